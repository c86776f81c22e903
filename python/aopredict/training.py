"""Training of EOF predictive filters from pseudo-open-loop telemetry (paper §2–3)."""
from __future__ import annotations

import math
import numbers

import numpy as np
import scipy.linalg

from .filter import Filter, average
from .gram import NormalEquations, data_matrix, normal_equations, row_range
from .solve import solve
from .telemetry import join_inputs
from .tuning import search_lambda

#: Fraction of the most recent training rows held out to choose λ.
HOLDOUT_FRACTION = 0.2
#: Fewest training rows for ``regularization="auto"`` (it needs a held-out part).
MIN_ROWS_AUTO = 10
#: Predicted values on which λ is scored when there are more (a fixed random subset): the
#: held-out residual summed over them has the same minimum, at a fraction of the solve cost.
TUNING_OUTPUTS = 100


def fit(
    telemetry,
    *,
    order: int,
    lag: float,
    inputs=None,
    regularization="auto",
    rank: int | None = None,
    blocks: int | None = None,
    solver: str = "gram",
) -> Filter:
    """Train a predictive filter on telemetry.

    Parameters
    ----------
    telemetry : array (T, m_out)
        Pseudo-open-loop measurements, time first, one frame per row.
    order : int
        Frames in the history (the paper's n).
    lag : float
        Frames ahead to predict (δt/dt). A fractional lag interpolates the target linearly.
    inputs : array (T, p), optional
        Other sensors (sensor fusion, §3.5): they join the history but are not predicted.
    regularization : "auto" or float
        Tikhonov λ relative to the mean diagonal of ``DᵀD``; ``0`` for plain least squares.
        ``"auto"`` picks λ on the most recent 20% of the rows, then refits on all of them.
    rank : int, optional
        Keep only the ``rank`` largest singular values of D (truncated SVD, §2.3).
    blocks : int, optional
        Fit one filter per block of T/blocks frames and average them (§3.3).
    solver : "gram" or "svd"
        ``"gram"`` accumulates ``DᵀD`` without holding D; ``"svd"`` is a float64 SVD of D,
        the reference.

    Returns
    -------
    Filter
    """
    order = _positive_int(order, "order")
    lag = _lag(lag)
    w, m_out = join_inputs(telemetry, inputs)
    n_frames, m_in = w.shape
    q = order * m_in
    if rank is not None:
        rank = _positive_int(rank, "rank")
        if rank > q:
            raise ValueError(f"rank must be at most order*m_in = {q}, got {rank}")
    auto = _is_auto(regularization)
    if not auto:
        regularization = _nonnegative(regularization, "regularization")
    if solver not in ("gram", "svd"):
        raise ValueError(f'solver must be "gram" or "svd", got {solver!r}')
    n_blocks = 1 if blocks is None else _positive_int(blocks, "blocks")

    start, stop = row_range(n_frames, order, lag)
    needed = (MIN_ROWS_AUTO if auto else 1) * n_blocks
    if stop - start < needed:
        raise ValueError(
            f"too few frames: order={order} and lag={lag} need at least "
            f"{order + math.ceil(lag) + needed - 1} frames"
            f"{' for regularization=auto' if auto else ''}"
            f"{f' with blocks={n_blocks}' if n_blocks > 1 else ''}, got {n_frames}"
        )

    problem = _Problem(w, m_out, order, lag, solver, rank)
    if auto:
        split = stop - max(1, round(HOLDOUT_FRACTION * (stop - start)))
        regularization = problem.tune(start, split, stop, n_blocks)
    matrix = problem.fit_blocks(start, stop, n_blocks, regularization)
    return Filter(
        matrix, order, lag, regularization=regularization, rank=rank, n_train=stop - start
    )


def fit_normal_equations(
    neq: NormalEquations, regularization: float, rank: int | None = None
) -> Filter:
    """Filter from accumulated normal equations (the live trainer's path)."""
    matrix = solve(neq, _nonnegative(regularization, "regularization"), rank)
    return Filter(
        matrix, neq.order, neq.lag, regularization=regularization, rank=rank,
        n_train=neq.n_rows,
    )


class _Problem:
    """One training set, solved by the Gram or SVD path over row ranges."""

    def __init__(self, w, m_out, order, lag, solver, rank):
        self.w, self.m_out, self.order, self.lag = w, m_out, order, lag
        self.solver, self.rank = solver, rank
        self._neqs: dict[tuple[int, int], NormalEquations] = {}

    def normal_equations(self, start: int, stop: int) -> NormalEquations:
        """Normal equations of rows [start, stop), summed from two cached halves if possible."""
        key = (start, stop)
        if key not in self._neqs:
            halves = [(a, b) for a, b in self._neqs if a == start and (b, stop) in self._neqs]
            if halves:
                self._neqs[key] = self._neqs[halves[0]] + self._neqs[(halves[0][1], stop)]
            else:
                self._neqs[key] = normal_equations(
                    self.w, self.m_out, self.order, self.lag, start, stop)
        return self._neqs[key]

    def bounds(self, start: int, stop: int, n_blocks: int) -> list[tuple[int, int]]:
        edges = np.linspace(start, stop, n_blocks + 1).round().astype(int)
        return list(zip(edges[:-1], edges[1:]))

    def fit_blocks(self, start, stop, n_blocks, regularization) -> np.ndarray:
        mats = [self.fit_rows(a, b, regularization) for a, b in self.bounds(start, stop, n_blocks)]
        if len(mats) == 1:
            return mats[0]
        weights = [b - a for a, b in self.bounds(start, stop, n_blocks)]
        parts = [Filter(m, self.order, self.lag) for m in mats]
        return average(parts, weights).matrix

    def fit_rows(self, start, stop, regularization) -> np.ndarray:
        if self.solver == "svd":
            return _SvdFit(self.w, self.m_out, self.order, self.lag, start, stop).matrix(
                regularization, self.rank
            )
        return solve(self.normal_equations(start, stop), regularization, self.rank)

    def tune(self, start, split, stop, n_blocks) -> float:
        """λ that minimises the residual on rows [split, stop) of filters fit before split."""
        parts = self.bounds(start, split, n_blocks)
        weights = np.array([b - a for a, b in parts], dtype=float) / (split - start)
        outputs = _tuning_outputs(self.m_out)

        if self.solver == "svd":
            fits = [_SvdFit(self.w, self.m_out, self.order, self.lag, a, b) for a, b in parts]
            d_val, p_val = data_matrix(self.w, self.m_out, self.order, self.lag, split, stop)

            def residual(lam):
                f = sum(wt * ft.matrix(lam, self.rank) for wt, ft in zip(weights, fits))
                return float(np.sum((d_val @ f.T - p_val)[:, outputs] ** 2))
        else:
            neqs = [self.normal_equations(a, b).select_outputs(outputs) for a, b in parts]
            val = self.normal_equations(split, stop).select_outputs(outputs)

            def residual(lam):
                f = sum(wt * solve(n, lam, self.rank) for wt, n in zip(weights, neqs))
                return float(np.sum(val.residual_power(f)))
        return search_lambda(residual)[0]


class _SvdFit:
    """Float64 SVD of the explicit data matrix of rows [start, stop): the reference solver."""

    def __init__(self, w, m_out, order, lag, start, stop):
        d, p = data_matrix(w, m_out, order, lag, start, stop)
        u, self.s, self.vt = scipy.linalg.svd(d, full_matrices=False, lapack_driver="gesdd")
        self.utp = u.T @ p
        self.mean_diagonal = float(np.sum(self.s**2)) / d.shape[1]

    def matrix(self, regularization: float, rank: int | None) -> np.ndarray:
        s = self.s
        keep = s > s[0] * max(self.vt.shape) * np.finfo(float).eps
        if rank is not None:
            keep[rank:] = False
        gain = np.zeros_like(s)
        gain[keep] = s[keep] / (s[keep] ** 2 + regularization * self.mean_diagonal)
        return ((self.vt.T * gain) @ self.utp).T


def _tuning_outputs(m_out: int) -> np.ndarray:
    """Indices of the predicted values that score λ: all, or a fixed random subset."""
    if m_out <= TUNING_OUTPUTS:
        return np.arange(m_out)
    return np.sort(np.random.default_rng(0).choice(m_out, TUNING_OUTPUTS, replace=False))


def _is_auto(regularization) -> bool:
    if isinstance(regularization, str):
        if regularization != "auto":
            raise ValueError(f'regularization must be "auto" or a number ≥ 0, got {regularization!r}')
        return True
    return False


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an integer ≥ 1, got {value!r}")
    return int(value)


def _nonnegative(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or value < 0:
        raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
    return float(value)


def _lag(value) -> float:
    return _nonnegative(value, "lag")
