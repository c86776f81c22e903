"""A frozen-flow model identified from telemetry: the physical predictor of §7.2 (issue 12).

Under frozen flow the wavefront translates: ``w(t + τ, x) = w(t, x − v·τ)``. The space-time
cross-correlation of the pupil maps, ``C_τ(s) = Σ_t Σ_x w(t + τ, x + s) w(t, x)``, normalised
by the overlap of the pupil with itself shifted by ``s``, then peaks at ``s = v·τ``
(:func:`identify_flow`). The model's predictor of ``lag`` frames ahead is that shift applied to
the newest frame, ``ŵ(t + lag) = S(v·lag) w(t)`` (:func:`shift_matrix`, :func:`physical_filter`):
a filter with no trained coefficient, which hybrid training can shrink toward instead of toward
zero or the integrator.

Positions are element coordinates in pitch units on a square grid (as
``Pupil.grid_index``); maps are formed on that grid.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .filter import Filter
from .neighbourhood import positions_array

#: Largest displacement searched, in pitches, at the chosen time lag.
MAX_SHIFT = 4.0
#: Shifts are searched where the pupil overlaps its shifted self by this fraction at least.
MIN_OVERLAP = 0.25
#: The time lag is doubled from 1 frame until the correlation peak moves at least this far
#: (pitches), so that sub-pitch speeds are measured over enough frames.
MIN_SHIFT = 1.5


@dataclass(frozen=True)
class FlowEstimate:
    """The dominant layer's velocity.

    Attributes
    ----------
    velocity : ndarray (2,)
        (vx, vy) in pitches per frame, in the positions' axes.
    lag_frames : int
        Time lag τ of the correlation the velocity was read from.
    peak : float
        Normalised correlation at the peak (1: the maps at t + τ are the maps at t shifted;
        lower: noise, boiling or several layers).
    """

    velocity: np.ndarray
    lag_frames: int
    peak: float

    def speed(self, pitch_m: float = 1.0, rate_hz: float = 1.0) -> float:
        """Speed in pitch_m·rate_hz units (m/s with the pitch in m and the rate in Hz)."""
        return float(np.hypot(*self.velocity)) * pitch_m * rate_hz


def _grid(positions: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """(row, column) of each element on its integer grid, and the grid shape; ValueError
    when the positions are not on a unit grid."""
    origin = positions.min(axis=0)
    cells = np.round(positions - origin).astype(np.int64)
    if np.max(np.abs(positions - origin - cells)) > 1e-6:
        raise ValueError("positions must lie on a square grid of unit pitch")
    if len(np.unique(cells[:, 1] * (cells[:, 0].max() + 1) + cells[:, 0])) != len(cells):
        raise ValueError("two elements share a grid position")
    return cells[:, ::-1], (int(cells[:, 1].max()) + 1, int(cells[:, 0].max()) + 1)


def _spectra(channels, shape):
    """For channels of (maps (T, ny, nx), mask): each one's map spectra on a grid twice the
    size (no wrap-around), complex64; the masks' overlap with themselves at every shift,
    summed; the mean power per element at zero shift; and the grid size."""
    size = tuple(2 * n for n in shape)
    spectra, overlap = [], np.zeros(size)
    power = count = 0.0
    for maps, mask in channels:
        fm = np.fft.rfft2(mask.astype(float), size)
        overlap += np.fft.irfft2(fm * np.conj(fm), size)
        spectra.append(np.fft.rfft2(maps, size).astype(np.complex64))
        power += float(np.sum(maps**2))
        count += float(mask.sum()) * len(maps)
    return spectra, overlap, power / count if count else 0.0, size


def _correlation(spectra, size, tau: int) -> np.ndarray:
    """Σ over channels of ``a(x + s) b(x)`` per frame pair, a the maps at t + τ and b at t,
    for every shift s (shift 0 at index 0)."""
    cross = np.zeros(size)
    for spectrum in spectra:
        pairs = np.einsum("tyx,tyx->yx", spectrum[tau:], np.conj(spectrum[:-tau]),
                          dtype=np.complex128)
        cross += np.fft.irfft2(pairs, size)
    return cross / (len(spectra[0]) - tau)


def _interpolate(values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Band-limited (DFT) interpolation of a periodic real-space array at signed (dy, dx)
    sample offsets from index 0, shape (P, 2)."""
    spectrum = np.fft.fft2(values)
    ey = np.exp(2j * np.pi * np.outer(points[:, 0], np.fft.fftfreq(values.shape[0])))
    ex = np.exp(2j * np.pi * np.outer(points[:, 1], np.fft.fftfreq(values.shape[1])))
    return np.real(np.einsum("py,yx,px->p", ey, spectrum, ex)) / values.size


def _peak(cross: np.ndarray, overlap: np.ndarray, min_overlap: float, max_shift: float):
    """(dy, dx) of the largest normalised correlation ``cross / overlap`` (both unshifted:
    shift 0 at index 0) within max_shift and with enough overlap, to 1/20 pitch (DFT
    interpolation around the best whole shift), its value, and whether the best whole shift
    lies at the edge of the searched region (it may be clipped there)."""
    ny, nx = cross.shape
    dy = np.fft.fftfreq(ny) * ny
    dx = np.fft.fftfreq(nx) * nx
    yy, xx = np.meshgrid(dy, dx, indexing="ij")
    allowed = (np.hypot(yy, xx) <= max_shift) & (overlap >= min_overlap)
    corr = np.where(allowed, cross / np.maximum(overlap, 1.0), -np.inf)
    at = np.unravel_index(int(np.argmax(corr)), corr.shape)
    iy, ix = at
    # The peak is a peak only if its four neighbours may be searched: one at the edge of the
    # allowed region (max_shift, or too little overlap on a small pupil) may be clipped there.
    clipped = not all(allowed[(iy + a) % ny, (ix + b) % nx]
                      for a, b in ((-1, 0), (1, 0), (0, -1), (0, 1)))
    centre = np.array([yy[at], xx[at]])
    offsets = np.arange(-1.0, 1.0 + 1e-9, 0.05)
    points = centre + np.array([(a, b) for a in offsets for b in offsets])
    values = _interpolate(cross, points) / np.maximum(_interpolate(overlap, points), 1.0)
    best = int(np.argmax(values))
    return points[best], float(values[best]), clipped


def identify_flow(frames, positions, *, max_shift: float = MAX_SHIFT,
                  min_shift: float = MIN_SHIFT, max_frames: int = 10000) -> FlowEstimate:
    """Velocity of the dominant frozen-flow layer from POL telemetry.

    Parameters
    ----------
    frames : array (T, m)
        POL telemetry on the elements, time first.
    positions : array (m, 2)
        Element (x, y) in pitch units, on a unit grid.
    max_shift, min_shift : float
        Pitches: the peak is searched within ``max_shift`` (and where the pupil overlaps its
        shifted self by :data:`MIN_OVERLAP` at least); the time lag τ doubles (1, 2, 4, …)
        until the peak lies at least ``min_shift`` away, or would come within a pitch of the
        search's edge (then the last τ is kept).
    max_frames : int
        At most this many frames are used (the most recent).

    Returns
    -------
    FlowEstimate

    Notes
    -----
    The correlation is that of the differences between neighbouring elements (along x and
    along y), not of the values: the lowest orders dominate Kolmogorov turbulence and would
    make the peak broad, and removing them frame by frame (a fitted piston or tilt) adds a
    part that does not move, which pulls the peak toward zero shift (measured: speeds 13%
    low).
    """
    if int(max_frames) != max_frames or max_frames < 4:
        raise ValueError(f"max_frames must be an integer ≥ 4, got {max_frames!r}")
    if not (np.isfinite(max_shift) and np.isfinite(min_shift) and 0 < min_shift < max_shift - 1):
        raise ValueError(f"need 0 < min_shift < max_shift - 1, got {min_shift}, {max_shift}")
    raw = np.asarray(frames)
    if raw.ndim != 2 or len(raw) < 4:
        raise ValueError(f"frames must be a (T ≥ 4, m) array, got shape {raw.shape}")
    xy = positions_array(positions, raw.shape[1])
    w = np.asarray(raw[-int(max_frames):], dtype=np.float64)
    if not np.isfinite(w).all():
        raise ValueError("frames hold NaN or Inf: they must be finite")
    # What does not move (a static aberration, a calibration offset) correlates at zero shift
    # for every τ and would hold the estimate at zero: the temporal mean is removed first.
    w = w - w.mean(axis=0)
    cells, shape = _grid(xy)
    maps = np.zeros((len(w),) + shape)
    maps[:, cells[:, 0], cells[:, 1]] = w
    mask = np.zeros(shape, dtype=bool)
    mask[cells[:, 0], cells[:, 1]] = True
    # Differences between neighbours along x and along y, where both are in the pupil: they
    # move with the screen (a fitted piston or tilt would not) and weigh the small scales.
    diffs = []
    for axis in (2, 1):
        both = np.logical_and(np.take(mask, range(1, shape[axis - 1]), axis=axis - 1),
                              np.take(mask, range(0, shape[axis - 1] - 1), axis=axis - 1))
        d = np.diff(maps, axis=axis) * both
        pad = [(0, 0)] * 3
        pad[axis] = (0, 1)
        diffs.append((np.pad(d, pad), np.pad(both, pad[1:])))
    min_overlap = MIN_OVERLAP * sum(m.sum() for _, m in diffs)
    spectra, overlap, zero_lag, size = _spectra(diffs, shape)
    found = None
    tau = 1
    while tau < len(w) // 2:
        cross = _correlation(spectra, size, tau)
        shift, value, clipped = _peak(cross, overlap, min_overlap, max_shift)
        if clipped or np.hypot(*shift) > max_shift - 1:
            break  # the peak leaves the search: keep the last τ (none at τ = 1: refused)
        found = (shift, value / zero_lag if zero_lag > 0 else 0.0, tau)
        if np.hypot(*shift) >= min_shift:
            break
        tau *= 2
    if found is None:
        raise ValueError("no flow identified: the correlation peak at one frame already "
                         "leaves the search (faster than max_shift − 1 pitches per frame, or "
                         "too few frames)")
    (dy, dx), peak, tau = found
    return FlowEstimate(np.array([dx, dy]) / tau, int(tau), float(peak))


def shift_matrix(positions, displacement) -> np.ndarray:
    """``S`` (m, m) with ``(S w)(x) = w(x − d)``, bilinear on the element grid (positions on
    a unit grid, any origin).

    Where ``x − d`` falls partly outside the pupil, the weights of the elements it does reach
    are renormalised; where it reaches none, the element keeps its own value (the
    integrator)."""
    xy = positions_array(positions, len(np.asarray(positions)))
    d = np.asarray(displacement, dtype=np.float64).reshape(2)
    if not np.isfinite(d).all():
        raise ValueError(f"displacement must be finite, got {displacement!r}")
    cells, _ = _grid(xy)  # (row, column) = (y, x) from the lowest corner
    where = {(int(c), int(r)): i for i, (r, c) in enumerate(cells)}  # keyed (x, y)
    s = np.zeros((len(xy), len(xy)))
    for k, (r, c) in enumerate(cells):
        src = np.array([c, r], dtype=np.float64) - d
        x0, y0 = math.floor(src[0]), math.floor(src[1])
        fx, fy = src[0] - x0, src[1] - y0
        total = 0.0
        for ax, wx in ((x0, 1 - fx), (x0 + 1, fx)):
            for ay, wy in ((y0, 1 - fy), (y0 + 1, fy)):
                j = where.get((ax, ay))
                if j is not None and wx * wy > 0:
                    s[k, j] += wx * wy
                    total += wx * wy
        if total > 0:
            s[k] /= total
        else:
            s[k, k] = 1.0
    return s


def physical_filter(positions, velocity, order: int, lag: float, **attrs) -> Filter:
    """The frozen-flow predictor as a Filter: ``[S(v·lag), 0, …, 0]`` (the newest frame
    shifted by the flow over ``lag`` frames)."""
    s = shift_matrix(positions, np.asarray(velocity, dtype=np.float64) * float(lag))
    m = len(s)
    matrix = np.zeros((m, int(order) * m))
    matrix[:, :m] = s
    return Filter(matrix, order, lag, **attrs)
