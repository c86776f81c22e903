"""`aopredict demo`: Ctrl-C stops plant, daemon and trainer, and leaves no segment behind."""
import json
import os
import signal
import subprocess
import sys
import time


def processes_naming(loop):
    """Pids of live processes whose command line names the loop."""
    pids = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                if loop.encode() in f.read():
                    pids.append(int(pid))
        except OSError:
            pass
    return pids


def test_ctrl_c_stops_everything_and_leaves_nothing(loop, tmp_path):
    proc = subprocess.Popen(
        [sys.executable, "-m", "aopredict.cli", "demo", "--loop", loop, "--duration-s", "60",
         "--out", str(tmp_path), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    trainer_log = tmp_path / "demo_trainer.log"
    deadline = time.monotonic() + 60
    while not (trainer_log.exists() and trainer_log.stat().st_size > 0):  # all three running
        assert proc.poll() is None, proc.communicate()[0]
        assert time.monotonic() < deadline, "the trainer never started"
        time.sleep(0.1)
    time.sleep(1.0)
    assert len(processes_naming(loop)) >= 4  # demo, plant, daemon, trainer
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C in a terminal does
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == 0, out
    assert not [n for n in os.listdir("/dev/shm") if n.startswith(f"aopredict.{loop}.")]
    assert processes_naming(loop) == []
    summary = json.loads((tmp_path / "demo.json").read_text())
    assert {"first_filter_s", "integrator_residual_nm", "predictive_residual_nm", "gain",
            "frames", "missed_frames", "truth_frames", "spike_frames", "worst_frame_nm",
            "caught_up_frames", "unacked_frames"} <= set(summary)
    assert summary["frames"] > 1000 and (tmp_path / "demo.png").exists()
