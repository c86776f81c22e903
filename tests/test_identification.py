"""Delay and optical gain from closed-loop telemetry (issue 9, point 3): with a probe at 1% of
the residual, known fractional delays and gains are recovered; without one the uncertainty is
infinite (the data cannot tell them apart)."""
import numpy as np
import pytest

from aopredict import identify
from aopredict.identification import probe_sequence
from aopredict.sim.atmosphere import FrozenFlowAtmosphere
from aopredict.sim.loop import AOLoop, LoopRun, OpenLoopIntegrator
from aopredict.sim.pupil import Pupil
from aopredict.stability import integrator_radius

from test_live_trainer import fake_daemon  # noqa: F401  (the fixture)


@pytest.fixture(scope="module")
def phase():
    pupil = Pupil(n_across=10)
    atmosphere = FrozenFlowAtmosphere(pupil, r0_m=0.2, rate_hz=1000.0, seed=2)
    x = atmosphere.phases_nm(20000).astype(np.float32)
    return x * np.float32(2000 / np.sqrt(np.mean(np.var(x, axis=1))))


def closed_loop(phase, true_delay, gain, pol_delay=2.0, probe_fraction=0.01, seed=0):
    loop = AOLoop(lag=true_delay, pol_delay=pol_delay, optical_gain=gain, noise_nm=1.51,
                  seed=seed)
    plain = loop.run(phase[:2000], OpenLoopIntegrator())
    rms = float(np.sqrt(np.mean(plain.measurement[200:].astype(np.float64) ** 2)))
    probe = probe_sequence(len(phase), phase.shape[1], probe_fraction * rms, seed=seed + 1)
    run = loop.run(phase, OpenLoopIntegrator(), probe_nm=probe)
    settled = slice(500, None)  # the loop closes from zero: leave out its first frames
    return LoopRun(run.residual[settled], run.pol[settled], run.command[settled],
                   run.measurement[settled]), probe[settled]


@pytest.mark.parametrize("true_delay, gain, seed", [(1.0, 1.0, 0), (1.7, 0.75, 1),
                                                    (2.3, 1.25, 2), (3.5, 1.0, 3),
                                                    (3.2, 0.7, 4), (1.5, 1.3, 5)])
def test_probe_recovers_delay_and_gain(phase, true_delay, gain, seed):
    pol_delay = float(np.floor(true_delay))  # POL at the integer part: a delay error
    assert integrator_radius(pol_delay, true_delay, gain) < 1  # the loop runs
    run, probe = closed_loop(phase, true_delay, gain, pol_delay=pol_delay, seed=seed)
    found = identify(run.measurement, run.command, probe)
    assert abs(found.delay_frames - true_delay) < 0.1, found.describe()
    assert abs(found.gain / gain - 1) < 0.05, found.describe()
    # The reported 1σ is honest: the truth lies within 4σ, and σ is not absurdly large.
    assert abs(found.delay_frames - true_delay) < 4 * found.delay_uncertainty + 1e-3
    assert abs(found.gain - gain) < 4 * found.gain_uncertainty + 1e-3
    assert found.delay_uncertainty < 0.1 and found.gain_uncertainty < 0.05 * gain


def test_interaction_matrix_scale_is_the_gain(phase):
    """Commands in another basis: IM maps them to the WFS; the gain is relative to IM."""
    run, probe = closed_loop(phase, 2.0, 1.0)
    m = phase.shape[1]
    im = 2.0 * np.eye(m)  # the DM in half-units: commands u/2 give the same measurement
    found = identify(run.measurement, run.command / 2.0, probe / 2.0, im)
    assert abs(found.delay_frames - 2.0) < 0.1
    assert abs(found.gain - 1.0) < 0.05


def test_without_probe_the_uncertainty_covers_anything(phase):
    run, _ = closed_loop(phase, 2.3, 1.25, probe_fraction=0.0)
    found = identify(run.measurement, run.command)
    assert not found.probe
    assert found.delay_uncertainty == np.inf and found.gain_uncertainty == np.inf
    assert "not identifiable" in found.describe()


def test_bad_input_refused(phase):
    run, probe = closed_loop(phase[:3500], 2.0, 1.0)
    s, u = run.measurement, run.command
    with pytest.raises(ValueError, match="NaN"):
        bad = s.copy()
        bad[10, 3] = np.nan
        identify(bad, u, probe)
    with pytest.raises(ValueError, match="frames"):
        identify(s[:-1], u, probe)
    with pytest.raises(ValueError, match="probe shape"):
        identify(s, u, probe[:, :5])
    with pytest.raises(ValueError, match="zero"):
        identify(s, u, np.zeros_like(probe))
    with pytest.raises(ValueError, match="too few"):
        identify(s[:100], u[:100], probe[:100])
    with pytest.raises(ValueError, match="interaction matrix"):
        identify(s, u, probe, np.eye(3))


def test_run_live_identifies_the_delay_and_warns(fake_daemon, phase):
    """The trainer with the daemon's probe on: telemetry [POL | command | probe] from a loop
    whose true delay is 2.3 frames while POL assumes 2.0."""
    from aopredict.rtc.trainer import run_live

    core, loop, make = fake_daemon
    run, probe = closed_loop(phase, 2.3, 1.0, pol_delay=2.0, seed=7)
    n = phase.shape[1]
    n_frames = len(run.pol)
    tele = make(n, 2 * n, 4, dict(rate_hz=1000.0, lag=2.0, order=4, pol_delay=2.0,
                                  probe_rms=float(probe[0, 0] ** 2) ** 0.5),
                slots=32768)
    for t in range(n_frames):
        tele.write(np.concatenate([run.pol[t], run.command[t], probe[t]]).astype(np.float32),
                   tag=t + 1)
    lines = []
    counts = run_live(loop, log=lines.append, duration_s=60.0, poll_s=0.002, backlog=True,
                      identify_s=15.0, stop=lambda: any(ln.startswith("identified")
                                                        for ln in lines))
    assert len(counts["identifications"]) == 1, lines
    found = counts["identifications"][0]
    assert abs(found["delay_frames"] - 2.3) < 0.1 and abs(found["gain"] - 1) < 0.05
    assert any(ln.startswith("warning: the identified delay") for ln in lines), lines


def test_real_daemon_probe_identifies_the_plant_delay(tmp_path):
    """The real plant (true delay 2.3 frames) against the real daemon (pol_delay 2.0) with
    its probe at about 1% of the residual: the telemetry [POL | command | probe] it records
    gives back the plant's delay."""
    import os

    from daemon_run import run_against_daemon

    from aopredict.rtc import plant as plant_mod
    from aopredict.rtc.config import LoopConfig
    from aopredict.rtc.identifier import LiveIdentifier
    from aopredict.rtc.shm_tool import remove_loop

    loop = f"test_probe_{os.getpid()}"
    plant = plant_mod.Plant(loop=loop, n_across=12, rate_hz=1000.0, lag=2.3, duration_s=8.0,
                            seed=3)
    streams = plant_mod.PlantStreams(loop, plant.n_wfs)
    config = LoopConfig(name=loop, n_wfs=plant.n_wfs, order=4, lag=2.0, pol_delay=2.0,
                        command_clip=20000.0, dm_ack=True, probe_rms=0.4, telemetry_slots=16384)
    try:
        _, status, values, meta, _ = run_against_daemon(config, plant, streams, tmp_path)
    finally:
        remove_loop(loop)
    assert status["probe_rms"] == pytest.approx(0.4)
    n = plant.n_wfs
    assert values.shape[1] == 3 * n
    probe = values[:, 2 * n:]
    assert np.all(np.isclose(np.abs(probe), 0.4))
    identifier = LiveIdentifier(n, n, 2.0, window_frames=int(0.8 * len(values)),
                                invalid_flags=int(_core_invalid()))
    found = identifier.add(values[500:], meta[500:, 0], meta[500:, 5])
    assert len(found) == 1
    assert abs(found[0].delay_frames - 2.3) < 0.1, found[0].describe()
    # 7 s here, not the 20 s of the ±5% target: the gain within 3σ, σ below 10%.
    assert abs(found[0].gain - 1.0) < 3 * found[0].gain_uncertainty, found[0].describe()
    assert found[0].gain_uncertainty < 0.1, found[0].describe()
    assert identifier.warning(found[0]) is not None


def _core_invalid():
    from aopredict import _core
    return _core.FRAME_INVALID


def test_live_identifier_bridges_lost_and_flagged_frames(phase):
    """Frames lost and frames flagged invalid start new segments: the window still completes
    (lags never cross a gap) and the delay is still right."""
    from aopredict.rtc.identifier import LiveIdentifier

    run, probe = closed_loop(phase, 2.3, 1.0, pol_delay=2.0, seed=8)
    rows = np.concatenate([run.pol, run.command, probe], axis=1)
    tags = np.arange(1, len(rows) + 1)
    keep = np.ones(len(rows), dtype=bool)
    keep[5000:5040] = False  # lost
    flags = np.zeros(len(rows), dtype=np.int64)
    flags[12000:12003] = 1  # refused (e.g. replaced)
    n = phase.shape[1]
    identifier = LiveIdentifier(n, n, 2.0, window_frames=int(keep.sum()) - 200,
                                invalid_flags=1)
    found = identifier.add(rows[keep], tags[keep], flags[keep])
    assert len(found) == 1
    assert abs(found[0].delay_frames - 2.3) < 0.1, found[0].describe()
    with pytest.raises(ValueError, match="segments"):
        identify(run.measurement, run.command, probe, segments=[(100, 50)])
