"""Filter solutions of the normal equations: Tikhonov (Cholesky) and truncated SVD (§2.3–2.4)."""
from __future__ import annotations

import numpy as np
import scipy.linalg

from .gram import NormalEquations


def tikhonov(neq: NormalEquations, regularization: float, input_weight: float = 1.0) -> np.ndarray:
    """Filter matrix ``F = Pᵀ D (DᵀD + λ·diag(w))⁻¹`` through a Cholesky factorisation.

    ``regularization`` is λ relative to the mean diagonal of ``DᵀD`` (:meth:`penalty` gives
    ``w``: other sensors are weighted by their own power times ``input_weight``). With λ = 0
    and a singular ``DᵀD`` this falls back to the minimum-norm (pseudo-inverse) solution.
    """
    q = neq.gram.shape[0]
    a = neq.gram.copy()
    a.flat[:: q + 1] += regularization * neq.penalty(input_weight)
    try:
        factor = scipy.linalg.cho_factor(a, overwrite_a=True, check_finite=False)
        return scipy.linalg.cho_solve(factor, neq.cross, check_finite=False).T
    except np.linalg.LinAlgError:
        if regularization > 0:
            raise
        return truncated(neq, None, 0.0)


def truncated(neq: NormalEquations, rank: int | None, regularization: float) -> np.ndarray:
    """Filter from the eigen-decomposition of ``DᵀD`` (the SVD of D: eigenvalues are σ²).

    Keeps the ``rank`` largest singular values (all when None), each damped by the relative
    Tikhonov λ. Eigenvalues below the float64 resolution are dropped as a pseudo-inverse does.
    """
    eigval, eigvec = scipy.linalg.eigh(neq.gram, check_finite=False)
    order = np.argsort(eigval)[::-1]
    eigval, eigvec = eigval[order], eigvec[:, order]
    floor = eigval[0] * eigval.size * np.finfo(float).eps
    keep = eigval > floor
    if rank is not None:
        keep[rank:] = False
    inv = np.zeros_like(eigval)
    inv[keep] = 1.0 / (eigval[keep] + regularization * neq.mean_diagonal)
    return ((eigvec * inv) @ (eigvec.T @ neq.cross)).T


def solve(neq: NormalEquations, regularization: float, rank: int | None,
          input_weight: float = 1.0) -> np.ndarray:
    """Filter matrix for one λ and rank: Cholesky when untruncated, eigen-decomposition else.

    With a rank, λ is a scalar relative to the mean diagonal (``input_weight`` unused).
    """
    if rank is None:
        return tikhonov(neq, regularization, input_weight)
    return truncated(neq, rank, regularization)
