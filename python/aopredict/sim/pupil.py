"""The telescope pupil and its wavefront elements (paper §5.1).

The paper's pupil: 8 m diameter, 30% linear central obstruction, about 400 zonal elements that
are both the WFS measurements and the DM commands. We lay the elements on a square grid of
pitch D/24 and keep those whose centre falls inside the annulus: 404 elements.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Pupil:
    """Annular pupil sampled by square elements on a regular grid.

    Parameters
    ----------
    diameter_m : float
        Outer diameter in metres.
    obstruction : float
        Central obstruction, as a fraction of the diameter (linear).
    n_across : int
        Elements across the diameter; the pitch is ``diameter_m / n_across``.
    """

    diameter_m: float = 8.0
    obstruction: float = 0.3
    n_across: int = 24
    grid_index: np.ndarray = field(init=False, repr=False)

    def __post_init__(self):
        if not (self.diameter_m > 0 and 0 <= self.obstruction < 1 and self.n_across >= 2):
            raise ValueError("need diameter_m > 0, 0 <= obstruction < 1 and n_across >= 2")
        c = (np.arange(self.n_across) - (self.n_across - 1) / 2) * self.pitch_m
        x, y = np.meshgrid(c, c)
        r = np.hypot(x, y)
        inside = (r <= self.diameter_m / 2) & (r >= self.obstruction * self.diameter_m / 2)
        # (row, column) of each element in the n_across x n_across grid, row-major order.
        object.__setattr__(self, "grid_index", np.argwhere(inside))

    @property
    def pitch_m(self) -> float:
        """Element size (and spacing) in metres."""
        return self.diameter_m / self.n_across

    @property
    def n_elements(self) -> int:
        return len(self.grid_index)

    @property
    def centres_m(self) -> np.ndarray:
        """Element centres (x, y) in metres from the pupil centre, shape (n_elements, 2)."""
        c = (self.grid_index - (self.n_across - 1) / 2) * self.pitch_m
        return c[:, ::-1].copy()  # columns are x, rows are y

    def to_map(self, values: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Element values (..., n_elements) as images (..., n_across, n_across)."""
        values = np.asarray(values)
        out = np.full(values.shape[:-1] + (self.n_across, self.n_across), fill, dtype=float)
        out[..., self.grid_index[:, 0], self.grid_index[:, 1]] = values
        return out
