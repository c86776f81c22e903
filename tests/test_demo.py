"""`aopredict demo`: Ctrl-C stops plant, daemon and trainer and leaves no segment behind; the
comparison with the integrator under changing turbulence."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest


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


def test_integrator_reference_is_the_lag_error_of_the_integrator():
    """On a ramp φ_e(t) = a_e·t without noise the integrator lags by 2 frames: its residual is
    2·a_e, and the demo's metric is its spread over the elements."""
    from aopredict.rtc.demo import integrator_reference
    slopes = np.array([0.0, 1.0, 3.0, -2.0])
    phase = np.arange(50)[:, None] * slopes[None, :]
    r = integrator_reference(phase, 2.0, 0.0)
    np.testing.assert_allclose(r[2:], np.std(2 * slopes), rtol=1e-6)


def test_compare_counts_the_span_worse_than_the_integrator():
    from aopredict.robustness.wind import compare
    rate, n = 1000.0, 10000
    steps = np.arange(n)
    reference = np.full(n, 30.0)
    live = np.full(n, 10.0)
    live[4000:5500] = 45.0  # 1.5 s above the integrator
    out = compare(steps, live, reference, rate, 1000)
    assert out["worse_than_integrator_s"] == pytest.approx(1.5)
    assert out["min_gain"] == pytest.approx(30 / 45)
    assert max(out["gain_per_window"]) == pytest.approx(3.0)
    assert out["reached_target_s"] == 0.0 and out["min_gain_after_reached"] == out["min_gain"]
    missing = steps % 7 != 0  # frames the watcher never saw are left out, not counted as 0
    assert compare(steps[missing], live[missing], reference, rate, 1000)[
        "worse_than_integrator_s"] == pytest.approx(1.5)
    # A gap of 2 s (the watcher lost them): no span across it, times still in seconds.
    seen = (steps < 2000) | (steps >= 4000)
    slow = np.where(steps < 5000, 45.0, 10.0)  # above the integrator until 5 s
    gapped = compare(steps[seen], slow[seen], reference, rate, 1000)
    assert gapped["worse_than_integrator_s"] == pytest.approx(1.0)  # 4–5 s, not 1–5 s
    assert gapped["reached_target_s"] == pytest.approx(4.0)  # the window at 5 s from 1 s


def test_filter_generations_and_their_interval():
    """demo.json's filter_interval_s: the median time between the new generations the
    telemetry shows (a return to 0, the identity, is not a new filter; its end is)."""
    from aopredict.rtc.demo import filter_interval_s, new_generations

    t = np.arange(10) * 1_000_000_000
    gen = np.array([0, 0, 1, 1, 2, 2, 0, 3, 3, 3])
    found = new_generations(t, gen, 0)
    assert found == [(2 * 10**9, 1), (4 * 10**9, 2), (7 * 10**9, 3)]
    assert filter_interval_s(found) == pytest.approx(2.5)
    assert new_generations(t[:2], np.array([3, 3]), 3) == []  # continues the last one seen
    assert filter_interval_s(found[:1]) is None

