"""Which inputs a local filter's output sees, and how outputs are grouped for training (§5.2).

The paper's §5.2 shows that a frozen-flow kernel is local: each element's prediction depends on
the elements around it. A local filter predicts output k from the inputs within a distance R of
it, at every delay. Positions are in pitch units (one element or actuator spacing).

Training groups the outputs into **patches**, square tiles of :data:`PATCH_SIZE` pitches. A
patch's **halo** is the union of its outputs' neighbourhoods: the lagged products of the halo's
inputs hold every local system of the patch, so one pass over the telemetry per patch builds
them all.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

#: Side of a training patch, in pitches. The halo's lagged products cost |halo|² per frame for
#: PATCH_SIZE² outputs: with R = 2, tiles of 4 pitches cost least per output (of 2, 4 and 8).
PATCH_SIZE = 4.0
#: The default neighbourhood radius R, in pitches (docs/local.md).
DEFAULT_RADIUS = 2.0


@dataclass(frozen=True)
class Neighbourhoods:
    """The inputs each output sees: output k's are ``indices[indptr[k]:indptr[k + 1]]``,
    increasing (a compressed-sparse-row pattern).

    Attributes
    ----------
    indptr : ndarray (m_out + 1,) int64
    indices : ndarray (nnz,) int64
    radius : float
        R in pitches.
    """

    indptr: np.ndarray
    indices: np.ndarray
    radius: float

    @property
    def m_out(self) -> int:
        return len(self.indptr) - 1

    @property
    def nnz(self) -> int:
        return len(self.indices)

    def of(self, k: int) -> np.ndarray:
        """The inputs output k sees."""
        return self.indices[self.indptr[k]:self.indptr[k + 1]]

    @property
    def mean_size(self) -> float:
        """Mean number of inputs per output."""
        return self.nnz / self.m_out


def positions_array(positions, m: int) -> np.ndarray:
    """Validated ``(m, 2)`` float64 positions in pitch units; ValueError otherwise."""
    try:
        xy = np.array(positions, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("positions must be a numeric (m, 2) array") from None
    if xy.shape != (m, 2):
        raise ValueError(f"positions must have shape ({m}, 2), one (x, y) per output in "
                         f"pitch units, got {xy.shape}")
    if not np.isfinite(xy).all():
        raise ValueError("positions hold NaN or Inf")
    return xy


def radius_value(radius) -> float:
    """A validated neighbourhood radius (finite, ≥ 0, pitches)."""
    if isinstance(radius, bool) or not isinstance(radius, (int, float, np.floating, np.integer)) \
            or not np.isfinite(radius) or radius < 0:
        raise ValueError(f"neighbourhood must be a finite radius ≥ 0 in pitches, got {radius!r}")
    return float(radius)


def neighbourhoods(positions: np.ndarray, radius: float) -> Neighbourhoods:
    """Inputs within ``radius`` (pitches, inclusive, with a 1e-9 tolerance) of each output.

    Every output sees itself (distance 0)."""
    xy = np.asarray(positions, dtype=np.float64)
    tree = cKDTree(xy)
    lists = tree.query_ball_point(xy, radius * (1 + 1e-9) + 1e-12)
    sizes = np.fromiter((len(n) for n in lists), dtype=np.int64, count=len(lists))
    indptr = np.concatenate([[0], np.cumsum(sizes)])
    indices = np.concatenate([np.sort(np.asarray(n, dtype=np.int64)) for n in lists])
    return Neighbourhoods(indptr, indices, float(radius))


def patches(positions: np.ndarray, size: float = PATCH_SIZE) -> list[np.ndarray]:
    """Outputs grouped by square tiles of ``size`` pitches, each group increasing, tiles in
    row-major order of their (y, x)."""
    xy = np.asarray(positions, dtype=np.float64)
    tile = np.floor((xy - xy.min(axis=0)) / size).astype(np.int64)
    key = tile[:, 1] * (tile[:, 0].max() + 1) + tile[:, 0]
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    return [np.sort(group) for group in np.split(order, bounds)]


def halo(hoods: Neighbourhoods, outputs: np.ndarray) -> np.ndarray:
    """The patch's outputs first (in their order), then the other inputs their neighbourhoods
    hold, increasing: the columns of the patch's lagged products."""
    seen = np.unique(np.concatenate([hoods.of(k) for k in outputs]))
    rest = np.setdiff1d(seen, outputs, assume_unique=True)
    return np.concatenate([np.asarray(outputs, dtype=np.int64), rest])
