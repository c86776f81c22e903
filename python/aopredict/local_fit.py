"""Training of local filters (§5.2): each output predicted from the inputs within R of it.

For each patch of outputs (:mod:`aopredict.neighbourhood`) the normal equations of its halo are
built once (:func:`aopredict.gram.normal_equations`, on the oldest 80% of the rows and on the
most recent 20% apart). Output k's local system is the sub-block of the halo's ``DᵀD`` and
``DᵀP`` on its own inputs at every delay: ``q_k = order·|N(k)|`` unknowns instead of
``order·m``.

Tuning, per patch: each output's training Gram matrix is diagonalised once, which gives its
Tikhonov solution for every λ of a grid (:data:`LOG_LAMBDA_GRID`) and both priors (toward zero
and toward the integrator, :mod:`aopredict.solve`) at the cost of a matrix-vector product each;
the pair with the least held-out residual summed over the patch's outputs wins. Then each output
on its own is compared with the integrator on the same held-out rows, and keeps the identity row
when it does not beat it: a local filter is never worse than the integrator on held-out data,
output by output. The chosen settings are refit on all the rows.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .gram import NormalEquations, normal_equations, row_range
from .neighbourhood import Neighbourhoods, halo
from .training import holdout_split

#: log10 of the relative λ tried when tuning (0.25 decade steps).
LOG_LAMBDA_GRID = np.arange(-12.0, 2.0 + 1e-9, 0.25)


@dataclass(frozen=True)
class PatchSystem:
    """Where a patch's local systems sit in its halo's normal equations.

    Attributes
    ----------
    outputs : ndarray (n,) int64
        The patch's outputs (also the halo's first n columns).
    halo : ndarray (h,) int64
        The halo's inputs.
    columns : list of ndarray
        Per output, the columns of its local system in the halo's ``DᵀD`` (delay-major:
        ``d·h + position``, d = 0 … order − 1).
    newest_self : list of int
        Per output, the index in ``columns`` of its own input at delay 0 (the integrator).
    """

    outputs: np.ndarray
    halo: np.ndarray
    columns: list
    newest_self: list


def patch_system(hoods: Neighbourhoods, outputs: np.ndarray, order: int) -> PatchSystem:
    """The local systems of one patch of outputs."""
    columns_of = halo(hoods, outputs)
    where = {int(j): p for p, j in enumerate(columns_of)}
    h = len(columns_of)
    columns, newest_self = [], []
    for k in outputs:
        pos = np.array([where[int(j)] for j in hoods.of(k)], dtype=np.int64)
        columns.append((np.arange(order)[:, None] * h + pos[None, :]).ravel())
        newest_self.append(int(np.flatnonzero(hoods.of(k) == k)[0]))
    return PatchSystem(np.asarray(outputs, dtype=np.int64), columns_of, columns, newest_self)


def patch_normal_equations(frames: np.ndarray, system: PatchSystem, order: int, lag: float,
                           bounds: tuple[int, ...]) -> list[NormalEquations]:
    """The halo's normal equations over each row range ``[bounds[i], bounds[i + 1])``."""
    halo_frames = np.ascontiguousarray(frames[:, system.halo], dtype=np.float64)
    n = len(system.outputs)
    return [normal_equations(halo_frames, n, order, lag, a, b)
            for a, b in zip(bounds[:-1], bounds[1:])]


@dataclass(frozen=True)
class PatchSolution:
    """One patch's filter rows and what tuning chose.

    Attributes
    ----------
    rows : list of ndarray (order, |N(k)|)
        Per output, its coefficients by delay and neighbour.
    regularization : float
        Relative λ (the patch's).
    prior : str
        ``"zero"`` or ``"integrator"``.
    identity : ndarray (n,) bool
        Outputs that kept the integrator row (their filter did not beat it held out).
    holdout_residual, holdout_integrator : float
        Held-out residual power summed over the patch's outputs, of the filter chosen (with
        its identity rows) and of the integrator.
    """

    rows: list
    regularization: float
    prior: str
    identity: np.ndarray
    holdout_residual: float
    holdout_integrator: float


def _local(neq: NormalEquations, system: PatchSystem, k: int):
    cols = system.columns[k]
    return neq.gram[np.ix_(cols, cols)], neq.cross[cols, k], float(neq.target_power[k])


def _residual(gram, cross, power, f):
    return power - 2.0 * float(f @ cross) + float(f @ gram @ f)


def solve_patch(system: PatchSystem, train: NormalEquations, held_out: NormalEquations | None,
                order: int, regularization="auto", prior: str = "auto") -> PatchSolution:
    """Tune (with ``held_out``) and solve one patch's local systems; see the module docstring.

    ``regularization`` "auto" or a relative λ ≥ 0; ``prior`` "auto", "zero" or "integrator".
    With a given λ (and no held-out rows) the prior "auto" means zero, and no output is
    compared with the integrator."""
    n = len(system.outputs)
    priors = ("zero", "integrator") if prior == "auto" else (prior,)
    auto = isinstance(regularization, str)
    if not train.mean_diagonal > 0:
        raise np.linalg.LinAlgError(f"the telemetry of outputs {system.outputs[:4].tolist()}… "
                                    f"has no power: nothing to fit")
    if auto:
        if held_out is None:
            raise ValueError("regularization='auto' needs held-out rows")
        scale = train.mean_diagonal
        lams = 10.0 ** LOG_LAMBDA_GRID
        totals = {p: np.zeros(len(lams)) for p in priors}
        per_output = {p: np.zeros((n, len(lams))) for p in priors}
        integrator = np.zeros(n)
        for k in range(n):
            g, c, _ = _local(train, system, k)
            gv, cv, pv = _local(held_out, system, k)
            e0 = system.newest_self[k]
            integrator[k] = pv - 2.0 * cv[e0] + gv[e0, e0]  # the identity row, held out
            val, vec = np.linalg.eigh(g)
            a = vec.T @ c
            b = vec[e0]  # Vᵀ e₀: the integrator in the eigenbasis
            gvp = vec.T @ gv @ vec
            cvp = vec.T @ cv
            denominator = np.maximum(val, 0.0)[None, :] + (lams * scale)[:, None]
            for p in priors:
                num = a[None, :] + ((lams * scale)[:, None] * b[None, :] if p == "integrator"
                                    else 0.0)
                coef = num / denominator  # (grid, q): the solution in the eigenbasis
                r = pv - 2.0 * coef @ cvp + np.sum((coef @ gvp) * coef, axis=1)
                per_output[p][k] = r
                totals[p] += r
        best = min(((totals[p].min(), p, int(np.argmin(totals[p]))) for p in priors))
        _, chosen, at = best
        regularization = float(lams[at])
        scores = per_output[chosen][:, at]
        identity = ~(scores < integrator)
        holdout = float(np.sum(np.where(identity, integrator, scores)))
        holdout_integrator = float(np.sum(integrator))
        full = train + held_out
    else:
        chosen = "zero" if prior == "auto" else prior
        identity = np.zeros(n, dtype=bool)
        holdout = holdout_integrator = math.nan
        full = train if held_out is None else train + held_out
    rows = refit_patch(system, full, order, regularization, chosen, identity)
    return PatchSolution(rows, float(regularization), chosen, identity, holdout,
                         holdout_integrator)


def refit_patch(system: PatchSystem, total: NormalEquations, order: int, regularization: float,
                prior: str, identity) -> list:
    """Each output's rows ``(order, |N(k)|)`` solved on ``total`` at relative λ
    ``regularization`` toward ``prior`` ("zero" or "integrator"); outputs where ``identity``
    is True keep the integrator row."""
    scale = total.mean_diagonal
    rows = []
    for k in range(len(system.outputs)):
        q = len(system.columns[k])
        f = np.zeros(q)
        f[system.newest_self[k]] = 1.0
        if not identity[k]:
            g, c, _ = _local(total, system, k)
            weight = regularization * scale
            a = g.copy()
            a.flat[:: q + 1] += weight
            rhs = c + (weight * f if prior == "integrator" else 0.0)
            try:  # Cholesky; where it fails (λ = 0, or a λ below the rounding of a singular
                # Gram matrix), the minimum-norm solution, as aopredict.solve.tikhonov at λ = 0
                f = scipy.linalg.cho_solve(scipy.linalg.cho_factor(a, check_finite=False), rhs,
                                           check_finite=False)
            except np.linalg.LinAlgError:
                f = scipy.linalg.lstsq(a, rhs, cond=1e-12, check_finite=False)[0]
        rows.append(f.reshape(order, -1))
    return rows


def patch_residual(system: PatchSystem, neq: NormalEquations, rows) -> float:
    """Residual power summed over the patch's outputs of ``rows`` (as :func:`refit_patch`
    gives) over the rows of ``neq`` (its halo's normal equations)."""
    return float(sum(_residual(*_local(neq, system, k), np.ravel(r)) for k, r in enumerate(rows)))


def tikhonov_method(priors) -> str:
    """Filter.method of a local filter whose patches shrink toward ``priors`` (a set)."""
    return "tikhonov-integrator" if set(priors) == {"integrator"} else "tikhonov"


def training_bounds(n_frames: int, order: int, lag: float, auto: bool) -> tuple[int, ...]:
    """Row bounds ``(start, split, stop)`` with a held-out part (as :func:`aopredict.fit`), or
    ``(start, stop)``."""
    start, stop = row_range(n_frames, order, lag)
    return (start, holdout_split(start, stop), stop) if auto else (start, stop)


def fit_local(frames, m_out: int, *, order: int, lag: float, positions, radius,
              regularization="auto", prior: str = "auto", progress: bool = False,
              patch_size: float | None = None, client=None):
    """A local filter (:class:`~aopredict.filter.Filter` in block form) from validated
    telemetry ``(T, m_out)`` (float32 or float64, or a dask array); called by
    :func:`aopredict.fit` with ``neighbourhood``. With ``client`` the patches are solved on
    Dask (:mod:`aopredict.distributed_fit`), else here, one after the other.

    Returns the filter and a summary dict: ``patches``, ``identity_outputs``,
    ``neighbours_mean``, and per patch ``regularization`` and ``prior``."""
    from tqdm.auto import tqdm

    from . import local_form, neighbourhood
    from .filter import Filter

    xy = neighbourhood.positions_array(positions, m_out)
    radius = neighbourhood.radius_value(radius)
    hoods = neighbourhood.neighbourhoods(xy, radius)
    if hoods.mean_size > 0.5 * m_out and m_out > 50:
        warnings.warn(f"fit: a radius of {radius:g} pitches gives each output "
                      f"{hoods.mean_size:.0f} of the {m_out} inputs: a local fit costs more "
                      f"than the dense one (neighbourhood=None) here", UserWarning, stacklevel=3)
    groups = neighbourhood.patches(xy, neighbourhood.PATCH_SIZE if patch_size is None
                                   else patch_size)
    auto = isinstance(regularization, str)
    bounds = training_bounds(len(frames), order, lag, auto)
    systems = [patch_system(hoods, outputs, order) for outputs in groups]
    bar = tqdm(total=len(systems), desc="local fit", unit="patch",
               disable=None if progress else True, leave=False)
    try:
        if client is not None:
            from .distributed_fit import solve_patches

            solutions = solve_patches(frames, systems, order=order, lag=lag, bounds=bounds,
                                      regularization=regularization, prior=prior, client=client,
                                      progress=lambda n: bar.update(n - bar.n))
        else:
            solutions = []
            for system in systems:
                parts = patch_normal_equations(frames, system, order, lag, bounds)
                solutions.append(solve_patch(system, parts[0], parts[1] if auto else None,
                                             order, regularization, prior))
                bar.update()
    finally:
        bar.close()
    values = np.zeros((hoods.nnz, order))
    for system, solution in zip(systems, solutions):
        for k, rows in zip(system.outputs, solution.rows):
            values[hoods.indptr[k]:hoods.indptr[k + 1]] = rows.T
    lams = np.array([sol.regularization for sol in solutions])
    priors = {sol.prior for sol in solutions}
    identity = int(sum(sol.identity.sum() for sol in solutions))
    if identity == m_out:
        method = "identity"
    elif auto:
        method = "local"
    elif regularization == 0:
        method = "least-squares"
    else:
        method = tikhonov_method(priors)
    start, stop = bounds[0], bounds[-1]
    filt = Filter(local_form.to_sparse(hoods.indptr, hoods.indices, values, m_out), order, lag,
                  regularization=float(np.median(lams)), n_train=stop - start, method=method,
                  radius=radius)
    summary = {"patches": len(groups), "identity_outputs": identity,
               "regularization": lams.tolist(), "prior": [sol.prior for sol in solutions],
               "neighbours_mean": hoods.mean_size}
    return filt, summary
