"""Closed-loop stability of a predictive filter under delay and optical-gain errors.

With exact pseudo-open-loop (POL) reconstruction the predictive loop is open: the controller
sees ``w = φ + n`` whatever it commanded, so any filter is stable. A model error closes it
again. If the DM applies commands with a true delay ``d`` while the POL model assumes
``d̂ = pol_delay``, and the WFS's optical gain is ``g`` instead of 1, the controller sees::

    w(t) = g·φ(t) + Σ_k c_k · v(t − k),      c(z) = D̂(z) − g·D(z),

where ``D(z) = (1 − f) z⁻ⁱ + f z⁻ⁱ⁻¹`` (``i = floor(d)``, ``f = d − i``, the DM model of
:mod:`aopredict.sim.loop`) and ``v`` is the command in WFS space (``IM·u``; ``u`` itself in the
zonal case). The loop ``v(t) = P Σ_j F_j w(t − j)`` (``P = IM·CM``, the identity by default)
is then a linear system whose closed-loop spectral radius ρ says whether it diverges (ρ > 1).

:func:`closed_loop_radius` estimates ρ for many (delay, gain) cases at once by power iteration
on the loop itself: one filter product per step for all cases together, so it scales to the
§5 size (404 elements, order 12) where the state has ~6000 dimensions. The unity integrator
``[I, 0, …, 0]`` is the reference: its ρ is the largest root of the scalar ``1 − c(z)``
(:func:`integrator_radius`), and it is itself only marginally stable at ±0.5 frame with an
integer delay (a pole at z = −1). :func:`check` accepts a filter when, in every case, its ρ
is below 1, or no larger than the integrator's (within the estimate's resolution): falling
back to the integrator would not make the loop more stable.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .filter import Filter

#: Delay error [frames] and relative optical-gain error checked by default (issue 9).
DELAY_ERROR_FRAMES = 0.5
GAIN_ERROR = 0.2
#: Resolution of the power-iteration estimate of ρ; a growth slower than this per frame
#: (e-folding ≥ 1000 frames) is not told apart from a marginal pole.
TOLERANCE = 1e-3
#: Power-iteration steps; ρ is measured over the second half.
STEPS = 2000
#: Steps between renormalisations of the power iteration's state: a growth of up to
#: 10^(38/8) ≈ 5·10⁴ per frame stays inside float32 in between.
RENORMALISE_EVERY = 8
#: log10 of a relative λ at which a Tikhonov filter is essentially its prior.
LOG_LAMBDA_PRIOR = 4.0


def delay_taps(delay_frames: float, n: int) -> np.ndarray:
    """Taps ``t[k]`` of ``D(z) = Σ_k t[k] z⁻ᵏ`` for a delay in frames (≥ 1), length ``n``."""
    i = int(np.floor(delay_frames))
    f = delay_frames - i
    taps = np.zeros(n)
    taps[i] = 1.0 - f
    if f:
        taps[i + 1] += f
    return taps


def _error_taps(pol_delay: float, cases) -> np.ndarray:
    """``c_k`` of each (true delay, gain) case, shape (cases, N + 1); ``c_0 = 0``."""
    n = int(np.floor(max([pol_delay] + [d for d, _ in cases]))) + 2
    return np.array([delay_taps(pol_delay, n) - g * delay_taps(d, n) for d, g in cases])


def _validate_cases(pol_delay, cases):
    pol_delay = float(pol_delay)
    if not (np.isfinite(pol_delay) and pol_delay >= 1):
        raise ValueError(f"pol_delay must be a finite delay ≥ 1 frame, got {pol_delay}")
    cases = [(float(d), float(g)) for d, g in cases]
    for d, g in cases:
        if not (np.isfinite(d) and d >= 1 and np.isfinite(g) and g > 0):
            raise ValueError(f"each case needs a true delay ≥ 1 frame and a gain > 0, "
                             f"got ({d}, {g})")
    if not cases:
        raise ValueError("no (delay, gain) case to check")
    return pol_delay, cases


def integrator_radius(pol_delay: float, delay_frames: float, gain: float) -> float:
    """Closed-loop spectral radius of the unity integrator ``u = w`` (exact: polynomial roots)."""
    pol_delay, [(d, g)] = _validate_cases(pol_delay, [(delay_frames, gain)])
    c = _error_taps(pol_delay, [(d, g)])[0]
    poly = -c
    poly[0] += 1.0  # 1 − c(z), in powers of z⁻¹; its roots in z are the closed-loop poles
    roots = np.roots(np.trim_zeros(poly, "b"))
    return float(np.max(np.abs(roots))) if roots.size else 0.0


def closed_loop_radius(filt: Filter, pol_delay: float, cases, *, projection=None,
                       steps: int = STEPS, seed: int = 0,
                       renormalise_every: int = RENORMALISE_EVERY) -> np.ndarray:
    """Closed-loop spectral radius of the predictive loop for each (true delay, gain) case.

    Parameters
    ----------
    filt : Filter
        The filter; only its loop inputs (the first ``m_out`` of each delay block) are fed
        back, extra sensors are exogenous.
    pol_delay : float
        Delay [frames] the POL reconstruction assumes (the daemon's ``pol_delay``).
    cases : sequence of (float, float)
        (true delay [frames] ≥ 1, optical gain > 0) pairs.
    projection : array_like (m_out, m_out), optional
        ``IM·CM``, the map from predicted WFS values to the DM's effect in WFS space;
        the identity (zonal loop) by default.
    steps : int
        Power-iteration steps (≥ 100); ρ is the growth per frame over the second half.
    seed : int
        Seed of the random start.
    renormalise_every : int
        Steps between renormalisations of the state (≥ 1); when the state overflows float32
        in between, the estimate is redone renormalising every step.

    Returns
    -------
    ndarray (cases,)
        ρ per case, to about :data:`TOLERANCE`. A case without error (true delay equal to
        ``pol_delay``, gain 1) gives 0: the loop is open.
    """
    pol_delay, cases = _validate_cases(pol_delay, cases)
    if filt.m_out != filt.m_telemetry:
        raise ValueError(f"this filter predicts {filt.m_out} target values from "
                         f"{filt.m_telemetry} telemetry values: the loop it closes is not the "
                         f"telemetry's own, which this check models")
    if steps < 100:
        raise ValueError(f"steps must be ≥ 100, got {steps}")
    if not 1 <= renormalise_every <= steps // 4:
        raise ValueError(f"renormalise_every must be in [1, steps / 4], got {renormalise_every}")
    m, order = filt.m_out, filt.order
    with np.errstate(over="ignore"):
        as_float32 = np.asarray(filt.coefficients if filt.is_local else filt.matrix,
                                dtype=np.float32)
    if not np.isfinite(as_float32).all():
        return np.full(len(cases), np.inf)  # coefficients beyond float32: not a stable loop
    loop = _Product(filt, projection)
    taps = _error_taps(pol_delay, cases).astype(np.float32)[:, 1:]  # c_1 … c_N
    n_real, n_u = taps.shape
    # Cases padded to a multiple of 8 columns (the C++ product's SIMD width) with zero
    # columns: no taps and a zero start, their state stays 0 (ρ = 0, dropped at the end).
    n_cases = -(-n_real // 8) * 8
    taps = np.concatenate([taps, np.zeros((n_cases - n_real, n_u), np.float32)])
    taps_t = np.ascontiguousarray(taps.T)[:, None, :]  # (N, 1, cases)
    rng = np.random.default_rng(seed)
    # Doubled circular buffers: window [p, p + len) holds the newest first.
    w = np.zeros((2 * order, m, n_cases), dtype=np.float32)
    u = np.zeros((2 * n_u, m, n_cases), dtype=np.float32)
    w[:order, :, :n_real] = rng.standard_normal((order, m, n_real))
    u[:n_u, :, :n_real] = rng.standard_normal((n_u, m, n_real))
    w[order:], u[n_u:] = w[:order], u[:n_u]
    pw = pu = 0
    log_norm = np.zeros(n_cases)
    every = int(renormalise_every)
    half = steps // 2 // every * every  # a renormalisation step
    mark = log_norm
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is detected below
        for step in range(steps):
            pw, pu = (pw - 1) % order, (pu - 1) % n_u
            past_u = u[pu + 1 : pu + 1 + n_u]  # u(t−1) … u(t−N)
            np.sum(taps_t * past_u, axis=0, out=w[pw])
            w[pw + order] = w[pw]
            loop.apply(w[pw : pw + order], u[pu])
            u[pu + n_u] = u[pu]
            if (step + 1) % every and step + 1 != steps:
                continue
            # Both halves of each buffer are scaled: the state is their window.
            norm = np.sqrt(np.einsum("kmb,kmb->b", w[pw : pw + order], w[pw : pw + order],
                                     dtype=np.float64)
                           + np.einsum("kmb,kmb->b", u[pu : pu + n_u], u[pu : pu + n_u],
                                       dtype=np.float64))
            if not np.isfinite(norm).all():  # grew past float32 in `every` steps: step by step
                if every == 1:  # beyond float32 in one step: divergent, and the estimate of the
                    return np.full(n_real, np.inf)  # other cases is cut short: none is kept
                return closed_loop_radius(filt, pol_delay, cases, projection=projection,
                                          steps=steps, seed=seed, renormalise_every=1)
            zero = norm == 0  # an error-free case: the state is gone, ρ = 0
            scale = np.where(zero, 1.0, norm).astype(np.float32)
            w /= scale
            u /= scale
            log_norm = log_norm + np.log(np.where(zero, 1e-300, norm))
            if step + 1 == half:
                mark = log_norm.copy()
    return np.exp((log_norm - mark) / (steps - half))[:n_real]


class _Product:
    """``u = P·Σ_j F_j w(t − j)`` for every case at once, ``apply(window, out)`` with
    ``window`` (order, m, cases) and ``out`` (m, cases) float32: the C++
    :class:`~aopredict._core.LocalBatchProduct` for a local filter without a projection (it
    costs the filter's nonzeros: 0.05 ms a step at 404 elements, R = 2, 14 cases, against
    0.8 ms for the dense product), else a dense float32 matrix product."""

    def __init__(self, filt: Filter, projection):
        m, order = filt.m_out, filt.order
        self._batch = self._matrix = None
        if filt.is_local and projection is None:
            from ._core import LocalBatchProduct

            indptr, indices = filt.neighbours
            keep = indices < m  # loop inputs only: extra sensors are exogenous
            rows = np.repeat(np.arange(m), np.diff(indptr))[keep]
            counts = np.bincount(rows, minlength=m)
            self._batch = LocalBatchProduct(
                np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                np.ascontiguousarray(indices[keep], dtype=np.int64),
                np.ascontiguousarray(filt.coefficients[keep], dtype=np.float32), m)
            return
        self._matrix = _dense_loop(filt, projection)
        self._q = order * m

    def apply(self, window: np.ndarray, out: np.ndarray) -> None:
        if self._batch is not None:
            self._batch.apply(window, out)
        else:
            np.matmul(self._matrix, window.reshape(self._q, -1), out=out)


def _dense_loop(filt: Filter, projection) -> np.ndarray:
    """``P·[F_0 … F_{order−1}]`` on the loop inputs, float32 ``(m, order·m)``."""
    m, order = filt.m_out, filt.order
    blocks = filt.blocks()[:, :, :m]  # dense, a local filter's too
    if projection is not None:
        projection = np.asarray(projection, dtype=np.float64)
        if projection.shape != (m, m) or not np.isfinite(projection).all():
            raise ValueError(f"projection must be a finite ({m}, {m}) matrix, got "
                             f"shape {projection.shape}")
        blocks = np.einsum("ab,bjc->ajc", projection, blocks)
    return np.ascontiguousarray(blocks.reshape(m, order * m), dtype=np.float32)


@dataclass(frozen=True)
class Stability:
    """The result of :func:`check`.

    Attributes
    ----------
    stable : bool
        True if every case passed.
    cases : tuple of (float, float)
        The (true delay [frames], optical gain) cases checked.
    radius : ndarray (cases,)
        The filter's closed-loop spectral radius per case.
    integrator : ndarray (cases,)
        The unity integrator's, per case.
    worst : int
        Index of the case with the least margin (``radius − limit`` largest).
    """

    stable: bool
    cases: tuple
    radius: np.ndarray
    integrator: np.ndarray
    worst: int

    @property
    def limit(self) -> np.ndarray:
        """Largest radius accepted per case: 1, or the integrator's plus :data:`TOLERANCE`."""
        return np.maximum(1.0, self.integrator + TOLERANCE)

    def describe(self) -> str:
        """One line for a log: the worst case."""
        d, g = self.cases[self.worst]
        return (f"closed-loop radius {self.radius[self.worst]:.4f} (integrator "
                f"{self.integrator[self.worst]:.4f}) at true delay {d:g} frames, gain {g:g}")


def error_cases(pol_delay: float, delay_error_frames: float = DELAY_ERROR_FRAMES,
                gain_error: float = GAIN_ERROR) -> list[tuple[float, float]]:
    """The checked grid: delay errors ``±e, ±e/2, 0`` × gains ``1 − γ, 1, 1 + γ``, without
    the error-free case, and without true delays below 1 frame."""
    if not (np.isfinite(delay_error_frames) and 0 <= delay_error_frames < 1):
        raise ValueError(f"delay error must be in [0, 1) frame, got {delay_error_frames}")
    if not (np.isfinite(gain_error) and 0 <= gain_error < 1):
        raise ValueError(f"gain error must be in [0, 1), got {gain_error}")
    delays = sorted({pol_delay + k * delay_error_frames for k in (-1.0, -0.5, 0.0, 0.5, 1.0)})
    gains = sorted({1.0 - gain_error, 1.0, 1.0 + gain_error})
    return [(d, g) for d in delays for g in gains
            if d >= 1 and not (d == pol_delay and g == 1.0)]


def check(filt: Filter, pol_delay: float, delay_error_frames: float = DELAY_ERROR_FRAMES,
          gain_error: float = GAIN_ERROR, *, projection=None, steps: int = STEPS) -> Stability:
    """Is the loop with ``filt`` stable for delay errors up to ``±delay_error_frames`` and
    optical-gain errors up to ``±gain_error`` (relative)?

    A case passes when the filter's closed-loop spectral radius is at most
    ``max(1, ρ_integrator + TOLERANCE)``: below 1, or no worse than the integrator the loop
    would fall back to. With no error to check (both 0) the filter passes trivially.
    """
    pol_delay = float(pol_delay)
    cases = error_cases(pol_delay, delay_error_frames, gain_error)
    if not cases:
        return Stability(True, (), np.zeros(0), np.zeros(0), 0)
    radius = closed_loop_radius(filt, pol_delay, cases, projection=projection, steps=steps)
    reference = np.array([integrator_radius(pol_delay, d, g) for d, g in cases])
    margin = radius - np.maximum(1.0, reference + TOLERANCE)
    worst = int(np.argmax(margin))
    return Stability(bool(np.all(margin <= 0)), tuple(cases), radius, reference, worst)


def least_regularised_stable(solve_at, log_lambda: float, is_stable, *, remembered=None,
                             lower_first: bool = True, decades: float = 8.0,
                             bisections: int = 6, step_up: bool = False,
                             lower_step: float = 0.5):
    """The least-regularised filter of one Tikhonov prior that passes a stability check.

    As λ grows the filter tends to its prior: toward zero, to no correction at all, an open
    and stable loop; toward the integrator, to the integrator, which passes :func:`check` by
    construction (it is the reference). So a large enough λ passes. ``remembered`` (the λ
    that passed last time) is tried first, after a step of ``lower_step`` decades (√10)
    below it if ``lower_first``
    (and with ``step_up``, when it fails, √10 above it, then two bisection steps in between: a
    stable λ at the edge that drifts up costs three checks more instead of a bisection over
    decades); otherwise λ is
    bisected in log between ``10**log_lambda`` and ``decades`` decades above it, or 10⁴
    (a filter within about 10⁻⁴ of its prior) if that is larger.

    Parameters
    ----------
    solve_at : callable
        λ → Filter, the solution at that relative λ (a ``LinAlgError`` counts as a failure at
        that λ).
    log_lambda : float
        log10 of the λ to start from (the tuned one, which failed).
    is_stable : callable
        Filter → :class:`Stability`.

    Returns
    -------
    (Filter or None, float, Stability or None)
        The filter, its λ and its check; None, the largest λ tried, None if that failed too.
    """
    def passing(lam):
        try:
            filt = solve_at(lam)
        except np.linalg.LinAlgError:  # a λ too small for the factorisation: not a candidate
            return None
        result = is_stable(filt)
        return (filt, result) if result.stable else None

    if remembered is not None:
        below = remembered * 10.0 ** -float(lower_step)
        for lam in ((below, remembered) if lower_first else (remembered,)):
            found = passing(lam)
            if found is not None:
                return found[0], lam, found[1]
        if step_up:
            lo = np.log10(remembered)
            found = _bisect(passing, lo, lo + 0.5, 2)
            if found[0] is not None:
                return found
    return _bisect(passing, log_lambda, max(log_lambda + decades, LOG_LAMBDA_PRIOR), bisections)


def _bisect(passing, lo: float, hi: float, steps: int):
    """``(filter, λ, check)`` at the least log λ in ``(lo, hi]`` found passing by ``steps``
    bisections, if ``hi`` passes; else ``(None, 10**hi, None)``."""
    best = passing(10.0**hi)
    if best is None:
        return None, 10.0**hi, None
    for _ in range(steps):
        mid = (lo + hi) / 2
        found = passing(10.0**mid)
        if found is None:
            lo = mid
        else:
            hi, best = mid, found
    return best[0], 10.0**hi, best[1]
