"""Automatic choice of the Tikhonov strength λ on held-out recent telemetry (§1.2, §2.4).

The held-out residual against λ is smooth and, in practice, has one minimum between "fits the
noise" (small λ) and "predicts nothing" (large λ). We walk it downhill in steps of two decades,
halve the step once on both sides of the best point, and finish with one parabolic step in
log λ (about seven evaluations). The walk is data-driven: no prior on the noise level.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

#: Search domain in log10 of the relative λ.
LOG_LAMBDA_RANGE = (-12.0, 2.0)
#: Where the walk starts (log10 λ) and its first step (decades).
LOG_LAMBDA_START = -4.0
COARSE_STEP = 2.0
#: The smallest parabolic move (decades) worth an evaluation.
MIN_MOVE = 0.15


def search_lambda(residual: Callable[[float], float]) -> tuple[float, dict[float, float]]:
    """λ minimising ``residual(λ)``; returns it and every evaluated ``{log10 λ: residual}``.

    ``residual`` may raise ``numpy.linalg.LinAlgError`` (a failed factorisation); such a λ
    counts as infinitely bad.
    """
    lo, hi = LOG_LAMBDA_RANGE
    seen: dict[float, float] = {}

    def at(x: float) -> float:
        x = round(min(max(x, lo), hi), 6)
        if x not in seen:
            try:
                value = float(residual(10.0**x))
            except np.linalg.LinAlgError:
                value = np.inf
            seen[x] = value if np.isfinite(value) else np.inf
        return seen[x]

    def best() -> float:
        return min(seen, key=seen.get)

    # Coarse walk downhill in steps of COARSE_STEP decades, then parabolic refinement.
    x0 = LOG_LAMBDA_START
    step = COARSE_STEP if at(x0 + COARSE_STEP) < at(x0) else -COARSE_STEP
    x = best()
    while lo < x < hi and at(x + step) < at(x):
        x = best()
    # Halve the step once on both sides of the best point, then one parabolic step.
    half = COARSE_STEP / 2
    xb = best()
    for x in (xb - half, xb + half):
        at(x)
    xb = best()
    vertex = _parabola_vertex(seen, xb)
    if vertex is not None:
        vertex = min(max(vertex, xb - half / 2), xb + half / 2)
        if min(abs(vertex - k) for k in seen) >= MIN_MOVE:
            at(vertex)
    xb = best()
    if not np.isfinite(seen[xb]):
        raise np.linalg.LinAlgError("no λ in the search range gave a finite held-out residual")
    return 10.0**xb, seen


def _parabola_vertex(seen: dict[float, float], xb: float) -> float | None:
    """Vertex of the parabola through the best point and its nearest finite neighbours."""
    left = [k for k in seen if k < xb and np.isfinite(seen[k])]
    right = [k for k in seen if k > xb and np.isfinite(seen[k])]
    if not left or not right:
        return None
    xl, xr = max(left), min(right)
    yl, y0, yr = seen[xl], seen[xb], seen[xr]
    if min(yl, y0, yr) > 0:  # residuals span decades: fit the parabola to their logarithm
        yl, y0, yr = np.log([yl, y0, yr])
    # Divided differences; the vertex of a convex parabola lies inside [xl, xr].
    d1 = (y0 - yl) / (xb - xl)
    d2 = (yr - y0) / (xr - xb)
    curvature = (d2 - d1) / (xr - xl)
    if curvature <= 0:
        return None
    return 0.5 * (xl + xb) - d1 / (2 * curvature)
