"""The block form of a local filter (§5.2), in memory and in its FITS file.

A local filter predicts output k from its neighbourhood N(k), the same inputs at every delay.
Its matrix F ``(m_out, order·m_in)`` is sparse with that structure, held as

- ``indptr`` (m_out + 1,) and ``indices`` (nnz,): N(k) = ``indices[indptr[k]:indptr[k+1]]``,
  increasing (a compressed-sparse-row pattern over inputs);
- ``values`` (nnz, order): ``values[p, d]`` multiplies input ``indices[p]`` at delay d, so
  ``F[k, d·m_in + indices[p]] = values[p, d]`` for p in output k's range, and every other
  coefficient is zero.

In a filter file the data are one float64 image of shape (nnz, 2 + order): per row the output
k, the input j, then the coefficients at delays 0 … order − 1, rows sorted by (k, j) with no
pair twice (indices are integers below 2^53, exact in float64).
"""
from __future__ import annotations

import numpy as np
import scipy.sparse

from .errors import FilterError

#: Most inputs per frame a local filter takes (the real-time history holds 2·order of each).
MAX_INPUTS = 1 << 22


def from_sparse(matrix, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """``(indptr, indices, values, m_in)`` of a scipy.sparse ``(m_out, order·m_in)`` matrix.

    Each row's neighbourhood is the set of inputs it holds at any delay; the block form
    stores the other delays of those inputs as zeros."""
    if len(matrix.shape) != 2:
        raise FilterError(f"filter matrix must be 2-D, got shape {matrix.shape}")
    m_out, n_cols = matrix.shape
    if n_cols % order:
        raise FilterError(f"filter matrix has {n_cols} columns, not a multiple of order {order}")
    m_in = n_cols // order
    coo = scipy.sparse.coo_array(matrix)
    rows, cols, data = coo.row.astype(np.int64), coo.col.astype(np.int64), coo.data
    if np.iscomplexobj(data):
        raise FilterError("filter matrix must be a real numeric array")
    delay, inputs = np.divmod(cols, m_in)
    pair = rows * m_in + inputs
    unique, where = np.unique(pair, return_inverse=True)
    values = np.zeros((len(unique), order))
    np.add.at(values, (where, delay), data.astype(np.float64))
    out_rows = unique // m_in
    indptr = np.searchsorted(out_rows, np.arange(m_out + 1)).astype(np.int64)
    return indptr, (unique % m_in).astype(np.int64), values, m_in


def check(indptr, indices, values, m_out: int, m_in: int, order: int):
    """Validated copies (int64, int64, float64) of a block form; FilterError naming the
    fault."""
    indptr = np.array(indptr, dtype=np.int64)
    indices = np.array(indices, dtype=np.int64)
    values = np.array(values, dtype=np.float64)
    if indptr.shape != (m_out + 1,) or indptr[0] != 0 or np.any(np.diff(indptr) < 0):
        raise FilterError(f"local filter: indptr must be ({m_out + 1},), from 0, non-decreasing")
    nnz = int(indptr[-1])
    if np.any(np.diff(indptr) < 1):
        raise FilterError("local filter: every output needs at least one input")
    if nnz * order >= 2**31 or m_in > MAX_INPUTS:
        raise FilterError(f"local filter: {nnz} neighbours × order {order} and m_in {m_in} must "
                          f"stay below 2^31 coefficients and {MAX_INPUTS} inputs")
    if indices.shape != (nnz,) or values.shape != (nnz, order):
        raise FilterError(f"local filter: {nnz} neighbours need indices ({nnz},) and values "
                          f"({nnz}, {order}), got {indices.shape} and {values.shape}")
    if nnz and (indices.min() < 0 or indices.max() >= m_in):
        raise FilterError(f"local filter: an input index is outside [0, {m_in})")
    rows = np.repeat(np.arange(m_out), np.diff(indptr))
    key = rows * m_in + indices
    if nnz > 1 and np.any(np.diff(key) <= 0):
        raise FilterError("local filter: each output's inputs must be increasing, none twice")
    if not np.isfinite(values).all():
        raise FilterError("local filter: coefficients hold NaN or Inf")
    for a in (indptr, indices, values):
        a.flags.writeable = False
    return indptr, indices, values


def to_sparse(indptr, indices, values, m_in: int, delay: int | None = None):
    """F as a scipy.sparse CSR array ``(m_out, order·m_in)``, or its delay-``delay`` block
    ``(m_out, m_in)``."""
    m_out = len(indptr) - 1
    order = values.shape[1]
    if delay is not None:
        return scipy.sparse.csr_array((values[:, delay], indices, indptr), shape=(m_out, m_in))
    sizes = np.diff(indptr)
    rows = np.repeat(np.arange(m_out), sizes)
    cols = (np.arange(order)[None, :] * m_in + indices[:, None]).ravel()
    data = values.ravel()
    return scipy.sparse.csr_array((data, (np.repeat(rows, order), cols)),
                                  shape=(m_out, order * m_in))


def to_file_rows(indptr, indices, values) -> np.ndarray:
    """The (nnz, 2 + order) float64 image of a filter file."""
    rows = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
    return np.column_stack([rows.astype(np.float64), indices.astype(np.float64), values])


def from_file_rows(data: np.ndarray, m_out: int, m_in: int, order: int):
    """``(indptr, indices, values)`` from a filter file's image; FilterError if malformed."""
    if data.ndim != 2 or data.shape[1] != 2 + order:
        raise FilterError(f"local filter: expected data of shape (nnz, {2 + order}), found "
                          f"{data.shape}")
    ids = data[:, :2]
    if not np.isfinite(ids).all() or np.any(ids != np.round(ids)) or np.any(ids < 0) \
            or np.any(ids[:, 0] >= m_out) or np.any(ids[:, 1] >= m_in):
        raise FilterError(f"local filter: output and input columns must be integers in "
                          f"[0, {m_out}) and [0, {m_in})")
    if m_out > len(data) or m_in > MAX_INPUTS:  # before allocating anything of their size
        raise FilterError(f"local filter: AOPMOUT = {m_out} outputs need at least as many rows "
                          f"(found {len(data)}), and AOPMIN at most {MAX_INPUTS}")
    rows = ids[:, 0].astype(np.int64)
    if np.any(np.diff(rows) < 0):
        raise FilterError("local filter: rows must be sorted by output")
    indptr = np.searchsorted(rows, np.arange(m_out + 1)).astype(np.int64)
    return check(indptr, ids[:, 1].astype(np.int64), data[:, 2:], m_out, m_in, order)
