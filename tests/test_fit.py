"""Training: exact recovery of known AR processes, solver parity, tuning, bad input."""
import tracemalloc

import numpy as np
import pytest

import aopredict as ao
from aopredict.gram import data_matrix, normal_equations, row_range


def sinusoids(n_frames, omegas=(0.1, 0.37), seed=0):
    """Two channels mixing two sinusoids: an exactly predictable (deterministic AR) process."""
    rng = np.random.default_rng(seed)
    t = np.arange(n_frames)[:, None]
    phases = rng.uniform(0, 2 * np.pi, (len(omegas), 2))
    amps = rng.uniform(0.5, 1.5, (len(omegas), 2))
    return sum(amps[k] * np.sin(om * t + phases[k]) for k, om in enumerate(omegas))


def var2(n_frames, seed=0):
    """A known stable 3-channel VAR(2) process and its coefficients [A1, A2]."""
    rng = np.random.default_rng(seed)
    a1 = np.array([[0.5, 0.2, 0.0], [0.0, 0.6, 0.1], [0.1, 0.0, 0.4]])
    a2 = -0.2 * np.eye(3)
    z = np.zeros((n_frames, 3))
    e = rng.standard_normal((n_frames, 3))
    for k in range(2, n_frames):
        z[k] = a1 @ z[k - 1] + a2 @ z[k - 2] + e[k]
    return z, np.hstack([a1, a2])


def target(x, lag):
    i = int(np.floor(lag))
    f = lag - i
    out = np.full_like(x, np.nan)
    n = len(x) - i - (1 if f else 0)
    out[:n] = (1 - f) * x[i : i + n] + (f * x[i + 1 : i + 1 + n] if f else 0)
    return out


@pytest.mark.parametrize("solver", ["gram", "svd"])
@pytest.mark.parametrize("lag", [1, 2, 1.5, 0.25])
def test_exact_recovery_of_deterministic_process(solver, lag):
    x = sinusoids(3000)
    filt = ao.fit(x[:2000], order=4, lag=lag, regularization=0, solver=solver)
    pred = filt.predict(x)
    truth = target(x, lag)
    rows = slice(3, len(x) - 2)
    assert np.nanmax(np.abs(pred[rows] - truth[rows])) < 1e-9
    assert np.isnan(pred[:3]).all()


def test_single_sinusoid_coefficients_are_the_recursion():
    omega = 0.3
    x = np.sin(omega * np.arange(500) + 0.2)[:, None]
    filt = ao.fit(x, order=2, lag=1, regularization=0)
    np.testing.assert_allclose(filt.matrix, [[2 * np.cos(omega), -1.0]], atol=1e-9)
    filt2 = ao.fit(x, order=2, lag=2, regularization=0)
    c = np.cos(omega)
    np.testing.assert_allclose(filt2.matrix, [[4 * c * c - 1, -2 * c]], atol=1e-9)


def test_var_coefficients_recovered_within_statistical_error():
    z, coeffs = var2(40000)
    filt = ao.fit(z, order=2, lag=1, regularization=0)
    # Standard error of each coefficient is about 1/sqrt(N) for unit innovations.
    assert np.abs(filt.matrix - coeffs).max() < 6 / np.sqrt(len(z))
    assert filt.n_train == len(z) - 2


@pytest.mark.parametrize(
    "shape",
    [(60, 3, 2, 4, 2.0), (50, 3, 3, 1, 0.0), (40, 2, 1, 3, 1.7), (200, 4, 3, 5, 3.3), (20, 2, 2, 12, 2)],
)
def test_normal_equations_equal_explicit_data_matrix(shape, monkeypatch):
    n, m_in, m_out, order, lag = shape
    monkeypatch.setattr("aopredict.gram.BLOCK_FRAMES", 7)
    w = np.random.default_rng(n).standard_normal((n, m_in))
    start, stop = row_range(n, order, lag)
    for a, b in [(start, stop), (start + 2, stop - 1), (start, start + 1)]:
        neq = normal_equations(w, m_out, order, lag, a, b)
        d, p = data_matrix(w, m_out, order, lag, a, b)
        np.testing.assert_allclose(neq.gram, d.T @ d, atol=1e-11)
        np.testing.assert_allclose(neq.cross, d.T @ p, atol=1e-11)
        np.testing.assert_allclose(neq.target_power, (p**2).sum(0), atol=1e-11)
        f = np.random.default_rng(1).standard_normal((m_out, order * m_in))
        np.testing.assert_allclose(
            neq.residual_power(f), ((d @ f.T - p) ** 2).sum(0), rtol=1e-9, atol=1e-9
        )


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(regularization=1e-3),
        dict(regularization=1e-6, rank=20),
        dict(regularization=0.0, rank=10),
        dict(regularization=1e-2, blocks=3),
        dict(regularization="auto"),
    ],
)
def test_gram_and_svd_solvers_agree(kwargs):
    rng = np.random.default_rng(3)
    x = sinusoids(3000) + 0.05 * rng.standard_normal((3000, 2))
    acc = np.cumsum(rng.standard_normal((3000, 1)), 0) * 0.01
    fits = [
        ao.fit(x[:2000], inputs=acc[:2000], order=8, lag=1.5, solver=s, **kwargs)
        for s in ("gram", "svd")
    ]
    preds = [f.predict(x, inputs=acc)[7:] for f in fits]
    rel = np.linalg.norm(preds[0] - preds[1]) / np.linalg.norm(preds[1])
    assert rel < 1e-4
    assert fits[0].regularization == pytest.approx(fits[1].regularization, rel=1e-6)
    assert fits[0].m_in == 3 and fits[0].m_out == 2


def test_rank_truncation_matches_pseudo_inverse():
    rng = np.random.default_rng(4)
    w = rng.standard_normal((500, 3)) @ rng.standard_normal((3, 3))
    filt = ao.fit(w, order=3, lag=1, regularization=0, rank=5, solver="gram")
    start, stop = row_range(500, 3, 1)
    d, p = data_matrix(w, 3, 3, 1, start, stop)
    u, s, vt = np.linalg.svd(d, full_matrices=False)
    ref = (vt[:5].T @ np.diag(1 / s[:5]) @ u[:, :5].T @ p).T
    np.testing.assert_allclose(filt.matrix, ref, rtol=1e-7, atol=1e-9)


def test_blocks_average_block_filters():
    z, _ = var2(3000, seed=5)
    filt = ao.fit(z, order=3, lag=1, regularization=1e-3, blocks=3)
    start, stop = row_range(3000, 3, 1)
    edges = np.linspace(start, stop, 4).round().astype(int)
    parts = [
        ao.fit_normal_equations(normal_equations(z, 3, 3, 1, a, b), 1e-3).matrix
        for a, b in zip(edges[:-1], edges[1:])
    ]
    weights = np.diff(edges)
    np.testing.assert_allclose(filt.matrix, np.average(parts, axis=0, weights=weights), atol=1e-12)


def hindsight(train, test, order, lag, **kw):
    """Residual on fresh data of the auto filter, and of the best λ in hindsight."""
    def score(filt):
        pred = filt.predict(test)
        truth = target(test, lag)
        ok = ~np.isnan(pred[:, 0]) & ~np.isnan(truth[:, 0])
        return np.mean((pred[ok] - truth[ok]) ** 2)

    auto = ao.fit(train, order=order, lag=lag, **kw)
    grid = [score(ao.fit(train, order=order, lag=lag, regularization=lam, **kw))
            for lam in 10.0 ** np.arange(-9, 1.5, 0.5)]
    return score(auto), min(grid)


@pytest.mark.parametrize("noise", [0.01, 0.3, 1.5])
def test_auto_regularization_close_to_best_in_hindsight(noise):
    rng = np.random.default_rng(7)
    n = 12000
    x = sinusoids(2 * n, omegas=(0.05, 0.21, 0.6), seed=2)
    x = x + noise * rng.standard_normal(x.shape)
    auto, best = hindsight(x[:n], x[n:], order=30, lag=2)
    # Residuals include the noise of the noisy truth; compare the predictable excess.
    assert auto <= 1.10 * best


def test_sensor_fusion_uses_an_informative_input():
    rng = np.random.default_rng(8)
    n = 8000
    drive = np.cumsum(rng.standard_normal(n + 5)) * 0.1
    x = drive[:n, None] + 0.05 * rng.standard_normal((n, 1))
    lead = drive[3 : n + 3, None] + 0.05 * rng.standard_normal((n, 1))  # sees 3 frames ahead
    alone = ao.fit(x[:6000], order=4, lag=2)
    fused = ao.fit(x[:6000], inputs=lead[:6000], order=4, lag=2)
    truth = target(x[6000:], 2)[3:-2]
    err_alone = np.mean((alone.predict(x[6000:])[3:-2] - truth) ** 2)
    err_fused = np.mean((fused.predict(x[6000:], inputs=lead[6000:])[3:-2] - truth) ** 2)
    assert err_fused < 0.5 * err_alone


def test_gram_memory_does_not_grow_with_frames():
    rng = np.random.default_rng(9)

    def peak(n_frames):
        w = rng.standard_normal((n_frames, 20))
        start, stop = row_range(n_frames, 6, 2)
        tracemalloc.start()
        normal_equations(w, 20, 6, 2.0, start, stop)
        _, top = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        return top

    small, large = peak(20000), peak(200000)
    assert large < 1.2 * small
    # A data matrix for the large case would be 200000 x 120 float64 = 192 MB.
    assert large < 20e6


def test_nan_refused_with_frame_index():
    x = sinusoids(500)
    x[123, 1] = np.nan
    with pytest.raises(ValueError, match="123"):
        ao.fit(x, order=4, lag=1)
    y = sinusoids(500)
    inputs = np.zeros((500, 1))
    inputs[77] = np.inf
    with pytest.raises(ValueError, match="77"):
        ao.fit(y, inputs=inputs, order=4, lag=1)


def test_bad_arguments_refused():
    x = sinusoids(100)
    with pytest.raises(ValueError, match="too few frames"):
        ao.fit(x[:10], order=12, lag=2)
    with pytest.raises(ValueError, match="too few frames"):
        ao.fit(x[:13], order=12, lag=2, regularization=0)
    assert ao.fit(x[:14], order=12, lag=2, regularization=0).n_train == 1
    with pytest.raises(ValueError, match="frames"):
        ao.fit(x, inputs=np.zeros((99, 1)), order=2, lag=1)
    with pytest.raises(ValueError, match="order"):
        ao.fit(x, order=0, lag=1)
    with pytest.raises(ValueError, match="lag"):
        ao.fit(x, order=2, lag=-1)
    with pytest.raises(ValueError, match="lag"):
        ao.fit(x, order=2, lag=np.nan)
    with pytest.raises(ValueError, match="regularization"):
        ao.fit(x, order=2, lag=1, regularization="best")
    with pytest.raises(ValueError, match="regularization"):
        ao.fit(x, order=2, lag=1, regularization=-1.0)
    with pytest.raises(ValueError, match="rank"):
        ao.fit(x, order=2, lag=1, rank=5)
    with pytest.raises(ValueError, match="solver"):
        ao.fit(x, order=2, lag=1, solver="qr")
    with pytest.raises(ValueError):
        ao.fit(x[:, 0], order=2, lag=1)


def test_auto_on_tiptilt_vibrations_close_to_best_in_hindsight():
    """The paper's §4 case, shortened: 20 line vibrations, 3-frame lag, 0.16 and 1.6 mas noise."""
    from aopredict.sim import LineVibrations

    truth = LineVibrations(seed=4).positions(24000)
    for noise_mas in (0.16, 1.6):
        meas = truth + noise_mas * np.random.default_rng(5).standard_normal(truth.shape)

        def score(filt):
            pred = filt.predict(meas[12000:])[99:-3]
            return np.mean((pred - truth[12000 + 99 + 3 :]) ** 2)

        auto = score(ao.fit(meas[:12000], order=100, lag=3))
        best = min(score(ao.fit(meas[:12000], order=100, lag=3, regularization=lam))
                   for lam in 10.0 ** np.arange(-8, 1.5, 0.5))
        assert auto <= 1.10 * best, noise_mas


def test_auto_does_not_depend_on_the_units_of_other_sensors():
    rng = np.random.default_rng(10)
    n = 6000
    drive = np.cumsum(rng.standard_normal(n + 5)) * 0.1
    x = drive[:n, None] + 0.05 * rng.standard_normal((n, 1))
    lead = drive[3 : n + 3, None] + 0.05 * rng.standard_normal((n, 1))
    preds = []
    for unit in (1.0, 1e4):
        filt = ao.fit(x[:4000], inputs=unit * lead[:4000], order=4, lag=2)
        preds.append(filt.predict(x[4000:], inputs=unit * lead[4000:])[3:])
    np.testing.assert_allclose(preds[0], preds[1], rtol=1e-6, atol=1e-9)
