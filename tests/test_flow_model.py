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
    recovered to 3% of the speed (the time lag adapts: 1 to 4 pitches of travel)."""
    pupil = Pupil(n_across=16)
    layer = Layer(1.0, speed_pitch * pupil.pitch_m * RATE, direction, 20.0)
    w, xy, _ = layer_phase(4000, [layer])
    found = identify_flow(w, xy)
    truth = velocity_of(layer, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.03 * np.hypot(*truth), (found, truth)
    assert found.peak > 0.8
    assert 1.0 <= np.hypot(*truth) * found.lag_frames <= 4.0


@pytest.mark.parametrize("n_across", [6, 8])
def test_small_pupils_are_not_clipped(n_across):
    """On 6 and 8 across the region the pupil overlaps itself by half is smaller than the
    search: a peak at its edge is not taken (the shorter time lag is kept), so the speed is
    not read low (it was 29% low)."""
    pupil = Pupil(n_across=n_across)
    layer = Layer(1.0, 0.35 * pupil.pitch_m * RATE, 0.0, 20.0)
    w, xy, _ = layer_phase(4000, [layer], n_across=n_across)
    found = identify_flow(w, xy)
    truth = velocity_of(layer, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.1 * np.hypot(*truth), (found, truth)


def test_a_static_pattern_does_not_hold_the_estimate_at_zero():
    """A static map (a non-common-path aberration) as strong as the moving layer: removed
    with the temporal mean, the velocity is the layer's."""
    pupil = Pupil(n_across=16)
    layer = Layer(1.0, 0.2 * pupil.pitch_m * RATE, 0.5, 20.0)
    w, xy, _ = layer_phase(4000, [layer])
    static = np.random.default_rng(5).standard_normal(w.shape[1]) * np.std(np.diff(w, axis=1))
    found = identify_flow(w + static, xy)
    truth = velocity_of(layer, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.05 * np.hypot(*truth), (found, truth)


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
    # The exact bilinear weights of an interior element: w(x − 0.5, y − 0.25).
    x, y = next(p for p in map(tuple, xy) if all(
        q in where for q in ((p[0] - 1, p[1] - 1), (p[0], p[1] - 1), (p[0] - 1, p[1]))))
    k = where[(x, y)]
    expected = {(x - 1, y - 1): 0.5 * 0.25, (x, y - 1): 0.5 * 0.25, (x - 1, y): 0.5 * 0.75,
                (x, y): 0.5 * 0.75}
    for p, weight in expected.items():
        assert half[k, where[p]] == pytest.approx(weight)
    assert np.count_nonzero(half[k]) == 4
    # At the edge, the weights inside the pupil renormalised: the leftmost element of the
    # middle row reaches only itself and the one below.
    row = xy[xy[:, 1] == 5.0]
    edge = where[tuple(row[np.argmin(row[:, 0])])]
    assert np.count_nonzero(half[edge]) == 2 and half[edge].sum() == pytest.approx(1.0)
    # Any origin, half-integer centres included (a centred pupil): the same matrix.
    np.testing.assert_allclose(shift_matrix(xy - 5.5, [0.5, 0.25]), half)
    with pytest.raises(ValueError, match="grid"):
        shift_matrix(xy * 1.5, [0.5, 0.0])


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
    with pytest.raises(ValueError, match="built in"):
        tikhonov(neq, lam, prior="integrator", prior_matrices={"integrator": f0})
    bad = f0.copy()
    bad[0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        tikhonov(neq, lam, prior="flow", prior_matrices={"flow": bad})
    with pytest.raises(ValueError, match="expected"):
        tikhonov(neq, lam, prior="flow", prior_matrices={"flow": f0[:, :10]})


def test_frozen_flow_prior_wins_on_short_training():
    """§7.2's hybrid: one frozen layer at 0.2 pitch per frame, 2% noise, 0.3 s of training
    (measured by hand at 0.2 and 0.4 s).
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
    # Given the positions, "auto" tries the frozen flow too, and chooses it here.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        chosen = ao.fit(w[:300], order=6, lag=2.0, positions=xy)
    assert chosen.method == "tikhonov-frozen-flow"
    assert rms(chosen) < 0.9 * rms(auto)


def test_frozen_flow_prior_is_identified_before_the_held_out_rows(monkeypatch):
    """With regularization="auto" the flow is identified on the frames of the training rows
    only (the held-out rows are not seen); with λ = 0 the prior does nothing and no flow is
    identified."""
    import aopredict as ao
    from aopredict import flow_model
    from aopredict.training import holdout_split, row_range

    pupil = Pupil(n_across=10)
    layer = Layer(1.0, 0.2 * pupil.pitch_m * RATE, 0.5, 20.0)
    w, xy, _ = layer_phase(1000, [layer], n_across=10)
    seen = []
    original = flow_model.identify_flow
    monkeypatch.setattr(flow_model, "identify_flow",
                        lambda frames, positions, **kw: seen.append(len(frames))
                        or original(frames, positions, **kw))
    ao.fit(w, order=3, lag=2.0, prior="frozen-flow", positions=xy)
    start, stop = row_range(len(w), 3, 2.0)
    assert seen == [holdout_split(start, stop) + 2]
    ao.fit(w, order=3, lag=2.0, prior="frozen-flow", positions=xy, regularization=0.0)
    assert len(seen) == 1


def test_auto_skips_a_frozen_flow_the_data_cannot_give():
    """Given positions, "auto" tries the frozen-flow prior; on telemetry with no flow to
    identify (white noise) that candidate is left out with a warning and the fit goes on;
    asked for explicitly, it is refused."""
    import aopredict as ao

    xy = Pupil(n_across=8).grid_index[:, ::-1].astype(float)
    w = np.random.default_rng(0).standard_normal((600, len(xy)))
    with pytest.warns(UserWarning, match="frozen-flow prior is not tried"):
        f = ao.fit(w, order=3, lag=1.0, positions=xy)
    assert f.method != "tikhonov-frozen-flow"
    with pytest.raises(ValueError, match="no flow identified"):
        ao.fit(w, order=3, lag=1.0, positions=xy, prior="frozen-flow")


def test_frozen_flow_prior_refusals():
    import aopredict as ao

    xy = Pupil(n_across=8).grid_index[:, ::-1].astype(float)
    w = np.random.default_rng(0).standard_normal((600, len(xy)))
    with pytest.raises(ValueError, match="positions"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow")
    with pytest.raises(ValueError, match="frozen-flow prior"):
        ao.fit(w, order=3, lag=1.0, positions=xy, prior="zero")  # positions: which use?
    with pytest.raises(ValueError, match="needs regularization 'auto'"):
        ao.fit(w, order=3, lag=1.0, positions=xy, regularization=1e-3)
    with pytest.raises(ValueError, match="the Gram solver"):
        ao.fit(w, order=3, lag=1.0, positions=xy, solver="svd")
    with pytest.raises(ValueError, match="rank"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy, rank=4)
    with pytest.raises(ValueError, match="Gram"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy, solver="svd")
    with pytest.raises(ValueError, match="local filter"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy, neighbourhood=2.0)
    with pytest.raises(ValueError, match="shape"):
        ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy[:-1])
