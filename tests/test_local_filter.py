"""Local filters (§5.2): training, the block form, files, the C++ LocalPredictor, refusals."""
import warnings

import numpy as np
import pytest
import scipy.sparse
from astropy.io import fits

from aopredict import Filter, FilterError, LocalPredictor, Predictor, average, fit
from aopredict.neighbourhood import neighbourhoods, patches
from aopredict.sim import paper_phase_nm
from aopredict.sim.loop import AOLoop
from aopredict.sim.pupil import Pupil


def _grid(n):
    """(n², 2) positions of an n × n grid, pitch units."""
    y, x = np.mgrid[:n, :n]
    return np.column_stack([x.ravel(), y.ravel()]).astype(float)


def _local_var(n_side, n_frames, seed=0):
    """w(t+1) = A w(t) + e(t), A local: each element from itself and its 4 nearest neighbours."""
    xy = _grid(n_side)
    m = len(xy)
    rng = np.random.default_rng(seed)
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    a = np.where(d <= 1.0, rng.uniform(-0.3, 0.3, (m, m)), 0.0)
    a *= 0.9 / max(abs(np.linalg.eigvals(a)))  # stable
    w = np.zeros((n_frames, m))
    e = rng.standard_normal((n_frames, m))
    for t in range(1, n_frames):
        w[t] = a @ w[t - 1] + e[t]
    return w, a, xy


def test_recovers_a_known_local_process():
    w, a, xy = _local_var(5, 40000)
    f = fit(w, order=1, lag=1.0, neighbourhood=1.0, positions=xy, regularization=0.0)
    assert f.is_local and f.radius == 1.0 and f.order == 1
    dense = f.matrix.toarray()
    # The structure is the process's: neighbours within 1 pitch, and nothing else.
    assert np.all(dense[a != 0] != 0)
    assert np.all(dense[np.hypot(*(xy[:, None] - xy[None]).transpose(2, 0, 1)) > 1] == 0)
    # Least squares on 40,000 frames: error ~ 1/sqrt(T) = 0.005 per coefficient.
    assert np.max(np.abs(dense - a)) < 0.03


def test_least_squares_equals_the_dense_filter_when_every_input_is_a_neighbour():
    w, _, xy = _local_var(4, 3000, seed=2)
    local = fit(w, order=3, lag=2.0, neighbourhood=100.0, positions=xy, regularization=0.0)
    dense = fit(w, order=3, lag=2.0, regularization=0.0)
    assert local.neighbours[1].size == 16 * 16
    np.testing.assert_allclose(local.matrix.toarray(), dense.matrix, rtol=1e-7, atol=1e-9)
    # And with the same λ toward zero (one λ per patch; a single patch here).
    local = fit(w, order=3, lag=2.0, neighbourhood=100.0, positions=xy, regularization=1e-3,
                prior="zero")
    dense = fit(w, order=3, lag=2.0, regularization=1e-3, prior="zero")
    np.testing.assert_allclose(local.matrix.toarray(), dense.matrix, rtol=1e-6, atol=1e-9)


def test_local_beats_dense_on_short_training_and_the_integrator():
    """A §5 atmosphere on a 12-across pupil, 3 s of training at 1 kHz: the dense filter
    (1,200 coefficients per output) has too little data; the local one does not."""
    pupil = Pupil(n_across=12)
    phase = paper_phase_nm(pupil, 5.0, seed=4)
    noise = AOLoop(lag=2.0, noise_nm=1.51, seed=5).noise((3000, pupil.n_elements))
    telemetry = phase[:3000] + noise
    xy = pupil.centres_m / pupil.pitch_m
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        dense = fit(telemetry, order=12, lag=2.0)
    local = fit(telemetry, order=12, lag=2.0, neighbourhood=2.0, positions=xy)
    assert local.method == "local"
    loop = AOLoop(lag=2.0, noise_nm=1.51, seed=6)
    test = phase[3000:]

    def rms(filt):
        r = loop.run_batch(test, filt).residual[50:].astype(np.float64)
        return float(np.sqrt(np.mean(np.var(r, axis=1))))

    integrator = rms(Filter.identity(pupil.n_elements, 12, 2.0))
    assert rms(local) < 0.5 * integrator
    assert rms(local) <= rms(dense)


def test_outputs_that_lose_to_the_integrator_held_out_keep_it():
    """Trained on an alternating process (w(t+1) = −w(t)), held out on a random walk: no
    filter fitted on the training rows beats the integrator held out, so each output keeps
    the identity row or, at the largest λ toward the integrator, a filter within a few
    percent of it; on more random walk the result is no worse than the integrator."""
    rng = np.random.default_rng(3)
    xy = _grid(4)
    n = 5000
    w = np.empty((n, 16))
    w[0] = rng.standard_normal(16)
    for t in range(1, n):
        w[t] = (-w[t - 1] if t < 0.75 * n else w[t - 1]) + 0.1 * rng.standard_normal(16)
    f = fit(w, order=2, lag=1.0, neighbourhood=1.0, positions=xy)
    dense = f.matrix.toarray()
    identity = Filter.identity(16, 2, 1.0).matrix
    exact = np.all(dense == identity, axis=1)
    assert exact.sum() >= 4  # outputs whose best filter lost held out keep the identity row
    assert np.abs(dense - identity).max() < 0.05
    walk = np.cumsum(0.1 * rng.standard_normal((4000, 16)), axis=0)
    err = f.predict(walk)[10:-1] - walk[11:]
    err_integrator = walk[10:-1] - walk[11:]
    assert np.mean(err**2) <= 1.01 * np.mean(err_integrator**2)


def test_a_local_filter_that_is_all_integrator_says_so():
    """White noise held out after a strongly predictable training part: every output keeps
    the integrator, with a UserWarning, and the filter's method says so."""
    rng = np.random.default_rng(8)
    xy = _grid(3)
    t = np.arange(4000)[:, None]
    w = np.sin(2 * np.pi * t / 50 + rng.uniform(0, 6, 9))  # predictable
    w[3200:] = np.cumsum(rng.standard_normal((800, 9)), axis=0)  # held out: a random walk
    with pytest.warns(UserWarning, match="integrator"):
        f = fit(w, order=3, lag=1.0, neighbourhood=1.0, positions=xy, prior="zero")
    assert f.method == "identity"
    np.testing.assert_array_equal(f.matrix.toarray(), Filter.identity(9, 3, 1.0).matrix)


def test_block_form_files_round_trip_and_refusals(tmp_path):
    w, _, xy = _local_var(4, 2000, seed=1)
    f = fit(w, order=3, lag=1.0, neighbourhood=1.5, positions=xy, regularization=1e-4)
    path = tmp_path / "local.fits"
    f.save(path)
    g = Filter.load(path)
    assert g.is_local and g.radius == 1.5 and g.method == f.method
    np.testing.assert_array_equal(g.coefficients, f.coefficients)
    for a, b in zip(g.neighbours, f.neighbours):
        np.testing.assert_array_equal(a, b)
    with fits.open(path) as hdul:
        data, header = hdul[0].data.copy(), hdul[0].header.copy()
    assert data.shape == (f.neighbours[1].size, 2 + 3)

    def corrupt(edit, match):
        d, h = data.copy(), header.copy()
        edit(d, h)
        bad = tmp_path / "bad.fits"
        fits.PrimaryHDU(d, h).writeto(bad, overwrite=True, checksum=True)
        with pytest.raises(FilterError, match=match):
            Filter.load(bad)

    corrupt(lambda d, h: d.__setitem__((slice(0, 2), 0), d[[1, 0], 0][::-1] + [5, -5]),
            "sorted|integers")
    corrupt(lambda d, h: d.__setitem__((3, 1), 99.0), "integers in")
    corrupt(lambda d, h: d.__setitem__((3, 1), 0.5), "integers in")
    corrupt(lambda d, h: d.__setitem__((4, 1), d[3, 1]) if d[4, 0] == d[3, 0] else
            d.__setitem__((4, 0), d[3, 0]), "increasing|sorted")
    corrupt(lambda d, h: d.__setitem__((2, 3), np.nan), "NaN")
    corrupt(lambda d, h: h.__setitem__("AOPLOCAL", -3.0), "AOPLOCAL")
    corrupt(lambda d, h: h.__setitem__("AOPORDER", 4), "shape")


def test_local_predictor_parity_and_dispatch():
    w, _, xy = _local_var(5, 3000, seed=4)
    f = fit(w[:2000], order=4, lag=2.0, neighbourhood=1.5, positions=xy)
    p = Predictor(f)
    assert isinstance(p, LocalPredictor) and p.nnz == f.neighbours[1].size
    test = w[2000:].astype(np.float32)
    out = p.run(test)
    ref = f.predict(test)
    dense = Predictor(f.dense()).run(test)
    scale = np.abs(ref[10:]).max()
    assert np.abs(out[10:] - ref[10:]).max() < 1e-5 * scale
    assert np.abs(out[10:] - dense[10:]).max() < 1e-5 * scale
    # A swap needs the same structure; the values come back as given.
    p.swap_filter(*f.neighbours, np.ascontiguousarray(2 * f.coefficients, np.float32))
    np.testing.assert_allclose(p.values, 2 * f.coefficients, rtol=1e-6)
    with pytest.raises(ValueError, match="same structure"):
        p.swap_filter(np.array([0, 1] + [1] * 24), np.array([0]), np.ones((1, 4), np.float32))
    with pytest.raises(ValueError, match="local Filter"):
        LocalPredictor(f.dense())


def test_average_keeps_the_block_form():
    w, _, xy = _local_var(4, 3000, seed=5)
    a = fit(w[:1500], order=2, lag=1.0, neighbourhood=1.0, positions=xy, regularization=1e-3)
    b = fit(w[1500:], order=2, lag=1.0, neighbourhood=1.0, positions=xy, regularization=1e-3)
    mean = average([a, b])
    assert mean.is_local
    np.testing.assert_allclose(mean.coefficients, 0.5 * (a.coefficients + b.coefficients))
    c = fit(w, order=2, lag=1.0, neighbourhood=2.0, positions=xy, regularization=1e-3)
    with pytest.raises(ValueError, match="same neighbourhoods"):
        average([a, c])
    with pytest.raises(ValueError, match="same neighbourhoods"):
        average([a, a.dense()])


def test_noise_gain_and_sparse_construction():
    m = scipy.sparse.csr_array(([1.0, 2.0, 3.0], ([0, 0, 1], [0, 3, 1])), shape=(2, 4))
    f = Filter(m, 2, 1.0)  # inputs 0 and 1 at delays 0 and 1 (column 3 = input 1, delay 1)
    assert f.is_local and f.m_in == 2
    np.testing.assert_array_equal(f.neighbours[1], [0, 1, 1])
    np.testing.assert_array_equal(f.coefficients, [[1, 0], [0, 2], [3, 0]])
    np.testing.assert_allclose(f.noise_gain, [5.0, 9.0])
    np.testing.assert_array_equal(f.blocks()[0], [[1, 0], [0, 2]])


def test_bad_local_arguments_refused():
    w, _, xy = _local_var(3, 500)
    cases = [
        (dict(neighbourhood=1.0), "positions"),
        (dict(positions=xy, prior="zero"), "neighbourhood"),
        (dict(neighbourhood=-1.0, positions=xy), "radius"),
        (dict(neighbourhood=np.nan, positions=xy), "radius"),
        (dict(neighbourhood=1.0, positions=xy[:4]), r"shape \(9, 2\)"),
        (dict(neighbourhood=1.0, positions=np.where(xy == 0, np.nan, xy)), "NaN"),
        (dict(neighbourhood=1.0, positions=xy, rank=3), "rank"),
        (dict(neighbourhood=1.0, positions=xy, inputs=w[:, :2]), "inputs"),
        (dict(neighbourhood=1.0, positions=xy, solver="svd"), "solver"),
        (dict(neighbourhood=1.0, positions=xy, prior="one"), "prior"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            fit(w, order=2, lag=1.0, **kwargs)
    with pytest.raises(FilterError, match="radius is for a local"):
        Filter(np.eye(3), 1, 1.0, radius=1.0)


def test_neighbourhoods_and_patches_cover_every_output():
    xy = Pupil().centres_m / Pupil().pitch_m
    hoods = neighbourhoods(xy, 2.0)
    for k in range(len(xy)):
        got = hoods.of(k)
        want = np.flatnonzero(np.hypot(*(xy - xy[k]).T) <= 2.0 + 1e-9)  # inclusive
        np.testing.assert_array_equal(got, want)
    groups = patches(xy)
    assert np.array_equal(np.sort(np.concatenate(groups)), np.arange(len(xy)))


def test_rank_deficient_least_squares_gives_the_minimum_norm_filter():
    """λ = 0 on collinear inputs: as the dense path, the minimum-norm solution (Cholesky
    fails), not the huge coefficients of a plain solve."""
    rng = np.random.default_rng(11)
    w = np.cumsum(rng.standard_normal((3000, 16)), axis=0)
    w[:, 1] = w[:, 0]
    w[:, 2] = 3 * w[:, 0] + 0.7 * w[:, 5]
    f = fit(w, order=4, lag=1.0, neighbourhood=1.5, positions=_grid(4), regularization=0.0)
    assert f.method == "least-squares"
    assert np.abs(f.coefficients).max() < 10
    test = np.cumsum(rng.standard_normal((2000, 16)), axis=0)
    test[:, 1] = test[:, 0]
    test[:, 2] = 3 * test[:, 0] + 0.7 * test[:, 5]
    err = f.predict(test)[10:-1] - test[11:]
    assert np.sqrt(np.mean(err**2)) < 2.0  # the innovation is 1 per step


def test_local_filters_through_stability_evaluation_and_pickle():
    import pickle

    from aopredict.evaluation import evaluate
    from aopredict.stability import check

    w, _, xy = _local_var(4, 4000, seed=9)
    f = fit(w[:3000], order=3, lag=1.0, neighbourhood=1.0, positions=xy, regularization=1e-3)
    d = f.dense()
    assert check(f, 1.0).stable == check(d, 1.0).stable
    a, b = evaluate(w[3000:], f), evaluate(w[3000:], d)
    assert a.predictive_rms == pytest.approx(b.predictive_rms, rel=1e-12)
    g = pickle.loads(pickle.dumps(f))
    assert g.is_local and g.radius == f.radius
    np.testing.assert_array_equal(g.coefficients, f.coefficients)
    with pytest.raises(ValueError):
        g.coefficients[0, 0] = 1.0  # read-only after unpickling too
    with pytest.raises(TypeError, match="LocalPredictor"):
        type("Sub", (Predictor,), {})(f)
    with pytest.raises(TypeError):  # float indices are not truncated into integers
        LocalPredictor.__bases__[0](f.neighbours[0].astype(float), f.neighbours[1],
                                    f.coefficients.astype(np.float32), f.m_in)


def test_files_claiming_huge_dimensions_or_empty_neighbourhoods_are_refused(tmp_path):
    m = scipy.sparse.csr_array(([1.0, 2.0], ([0, 1], [0, 1])), shape=(2, 2))
    path = tmp_path / "f.fits"
    Filter(m, 1, 1.0).save(path)
    with fits.open(path) as hdul:
        data, header = hdul[0].data.copy(), hdul[0].header.copy()
    for key, value, match in (("AOPMOUT", 50_000_000, "AOPMOUT"), ("AOPMIN", 50_000_000, "AOPMIN")):
        h = header.copy()
        h[key] = value
        fits.PrimaryHDU(data, h).writeto(tmp_path / "bad.fits", overwrite=True, checksum=True)
        with pytest.raises(FilterError, match=match):
            Filter.load(tmp_path / "bad.fits")
    with pytest.raises(FilterError, match="at least one input"):
        Filter(scipy.sparse.csr_array(([1.0], ([0], [0])), shape=(2, 2)), 1, 1.0)
    with pytest.raises(FilterError, match="2-D"):
        Filter(scipy.sparse.coo_array(np.ones(3)), 1, 1.0)
