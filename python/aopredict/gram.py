"""Normal equations of the EOF least-squares problem (paper §2.2), built without the data matrix.

The data matrix D has one row per training frame t, the history
``h(t) = [w(t), w(t-1), ..., w(t-order+1)]``, and the target is the telemetry ``lag`` frames
ahead, ``P(t) = (1-f) x(t+i) + f x(t+i+1)`` with ``i = floor(lag)``, ``f = lag - i`` (§2.2,
fractional lag by linear interpolation). The filter only needs ``DᵀD`` and ``DᵀP``.

Every block of ``DᵀD`` is a lagged product ``Σ_s w(s) w(s-d)ᵀ`` over a range of ``s`` shifted by
the block's delay. We compute each lagged product once over a common core range (one BLAS
``gemm`` per delay ``d``) and correct the few frames at each end exactly. That costs
``(order + lag + 1)`` products of ``m_in × T × m_in`` instead of the ``(order·m_in)² × T`` of a
plain ``DᵀD``, and never holds ``D``: the extra memory does not grow with the number of frames.
"""
from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

#: Frames per BLAS product while accumulating the core lagged products.
BLOCK_FRAMES = 8192


def split_lag(lag: float) -> tuple[int, float]:
    """Integer frames ``i`` and fraction ``f`` of a lag in frames (``lag = i + f``)."""
    i = math.floor(lag)
    return i, float(lag - i)


def row_range(n_frames: int, order: int, lag: float) -> tuple[int, int]:
    """First and one-past-last training row ``t``: full history and a known target."""
    i, f = split_lag(lag)
    return order - 1, n_frames - i - (1 if f > 0 else 0)


def penalty_weights(diagonal: np.ndarray, order: int, n_telemetry: int,
                    input_weight: float = 1.0) -> np.ndarray:
    """Tikhonov weights from the diagonal of ``DᵀD`` (see :meth:`NormalEquations.penalty`)."""
    d = np.asarray(diagonal).reshape(order, -1)
    per_input = d.mean(axis=0)
    per_input[:n_telemetry] = d[:, :n_telemetry].mean()
    per_input[n_telemetry:] *= input_weight
    return np.tile(per_input, order)


@dataclass
class NormalEquations:
    """``DᵀD``, ``DᵀP`` and ``Σ P²`` of one training set.

    Attributes
    ----------
    gram : ndarray (order*m_in, order*m_in)
        ``DᵀD``, symmetric.
    cross : ndarray (order*m_in, m_out)
        ``DᵀP``.
    target_power : ndarray (m_out,)
        ``Σ_t P_k(t)²`` per predicted value, for residuals without the data.
    n_rows : int
        Training rows (frames with a full history and a known target).
    n_telemetry : int
        Values of each input frame that are telemetry (the first ones); the rest are other
        sensors (sensor fusion).
    outputs : ndarray (m_out,) of int, optional
        Which telemetry value each predicted value is (its input index); None: the first
        ``m_out`` in order. :meth:`select_outputs` keeps track, so that a prior toward the
        integrator (predicted value k from input k) stays right on a subset.
    """

    gram: np.ndarray
    cross: np.ndarray
    target_power: np.ndarray
    n_rows: int
    order: int
    lag: float
    n_telemetry: int
    outputs: np.ndarray | None = None

    @property
    def output_index(self) -> np.ndarray:
        """The input index of each predicted value (see ``outputs``)."""
        return np.arange(self.m_out) if self.outputs is None else self.outputs

    @property
    def m_out(self) -> int:
        return self.cross.shape[1]

    @property
    def m_in(self) -> int:
        return self.gram.shape[0] // self.order

    @property
    def mean_diagonal(self) -> float:
        """Mean diagonal of ``DᵀD``: the scale of the relative Tikhonov λ."""
        return float(np.trace(self.gram)) / self.gram.shape[0]

    def penalty(self, input_weight: float = 1.0) -> np.ndarray:
        """Tikhonov weight of each coefficient, the scale of the relative λ, shape (q,).

        Telemetry coefficients get the mean diagonal of the telemetry part of ``DᵀD``; each
        other sensor gets its own mean power (so λ does not depend on its units), times
        ``input_weight``. Without other sensors this is the mean diagonal of ``DᵀD``.
        """
        return penalty_weights(np.diagonal(self.gram), self.order, self.n_telemetry,
                               input_weight)

    def __add__(self, other: "NormalEquations") -> "NormalEquations":
        if (other.order, other.lag, other.gram.shape, other.m_out, other.n_telemetry) != (
            self.order, self.lag, self.gram.shape, self.m_out, self.n_telemetry
        ) or not np.array_equal(self.output_index, other.output_index):
            raise ValueError("cannot add normal equations of different order, lag or shape")
        return NormalEquations(
            self.gram + other.gram,
            self.cross + other.cross,
            self.target_power + other.target_power,
            self.n_rows + other.n_rows,
            self.order,
            self.lag,
            self.n_telemetry,
            self.outputs,
        )

    def select_outputs(self, outputs) -> "NormalEquations":
        """The same problem restricted to some predicted values (shares ``gram``)."""
        return NormalEquations(self.gram, self.cross[:, outputs], self.target_power[outputs],
                               self.n_rows, self.order, self.lag, self.n_telemetry,
                               self.output_index[outputs])

    def residual_power(self, matrix: np.ndarray) -> np.ndarray:
        """``Σ_t (F h(t) - P(t))²`` per predicted value, from the normal equations alone."""
        fg = matrix @ self.gram
        return (
            self.target_power
            - 2.0 * np.einsum("kq,qk->k", matrix, self.cross)
            + np.einsum("kq,kq->k", fg, matrix)
        )


def max_delay(order: int, lag: float) -> int:
    """Largest frame delay ``d`` of a lagged product the normal equations need."""
    i, f = split_lag(lag)
    return max(order - 1, i + order - 1 + (1 if f > 0 else 0), 1 if f > 0 else 0)


def core_range(order: int, lag: float, start: int, stop: int) -> tuple[int, int]:
    """The frames ``s`` in ``[c0, c1)`` over which every lagged product of rows
    ``[start, stop)`` is summed whole; the few frames either side are exact end corrections."""
    i, _ = split_lag(lag)
    c0 = start + i + 1
    return c0, max(c0, stop - order + 1)


def lagged_products(frames, d_max: int, c0: int, c1: int) -> np.ndarray:
    """``core[d] = Σ_{s∈[c0, c1)} w(s) w(s − d)ᵀ`` for d = 0 … d_max, shape (d_max + 1, m, m).

    ``frames[s]`` is w(s) for ``c0 − d_max ≤ s < c1`` (one BLAS product per delay and block of
    :data:`BLOCK_FRAMES` frames). Sums over consecutive ranges add up to the sum over their
    union (the distributed training sums one range per chunk of telemetry)."""
    m = frames.shape[1]
    core = np.zeros((d_max + 1, m, m))
    for a in range(c0, c1, BLOCK_FRAMES):
        b = min(a + BLOCK_FRAMES, c1)
        block = np.asarray(frames[a - d_max : b], dtype=np.float64)
        newest = block[d_max:]
        for d in range(d_max + 1):
            core[d] += newest.T @ block[d_max - d : d_max - d + (b - a)]
    return core


def normal_equations(
    frames: np.ndarray, m_out: int, order: int, lag: float, start: int, stop: int,
    targets: np.ndarray | None = None,
) -> NormalEquations:
    """Normal equations for training rows ``start <= t < stop``.

    Parameters
    ----------
    frames : ndarray (T, m_in), float64
        History inputs, time first: the telemetry, then any extra sensors.
    m_out : int
        Without ``targets``: the number of predicted values, the first ``m_out`` columns of
        ``frames`` (which are then all the telemetry). With ``targets``: the number of
        telemetry columns of ``frames`` (the rest are other sensors).
    order : int
        Frames in the history.
    lag : float
        Frames between the newest history frame and the target.
    start, stop : int
        Row range; it must lie inside :func:`row_range`.
    targets : ndarray (T, k), float64, optional
        A quantity outside the history to predict instead (§2.5): row t's target is
        ``targets`` ``lag`` frames after t (:func:`target_rows`).
    """
    n_frames = frames.shape[0]
    lo_ok, hi_ok = row_range(n_frames, order, lag)
    if not (lo_ok <= start < stop <= hi_ok):
        raise ValueError(f"training rows [{start}, {stop}) outside the valid [{lo_ok}, {hi_ok})")
    if targets is not None:
        return _target_equations(frames, m_out, order, lag, start, stop, targets)
    c0, c1 = core_range(order, lag, start, stop)
    core = lagged_products(frames, max_delay(order, lag), c0, c1)
    return assemble(core, frames, m_out, order, lag, start, stop)


def target_rows(values: np.ndarray, lag: float, start: int, stop: int) -> np.ndarray:
    """``P(t) = (1-f) x(t+i) + f x(t+i+1)`` for rows ``start <= t < stop`` (float64)."""
    i, f = split_lag(lag)
    p = (1.0 - f) * np.asarray(values[start + i : stop + i], np.float64)
    if f > 0:
        p = p + f * np.asarray(values[start + i + 1 : stop + i + 1], np.float64)
    return p


def _target_equations(frames, n_telemetry, order, lag, start, stop, targets):
    """Normal equations whose targets are another quantity: ``DᵀD`` from the frames' lagged
    products (as without targets), ``DᵀP`` one product per delay with the interpolated
    targets (held as rows: the size of the targets themselves)."""
    m_in = frames.shape[1]
    c0, c1 = core_range(order, lag, start, stop)
    lagged = _lagged(lagged_products(frames, order - 1, c0, c1), frames, c0, c1)
    gram = _gram(lagged, order, m_in, start, stop)
    p = target_rows(targets, lag, start, stop)
    cross = np.empty((order * m_in, p.shape[1]))
    for j in range(order):
        cross[j * m_in : (j + 1) * m_in] = np.asarray(frames[start - j : stop - j],
                                                      np.float64).T @ p
    return NormalEquations(gram, cross, np.einsum("tk,tk->k", p, p), stop - start, order,
                           float(lag), n_telemetry)


def edge_windows(order: int, lag: float, start: int, stop: int) -> list[tuple[int, int]]:
    """The frame ranges outside the core that :func:`assemble` reads for rows
    ``[start, stop)``: a few frames before ``c0`` and around ``c1``."""
    i, _ = split_lag(lag)
    d_max = max_delay(order, lag)
    c0, c1 = core_range(order, lag, start, stop)
    return [(max(0, start - order + 1 - d_max), c0), (max(0, c1 - d_max), stop + i + 2)]


def assemble(core: np.ndarray, frames, m_out: int, order: int, lag: float, start: int,
             stop: int) -> NormalEquations:
    """Normal equations of rows ``[start, stop)`` from the core lagged products
    (:func:`lagged_products` over :func:`core_range`) and the frames of
    :func:`edge_windows` (``frames[a:b]`` is read there only)."""
    i, f = split_lag(lag)
    m_in = core.shape[1]
    c0, c1 = core_range(order, lag, start, stop)
    lagged = _lagged(core, frames, c0, c1)
    q = order * m_in
    gram = _gram(lagged, order, m_in, start, stop)

    # DᵀP: block j is Σ_t w(t-j) x(t+e)ᵀ = (Σ_s x(s) w(s-e-j)ᵀ)ᵀ with s = t + e.
    cross = np.zeros((q, m_out))
    terms = [(i, 1.0 - f)] + ([(i + 1, f)] if f > 0 else [])
    for e, weight in terms:
        for j in range(order):
            blk = lagged(e + j, start + e, stop + e)[:m_out]
            cross[j * m_in : (j + 1) * m_in] += weight * blk.T

    def diag_out(d: int, a: int, b: int) -> np.ndarray:
        return np.diagonal(lagged(d, a, b)[:m_out, :m_out]).copy()

    power = (1.0 - f) ** 2 * diag_out(0, start + i, stop + i)
    if f > 0:
        power += 2.0 * f * (1.0 - f) * diag_out(1, start + i + 1, stop + i + 1)
        power += f**2 * diag_out(0, start + i + 1, stop + i + 1)
    return NormalEquations(gram, cross, power, stop - start, order, float(lag), m_out)


def _lagged(core, w, c0: int, c1: int):
    """``lagged(d, a, b) = Σ_{s in [a, b)} w(s) w(s-d)ᵀ`` through the core products over
    ``[c0, c1)`` and exact end corrections."""

    def span(d: int, a: int, b: int) -> np.ndarray:
        """Signed ``Σ_{s in [a, b)} w(s) w(s-d)ᵀ`` (negative when ``b < a``)."""
        if a < b:
            return np.asarray(w[a:b], np.float64).T @ np.asarray(w[a - d : b - d], np.float64)
        if b < a:
            return -(np.asarray(w[b:a], np.float64).T @ np.asarray(w[b - d : a - d], np.float64))
        return 0.0

    def lagged(d: int, a: int, b: int) -> np.ndarray:
        return core[d] + span(d, a, c0) + span(d, c1, b)

    return lagged


def _gram(lagged, order: int, m_in: int, start: int, stop: int) -> np.ndarray:
    """``DᵀD`` of rows ``[start, stop)``: block (j, k) is ``Σ_t w(t-j) w(t-k)ᵀ``."""
    q = order * m_in
    gram = np.empty((q, q))
    for j in range(order):
        for k in range(j, order):
            blk = lagged(k - j, start - j, stop - j)
            gram[j * m_in : (j + 1) * m_in, k * m_in : (k + 1) * m_in] = blk
            if k != j:
                gram[k * m_in : (k + 1) * m_in, j * m_in : (j + 1) * m_in] = blk.T
    return gram


class EdgeFrames:
    """Frames known only in some windows: ``self[a:b]`` for a range inside one of them.

    What :func:`assemble` needs besides the core products, when the telemetry itself stays
    on the workers (:mod:`aopredict.distributed_fit`)."""

    def __init__(self, windows):
        #: [(first frame, array of the window's frames)]
        self.windows = [(int(lo), np.asarray(x)) for lo, x in windows]

    def __getitem__(self, key):
        if not isinstance(key, slice) or key.step not in (None, 1):
            raise TypeError("EdgeFrames takes a slice of frames")
        a, b = key.start, key.stop
        for lo, x in self.windows:
            if lo <= a and b <= lo + len(x):
                return x[a - lo : b - lo]
        raise IndexError(f"frames [{a}, {b}) are outside the edge windows")


def data_matrix(
    frames: np.ndarray, m_out: int, order: int, lag: float, start: int, stop: int,
    targets: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Explicit ``D`` (rows h(t)) and targets ``P`` for rows ``start <= t < stop``: the first
    ``m_out`` columns of ``frames``, or ``targets`` when given (:func:`normal_equations`).

    This is the paper's data matrix (transposed: one row per frame). It is large; the
    ``"svd"`` reference solver and the tests use it, :func:`normal_equations` does not.
    """
    m_in = frames.shape[1]
    n = stop - start
    d = np.empty((n, order * m_in))
    for j in range(order):
        d[:, j * m_in : (j + 1) * m_in] = frames[start - j : stop - j]
    values = frames[:, :m_out] if targets is None else targets
    return d, target_rows(values, lag, start, stop)
