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
