"""The truncated-SVD candidate of fit("auto") (issue 9, point 2): one eigen-decomposition
for every rank, chosen on held-out rows, recorded in the Filter."""
import warnings

import numpy as np

import aopredict as ao
from aopredict.gram import data_matrix, normal_equations, row_range
from aopredict.solve import truncated, truncated_path


def latent_oscillators(n_frames, m, k, noise, seed=0):
    """k damped AR(2) oscillators (state dimension 2k) mixed into m values, plus white
    noise of ``noise`` times their RMS."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n_frames, k))
    theta = rng.uniform(0.05, 0.3, k)
    for t in range(2, n_frames):
        x[t] = 2 * 0.99 * np.cos(theta) * x[t - 1] - 0.99**2 * x[t - 2] + rng.standard_normal(k)
    clean = x @ rng.standard_normal((k, m))
    return clean + noise * clean.std() * rng.standard_normal(clean.shape), clean


def test_truncated_path_matches_an_explicit_svd_of_the_scaled_data_matrix():
    """Every rank of the path, with another sensor and λ > 0, against numpy's SVD of D with
    each column divided by the square root of its penalty weight (an independent route)."""
    w, _ = latent_oscillators(800, 6, 2, 0.3)
    acc = 1e3 * np.random.default_rng(5).standard_normal((800, 2))  # other units, other power
    joined = np.hstack([w, acc])
    order, lag, lam, weight = 3, 1.0, 1e-3, 0.1
    start, stop = row_range(len(joined), order, lag)
    neq = normal_equations(joined, 6, order, lag, start, stop)
    path = truncated_path(neq, [1, 4, 18, None], lam, weight)
    d, p = data_matrix(joined, 6, order, lag, start, stop)
    penalty = neq.penalty(weight)
    scale = np.sqrt(penalty / penalty[0])
    u, sv, vt = np.linalg.svd(d / scale, full_matrices=False)
    for rank in (1, 4, 18, None):
        k = len(sv) if rank is None else rank
        gain = sv[:k] / (sv[:k] ** 2 + lam * penalty[0])
        expected = ((vt[:k].T * gain) @ (u[:, :k].T @ p)).T / scale
        np.testing.assert_allclose(path[rank], expected, rtol=1e-6, atol=1e-9 * np.abs(
            expected).max())
    np.testing.assert_allclose(truncated(neq, 4, lam, weight), path[4])


def test_a_sensor_without_power_is_not_scaled_to_nan():
    w, _ = latent_oscillators(600, 4, 1, 0.3)
    dead = np.zeros((600, 1))
    for solver in ("gram", "svd"):
        filt = ao.fit(w, inputs=dead, order=3, lag=1, rank=3, regularization=0.0,
                      solver=solver)
        assert np.isfinite(filt.matrix).all(), solver


def test_auto_finds_the_state_dimension_of_a_low_rank_process():
    """Three oscillators seen through 30 noisy values: the best truncation keeps their six
    states, and it predicts the next frames better than the best Tikhonov filter."""
    w, clean = latent_oscillators(8000, 30, 3, 1.0)
    train, test = slice(0, 6000), slice(6000, None)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        auto = ao.fit(w[train], order=4, lag=1)
    assert auto.method == "truncated-svd" and auto.rank == 6, auto
    assert auto.regularization == 0.0

    def error(filt):
        predicted = filt.predict(w)[test][:-1]  # predicts frame t + 1 from frame t
        return float(np.sqrt(np.mean((predicted - clean[test][1:]) ** 2)))

    tikhonov = _best_tikhonov(w[train])
    assert error(auto) < error(tikhonov)
    assert error(auto) < error(ao.Filter.identity(30, 4, 1))


def _best_tikhonov(w):
    """fit's own λ search toward zero, without the rank candidate (a rank is not searched
    with an explicit prior)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return ao.fit(w, order=4, lag=1, prior="zero")


def test_rank_survives_the_fits_file(tmp_path):
    w, _ = latent_oscillators(3000, 10, 2, 0.5, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        auto = ao.fit(w, order=3, lag=1)
    assert auto.method == "truncated-svd", auto
    auto.save(tmp_path / "f.fits")
    back = ao.Filter.load(tmp_path / "f.fits")
    assert (back.method, back.rank) == ("truncated-svd", auto.rank)
