"""The aopredict-rtc daemon as a process: trainer kills, daemon kills, bad data, config.

Each test runs the real daemon binary on a unique loop. The test process plays the
plant (a thread writing WFS frames) and the trainer (FilterPublisher, in forked
children that are SIGKILLed).
"""
import os
import random
import signal
import subprocess
import threading
import time

import numpy as np
import pytest
from astropy.io import fits

from aopredict import Filter, _core
from aopredict.rtc.config import LoopConfig, daemon_command, load_config
from aopredict.rtc.status import STATUS_FIELDS, read_status

N, ORDER, CLIP = 8, 2, 50.0



class Plant(threading.Thread):
    """Writes WFS frames at about 2 kHz: ones, or what `frame()` returns."""

    def __init__(self, loop, frame=None):
        super().__init__(daemon=True)
        self.writer = _core.ShmWriter(loop, "wfs", N, 64, attach=True)
        self.frame = frame or (lambda k: np.ones(N, np.float32))
        self.stop = threading.Event()
        self.k = 0

    def run(self):
        while not self.stop.is_set():
            self.writer.write(self.frame(self.k), tag=self.k)
            self.k += 1
            time.sleep(0.0005)


def start_daemon(loop, tmp_path, **kw):
    """The daemon with IM = 0 (POL = WFS frame) so that command = F . history."""
    im = tmp_path / "im.fits"
    if not im.exists():
        fits.writeto(im, np.zeros((N, N), np.float32))
    config = LoopConfig(name=loop, n_wfs=N, order=ORDER, command_clip=CLIP, interaction=im, **kw)
    return subprocess.Popen(daemon_command(config, tmp_path), stderr=subprocess.PIPE, text=True)


def wait_for(predicate, timeout_s=10.0):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        value = predicate()
        if value:
            return value
        time.sleep(0.01)
    raise AssertionError("timed out")


def open_when_ready(loop, stream):
    def attempt():
        try:
            return _core.ShmReader(loop, stream)
        except ValueError:
            return None
    return wait_for(attempt)


def status(loop):
    """The daemon's latest status values by name (zeros before the first)."""
    return read_status(loop) or dict.fromkeys(STATUS_FIELDS, 0.0)


def filter_for(generation):
    """Every element encodes the generation, so a mixed filter would show."""
    return np.full((N, ORDER * N), _coefficient(generation), np.float32)


def _coefficient(generation):
    return np.float32((generation % 1000 + 1) * 1e-4)


def expected_command(generation):
    # Frames of ones through a filter of constant c: c * order * N (identity: 1).
    return 1.0 if generation == 0 else float(_coefficient(generation)) * ORDER * N


def check_commands(loop):
    """Every command in the telemetry ring is finite, within the clip, and the product
    of one whole filter: the one its generation says."""
    tel = _core.ShmReader(loop, "telemetry")
    frames, meta = tel.read_range(max(1, tel.frame_counter - tel.slots + 2), tel.frame_counter)
    assert len(frames) > 0
    # A gap of more than `order` frames resets the history: the integrator
    # answers until `order` frames have come in again (docs/rtc.md).
    reset = (meta[:, 5] & _core.FRAME_FLAGS["reset"]) != 0
    since = np.zeros(len(meta), int)
    for i in range(1, len(meta)):
        since[i] = 0 if reset[i] else since[i - 1] + 1
    cmd = frames[ORDER + 1:, N:]  # after the first `order` frames of history
    assert np.all(np.isfinite(cmd)) and np.all(np.abs(cmd) <= CLIP)
    for c, gen, k in zip(cmd, meta[ORDER + 1:, 4], since[ORDER + 1:]):
        np.testing.assert_allclose(c, 1.0 if k < ORDER - 1 else expected_command(int(gen)), rtol=1e-5)
    return meta


def stop_daemon(proc):
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    return err


def test_trainer_killed_100_times_daemon_keeps_its_last_good_filter(loop, tmp_path):
    plant = Plant(loop)
    plant.start()
    daemon = start_daemon(loop, tmp_path)
    try:
        open_when_ready(loop, "status")

        def trainer():  # publishes back to back until killed
            pub = _core.FilterPublisher(loop, N, N, ORDER, attach=True)
            while True:
                pub.publish(filter_for(pub.generation + 1), lag=2.0, pol_delay=2.0)

        rng = random.Random(1)
        for _ in range(100):
            pid = os.fork()
            if pid == 0:
                try:
                    trainer()
                finally:
                    os._exit(1)
            time.sleep(rng.uniform(0.001, 0.02))
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            assert daemon.poll() is None
        frames_before = status(loop)["frames"]
        check_commands(loop)
        # The next trainer publishes normally and the daemon adopts it.
        pub = _core.FilterPublisher(loop, N, N, ORDER, attach=True)
        gen = pub.publish(filter_for(pub.generation + 1), lag=2.0, pol_delay=2.0)
        wait_for(lambda: status(loop)["generation"] == gen)
        wait_for(lambda: status(loop)["frames"] > frames_before + 100)
        meta = check_commands(loop)
        assert meta[-1, 4] == gen
        assert status(loop)["rejects"] == 0
    finally:
        plant.stop.set()
        plant.join()
        stop_daemon(daemon)


def test_daemon_killed_restarted_daemon_reattaches(loop, tmp_path):
    plant = Plant(loop)
    plant.start()
    pub = None
    daemon = start_daemon(loop, tmp_path)
    try:
        open_when_ready(loop, "status")
        pub = _core.FilterPublisher(loop, N, N, ORDER, attach=True)
        gen = pub.publish(filter_for(pub.generation + 1), lag=2.0, pol_delay=2.0)
        wait_for(lambda: status(loop)["generation"] == gen)
        dm = _core.ShmReader(loop, "dm")
        before = dm.frame_counter
        daemon.send_signal(signal.SIGKILL)
        daemon.wait()
        time.sleep(0.1)
        daemon = start_daemon(loop, tmp_path, adopt_filter=True)
        # Same segments, counters carry on, the published filter is taken up
        # again (adopt_filter: a restart after a crash; by default a filter
        # published before the daemon started is ignored).
        wait_for(lambda: dm.frame_counter > before + 200)
        wait_for(lambda: status(loop)["generation"] == gen)
        assert _core.ShmReader(loop, "dm").writer_pid == daemon.pid
        check_commands(loop)
        # The trainer carries on with the same publisher.
        gen2 = pub.publish(filter_for(pub.generation + 1), lag=2.0, pol_delay=2.0)
        wait_for(lambda: status(loop)["generation"] == gen2)
        assert plant.is_alive()
    finally:
        plant.stop.set()
        plant.join()
        stop_daemon(daemon)


def test_bad_frames_and_filters_are_refused_and_counted(loop, tmp_path):
    bad = {3: np.nan, 4: np.inf, 5: -np.inf}
    big = np.full(N, 1e6, np.float32)

    def frame(k):
        if k % 50 in bad:
            f = np.ones(N, np.float32)
            f[k % N] = bad[k % 50]
            return f
        return big if k % 50 == 20 else np.ones(N, np.float32)

    plant = Plant(loop, frame)
    plant.start()
    daemon = start_daemon(loop, tmp_path)
    try:
        open_when_ready(loop, "status")
        wait_for(lambda: status(loop)["bad_frames"] >= 9)
        pub = _core.FilterPublisher(loop, N, N, ORDER, attach=True)
        gen = pub.publish(filter_for(1), lag=2.0, pol_delay=2.0)
        wait_for(lambda: status(loop)["generation"] == gen)
        nan_filter = filter_for(2)
        nan_filter[3, 5] = np.nan
        pub.publish(nan_filter, lag=2.0, pol_delay=2.0)
        wait_for(lambda: status(loop)["rejects"] >= 1)
        time.sleep(0.2)
        s = status(loop)
        assert s["generation"] == gen  # the old filter stays
        assert s["clipped"] > 0
        tel = _core.ShmReader(loop, "telemetry")
        frames, meta = tel.read_range(1, tel.frame_counter)
        cmd = frames[:, N:]
        assert np.all(np.isfinite(cmd)) and np.all(np.abs(cmd) <= CLIP)
        assert np.all(np.isfinite(frames[:, :N]))  # no NaN reaches the POL history either
    finally:
        plant.stop.set()
        plant.join()
        err = stop_daemon(daemon)
    assert "rejected filter" in err


def test_wrong_size_wfs_stream_is_refused_with_the_reason(loop, tmp_path):
    _core.ShmWriter(loop, "wfs", N + 1, 8)
    daemon = start_daemon(loop, tmp_path)
    time.sleep(0.5)
    assert daemon.poll() is None  # keeps waiting for a correct stream
    err = stop_daemon(daemon)
    assert f"n = {N + 1}" in err and f"expected n = {N}" in err


def test_sigterm_exits_cleanly_with_a_summary(loop, tmp_path):
    plant = Plant(loop)
    plant.start()
    daemon = start_daemon(loop, tmp_path)
    try:
        open_when_ready(loop, "status")
        wait_for(lambda: status(loop)["frames"] > 50)
    finally:
        plant.stop.set()
        plant.join()
        err = stop_daemon(daemon)
    assert "stopped after" in err


def test_daemon_starts_on_a_filter_file(loop, tmp_path):
    path = tmp_path / "start.fits"
    Filter(filter_for(41), ORDER, 2.0).save(path)
    plant = Plant(loop)
    plant.start()
    daemon = start_daemon(loop, tmp_path, filter=path)
    try:
        open_when_ready(loop, "status")
        wait_for(lambda: status(loop)["frames"] > ORDER + 20)
        tel = _core.ShmReader(loop, "telemetry")
        frames, meta = tel.read_range(1, tel.frame_counter)
        # Generation 0 is the file's filter, not the identity: constant ones -> c * order * N.
        np.testing.assert_allclose(frames[ORDER + 1:, N:],
                                   float(_coefficient(41)) * ORDER * N, rtol=1e-5)
        assert np.all(meta[:, 4] == 0)
    finally:
        plant.stop.set()
        plant.join()
        stop_daemon(daemon)
    other = tmp_path / "other.fits"
    Filter(np.zeros((N, (ORDER + 1) * N)), ORDER + 1, 2.0).save(other)
    with pytest.raises(ValueError, match="order"):
        daemon_command(LoopConfig(name=loop, n_wfs=N, order=ORDER, command_clip=CLIP,
                                  filter=other), tmp_path)


def test_daemon_applies_a_filter_of_fewer_targets_through_its_cm(loop, tmp_path):
    """fit(targets=...) with 3 target values from the 8 WFS values: the daemon predicts 3
    values (--n-target) and the CM (8, 3) maps them to commands."""
    path = tmp_path / "targets.fits"
    c = float(_coefficient(7))
    Filter(np.full((3, ORDER * N), c), ORDER, 2.0, m_telemetry=N, targets=True).save(path)
    cm = tmp_path / "cm.fits"
    fits.writeto(cm, np.full((N, 3), 0.5, np.float32))
    plant = Plant(loop)
    plant.start()
    daemon = start_daemon(loop, tmp_path, filter=path, control=cm)
    try:
        open_when_ready(loop, "status")
        wait_for(lambda: status(loop)["frames"] > ORDER + 20)
        tel = _core.ShmReader(loop, "telemetry")
        frames, _ = tel.read_range(1, tel.frame_counter)
        # POL = ones: each target c · order · N, each command 0.5 · 3 of them.
        np.testing.assert_allclose(frames[ORDER + 1:, N:], 1.5 * c * ORDER * N, rtol=1e-5)
    finally:
        plant.stop.set()
        plant.join()
        stop_daemon(daemon)


def test_daemon_reads_another_sensor_and_falls_back_when_it_goes_stale(loop, tmp_path):
    """streams.extra (docs/rtc.md, "Other sensors"): the sensor's readings join the POL in
    the filter's input frame; silent for extra_stale_frames frames, the loop runs the
    fallback filter (the identity) and flags the frames."""
    p = 2
    acc = _core.ShmWriter(loop, "acc", p, 64)
    matrix = np.zeros((N, ORDER * (N + p)))
    matrix[:, N] = 0.5  # every output: 0.5 × the first extra value, newest frame
    path = tmp_path / "fused.fits"
    Filter(matrix, ORDER, 2.0).save(path)
    plant = Plant(loop)
    plant.start()
    daemon = start_daemon(loop, tmp_path, filter=path, extra_stream="acc", n_extra=p,
                          extra_ratio=2, extra_stale_frames=5)
    fallback_bit = dict(_core.FRAME_FLAGS)["fallback"]
    try:
        open_when_ready(loop, "status")
        tel = open_when_ready(loop, "telemetry")
        assert tel.n == N + N + p + 1
        writing = threading.Event()
        writing.set()

        def sensor():
            while not plant.stop.is_set():
                if writing.is_set():
                    acc.write(np.array([8.0, -1.0], np.float32))
                time.sleep(0.0002)
        thread = threading.Thread(target=sensor, daemon=True)
        thread.start()
        wait_for(lambda: status(loop)["frames"] > 200)
        frames, meta = tel.read_range(tel.frame_counter - 50, tel.frame_counter)
        fresh = (meta[:, 5].astype(np.int64) & fallback_bit) == 0
        assert fresh.mean() > 0.9
        np.testing.assert_allclose(frames[fresh, N:2 * N], 4.0, rtol=1e-6)  # 0.5 × 8
        assert np.all(frames[fresh, 2 * N:2 * N + p] == [8.0, -1.0])  # the extra values used
        writing.clear()
        start = status(loop)["frames"]
        wait_for(lambda: status(loop)["frames"] > start + 200)
        frames, meta = tel.read_range(tel.frame_counter - 50, tel.frame_counter)
        assert np.all(meta[:, 5].astype(np.int64) & fallback_bit)
        np.testing.assert_allclose(frames[:, N:2 * N], 1.0)  # the identity: POL = ones
        assert np.all(frames[:, -1] >= 5)  # the extra values' age, frames
        assert status(loop)["extra_fallback"] >= 50
    finally:
        plant.stop.set()
        plant.join()
        stop_daemon(daemon)
    with pytest.raises(ValueError, match="other sensors' values per frame"):
        daemon_command(LoopConfig(name=loop, n_wfs=N, order=ORDER, command_clip=CLIP,
                                  filter=path), tmp_path)  # a fused filter without the sensor


def test_config_file_round_trip_and_refusals(tmp_path):
    good = tmp_path / "loop.toml"
    good.write_text('[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 5.0\norder = 3\n'
                    'wait = "spin"\n')
    config = load_config(good)
    assert (config.name, config.n_wfs, config.order, config.wait) == ("abc", 10, 3, "spin")
    argv = daemon_command(config, tmp_path)
    assert argv[argv.index("--order") + 1] == "3" and argv[argv.index("--clip") + 1] == "5.0"
    cases = {
        '[loop]\nname = "abc"\nn_wfs = 10\n': "command_clip",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\nspeed = 3\n': "speed",
        '[loop]\nname = "a b"\nn_wfs = 10\ncommand_clip = 1.0\n': "loop.name",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = -1.0\n': "command_clip",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\n[matrices]\ncontrol = "no.fits"\n':
            "does not exist",
        'not toml [': "not valid TOML",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\n[matrices]\ninteraction = 0\n':
            "finite, non-zero number",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\n[matrices]\ncontrol = nan\n':
            "finite, non-zero number",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\n[matrices]\ncontrol = 1e300\n':
            "finite, non-zero number",
        '[loop]\nname = "abc"\nn_wfs = 10\nn_act = 6\ncommand_clip = 1.0\n[matrices]\n'
        'interaction = -1\n': "needs n_act = n_wfs",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\n[matrices]\ninteraction = -1\n':
            "opposite signs",
        '[loop]\nname = "abc"\nn_wfs = 10\ncommand_clip = 1.0\n[matrices]\n'
        'interaction = 2.0\ncontrol = -0.5\n': "opposite signs",
        # Refused before a filter is read or densified (a local filter of this size is small).
        '[loop]\nname = "abc"\nn_wfs = 5000\norder = 12\ncommand_clip = 1.0\n':
            "exceeds the daemon's filter limit",
    }
    for text, reason in cases.items():
        good.write_text(text)
        with pytest.raises(ValueError, match=reason):
            load_config(good)
    fits.writeto(tmp_path / "im.fits", np.zeros((4, 10), np.float32))
    config = LoopConfig(name="abc", n_wfs=10, command_clip=1.0, interaction=tmp_path / "im.fits")
    with pytest.raises(ValueError, match=r"shape \(4, 10\), expected \(10, 10\)"):
        daemon_command(config, tmp_path)


def test_daemon_refuses_bad_arguments():
    from aopredict.rtc.config import rtc_binary

    for args, reason in ((["--loop", "x", "--n-wfs", "4"], "required"),
                         (["--loop", "x", "--n-wfs", "4", "--clip", "1", "--speed", "2"], "unknown"),
                         (["--loop", "x", "--n-wfs", "4", "--clip", "-1"], "clip"),
                         (["--loop", "x", "--n-wfs", "4", "--clip", "1", "--im-scale", "0"],
                          "--im-scale: must be a finite, non-zero"),
                         (["--loop", "x", "--n-wfs", "4", "--clip", "1", "--cm-scale", "1e40"],
                          "--cm-scale: must be a finite, non-zero"),
                         (["--loop", "x", "--n-wfs", "4", "--clip", "1", "--im-scale", "-1",
                           "--im", "/nonexistent.npy"], "exclude each other")):
        proc = subprocess.run([rtc_binary(), *args], capture_output=True, text=True, timeout=10)
        assert proc.returncode == 2 and reason in proc.stderr
