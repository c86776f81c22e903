"""Automatic choice of the Tikhonov strength λ on held-out recent telemetry (§1.2, §2.4).

The held-out residual against λ is smooth and, in practice, has one minimum between "fits the
noise" (small λ) and "predicts nothing" (large λ). We walk it downhill two decades at a time
from the middle of the search domain, then take up to two parabolic steps in log λ around the
best point, stopping early where the curve is flat: four to six evaluations in all. Toward a
prior that is itself a filter, ``fit`` also walks down from the top of the domain
(``from_top``), where a second minimum can lie: two to four evaluations more (measured on
76 elements: 5 → 7 or 8, the same λ chosen). The walk is data-driven: no prior on the noise
level.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

#: Search domain in log10 of the relative λ.
LOG_LAMBDA_RANGE = (-12.0, 2.0)
#: Where the walk starts (log10 λ: the middle of the domain), and its step (decades).
LOG_LAMBDA_START = -6.0
STEP = 2.0
#: Parabolic refinement steps, and the smallest move (decades) worth an evaluation.
REFINEMENTS = 2
MIN_MOVE = 0.15
#: Relative residual change below which the minimum counts as found.
FLAT = 0.005


def search_lambda(
    residual: Callable[[float], float], start: float = LOG_LAMBDA_START,
    domain: tuple[float, float] = LOG_LAMBDA_RANGE, from_top: bool = False,
) -> tuple[float, dict[float, float]]:
    """λ minimising ``residual(λ)``; returns it and every evaluated ``{log10 λ: residual}``.

    ``start`` is log10 of the first λ tried, ``domain`` the log10 range searched (the same
    walk serves any positive scale parameter). ``residual`` may raise
    ``numpy.linalg.LinAlgError`` (a failed factorisation); such a λ counts as infinitely bad.

    ``from_top``: then also walk down from the top of the domain while the residual falls
    (two or more evaluations), and refine around the better of the two walks. Toward a prior that is itself a filter (the integrator, the
    telemetry's own filter), the curve can have two minima: least squares at small λ, and
    near the prior at large λ, with worse filters between them.
    """
    lo, hi = domain
    seen: dict[float, float] = {}

    def at(x: float) -> float:
        x = round(float(min(max(x, lo), hi)), 6)
        if x not in seen:
            try:
                value = float(residual(10.0**x))
            except np.linalg.LinAlgError:
                value = np.inf
            seen[x] = value if np.isfinite(value) else np.inf
        return seen[x]

    def best() -> float:
        return min(seen, key=seen.get)

    # Walk downhill one STEP at a time.
    x0 = round(float(min(max(start, lo), hi)), 6)
    step = STEP if at(x0 + STEP) < at(x0) else -STEP
    x = best()
    while lo < x < hi and at(x + step) < at(x):
        x = best()
    if from_top:
        x = round(float(hi), 6)
        while x > lo and at(x - STEP) < at(x):
            x = round(max(x - STEP, lo), 6)
    # Parabolic steps in log λ, each confined to half the previous spacing around the best.
    reach = STEP / 2
    for _ in range(REFINEMENTS):
        xb = best()
        vertex = _parabola_vertex(seen, xb)
        if vertex is None:
            break
        vertex = min(max(vertex, xb - reach), xb + reach)
        if min(abs(vertex - k) for k in seen) < MIN_MOVE:
            break
        if abs(at(vertex) - seen[xb]) < FLAT * seen[xb]:
            break  # flat to within FLAT here: more refinement cannot matter
        reach /= 2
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
