"""Filter solutions of the normal equations: Tikhonov (Cholesky) and truncated SVD (§2.3–2.4)."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from .gram import NormalEquations


#: What a Tikhonov penalty pulls the filter toward: zero (the paper's §2.4), or the
#: integrator ``[I, 0, …, 0]`` (predict the newest measurement), which the data must then
#: beat coefficient by coefficient (Filter.identity).
PRIORS = ("zero", "integrator")


def tikhonov(neq: NormalEquations, regularization: float, input_weight: float = 1.0,
             prior: str = "zero", prior_matrices=None) -> np.ndarray:
    """Filter matrix minimising ``‖P − D Fᵀ‖² + λ ‖(F − F₀) diag(w)^½‖²``, by Cholesky.

    That is ``Fᵀ = (DᵀD + λ·diag(w))⁻¹ (DᵀP + λ·diag(w) F₀ᵀ)``, with ``F₀ = 0`` for
    ``prior="zero"`` and the integrator ``[I, 0, …, 0]`` for ``prior="integrator"``.
    ``regularization`` is λ relative to the mean diagonal of ``DᵀD`` (:meth:`penalty` gives
    ``w``: other sensors are weighted by their own power times ``input_weight``). As λ grows
    the filter tends to ``F₀``: to predicting nothing, or to the integrator. With λ = 0 and
    a singular ``DᵀD`` this falls back to the minimum-norm (pseudo-inverse) solution.

    ``prior_matrices`` names other priors: ``{name: F₀}``, each F₀ a full filter matrix
    ``(m_out of the problem before any select_outputs, q)``, for example the frozen-flow
    predictor of :mod:`aopredict.flow_model` (§7.2's hybrid of EOF and a physical model).
    """
    return tikhonov_priors(neq, regularization, input_weight, (prior,),
                           prior_matrices)[prior]


def tikhonov_priors(neq: NormalEquations, regularization: float, input_weight: float = 1.0,
                    priors=PRIORS, prior_matrices=None) -> dict[str, np.ndarray]:
    """:func:`tikhonov` for several priors from one Cholesky factorisation: the priors change
    only the right-hand side. Returns ``{prior: matrix}``."""
    priors = tuple(priors)
    named = {} if prior_matrices is None else dict(prior_matrices)
    if any(name in PRIORS for name in named):
        raise ValueError(f"a prior matrix may not be named {PRIORS}: those are built in")
    for prior in priors:
        if prior not in PRIORS and prior not in named:
            raise ValueError(f"prior must be one of {PRIORS + tuple(named)}, got {prior!r}")
        if prior in named:
            f0 = np.asarray(named[prior], dtype=np.float64)
            if f0.ndim != 2 or f0.shape[1] != neq.gram.shape[0] \
                    or f0.shape[0] <= int(np.max(neq.output_index, initial=-1)):
                raise ValueError(f"prior {prior!r}: expected a matrix (m_out, "
                                 f"{neq.gram.shape[0]}), got shape {f0.shape}")
            if not np.isfinite(f0).all():
                raise ValueError(f"prior {prior!r} holds NaN or Inf")
            named[prior] = f0
    q, m = neq.gram.shape[0], neq.m_out
    a = neq.gram.copy()
    weights = regularization * neq.penalty(input_weight)
    a.flat[:: q + 1] += weights
    rhs = np.empty((q, m * len(priors)))
    for i, prior in enumerate(priors):
        block = rhs[:, i * m:(i + 1) * m]
        block[:] = neq.cross
        if prior == "integrator":
            k = neq.output_index  # F₀ᵀ[k(j), j] = 1: predicted value j from its input at delay 0
            block[k, np.arange(m)] += weights[k]
        elif prior in named:  # the rows of F₀ of the values predicted here
            block += weights[:, None] * named[prior][neq.output_index].T
    try:
        factor = scipy.linalg.cho_factor(a, overwrite_a=True, check_finite=False)
        sol = scipy.linalg.cho_solve(factor, rhs, check_finite=False)
        return {prior: sol[:, i * m:(i + 1) * m].T.copy() for i, prior in enumerate(priors)}
    except np.linalg.LinAlgError:
        if regularization > 0:
            raise
        fallback = truncated(neq, None, 0.0)  # λ = 0: no penalty, no prior
        return {prior: fallback for prior in priors}


def truncated(neq: NormalEquations, rank: int | None, regularization: float,
              input_weight: float = 1.0) -> np.ndarray:
    """Filter from the eigen-decomposition of the scaled ``DᵀD`` (the SVD of D: eigenvalues
    are σ²).

    Keeps the ``rank`` largest singular values (all when None), each damped by the relative
    Tikhonov λ. Columns are first scaled by the square root of their penalty weight
    (:meth:`NormalEquations.penalty`, relative to the telemetry's), so that other sensors
    count in units of their own power times ``input_weight``: a large weight shrinks a
    sensor's columns below the kept singular values. Without other sensors no column is
    scaled. Eigenvalues below the float64 resolution are dropped as a pseudo-inverse does.
    """
    return truncated_path(neq, [rank], regularization, input_weight)[rank]


def truncated_path(neq: NormalEquations, ranks, regularization: float = 0.0,
                   input_weight: float = 1.0) -> dict:
    """:func:`truncated` for several ranks from one eigen-decomposition: ``{rank: matrix}``
    (a rank above the number of usable singular values keeps them all)."""
    weights = neq.penalty(input_weight)
    if not weights[0] > 0:
        raise np.linalg.LinAlgError("the telemetry has no power: nothing to decompose")
    # The telemetry's columns are not scaled; a sensor without power (all zeros) neither.
    scale = np.sqrt(np.where(weights > 0, weights, weights[0]) / weights[0])
    gram = neq.gram / np.outer(scale, scale)
    eigval, eigvec = scipy.linalg.eigh(gram, check_finite=False)
    order = np.argsort(eigval)[::-1]
    eigval, eigvec = eigval[order], eigvec[:, order]
    floor = eigval[0] * eigval.size * np.finfo(float).eps
    usable = int(np.sum(eigval > floor))
    inv = np.zeros_like(eigval)
    inv[:usable] = 1.0 / (eigval[:usable] + regularization * weights[0])
    projected = eigvec.T @ (neq.cross / scale[:, None])  # (q, m): DᵀP in the eigenbasis
    out = {}
    for rank in ranks:
        k = usable if rank is None else min(int(rank), usable)
        out[rank] = (eigvec[:, :k] @ (inv[:k, None] * projected[:k])).T / scale
    return out


def solve(neq: NormalEquations, regularization: float, rank: int | None,
          input_weight: float = 1.0, prior: str = "zero", prior_matrices=None) -> np.ndarray:
    """Filter matrix for one λ and rank: Cholesky when untruncated, eigen-decomposition else.

    With a rank, other sensors' columns are scaled by their penalty weight (:func:`truncated`)
    and the prior must be zero (truncation shrinks toward zero by construction).
    """
    if rank is None:
        return tikhonov(neq, regularization, input_weight, prior, prior_matrices)
    if prior != "zero":
        raise ValueError(f"a truncated SVD (rank) shrinks toward zero: prior must be 'zero', "
                         f"got {prior!r}")
    return truncated(neq, rank, regularization, input_weight)
