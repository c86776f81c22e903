"""Closed-loop stability under delay and gain errors (issue 9, point 4): the power-iteration
radius against exact eigenvalues, the integrator's poles, and a filter that diverges in a
simulated loop with a 0.4-frame delay error."""
import numpy as np
import pytest

import aopredict as ao
from aopredict.rtc.trainer import LiveTrainer
from aopredict.sim.atmosphere import FrozenFlowAtmosphere
from aopredict.sim.loop import AOLoop, OpenLoopIntegrator, PredictiveController
from aopredict.sim.pupil import Pupil
from aopredict.stability import (check, closed_loop_radius, delay_taps, error_cases,
                                 integrator_radius)


def companion_radius(filt, pol_delay, delay, gain):
    """Exact ρ: eigenvalues of the loop's state matrix (state w(t−1..t−n+1), u(t−1..t−N))."""
    m, order = filt.m_out, filt.order
    n_u = int(np.floor(max(pol_delay, delay))) + 1
    c = delay_taps(pol_delay, n_u + 1) - gain * delay_taps(delay, n_u + 1)
    blocks = [filt.matrix[:, j * filt.m_in : j * filt.m_in + m] for j in range(order)]
    n_w = (order - 1) * m
    a = np.zeros((n_w + n_u * m,) * 2)
    w_now = np.zeros((m, a.shape[1]))  # w(t) = Σ c_k u(t−k)
    for k in range(1, n_u + 1):
        w_now[:, n_w + (k - 1) * m : n_w + k * m] = c[k] * np.eye(m)
    u_now = blocks[0] @ w_now
    for j in range(1, order):
        u_now[:, (j - 1) * m : j * m] += blocks[j]
    if order > 1:
        a[:m] = w_now
        for r in range(1, order - 1):
            a[r * m : (r + 1) * m, (r - 1) * m : r * m] = np.eye(m)
    a[n_w : n_w + m] = u_now
    a[n_w + m :, n_w : n_w + (n_u - 1) * m] = np.eye((n_u - 1) * m)
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def test_integrator_poles():
    # Delay 2 with a 0.5-frame error: a pole at z = −1 (1 − c(z) vanishes there).
    assert integrator_radius(2.0, 2.5, 1.0) == pytest.approx(1.0, abs=1e-9)
    assert integrator_radius(2.0, 1.5, 1.0) == pytest.approx(1.0, abs=1e-9)
    assert integrator_radius(2.0, 2.0, 1.0) == 0.0  # no error: open loop
    # 1 − c = 1 + 0.2 z⁻²: poles at ±j·√0.2.
    assert integrator_radius(2.0, 2.0, 1.2) == pytest.approx(np.sqrt(0.2))
    assert integrator_radius(3.5, 3.0, 1.2) > 1.0  # the integrator itself diverges


@pytest.mark.parametrize("pol_delay", [1.0, 2.0, 3.5])
def test_identity_radius_matches_its_poles(pol_delay):
    filt = ao.Filter.identity(5, 3, 2.0)
    cases = [(d, g) for d in (pol_delay - 0.4, pol_delay + 0.3, pol_delay + 0.5)
             for g in (0.8, 1.2) if d >= 1]
    radius = closed_loop_radius(filt, pol_delay, cases)
    exact = [integrator_radius(pol_delay, d, g) for d, g in cases]
    np.testing.assert_allclose(radius, exact, atol=2e-3)


def test_radius_matches_eigenvalues_of_random_filters():
    rng = np.random.default_rng(4)
    for trial in range(4):
        m, order = 4, 3
        matrix = ao.Filter.identity(m, order, 2.0).matrix.copy()
        matrix += 0.4 * rng.standard_normal(matrix.shape)
        filt = ao.Filter(matrix, order, 2.0)
        cases = [(1.6, 1.0), (2.4, 1.2), (2.0, 0.8), (1.5, 1.1)]
        radius = closed_loop_radius(filt, 2.0, cases, seed=trial)
        exact = [companion_radius(filt, 2.0, d, g) for d, g in cases]
        np.testing.assert_allclose(radius, exact, atol=3e-3)


def test_extra_inputs_are_not_fed_back():
    rng = np.random.default_rng(2)
    core = ao.Filter.identity(3, 2, 2.0).matrix + 0.3 * rng.standard_normal((3, 6))
    with_extra = np.zeros((3, 2 * 5))
    for j in range(2):
        with_extra[:, j * 5 : j * 5 + 3] = core[:, j * 3 : (j + 1) * 3]
        with_extra[:, j * 5 + 3 : (j + 1) * 5] = 50.0 * rng.standard_normal((3, 2))
    cases = [(2.4, 1.0), (1.6, 0.8)]
    np.testing.assert_allclose(
        closed_loop_radius(ao.Filter(with_extra, 2, 2.0), 2.0, cases),
        closed_loop_radius(ao.Filter(core, 2, 2.0), 2.0, cases), rtol=1e-6)


def test_projection_changes_the_loop():
    filt = ao.Filter(2.0 * ao.Filter.identity(3, 1, 2.0).matrix, 1, 2.0)
    cases = [(2.3, 1.0)]
    full = closed_loop_radius(filt, 2.0, cases)
    half = closed_loop_radius(filt, 2.0, cases, projection=0.5 * np.eye(3))
    np.testing.assert_allclose(half, [integrator_radius(2.0, 2.3, 1.0)], atol=2e-3)
    assert full[0] > half[0] + 0.1
    with pytest.raises(ValueError, match="projection"):
        closed_loop_radius(filt, 2.0, cases, projection=np.eye(2))


def test_error_cases_and_bad_input():
    cases = error_cases(2.0, 0.5, 0.2)
    assert (2.0, 1.0) not in cases and len(cases) == 14
    assert {d for d, _ in cases} == {1.5, 1.75, 2.0, 2.25, 2.5}
    assert all(d >= 1 for d, _ in error_cases(1.0, 0.5, 0.0))
    assert check(ao.Filter.identity(2, 1, 1.0), 2.0, 0.0, 0.0).stable
    for bad in (np.nan, -0.1, 1.0):
        with pytest.raises(ValueError, match="delay error"):
            error_cases(2.0, bad, 0.2)
    with pytest.raises(ValueError, match="gain error"):
        error_cases(2.0, 0.5, 1.5)
    with pytest.raises(ValueError, match="pol_delay"):
        closed_loop_radius(ao.Filter.identity(2, 1, 1.0), 0.5, [(1.0, 1.0)])
    with pytest.raises(ValueError, match="gain > 0"):
        closed_loop_radius(ao.Filter.identity(2, 1, 1.0), 2.0, [(2.0, 0.0)])


def test_integrator_passes_its_own_marginal_cases():
    """At ±0.5 frame the integrator has a pole on the unit circle: the check, which compares
    against it, must still accept it (and a filter no worse)."""
    for pol_delay in (1.0, 2.0, 3.5):
        result = check(ao.Filter.identity(6, 4, 2.0), pol_delay)
        assert result.stable, result.describe()


@pytest.fixture(scope="module")
def wrong_delay_filter():
    """The live-training failure: POL recorded with a true delay of 2.4 frames while the
    reconstruction assumes 2.0, fitted with almost no regularisation toward the integrator."""
    pupil = Pupil(n_across=10)
    atmosphere = FrozenFlowAtmosphere(pupil, r0_m=0.2, rate_hz=1000.0, seed=1)
    phase = atmosphere.phases_nm(15000).astype(np.float32)
    phase *= np.float32(2000 / np.sqrt(np.mean(np.var(phase, axis=1))))
    recording = AOLoop(lag=2.4, pol_delay=2.0, noise_nm=1.51, seed=3).run(
        phase[:10000], OpenLoopIntegrator())
    filt = ao.fit(recording.pol, order=12, lag=2.0, regularization=1e-12, prior="integrator")
    return filt, phase[10000:], recording.pol


def test_check_rejects_a_filter_that_diverges_with_a_04_frame_error(wrong_delay_filter):
    filt, phase, _ = wrong_delay_filter

    def residual_nm(true_delay):
        run = AOLoop(lag=true_delay, pol_delay=2.0, noise_nm=1.51, seed=3).run(
            phase, PredictiveController(filt))
        with np.errstate(over="ignore", invalid="ignore"):
            return np.sqrt(np.mean(run.residual[-1000:].astype(np.float64) ** 2))

    # In the simulated loop: the correct delay and a 0.25-frame error are fine, 1.6 diverges.
    assert residual_nm(2.0) < 10
    assert residual_nm(1.75) < 10
    assert not residual_nm(1.6) < 1e3
    rejected = check(filt, 2.0, 0.4, 0.0)
    assert not rejected.stable
    assert rejected.radius[rejected.worst] > 1.0
    assert check(filt, 2.0, 0.25, 0.0).stable
    assert check(filt, 2.0, 0.0, 0.0).stable  # the correct delay: the loop is open


def test_live_trainer_publishes_only_filters_that_pass(wrong_delay_filter):
    """Live training on the same wrong-delay POL: without the check it publishes filters that
    diverge with a 0.4-frame error; with it, none (each failure is retried toward the
    integrator, and a stabilised filter may be published)."""
    _, _, pol = wrong_delay_filter

    def train(margin):
        trainer = LiveTrainer(pol.shape[1], 12, 2.0, rate_hz=1000.0, block_s=1.0,
                              pol_delay=2.0, stability_delay_frames=margin, stability_gain=0.0)
        return [d for d in trainer.add(pol) if d.filter is not None]

    unchecked = [d.filter for d in train(0.0) if d.published]
    assert unchecked and not all(check(f, 2.0, 0.4, 0.0).stable for f in unchecked)
    decisions = train(0.4)
    assert any("unstable under model error" in d.reason for d in decisions)
    for d in decisions:
        if d.published:
            assert d.stability is not None and d.stability.stable, d.reason
            assert check(d.filter, 2.0, 0.4, 0.0, steps=4000).stable, d.reason


def test_live_trainer_publishes_a_stabilised_filter():
    """Exact POL, and filters that predict well but diverge at −0.5 frame with a 20% gain
    error (the integrator is marginal there): the trainer publishes instead the least
    regularised filter that passes (toward zero or the integrator), and it still beats the
    integrator."""
    pupil = Pupil(n_across=10)
    atmosphere = FrozenFlowAtmosphere(pupil, r0_m=0.2, rate_hz=1000.0, seed=4)
    phase = atmosphere.phases_nm(10000).astype(np.float32)
    phase *= np.float32(2000 / np.sqrt(np.mean(np.var(phase, axis=1))))
    loop = AOLoop(lag=2.0, noise_nm=1.51, seed=5)
    pol = phase[:8000] + loop.noise((8000, phase.shape[1]))
    trainer = LiveTrainer(pol.shape[1], 12, 2.0, rate_hz=1000.0, block_s=1.0, pol_delay=2.0)
    decisions = [d for d in trainer.add(pol) if d.filter is not None]
    stabilised = [d for d in decisions if d.published and "stabilised" in d.reason]
    assert stabilised, [d.reason for d in decisions]
    integrator = loop.run_batch(phase[8000:], ao.Filter.identity(pol.shape[1], 12, 2.0))
    for d in stabilised:
        assert "unstable under model error" in d.reason
        assert d.filter.method in ("tikhonov", "tikhonov-integrator") and d.stability.stable
        assert check(d.filter, 2.0, steps=4000).stable
    final = loop.run_batch(phase[8000:], stabilised[-1].filter)
    assert final.rms_nm(100) < 0.8 * integrator.rms_nm(100)


def test_stabilisation_explores_the_other_prior_every_tenth_block():
    """A remembered prior that still passes is kept between explorations, but every
    STABILITY_LOWER_EVERY blocks the other prior is searched too: a trainer that once
    stabilised toward the integrator (stable only where it gains little) is not stuck there."""
    from aopredict.rtc import trainer as tr
    pupil = Pupil(n_across=8)
    phase = FrozenFlowAtmosphere(pupil, r0_m=0.2, rate_hz=1000.0, seed=2).phases_nm(5000)
    phase *= 2000 / np.sqrt(np.mean(np.var(phase, axis=1)))
    pol = phase + AOLoop(lag=2.0, noise_nm=1.51, seed=3).noise(phase.shape)
    trainer = LiveTrainer(pol.shape[1], 6, 2.0, rate_hz=1000.0, block_s=1.0, pol_delay=2.0,
                          stability_delay_frames=0.0, stability_gain=0.0)
    trainer.add(pol)
    trainer.stability_delay_frames = 0.5
    trainer._stable = ("integrator", 100.0)  # passes: λ = 100 toward the integrator
    trainer._explored = trainer.n_blocks = 11
    trainer.n_blocks += tr.STABILITY_LOWER_EVERY - 1
    assert set(trainer._stabilise()) == {"integrator"}
    trainer.n_blocks += 3  # not a multiple of anything: counted since the last search
    found = trainer._stabilise()
    assert set(found) == set(tr.PRIORS)
    assert found["zero"][0] is None or found["zero"][2].stable


def _local_filter(m=30, order=4, extra=0, seed=3, scale=0.35):
    """A random local filter (neighbourhoods of 2 to 6 inputs, some extra sensors)."""
    import scipy.sparse

    rng = np.random.default_rng(seed)
    dense = np.zeros((m, order * (m + extra)))
    for k in range(m):
        hood = rng.choice(m + extra, rng.integers(2, 7), replace=False)
        for d in range(order):
            dense[k, d * (m + extra) + hood] = scale * rng.standard_normal(len(hood))
    return ao.Filter(scipy.sparse.csr_array(dense), order, 2.0), ao.Filter(dense, order, 2.0)


@pytest.mark.parametrize("extra", [0, 3])
def test_local_radius_matches_dense_and_exact(extra):
    # The C++ batch product (local filters) and the dense product give the same ρ, and both
    # the exact eigenvalue radius, with and without exogenous extra inputs.
    local, dense = _local_filter(extra=extra)
    cases = error_cases(2.0)
    a = closed_loop_radius(local, 2.0, cases)
    b = closed_loop_radius(dense, 2.0, cases)
    np.testing.assert_allclose(a, b, rtol=1e-5)
    loop_only = ao.Filter(dense.blocks()[:, :, :30].reshape(30, -1), 4, 2.0)
    for (d, g), rho in list(zip(cases, a))[::4]:
        assert rho == pytest.approx(companion_radius(loop_only, 2.0, d, g), abs=2e-3)


def test_fast_growth_falls_back_to_every_step(monkeypatch):
    # A loop growing ~2·10⁵ per frame overflows float32 within 8 steps (10⁴² > 3.4·10³⁸):
    # the estimate is redone renormalising every
    # step, once, and is then right.
    from aopredict import stability

    local, dense = _local_filter(m=10, order=2, scale=4e10)
    cases = [(2.5, 1.2)]
    calls = []
    original = stability.closed_loop_radius

    def counting(*args, **kwargs):
        calls.append(kwargs.get("renormalise_every", stability.RENORMALISE_EVERY))
        return original(*args, **kwargs)

    monkeypatch.setattr(stability, "closed_loop_radius", counting)
    rho = stability.closed_loop_radius(local, 2.0, cases)
    assert calls == [8, 1]  # the fallback happened
    assert np.isfinite(rho).all() and rho[0] > 1e4
    assert rho[0] == pytest.approx(original(dense, 2.0, cases, renormalise_every=1)[0],
                                   rel=1e-3)


def test_coefficients_beyond_float32_are_unstable():
    # A coefficient float32 cannot hold: the loop is reported divergent, local or dense.
    local, dense = _local_filter(m=6, order=2)
    big = dense.matrix.copy()
    big[0, 0] = 1e39
    import scipy.sparse

    for filt in (ao.Filter(big, 2, 2.0), ao.Filter(scipy.sparse.csr_array(big), 2, 2.0)):
        assert np.isinf(closed_loop_radius(filt, 2.0, error_cases(2.0))).all()
        assert not check(filt, 2.0).stable


def test_local_batch_product_refuses_bad_input():
    from aopredict._core import LocalBatchProduct

    indptr = np.array([0, 1, 3], dtype=np.int64)
    indices = np.array([0, 0, 1], dtype=np.int64)
    values = np.ones((3, 2), dtype=np.float32)
    product = LocalBatchProduct(indptr, indices, values, 2)
    x = np.arange(2 * 2 * 5, dtype=np.float32).reshape(2, 2, 5)
    out = np.zeros((2, 5), np.float32)
    product.apply(x, out)
    np.testing.assert_array_equal(out[0], x[0, 0] + x[1, 0])
    np.testing.assert_array_equal(out[1], x[:, 0].sum(0) + x[:, 1].sum(0))
    with pytest.raises(ValueError, match="float32"):
        product.apply(x.astype(np.float64), out)
    with pytest.raises(ValueError, match="float32"):
        product.apply(x, np.zeros((5, 2), np.float32).T)  # not C-contiguous
    with pytest.raises(ValueError, match="expected"):
        product.apply(x[:, :1].copy(), out)
    with pytest.raises(ValueError, match="overlap"):
        product.apply(x, x[0])
    with pytest.raises(ValueError, match="outside"):
        LocalBatchProduct(indptr, np.array([0, 0, 2], dtype=np.int64), values, 2)
    with pytest.raises(ValueError, match="finite"):
        LocalBatchProduct(indptr, indices, np.full((3, 2), np.nan, np.float32), 2)
    with pytest.raises(ValueError, match="agree"):
        LocalBatchProduct(indptr, indices, values[:2], 2)


def test_step_up_finds_a_drifted_edge_in_a_few_checks():
    """The remembered λ fails (the stable edge moved up by less than √10): with step_up the
    search checks √10 above it and bisects twice in between, four checks in all, and returns a
    λ within 10^0.125 of the edge; without it, a search over decades."""
    from aopredict.stability import Stability, least_regularised_stable

    edge = 2.2e-5
    calls = []

    def solve_at(lam):
        return lam

    def is_stable(lam):
        calls.append(lam)
        return Stability(lam >= edge, (), np.zeros(0), np.zeros(0), 0)

    filt, lam, _ = least_regularised_stable(solve_at, -8.0, is_stable, remembered=1e-5,
                                            lower_first=False, step_up=True)
    assert edge <= lam <= edge * 10**0.125 and filt == lam
    assert len(calls) == 4
    calls.clear()
    least_regularised_stable(solve_at, -8.0, is_stable, remembered=1e-5, lower_first=False)
    assert len(calls) == 8  # the remembered λ, the top of the range and six bisections
    calls.clear()
    # An edge beyond √10 of the remembered λ: the full search after the step fails.
    filt, lam, _ = least_regularised_stable(solve_at, -8.0, is_stable, remembered=1e-6,
                                            lower_first=False, step_up=True)
    assert lam >= edge and len(calls) == 2 + 7
