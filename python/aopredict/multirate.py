"""Other sensors at their own rates, on the WFS clock (paper §4.4: the framework "does not
require the sensor sampling frequencies to match").

A filter's history holds one input frame per WFS frame. A sensor read ``ratio`` times per WFS
frame joins it by one documented rule; the joined values are then the filter's other inputs
(``fit(..., inputs=...)``, :class:`~aopredict.Predictor`), exactly as a sensor at the WFS rate.

Timing: WFS frame k is the one available at time ``k / fs``; reading j of the other sensor is
available at ``j / (ratio·fs)`` (its own delay is part of the reading, as for
:class:`~aopredict.sim.tiptilt.Accelerometer`). Frame k therefore sees the readings up to
``j = k·ratio`` (faster sensor) or ``j = floor(k / r)`` (slower, ``ratio = 1/r``).

Rules:

- ``"mean"`` (faster): the mean of the ``ratio`` newest readings, ``(k−1)·ratio + 1 … k·ratio``
  (binning: the sensor's own noise averaged down, its frequencies above the WFS Nyquist
  folded as the WFS's are). p values per frame.
- ``"samples"`` (faster): those ``ratio`` readings themselves, oldest first: ``p·ratio`` values
  per frame, so that the filter may use what happens within a frame (p·ratio coefficients per
  delay instead of p).
- ``"latest"`` (slower): the newest reading, held until the next (:func:`reading_age` gives its
  age in frames, what the daemon records).

Frames before the first reading repeat reading 0.
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

from .telemetry import as_frames

__all__ = ["RULES", "on_wfs_clock", "reading_age", "readings_per_frame"]

#: The rules, and the ratios each serves: "mean" and "samples" for a faster sensor (ratio an
#: integer ≥ 1), "latest" for a slower one (1/ratio an integer ≥ 1).
RULES = ("mean", "samples", "latest")


def readings_per_frame(ratio) -> Fraction:
    """``ratio`` (readings per WFS frame) as an exact fraction: an integer ≥ 1 or 1/r."""
    try:
        value = Fraction(ratio).limit_denominator(1_000_000)
    except (TypeError, ValueError):
        raise ValueError(f"ratio must be a number of readings per WFS frame, got {ratio!r}") from None
    if not (value > 0 and (value.denominator == 1 or value.numerator == 1)) \
            or abs(float(value) - float(ratio)) > 1e-9 * float(value):
        raise ValueError(f"ratio must be an integer ≥ 1 (a faster sensor) or 1/r with r an "
                         f"integer (a slower one), got {ratio!r}")
    return value


def on_wfs_clock(readings, ratio, rule: str) -> np.ndarray:
    """A sensor's readings joined to the WFS clock by ``rule`` (see the module docstring).

    Parameters
    ----------
    readings : array_like (N, p)
        The sensor's readings, oldest first; reading j is available at ``j / (ratio·fs)``.
    ratio : int or float
        Readings per WFS frame: an integer ≥ 1 for a faster sensor, ``1/r`` for a slower.
    rule : {"mean", "samples", "latest"}

    Returns
    -------
    ndarray (T, p) or (T, p·ratio) float64
        One row per WFS frame: ``T = (N − 1) // ratio + 1`` for a faster sensor (the frames
        whose newest reading exists), ``N · r`` for a slower one.

    Raises
    ------
    ValueError
        On NaN or Inf, a bad shape, a ratio that is neither an integer nor its inverse, or a
        rule that does not fit the ratio.
    """
    x = as_frames(readings, "readings")
    r = readings_per_frame(ratio)
    if rule not in RULES:
        raise ValueError(f"rule must be one of {RULES}, got {rule!r}")
    faster = r.denominator == 1
    if rule == "latest":
        if faster and r != 1:
            raise ValueError(f"rule 'latest' is for a slower sensor (ratio 1/r); at {ratio} "
                             f"readings per frame use 'mean' or 'samples'")
        return np.repeat(x, r.denominator, axis=0)
    if not faster:
        raise ValueError(f"rule {rule!r} is for a faster sensor; at {ratio} readings per frame "
                         f"use 'latest'")
    n = int(r)
    frames = (len(x) - 1) // n + 1
    newest = np.arange(frames) * n  # frame k's newest reading
    window = newest[:, None] + np.arange(-n + 1, 1)[None, :]  # oldest first
    block = x[np.maximum(window, 0)]  # (T, n, p): frames before the first repeat reading 0
    if rule == "mean":
        return block.mean(axis=1)
    return block.reshape(frames, -1)


def reading_age(n_frames: int, ratio) -> np.ndarray:
    """Age in WFS frames of the newest reading at each frame, shape (n_frames,): 0 for a
    sensor at the WFS rate or faster, ``k mod r`` for a slower one (``ratio = 1/r``)."""
    r = readings_per_frame(ratio)
    k = np.arange(int(n_frames))
    return k % r.denominator if r.denominator > 1 else np.zeros(len(k), dtype=int)
