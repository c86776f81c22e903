"""Tip-tilt disturbances: 2D line vibrations (paper §4.1)."""
from __future__ import annotations

import numpy as np


def photon_noise_mas(wavelength_m: float, diameter_m: float, n_photons: float) -> float:
    """Single-axis photon-noise-limited tip-tilt precision ``λ / (π D √N)`` in mas (§4.1)."""
    rad = wavelength_m / (np.pi * diameter_m * np.sqrt(n_photons))
    return float(np.degrees(rad) * 3.6e6)


class LineVibrations:
    """A sum of 2D line vibrations: each moves along its own axis at its own frequency.

    Parameters
    ----------
    n : int
        Number of vibrations (20 in §4.1).
    f_min_hz, f_max_hz : float
        Frequency range in Hz (15–92 Hz in §4.1).
    rms_mas : float
        Total RMS of the 2D position (both axes together) in mas.
    seed : int
        Draws each vibration's frequency, amplitude (log-uniform over a decade), temporal
        phase and axis position angle.
    """

    def __init__(self, n: int = 20, f_min_hz: float = 15.0, f_max_hz: float = 92.0,
                 rms_mas: float = 1.0, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.frequencies_hz = np.sort(rng.uniform(f_min_hz, f_max_hz, n))
        amp = 10.0 ** rng.uniform(-1.0, 0.0, n)
        self.amplitudes_mas = amp * rms_mas / np.sqrt(np.sum(amp**2) / 2.0)
        self.phases_rad = rng.uniform(0.0, 2.0 * np.pi, n)
        self.angles_rad = rng.uniform(0.0, np.pi, n)

    def positions(self, n_frames: int, rate_hz: float = 1000.0) -> np.ndarray:
        """True (x, y) position in mas at each frame, shape (n_frames, 2)."""
        t_s = np.arange(n_frames)[:, None] / rate_hz
        s = self.amplitudes_mas * np.sin(2 * np.pi * self.frequencies_hz * t_s + self.phases_rad)
        axis = np.stack([np.cos(self.angles_rad), np.sin(self.angles_rad)], axis=1)
        return s @ axis
