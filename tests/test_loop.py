"""The simulated AO loop: POL identities, the integrator's error budget, batch = per frame."""
import numpy as np
import pytest

import aopredict as ao
from aopredict.benchmark import translating_modes
from aopredict.sim.loop import AOLoop, LeakyIntegrator, OpenLoopIntegrator, PredictiveController


def phase(n_frames=600, m=36, seed=0):
    return (100.0 * translating_modes(n_frames, m, seed=seed, noise=0.0)).astype(np.float32)


@pytest.mark.parametrize("lag", [1.0, 2.0, 1.5, 2.3])
def test_pol_equals_open_loop(lag):
    phi = phase()
    run = AOLoop(lag=lag, noise_nm=0.0).run(phi, LeakyIntegrator(gain=0.4, leak=0.01))
    scale = np.abs(phi).max()
    assert np.abs(run.pol - phi).max() < 1e-5 * scale
    # The loop is closed: the integrator corrects most of the slow phase.
    assert run.rms_nm(100) < 0.5 * np.sqrt(np.mean(phi[100:] ** 2))


def test_integrator_residual_is_lag_error_plus_noise():
    phi = phase()
    loop = AOLoop(lag=2.0, noise_nm=3.0, seed=4)
    run = loop.run(phi, OpenLoopIntegrator())
    noise = loop.noise(phi.shape)
    expected = phi[2:] - phi[:-2] - noise[:-2]
    assert np.abs(run.residual[2:] - expected).max() < 1e-4 * np.abs(phi).max()
    # And its variance is the temporal structure function at 2 frames plus the noise variance.
    lag_var = np.mean((phi[2:] - phi[:-2]) ** 2)
    assert run.rms_nm(2) ** 2 == pytest.approx(lag_var + 9.0, rel=0.05)


@pytest.mark.parametrize("lag", [2.0, 2.5])
def test_batch_equals_frame_by_frame(lag):
    phi = phase(900)
    loop = AOLoop(lag=lag, noise_nm=0.5, seed=1)
    filt = ao.fit(phi[:600] + loop.noise((600, phi.shape[1])), order=4, lag=lag)
    frame = loop.run(phi, PredictiveController(filt))
    batch = loop.run_batch(phi, filt)
    scale = np.linalg.norm(frame.residual)
    assert np.linalg.norm(frame.residual - batch.residual) < 1e-4 * scale
    np.testing.assert_allclose(frame.pol, batch.pol, atol=1e-4 * np.abs(phi).max())


def test_prediction_beats_the_integrator_on_frozen_flow():
    phi = phase(3000, m=64, seed=2)
    loop = AOLoop(lag=2.0, noise_nm=0.05)
    train = phi[:2000] + loop.noise((2000, 64))
    filt = ao.fit(train, order=6, lag=2)
    integ = loop.run(phi[2000:], OpenLoopIntegrator()).rms_nm(10)
    pred = loop.run_batch(phi[2000:], filt).rms_nm(10)
    assert pred < integ / 3


def test_bad_arguments():
    with pytest.raises(ValueError):
        AOLoop(lag=0.5)
    with pytest.raises(ValueError):
        LeakyIntegrator(gain=0)
    filt = ao.Filter.identity(3, 2, 2)
    with pytest.raises(ValueError, match="predicts 3"):
        AOLoop().run(np.zeros((10, 4), np.float32), PredictiveController(filt))
