"""The frozen-flow model identified from telemetry (aopredict.flow_model, issue 12 part 3)."""
import numpy as np
import pytest

from aopredict.filter import Filter
from aopredict.flow_model import identify_flow, physical_filter, shift_matrix
from aopredict.sim.atmosphere import FrozenFlowAtmosphere, Layer
from aopredict.sim.pupil import Pupil

RATE = 1000.0


def layer_phase(n_frames, layers, n_across=16, seed=0):
    pupil = Pupil(n_across=n_across)
    atm = FrozenFlowAtmosphere(pupil, layers, r0_m=0.2, rate_hz=RATE, seed=seed)
    return atm.phases_nm(n_frames).astype(np.float64), pupil.grid_index[:, ::-1].astype(float), \
        pupil


def velocity_of(layer, pupil):
    """A layer's velocity in pitches per frame."""
    speed = layer.speed_mps / (pupil.pitch_m * RATE)
    return speed * np.array([np.cos(layer.direction_rad), np.sin(layer.direction_rad)])


@pytest.mark.parametrize("speed_pitch, direction", [(0.3, 0.5), (0.05, 2.4), (0.011, -1.2)])
def test_identifies_the_velocity_of_one_layer(speed_pitch, direction):
    """One frozen layer at 0.011–0.3 pitch per frame in three directions: the velocity is
    recovered to 3% of the speed (the time lag adapts: about 1.5 pitches of travel)."""
    pupil = Pupil(n_across=16)
    layer = Layer(1.0, speed_pitch * pupil.pitch_m * RATE, direction, 20.0)
    w, xy, _ = layer_phase(4000, [layer])
    found = identify_flow(w, xy)
    truth = velocity_of(layer, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.03 * np.hypot(*truth), (found, truth)
    assert found.peak > 0.8
    assert 1.5 <= np.hypot(*truth) * found.lag_frames <= 4.0


def test_dominant_layer_of_two():
    """Two layers, 80% and 20% of the power, in different directions: the dominant one's
    velocity, to 10% of its speed."""
    pupil = Pupil(n_across=16)
    strong = Layer(0.8, 0.1 * pupil.pitch_m * RATE, 0.3, 20.0)
    weak = Layer(0.2, 0.25 * pupil.pitch_m * RATE, 2.5, 20.0)
    w, xy, _ = layer_phase(4000, [strong, weak])
    found = identify_flow(w, xy)
    truth = velocity_of(strong, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.1 * np.hypot(*truth), (found, truth)


def test_physical_predictor_beats_the_integrator_on_frozen_flow():
    """The identified shift, applied to the newest frame, predicts 2 frames ahead better than
    the integrator on a frozen layer moving 0.2 pitch per frame, with no training: 0.55× its
    residual (what is left is the bilinear interpolation of element averages, and the edge)."""
    pupil = Pupil(n_across=16)
    layer = Layer(1.0, 0.2 * pupil.pitch_m * RATE, 1.0, 20.0)
    w, xy, _ = layer_phase(3000, [layer])
    found = identify_flow(w[:2000], xy)
    model = physical_filter(xy, found.velocity, order=4, lag=2.0)
    integrator = Filter.identity(len(xy), 4, 2.0)
    test = w[2000:]

    def rms(filt):
        pred = filt.predict(test)[3:-2]
        return np.sqrt(np.mean((pred - test[5:]) ** 2))

    assert rms(model) < 0.6 * rms(integrator)


def test_shift_matrix_is_exact_for_whole_pitches_and_renormalised_at_the_edge():
    xy = Pupil(n_across=12).grid_index[:, ::-1].astype(float)
    s0 = shift_matrix(xy, [0.0, 0.0])
    np.testing.assert_array_equal(s0, np.eye(len(xy)))
    s = shift_matrix(xy, [1.0, 0.0])
    np.testing.assert_allclose(s.sum(axis=1), 1.0)
    where = {tuple(p): i for i, p in enumerate(xy)}
    for k, p in enumerate(xy):
        j = where.get((p[0] - 1.0, p[1]))
        if j is not None:  # inside: w(x − d) exactly
            assert s[k, j] == 1.0
    half = shift_matrix(xy, [0.5, 0.25])
    assert np.all(half >= 0) and np.allclose(half.sum(axis=1), 1.0)


def test_refusals():
    xy = Pupil(n_across=8).grid_index[:, ::-1].astype(float)
    w = np.random.default_rng(0).standard_normal((100, len(xy)))
    with pytest.raises(ValueError, match="grid"):
        identify_flow(w, xy * 1.5)
    bad = w.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        identify_flow(bad, xy)
    with pytest.raises(ValueError, match="shape"):
        identify_flow(w[:, :-1], xy)
    with pytest.raises(ValueError, match="finite"):
        shift_matrix(xy, [np.inf, 0.0])


def test_tikhonov_toward_a_prior_matrix():
    """Tikhonov toward a named prior F₀: the closed form (DᵀD + λw)⁻¹(DᵀP + λw F₀ᵀ), F₀ at
    large λ, least squares at λ = 0; only the rows of the values predicted are used."""
    from aopredict.gram import normal_equations, row_range
    from aopredict.solve import tikhonov

    rng = np.random.default_rng(0)
    w = np.cumsum(rng.standard_normal((400, 5)), axis=0)
    start, stop = row_range(400, 3, 1.0)
    neq = normal_equations(w, 5, 3, 1.0, start, stop)
    f0 = rng.standard_normal((5, 15))
    lam = 0.3
    weights = lam * neq.penalty()
    expected = np.linalg.solve(neq.gram + np.diag(weights),
                               neq.cross + weights[:, None] * f0.T).T
    got = tikhonov(neq, lam, prior="flow", prior_matrices={"flow": f0})
    np.testing.assert_allclose(got, expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(tikhonov(neq, 1e9, prior="flow", prior_matrices={"flow": f0}),
                               f0, atol=1e-6)
    np.testing.assert_allclose(tikhonov(neq, 0.0, prior="flow", prior_matrices={"flow": f0}),
                               tikhonov(neq, 0.0), atol=1e-9)
    sub = neq.select_outputs([1, 3])
    np.testing.assert_allclose(tikhonov(sub, lam, prior="flow", prior_matrices={"flow": f0}),
                               expected[[1, 3]], rtol=1e-9, atol=1e-9)
    with pytest.raises(ValueError, match="prior"):
        tikhonov(neq, lam, prior="flow")
    with pytest.raises(ValueError, match="expected"):
        tikhonov(neq, lam, prior="flow", prior_matrices={"flow": f0[:, :10]})


def test_frozen_flow_prior_wins_on_short_training():
    """§7.2's hybrid: one frozen layer at 0.2 pitch per frame, 2% noise, 0.3 s of training.
    Tikhonov toward the identified frozen-flow predictor (λ tuned held out) predicts fresh
    data better than fit's automatic filter and than the integrator (measured: 94 against
    127 and 154 nm at 0.2 s, 93 against 110 at 0.4 s)."""
    import warnings

    import aopredict as ao

    pupil = Pupil(n_across=12)
    layer = Layer(1.0, 0.2 * pupil.pitch_m * RATE, 0.7, 20.0)
    w, xy, _ = layer_phase(4000, [layer], n_across=12, seed=3)
    w = w + 0.02 * w.std() * np.random.default_rng(2).standard_normal(w.shape)
    test = w[2000:]

    def rms(filt):
        return np.sqrt(np.mean((filt.predict(test)[5:-2] - test[7:]) ** 2))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        hybrid = ao.fit(w[:300], order=6, lag=2.0, prior="frozen-flow", positions=xy)
        auto = ao.fit(w[:300], order=6, lag=2.0)
    assert hybrid.method == "tikhonov-frozen-flow"
    integrator = Filter.identity(len(xy), 6, 2.0)
    assert rms(hybrid) < 0.9 * rms(auto)
    assert rms(hybrid) < 0.75 * rms(integrator)


def test_frozen_flow_prior_refusals():
    import aopredict as ao

    xy = Pupil(n_across=8).grid_index[:, ::-1].astype(float)
    w = np.random.default_rng(0).standard_normal((600, len(xy)))
    with pytest.raises(ValueError, match="positions"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow")
    with pytest.raises(ValueError, match="frozen-flow prior"):
        ao.fit(w, order=3, lag=1.0, positions=xy)  # positions alone: which use?
    with pytest.raises(ValueError, match="rank"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy, rank=4)
    with pytest.raises(ValueError, match="Gram"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy, solver="svd")
    with pytest.raises(ValueError, match="local filter"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy, neighbourhood=2.0)
    with pytest.raises(ValueError, match="shape"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy[:-1])
