"""The simulated bench (aopredict plant): DM delay, held commands, POL identity, the frozen-flow
input, pacing, and the shm glue (with a fake core, and against real segments when the bindings
have re-attach and read_range)."""
import os
import threading
import time

import numpy as np
import pytest

from aopredict import _core
from aopredict.rtc import plant as plant_mod
from aopredict.rtc.plant import Pacer, Plant, PlantStreams
from aopredict.sim.atmosphere import rms_nm

N = 100  # n_across=12


@pytest.fixture(scope="module")
def phase():
    """2 s of the §5 atmosphere on 100 elements (generated once)."""
    return Plant(duration_s=2.0, seed=3).phases_nm


def close_loop(plant, controller, n_steps=None):
    """Run ``plant`` step by step; ``controller(k, s, applied)`` returns the command computed
    at step k (None: no answer). Returns residuals and measurements, (T, n)."""
    n_steps = n_steps or plant.n_frames
    r_all, s_all = np.empty((2, n_steps, plant.n_wfs), dtype=np.float32)
    for t in range(n_steps):
        r_all[t], s_all[t] = plant.step(t)
        u = controller(t, s_all[t], plant.applied_nm)
        if u is not None:
            assert plant.deliver(t, u)
    return r_all, s_all


def test_input_has_configured_rms_and_is_frozen_flow(phase):
    assert phase.shape == (2000, N) and phase.dtype == np.float32
    assert rms_nm(phase, remove_piston=True) == pytest.approx(2000.0, rel=1e-4)
    # Continuous: a frame moves the screens by v/fs ≈ 7 mm ≪ the 0.67 m pitch.
    step = rms_nm(np.diff(phase, axis=0), remove_piston=True)
    assert 0 < step < 0.05 * 2000
    again = Plant(duration_s=2.0, seed=3, input_rms_nm=500.0).phases_nm
    np.testing.assert_allclose(again, phase / 4, rtol=1e-5, atol=1e-3)


def test_zero_command_truth_is_phase(phase):
    plant = Plant(phases_nm=phase[:500], noise_nm=2.0)
    r, s = close_loop(plant, lambda k, s, a: np.zeros(N, np.float32))
    np.testing.assert_array_equal(r, phase[:500])
    assert np.std(s - r) == pytest.approx(2.0, rel=0.02)
    assert plant.late_commands == 0 and plant.frames == 500
    assert plant.residual_rms_nm == pytest.approx(rms_nm(phase[:500], True), rel=1e-5)


@pytest.mark.parametrize("lag", [1, 2, 3])
def test_oracle_cancels_the_phase(phase, lag):
    plant = Plant(phases_nm=phase[:400], lag=lag, noise_nm=1.5)
    r, _ = close_loop(plant, lambda k, s, a: phase[k + lag] if k + lag < 400 else None)
    np.testing.assert_array_equal(r[:lag], phase[:lag])  # nothing applied yet
    assert np.abs(r[lag:]).max() == 0.0
    assert plant.late_commands == 0


@pytest.mark.parametrize("lag", [1, 2])
def test_pol_integrator_residual_is_lag_error_plus_noise(phase, lag):
    plant = Plant(phases_nm=phase, lag=lag, noise_nm=3.0, seed=7)
    r, s = close_loop(plant, lambda k, s, applied: s + applied)  # u(k) = w(k)
    noise = s - r
    expected = phase[lag:] - phase[:-lag] - noise[:-lag]
    assert np.abs(r[lag:] - expected).max() < 1e-3  # float32 rounding of 2 µm values
    assert rms_nm(r[lag:], True) < 0.1 * 2000  # the loop is closed


def test_fractional_lag_interpolates(phase):
    plant = Plant(phases_nm=phase[:50], lag=1.5, noise_nm=0.0)
    commands = np.arange(1, 51, dtype=np.float32)[:, None] * np.ones(N, np.float32)
    r, _ = close_loop(plant, lambda k, s, a: commands[k])  # e(k) = k + 1
    applied = phase[:50] - r
    # u_applied(t) = ½ e(t − 1) + ½ e(t − 2) = ½ (t + t − 1)
    np.testing.assert_allclose(applied[2:, 0], 0.5 * (np.arange(2, 50) + np.arange(1, 49)),
                               atol=1e-3)
    np.testing.assert_allclose(applied[:2, 0], [0.0, 0.5], atol=1e-3)


@pytest.mark.parametrize("lag", [2.0, 1.5])
def test_stroke_limits_what_the_dm_applies(phase, lag):
    """Each command is limited to ±stroke_nm before the delay blend: a DM that saturates."""
    stroke = 40.0
    plant = Plant(phases_nm=phase[:50, :4], lag=lag, noise_nm=0.0, stroke_nm=stroke)
    i, f = int(np.floor(lag)), lag - np.floor(lag)
    commands = [np.array([100.0, -100.0, 10.0, -39.0], np.float32) * (1 + 0.01 * t)
                for t in range(50)]
    for t in range(50):
        residual, _ = plant.step(t)
        plant.deliver(t, commands[t])

        def e(k):
            return np.zeros(4) if k < 0 else np.clip(commands[k], -stroke, stroke)
        np.testing.assert_allclose(plant.applied_nm, (1 - f) * e(t - i) + f * e(t - i - 1),
                                   rtol=1e-6)
        np.testing.assert_allclose(residual, phase[t, :4] - plant.applied_nm, rtol=1e-6)
    with pytest.raises(ValueError, match="stroke_nm"):
        Plant(phases_nm=phase[:3], stroke_nm=0.0)


def test_late_commands_are_held_and_counted(phase):
    plant = Plant(phases_nm=phase[:20], lag=2, noise_nm=0.0)
    answered = {0, 1, 2, 5, 9}  # the daemon misses steps 3, 4, 6, 7, 8
    applied = []
    for t in range(20):
        plant.step(t)
        applied.append(plant.applied_nm[0])
        if t in answered:
            assert plant.deliver(t, np.full(N, 10.0 * (t + 1), np.float32))
        if t == 8:  # the answer to step 4 arrives when step 6 has already used e(4)
            assert not plant.deliver(4, np.full(N, -1.0, np.float32))
            assert not plant.deliver(9, np.zeros(N, np.float32))  # a step not yet taken
    e = [10, 20, 30, 30, 30, 60, 60, 60, 60, 100] + [100] * 8  # e(k), held when missing
    np.testing.assert_array_equal(applied, [0, 0] + e)
    # Late: steps 3, 4, 6, 7, 8 and 10..17 (resolved at steps 5..19).
    assert plant.late_commands == 5 + 8
    assert plant.discarded_commands == 2


def test_steps_must_be_in_order(phase):
    plant = Plant(phases_nm=phase[:3])
    plant.step(0)
    with pytest.raises(ValueError, match="in order"):
        plant.step(2)
    plant.step(1), plant.step(2)
    with pytest.raises(IndexError):
        plant.step(3)
    with pytest.raises(ValueError, match="lag"):
        Plant(phases_nm=phase[:3], lag=0.5)


# -- frame drops ------------------------------------------------------------------------------
def test_drops_are_binomial_and_leave_atmosphere_and_noise_unchanged():
    frames, p = 2000, 0.1
    kept = Plant(duration_s=2.0, seed=3, noise_nm=2.0)
    lossy = Plant(duration_s=2.0, seed=3, noise_nm=2.0, drop_fraction=p)
    np.testing.assert_array_equal(lossy.phases_nm, kept.phases_nm)  # the same atmosphere
    zero = lambda k, s, a: np.zeros(N, np.float32)  # noqa: E731
    r0, s0 = close_loop(kept, zero)
    r1, s1 = [], []
    for t in range(frames):
        r, s = lossy.step(t)
        r1.append(r)
        s1.append(s)
    dropped = [s is None for s in s1]
    assert lossy.dropped == sum(dropped) and kept.dropped == 0
    assert abs(lossy.dropped - frames * p) < 5 * np.sqrt(frames * p * (1 - p))
    assert lossy.stats()["dropped"] == lossy.dropped and kept.stats()["dropped"] == 0
    np.testing.assert_array_equal(np.array(r1), r0)  # truth is still every step's residual
    kept_steps = np.flatnonzero(~np.array(dropped))
    # The noise of a step does not depend on which steps were dropped.
    np.testing.assert_array_equal(np.array([s1[t] for t in kept_steps]), s0[kept_steps])


def test_dropped_step_holds_the_previous_command_and_is_not_late(phase):
    plant = Plant(phases_nm=phase[:400], lag=2, noise_nm=0.0, drop_fraction=0.3, seed=5)
    applied, dropped = [], []
    for t in range(400):
        _, wfs = plant.step(t)
        applied.append(plant.applied_nm[0])
        dropped.append(wfs is None)
        if wfs is not None:  # the daemon answers every frame it receives: e(t) = t + 1
            assert plant.deliver(t, np.full(N, t + 1.0, np.float32))
    assert 0 < plant.dropped == sum(dropped) and plant.late_commands == 0
    e, last = [], 0.0
    for t in range(398):
        last = last if dropped[t] else t + 1.0  # no answer to a dropped frame: e(t−1) held
        e.append(last)
    np.testing.assert_array_equal(applied, [0.0, 0.0] + e)


@pytest.mark.parametrize("bad", [-0.1, 1.0, 1.5, float("nan"), float("inf"), "0.1", True])
def test_invalid_drop_fraction_refused(phase, bad):
    with pytest.raises(ValueError, match="drop_fraction"):
        Plant(phases_nm=phase[:3], drop_fraction=bad)


def test_pacer_uses_absolute_deadlines_and_slips_after_a_stall():
    now = [10.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt + 0.0002  # every sleep overshoots by 0.2 ms

    pacer = Pacer(1000.0, clock=lambda: now[0], sleep=sleep)
    lateness = [pacer.wait(t) for t in range(1, 101)]
    # The overshoots do not accumulate: each deadline is t0 + t/rate.
    assert now[0] == pytest.approx(10.0 + 0.1 + 0.0002)
    assert max(lateness) == pytest.approx(0.0002)
    now[0] += 0.005  # a 5 ms stall: this frame starts late, without sleeping ...
    n = len(slept)
    assert pacer.wait(101) == pytest.approx(0.0052 - 0.001)
    assert len(slept) == n and pacer.slipped_s == pytest.approx(0.0042)
    # ... and the schedule slips: the next frame comes a full period later, not at once.
    before = now[0]
    assert pacer.wait(102) == pytest.approx(0.0002)
    assert now[0] - before == pytest.approx(0.001 + 0.0002)
    # Starting less than half a period late does not slip it.
    now[0] += 0.0012
    assert pacer.wait(103) == pytest.approx(0.0004)
    assert pacer.slipped_s == pytest.approx(0.0042)


# -- the shm glue, with an in-memory core ---------------------------------------------------
class FakeStream:
    def __init__(self, n, slots, pid):
        self.n, self.slots, self.writer_pid = n, slots, pid
        self.frame_counter, self.frames = 0, {}


class FakeCore:
    """ShmWriter/ShmReader over dicts, with segment ids standing in for inodes."""

    def __init__(self):
        self.segments, self.ids, self.next_id = {}, {}, 1

    def create(self, stream, n, slots, pid):
        self.segments[stream] = FakeStream(n, slots, pid)
        self.ids[stream], self.next_id = self.next_id, self.next_id + 1
        return self.segments[stream]

    def ShmWriter(self, loop, stream, n, slots, attach=False):
        seg = self.segments.get(stream) or self.create(stream, n, slots, os.getpid())

        class Writer:
            def write(self, values, tag=0, aux=0, source_ns=0):
                seg.frame_counter += 1
                seg.frames[seg.frame_counter] = (np.array(values, np.float32), tag, aux)

            frame_counter = property(lambda self: seg.frame_counter)
        return Writer()

    def ShmReader(self, loop, stream, expected_n=0):
        if stream not in self.segments:
            raise ValueError("cannot open")
        seg = self.segments[stream]

        class Reader:
            n, slots = seg.n, seg.slots
            frame_counter = property(lambda self: seg.frame_counter)
            writer_pid = property(lambda self: seg.writer_pid)

            def read_range(self, first, last):
                keys = [k for k in range(max(first, last - seg.slots + 1), last + 1)]
                frames = np.array([seg.frames[k][0] for k in keys]).reshape(-1, seg.n)
                meta = np.array([[k, 0, 0, seg.frames[k][1], 0] for k in keys],
                                dtype=np.uint64).reshape(-1, 5)
                return frames, meta
        return Reader()

    def daemon_write(self, values, tag):
        seg = self.segments["dm"]
        seg.frame_counter += 1
        seg.frames[seg.frame_counter] = (np.asarray(values, np.float32), tag)


def fake_streams(fake, n=4):
    streams = PlantStreams("fake", n, check_interval_s=0.0, core=fake)
    streams._segment_id = lambda: fake.ids.get("dm") if "dm" in fake.segments else None
    return streams


def test_streams_map_frames_to_steps_and_follow_the_daemon():
    fake = FakeCore()
    fake.create("wfs", 4, 64, os.getpid())
    fake.segments["wfs"].frame_counter = 40  # re-attached: frame numbers continue
    streams = fake_streams(fake)
    assert streams.poll(0.0) == []  # no dm yet
    for t in range(3):
        assert streams.publish(t, np.zeros(4), np.zeros(4)) == 41 + t
        assert fake.segments["truth"].frames[t + 1][1] == t  # tag = step
    assert streams.step_of(41) == 0 and streams.step_of(40) is None
    fake.create("dm", 4, 64, pid=111)
    fake.daemon_write(np.full(4, 9.0), tag=17)  # answers a previous run's frame: dropped
    fake.daemon_write(np.full(4, 1.0), tag=41)
    fake.daemon_write(np.full(4, 2.0), tag=42)
    got = streams.poll(1.0)
    assert [s for s, _ in got] == [0, 1] and got[1][1][0] == 2.0
    assert streams.dm_pid == 111 and streams.dm_opens == 1
    assert streams.poll(1.1) == []
    # The daemon restarts and re-attaches (same segment, new pid, counter continues).
    fake.segments["dm"].writer_pid = 222
    fake.daemon_write(np.full(4, 3.0), tag=43)
    assert [s for s, _ in streams.poll(2.0)] == [2]
    assert streams.dm_pid == 222 and streams.dm_opens == 2
    # It is removed, then recreated from scratch (new segment, counter from 0).
    del fake.segments["dm"]
    assert streams.poll(3.0) == [] and streams.dm_pid == 0
    fake.create("dm", 4, 64, pid=333)
    streams.publish(3, np.zeros(4), np.zeros(4))
    fake.daemon_write(np.full(4, 4.0), tag=44)
    assert [s for s, _ in streams.poll(4.0)] == [3]
    assert streams.dm_opens == 3


def test_run_loop_with_fake_core_and_integrator_daemon(phase):
    """The real-time loop end to end (pacing included) with a daemon answering in time."""
    fake = FakeCore()
    streams = fake_streams(fake, N)
    fake.create("dm", N, 64, pid=5)
    plant = Plant(phases_nm=phase[:300], lag=2, noise_nm=1.0)
    commands = {}
    original = streams.publish

    def publish_and_answer(t, wfs, residual, held=(-1, -1)):  # answered before the next frame
        frame = original(t, wfs, residual, held)
        k = frame - 1
        commands[k] = wfs + commands.get(k - 2, 0.0)  # POL integrator u = s + u(k − lag)
        fake.daemon_write(commands[k], tag=frame)
        return frame

    streams.publish = publish_and_answer
    result = plant_mod.run(plant, streams, quiet=True)
    assert result["frames"] == 300 and result["late_commands"] == 0
    assert 0.29 < result["elapsed_s"] < 2.0  # paced at 1 kHz
    truth = np.array([fake.segments["truth"].frames[t + 1][0] for t in range(300)])
    wfs = np.array([fake.segments["wfs"].frames[t + 1][0] for t in range(300)])
    noise = wfs - truth
    expected = phase[2:300] - phase[:298] - noise[:298]
    assert np.abs(truth[2:] - expected).max() < 1e-3
    assert result["residual_rms_nm"] == pytest.approx(rms_nm(truth, True), rel=1e-5)


def test_run_with_drops_maps_every_answer_to_its_step(phase):
    """Dropped frames are not written on wfs, truth still gets every step, and the daemon's
    answers (tag = wfs frame number) still reach the step they answer."""
    fake = FakeCore()
    fake.create("wfs", N, 64, os.getpid())
    fake.segments["wfs"].frame_counter = 7  # re-attached: frame numbers do not start at 1
    streams = fake_streams(fake, N)
    fake.create("dm", N, 64, pid=5)
    plant = Plant(phases_nm=phase[:400], lag=2, noise_nm=0.0, rate_hz=4000.0,
                  drop_fraction=0.1, seed=11)
    original = streams.publish

    def publish_and_answer(t, wfs, residual, held=(-1, -1)):  # answers e = step + 1 (tag)
        frame = original(t, wfs, residual, held)
        if frame is not None:
            assert wfs is not None and fake.segments["wfs"].frames[frame][1] == t
            fake.daemon_write(np.full(N, t + 1.0, np.float32), tag=frame)
        return frame

    streams.publish = publish_and_answer
    result = plant_mod.run(plant, streams, quiet=True)
    wfs = fake.segments["wfs"]
    assert result["frames"] == 400 and 0 < result["dropped"] == plant.dropped
    assert wfs.frame_counter - 7 == 400 - plant.dropped  # exactly the frames not dropped
    tags = [wfs.frames[f][1] for f in range(8, wfs.frame_counter + 1)]
    assert tags == sorted(set(tags)) and len(set(range(400)) - set(tags)) == plant.dropped
    assert [streams.step_of(f) for f in range(8, wfs.frame_counter + 1)] == tags
    assert streams.step_of(7) is None  # a previous run's frame
    assert fake.segments["truth"].frame_counter == 400
    assert [fake.segments["truth"].frames[t + 1][1] for t in range(400)] == list(range(400))
    # Every answer arrived in time and went to its step; dropped steps held the last command.
    assert result["late_commands"] == 0 and result["discarded_commands"] == 0
    truth = np.array([fake.segments["truth"].frames[t + 1][0] for t in range(400)])
    applied = (phase[:400] - truth)[:, 0]
    kept = set(tags)
    e, last = [], 0.0
    for t in range(398):
        last = t + 1.0 if t in kept else last
        e.append(last)
    np.testing.assert_allclose(applied, [0.0, 0.0] + e, atol=1e-3)
    # Each frame's DM acknowledgement names the frame whose answer (its step + 1) was applied.
    for f in range(8, wfs.frame_counter + 1):
        _, t, aux = wfs.frames[f]
        newer = aux & 0xFFFFFFFF
        assert applied[t] == pytest.approx(0.0 if newer == 0 else streams.step_of(newer) + 1.0,
                                           abs=1e-3)


def test_step_map_is_bounded():
    fake = FakeCore()
    streams = fake_streams(fake)
    for t in range(plant_mod.STEP_MAP_FRAMES + 10):
        streams.publish(t, np.zeros(4), np.zeros(4))
    assert len(streams._steps) == len(streams._frame_of) == plant_mod.STEP_MAP_FRAMES
    assert streams.step_of(10) is None and streams.step_of(11) == 10
    assert streams.step_of(plant_mod.STEP_MAP_FRAMES + 10) == plant_mod.STEP_MAP_FRAMES + 9


# -- real segments (needs the re-attach / read_range bindings) ------------------------------
needs_shm_api = pytest.mark.skipif(not hasattr(_core, "shm_inspect"),
                                   reason="bindings without attach/read_range yet")



def loop():
    name = f"plant{os.getpid()}"
    yield name
    for stream in ("wfs", "truth", "dm"):
        _core.shm_unlink(name, stream)


def fake_daemon(loop, n, lag, stop, restart_at=None):
    """Reads wfs, writes dm = the POL integrator answer, tag = the wfs frame number.
    At ``restart_at`` frames it removes and recreates its dm segment."""
    while not stop.is_set():
        try:
            wfs = _core.ShmReader(loop, "wfs", n)
            break
        except ValueError:
            time.sleep(0.005)
    dm = _core.ShmWriter(loop, "dm", n, 64, attach=True)
    history, last = {}, wfs.frame_counter
    while not stop.is_set():
        counter = wfs.wait_next(last, 0.05, mode="futex")
        if counter is None:
            continue
        frames, meta = wfs.read_range(last + 1, counter)
        last = counter
        for values, frame in zip(frames, meta[:, 0]):
            frame = int(frame)
            history[frame] = values + history.get(frame - lag, 0.0)
            dm.write(history[frame].astype(np.float32), tag=frame)
            if restart_at and frame == restart_at:
                del dm
                _core.shm_unlink(loop, "dm")
                dm = _core.ShmWriter(loop, "dm", n, 64)


@needs_shm_api
def test_against_real_segments(loop):
    plant = Plant(loop=loop, duration_s=1.5, seed=2)
    stop = threading.Event()
    daemon = threading.Thread(target=fake_daemon, args=(loop, N, 2, stop, 700))
    daemon.start()
    try:
        result = plant_mod.run(plant, quiet=True)
    finally:
        stop.set()
        daemon.join(5)
    assert result["frames"] == 1500
    assert result["dm_opens"] >= 2  # found the dm, then its replacement
    assert result["late_commands"] < 0.2 * 1500
    assert result["residual_rms_nm"] < 0.2 * 2000
    truth = _core.ShmReader(loop, "truth", N)
    values, meta = truth.read_latest_meta()
    assert meta["tag"] == 1499 and truth.frame_counter == 1500
    np.testing.assert_array_equal(values, plant._recent[1499 % len(plant._recent)])
    assert os.path.exists(f"/dev/shm/aopredict.{loop}.wfs")  # left for the orchestrator


@needs_shm_api
def test_main_runs_and_unlinks(loop, capsys):
    import argparse

    parser = argparse.ArgumentParser()
    plant_mod.add_arguments(parser)
    args = parser.parse_args(["--loop", loop, "--duration-s", "1.2", "--unlink"])
    assert plant_mod.main(args) == 0
    out = capsys.readouterr().out
    assert "dm absent" in out and "late_commands=" in out
    assert not os.path.exists(f"/dev/shm/aopredict.{loop}.wfs")
    assert not os.path.exists(f"/dev/shm/aopredict.{loop}.truth")


def test_changing_turbulence_options_parse_and_refuse_bad_values():
    import argparse
    import math
    from aopredict.sim.evolving import EvolvingAtmosphere
    change = plant_mod._wind_change("100,60,90,2")
    assert (change.start_s, change.duration_s, change.speed_factor) == (100, 60, 2)
    assert change.rotation_rad == pytest.approx(math.pi / 2)
    assert plant_mod._boiling("0.3,0.5").time_constant_s == 0.5
    onset = plant_mod._onset("30,0.2,15,45,5")
    assert (onset.start_s, onset.ramp_s, onset.layer.speed_mps) == (30, 5, 15)
    for parse, text in ((plant_mod._wind_change, "1,2,3"), (plant_mod._wind_change, "a,b,c,d"),
                        (plant_mod._wind_change, "0,-1,90,2"), (plant_mod._boiling, "2,1"),
                        (plant_mod._boiling, "0.5,0"), (plant_mod._onset, "1,0,10,0")):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)
    # The plant plays the changing atmosphere: the same sequence as EvolvingAtmosphere's.
    p = Plant(n_across=6, duration_s=0.2, input_rms_nm=None, seed=4, wind_change=change)
    atm = EvolvingAtmosphere(p.pupil, seed=4, wind_change=change)
    np.testing.assert_allclose(p.phases_nm, atm.phases_nm(200), rtol=1e-5, atol=1e-3)


def test_plant_plays_a_recorded_phase_file(tmp_path):
    phase = np.random.default_rng(0).normal(size=(50, 8)).astype(np.float32)
    np.save(tmp_path / "phase.npy", phase)
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((3, 8), np.nan))
    parser = __import__("argparse").ArgumentParser()
    plant_mod.add_arguments(parser)
    args = parser.parse_args(["--loop", "x", "--phases-npy", str(bad)])
    assert plant_mod.main(args) == 2  # refused before any segment is made
    p = Plant(phases_nm=np.load(tmp_path / "phase.npy"))
    assert p.n_frames == 50 and p.n_wfs == 8
