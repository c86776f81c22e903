"""One closed-loop run of the real plant against the real daemon (shared by the test suites)."""
import signal
import subprocess
import time

from aopredict import _core
from aopredict.rtc import plant as plant_mod
from aopredict.rtc.config import daemon_command
from aopredict.rtc.status import read_status


def run_against_daemon(config, plant, streams, workdir):
    """Start ``aopredict-rtc`` on ``config`` (matrices in ``workdir``), wait for its status,
    run ``plant`` through ``streams`` to the end, read the final status and the whole
    telemetry ring, stop the daemon with SIGTERM (it must exit 0).

    Returns (plant stats, final status, telemetry values, telemetry meta, daemon stderr).
    """
    loop = config.name
    daemon = subprocess.Popen(daemon_command(config, workdir), stderr=subprocess.PIPE, text=True)
    try:
        for _ in range(1000):
            if read_status(loop) is not None:
                break
            assert daemon.poll() is None, daemon.communicate()[1]
            time.sleep(0.01)
        stats = plant_mod.run(plant, streams, quiet=True)
        time.sleep(0.25)  # a status period after the last frame
        status = read_status(loop)
        tel = _core.ShmReader(loop, "telemetry")
        values, meta = tel.read_range(1, tel.frame_counter)
    finally:
        daemon.send_signal(signal.SIGTERM)
        _, err = daemon.communicate(timeout=10)
    assert daemon.returncode == 0, err
    return stats, status, values, meta, err
