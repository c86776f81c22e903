"""Never worse than the integrator (issue 9): Tikhonov toward the integrator, the identity
scored on the held-out rows, the identity returned when nothing beats it, and what the
Filter records."""
import warnings

import numpy as np
import pytest

import aopredict as ao
from aopredict.gram import data_matrix, normal_equations, row_range
from aopredict.rtc.plant import Plant
from aopredict.rtc.trainer import LiveTrainer
from aopredict.sim.atmosphere import rms_nm
from aopredict.solve import tikhonov, tikhonov_priors

ORDER, LAG = 12, 2


def random_walk(n_frames, m, seed=0):
    """Independent random walks: the integrator is the best predictor there is."""
    rng = np.random.default_rng(seed)
    return np.cumsum(rng.standard_normal((n_frames, m)), axis=0)


@pytest.mark.parametrize("lam", [1e-4, 0.3, 1e3])
def test_integrator_prior_is_the_stacked_least_squares(lam):
    """Fᵀ = argmin ‖P − D Fᵀ‖² + λ‖(F − F₀) diag(w)^½‖², solved as one stacked lstsq."""
    rng = np.random.default_rng(1)
    w = rng.standard_normal((400, 3)).cumsum(axis=0)
    order, lag = 3, 1.5
    start, stop = row_range(len(w), order, lag)
    neq = normal_equations(w, 3, order, lag, start, stop)
    d, p = data_matrix(w, 3, order, lag, start, stop)
    f0 = ao.Filter.identity(3, order, lag).matrix
    sw = np.sqrt(lam * neq.penalty())
    a = np.vstack([d, np.diag(sw)])
    b = np.vstack([p, sw[:, None] * f0.T])
    expected = np.linalg.lstsq(a, b, rcond=None)[0].T
    np.testing.assert_allclose(tikhonov(neq, lam, prior="integrator"), expected, atol=1e-8)
    # And toward zero, the same with F₀ = 0.
    b0 = np.vstack([p, np.zeros((d.shape[1], 3))])
    np.testing.assert_allclose(tikhonov(neq, lam), np.linalg.lstsq(a, b0, rcond=None)[0].T,
                               atol=1e-8)


def test_one_factorisation_gives_each_prior_the_same_filter():
    w = random_walk(1200, 4, seed=11)
    start, stop = row_range(len(w), 3, 1.5)
    neq = normal_equations(w, 4, 3, 1.5, start, stop).select_outputs([2, 1])
    both = tikhonov_priors(neq, 0.05)
    for prior in ("zero", "integrator"):
        np.testing.assert_allclose(both[prior], tikhonov(neq, 0.05, prior=prior), rtol=0,
                                   atol=1e-12)
    assert not np.allclose(both["zero"], both["integrator"])
    with pytest.raises(ValueError, match="prior"):
        tikhonov_priors(neq, 0.05, priors=("zero", "physics"))


def test_integrator_prior_tends_to_the_identity_and_keeps_it_on_a_subset():
    w = random_walk(3000, 5, seed=2)
    start, stop = row_range(len(w), 4, 2)
    neq = normal_equations(w, 5, 4, 2.0, start, stop)
    ident = ao.Filter.identity(5, 4, 2).matrix
    np.testing.assert_allclose(tikhonov(neq, 1e9, prior="integrator"), ident, atol=1e-6)
    assert np.abs(tikhonov(neq, 1e9)).max() < 1e-6  # toward zero: nothing
    # On a subset of the outputs (λ tuning scores a subset), each row keeps its own prior.
    rows = np.array([3, 0])
    np.testing.assert_allclose(tikhonov(neq.select_outputs(rows), 0.7, prior="integrator"),
                               tikhonov(neq, 0.7, prior="integrator")[rows], atol=1e-10)


def test_gram_and_svd_agree_toward_the_integrator():
    w = random_walk(2500, 4, seed=3) + np.random.default_rng(4).standard_normal((2500, 4))
    inputs = np.random.default_rng(5).standard_normal((2500, 2))
    for kw in ({}, {"inputs": inputs}):
        g = ao.fit(w, order=5, lag=1.5, regularization=0.05, prior="integrator", **kw)
        s = ao.fit(w, order=5, lag=1.5, regularization=0.05, prior="integrator", solver="svd",
                   **kw)
        np.testing.assert_allclose(g.matrix, s.matrix, atol=1e-7)
        assert g.method == s.method == "tikhonov-integrator"


def held_out_rms(filt, pol, truth, n_train):
    """True residual of the prediction of truth(t + lag) from POL up to t, after training."""
    pred = filt.predict(pol[n_train:])
    t = np.arange(filt.order - 1, len(pol) - n_train - LAG)
    return rms_nm((truth[n_train:][t + LAG] - pred[t]).astype(np.float32), remove_piston=True)


@pytest.fixture(scope="module")
def short_case():
    """100 elements of the §5 frozen flow, 20 s of POL (truth, noisy POL)."""
    plant = Plant(n_across=12, duration_s=20.0, seed=3)
    truth = plant.phases_nm.astype(np.float64)
    return truth + plant.noise(truth.shape), truth


def test_four_seconds_of_training_is_no_worse_than_the_integrator(short_case):
    """The issue's 100-element, 4 s case. Toward zero, every λ loses to the integrator on the
    next 6 s (what the old "auto" returned); the held-out rows see it, so "auto" toward zero
    now falls back to the identity with a warning, and "auto" is never worse."""
    pol, truth = short_case
    n_train = 4000
    ident = ao.Filter.identity(pol.shape[1], ORDER, LAG)
    integrator = held_out_rms(ident, pol, truth, n_train)
    zero = {lam: held_out_rms(ao.fit(pol[:n_train], order=ORDER, lag=LAG, regularization=lam,
                                     prior="zero"), pol, truth, n_train)
            for lam in (1e-6, 1e-2, 1.0, 1e2)}
    assert min(zero.values()) > 1.5 * integrator, (integrator, zero)
    with pytest.warns(UserWarning, match="beats the integrator"):
        toward_zero = ao.fit(pol[:n_train], order=ORDER, lag=LAG, prior="zero")
    assert toward_zero.method == "identity"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        auto = ao.fit(pol[:n_train], order=ORDER, lag=LAG)
    score = held_out_rms(auto, pol, truth, n_train)
    assert auto.method in ("tikhonov-integrator", "identity"), auto
    assert score <= 1.001 * integrator, (score, integrator, auto)


def test_eight_seconds_of_training_beat_the_integrator(short_case):
    """With a little more data the trained filter is chosen, and is far better."""
    pol, truth = short_case
    n_train = 8000
    integrator = held_out_rms(ao.Filter.identity(pol.shape[1], ORDER, LAG), pol, truth, n_train)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no fallback here
        auto = ao.fit(pol[:n_train], order=ORDER, lag=LAG)
    score = held_out_rms(auto, pol, truth, n_train)
    assert auto.method != "identity", auto
    assert score < 0.6 * integrator, (score, integrator, auto)


def test_fifteen_seconds_at_full_size_are_no_worse_than_the_integrator():
    """The issue's case: the §5 pupil (404 elements), order 12, lag 2, 15 s of training, the
    next 10 s scored. Before issue 9 "auto" (toward zero only) gave 59–61 nm against the
    integrator's 46 nm. About 30 s on the 2-core VM."""
    plant = Plant(n_across=24, duration_s=25.0, seed=1)
    truth = plant.phases_nm.astype(np.float64)
    pol = truth + plant.noise(truth.shape)
    n_train = 15000
    integrator = held_out_rms(ao.Filter.identity(pol.shape[1], ORDER, LAG), pol, truth, n_train)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        auto = ao.fit(pol[:n_train], order=ORDER, lag=LAG)
    score = held_out_rms(auto, pol, truth, n_train)
    assert score <= integrator, (score, integrator, auto)


def test_identity_returned_with_a_warning_when_nothing_beats_it():
    """Random walks, far too little data for 60 inputs and toward zero only: every fitted
    filter loses to the integrator on the held-out rows."""
    w = random_walk(160, 20, seed=6)
    with pytest.warns(UserWarning, match="beats the integrator"):
        filt = ao.fit(w, order=3, lag=2, prior="zero")
    assert filt.method == "identity" and filt.n_train > 0
    np.testing.assert_array_equal(filt.matrix, ao.Filter.identity(20, 3, 2).matrix)
    # A given λ is the user's choice: no comparison, no warning.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert ao.fit(w, order=3, lag=2, regularization=1e-3).method == "tikhonov"


def test_what_was_chosen_is_recorded_and_saved(tmp_path):
    rng = np.random.default_rng(7)
    x = np.cumsum(rng.standard_normal((3000, 2)), axis=0) * 0.1 + rng.standard_normal((3000, 2))
    lead = rng.standard_normal((3000, 1))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fused = ao.fit(x, inputs=lead, order=3, lag=1)
    assert fused.method in ("tikhonov", "tikhonov-integrator"), fused  # a random walk: predictable
    assert fused.input_weight is not None and fused.input_weight > 0
    assert ao.fit(x, order=3, lag=1, regularization=0).method == "least-squares"
    assert ao.fit(x, order=3, lag=1, regularization=0.1, rank=2).method == "truncated-svd"
    path = tmp_path / "f.fits"
    made = ao.Filter(fused.matrix, 3, 1, method="tikhonov-integrator", input_weight=0.25)
    made.save(path)
    back = ao.Filter.load(path)
    assert (back.method, back.input_weight) == ("tikhonov-integrator", 0.25)
    ao.Filter(fused.matrix, 3, 1).save(path, overwrite=True)  # unknown: no cards
    assert (ao.Filter.load(path).method, ao.Filter.load(path).input_weight) == (None, None)
    with pytest.raises(ao.FilterError, match="method"):
        ao.Filter(fused.matrix, 3, 1, method="magic")
    with pytest.raises(ao.FilterError, match="input_weight"):
        ao.Filter(fused.matrix, 3, 1, input_weight=0.0)
    # A file whose AOPMETH is not a method is refused, naming the file.
    from astropy.io import fits
    made.save(path, overwrite=True)
    with fits.open(path, mode="update") as hdul:
        hdul[0].header["AOPMETH"] = "magic"
        hdul[0].add_checksum()
    with pytest.raises(ao.FilterError, match=f"{path}.*method"):
        ao.Filter.load(path)


def test_bad_prior_refused():
    x = random_walk(300, 2)
    with pytest.raises(ValueError, match="prior"):
        ao.fit(x, order=2, lag=1, prior="physics")
    with pytest.raises(ValueError, match="prior"):
        ao.fit(x, order=2, lag=1, rank=2, prior="integrator")


def test_live_trainer_never_publishes_a_filter_that_loses_to_the_integrator():
    """On random walks: a candidate better than the filter in use (zero) but worse than the
    integrator (half its gain) is not published; the integrator is, since the filter in use
    loses to it too. Then, with the integrator in use, such a candidate is refused, and one
    that beats it is published."""
    m, order, lag = 4, 3, 1.0
    w = random_walk(1500, m, seed=8)
    start, stop = row_range(len(w), order, lag)
    check = normal_equations(w, m, order, lag, start, stop)
    trainer = LiveTrainer(m, order, lag, block_s=0.5, min_train_blocks=2,
                          current=ao.Filter(np.zeros((m, order * m)), order, lag))
    identity = ao.Filter.identity(m, order, lag).matrix
    half = ao.Filter(0.5 * identity, order, lag)
    decision = trainer._judge(0, half, check, 0.1, 0.0)
    assert decision.published and "published the integrator" in decision.reason
    np.testing.assert_array_equal(decision.filter.matrix, identity)
    assert decision.filter.method == "identity"
    np.testing.assert_array_equal(trainer.current.matrix, identity)
    decision = trainer._judge(1, half, check, 0.1, 0.0)
    assert not decision.published and "not better than the integrator" in decision.reason
    # The least-squares filter of these very rows beats the integrator on them: published.
    better = ao.fit(w, order=order, lag=lag, regularization=0.0)
    decision = trainer._judge(2, better, check, 0.0, 0.0)
    assert decision.published and decision.reason.startswith("published:"), decision.reason
