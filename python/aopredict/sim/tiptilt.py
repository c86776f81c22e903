"""Tip-tilt disturbances and sensors (paper §4).

Times are in frames of the loop (``rate_hz``, 1 kHz in the paper) unless a name ends in
``_s``; positions are sky angles in mas, accelerations in mas/s².

Frame k is wall-clock time k / rate_hz. A sensor with a delay of d frames returns at frame k
the value of frame k - d (its first d rows hold frame 0's value): a tip-tilt sensor with
``delay_frames=3`` gives telemetry w[k] = x[k-3] + noise, so a filter trained with
``lag=3`` predicts w[k+3], the true position x[k] now.
"""
from __future__ import annotations

import numpy as np

#: H-band photon flux of a magnitude-0 star above the atmosphere, in photons/s/m²/µm. It is
#: the value implied by §4.1 (6991 photons per 1 ms frame for m_H = 9.05 on an unobstructed
#: 8 m pupil with 20% efficiency over 0.307 µm); the Vega-based 1020 Jy zero point agrees.
H_ZERO_POINT_PH_S_M2_UM = 9.443e9
#: H-band central wavelength (§4.1), in m.
H_WAVELENGTH_M = 1.63e-6

MAS_PER_RAD = np.degrees(1.0) * 3.6e6


def photon_noise_mas(wavelength_m: float, diameter_m: float, n_photons: float) -> float:
    """Single-axis photon-noise-limited tip-tilt precision ``λ / (π D √N)`` in mas (§4.1)."""
    rad = wavelength_m / (np.pi * diameter_m * np.sqrt(n_photons))
    return float(rad * MAS_PER_RAD)


def photons_per_frame(magnitude: float, *, diameter_m: float = 8.0, efficiency: float = 0.2,
                      bandpass_um: float = 0.307, frame_s: float = 1e-3,
                      zero_point_ph_s_m2_um: float = H_ZERO_POINT_PH_S_M2_UM) -> float:
    """Photons detected per frame from a star of the given magnitude (H band by default, §4.1).

    The pupil is an unobstructed disc of ``diameter_m``; m_H = 9.05 gives 6991 photons.
    """
    area_m2 = np.pi * diameter_m**2 / 4.0
    return float(zero_point_ph_s_m2_um * 10.0 ** (-0.4 * magnitude) * area_m2 * bandpass_um
                 * efficiency * frame_s)


def magnitude_noise_mas(magnitude: float, *, wavelength_m: float = H_WAVELENGTH_M,
                        diameter_m: float = 8.0, **photon_kwargs) -> float:
    """Single-axis photon noise in mas per frame for a star of the given magnitude.

    m_H = 9.05 gives 0.16 mas, m_H = 14.05 gives 1.6 mas (§4.1, §4.3). ``photon_kwargs`` go
    to :func:`photons_per_frame`.
    """
    n = photons_per_frame(magnitude, diameter_m=diameter_m, **photon_kwargs)
    return photon_noise_mas(wavelength_m, diameter_m, n)


def _delayed(values: np.ndarray, frames: int) -> np.ndarray:
    """Row k holds ``values[k - frames]``; the first rows hold ``values[0]``."""
    values = np.asarray(values, dtype=float)
    if frames == 0:
        return values.copy()
    return np.concatenate([np.repeat(values[:1], frames, axis=0), values[:-frames]])


class LineVibrations:
    """A sum of 2D line vibrations: each moves along its own axis at its own frequency (§4.1).

    The paper gives no amplitudes. Ours are geometrically spaced over ``decades`` (five per
    decade for the default 20 over 4 decades), from ``max_amplitude_mas`` down, and assigned
    to the frequencies at random: a few strong lines dominate and the weakest sit far below
    any noise, as in measured telescope vibration spectra. The defaults give a 2D RMS of
    0.90 mas (0.63 mas per axis).

    Parameters
    ----------
    n : int
        Number of vibrations (20 in §4.1).
    f_min_hz, f_max_hz : float
        Frequency range in Hz (15–92 Hz in §4.1), drawn uniformly.
    max_amplitude_mas : float
        Peak amplitude of the strongest vibration, in mas.
    decades : float
        Ratio of strongest to weakest amplitude, in decades.
    seed : int
        Draws each vibration's frequency, which amplitude it gets, its temporal phase and its
        axis position angle.
    """

    def __init__(self, n: int = 20, f_min_hz: float = 15.0, f_max_hz: float = 92.0,
                 max_amplitude_mas: float = 1.0, decades: float = 4.0, seed: int = 0):
        rng = np.random.default_rng(seed)
        self.frequencies_hz = np.sort(rng.uniform(f_min_hz, f_max_hz, n))
        rank = rng.permutation(n)
        self.amplitudes_mas = max_amplitude_mas * 10.0 ** (-decades * rank / max(n - 1, 1))
        self.phases_rad = rng.uniform(0.0, 2.0 * np.pi, n)
        self.angles_rad = rng.uniform(0.0, np.pi, n)

    @property
    def rms_mas(self) -> float:
        """2D RMS of the position (both axes together), in mas."""
        return float(np.sqrt(np.sum(self.amplitudes_mas**2) / 2.0))

    def _axes(self) -> np.ndarray:
        return np.stack([np.cos(self.angles_rad), np.sin(self.angles_rad)], axis=1)

    def _phase(self, n_frames: int, rate_hz: float, start_frame: int) -> np.ndarray:
        t_s = (start_frame + np.arange(n_frames))[:, None] / rate_hz
        return 2 * np.pi * self.frequencies_hz * t_s + self.phases_rad

    def positions(self, n_frames: int, rate_hz: float = 1000.0,
                  start_frame: int = 0) -> np.ndarray:
        """True (x, y) position in mas at frames ``start_frame ...``, shape (n_frames, 2)."""
        s = self.amplitudes_mas * np.sin(self._phase(n_frames, rate_hz, start_frame))
        return s @ self._axes()

    def accelerations(self, n_frames: int, rate_hz: float = 1000.0,
                      start_frame: int = 0) -> np.ndarray:
        """True (x, y) acceleration in mas/s² (exact second derivative), shape (n_frames, 2)."""
        omega2 = (2 * np.pi * self.frequencies_hz) ** 2
        s = -omega2 * self.amplitudes_mas * np.sin(self._phase(n_frames, rate_hz, start_frame))
        return s @ self._axes()


class TipTiltSensor:
    """A tip-tilt sensor: delayed position with white Gaussian noise (§4.1–4.3).

    Parameters
    ----------
    noise_mas : float
        Single-axis noise per frame in mas (see :meth:`from_magnitude`).
    delay_frames : int
        Frames between the position and its measurement (3 in §4.2).
    seed : int
        Noise seed.
    """

    def __init__(self, noise_mas: float, delay_frames: int = 3, seed: int = 0):
        self.noise_mas = float(noise_mas)
        self.delay_frames = int(delay_frames)
        self.seed = seed

    @classmethod
    def from_magnitude(cls, magnitude: float, delay_frames: int = 3, seed: int = 0,
                       **noise_kwargs) -> "TipTiltSensor":
        """Photon-noise-limited sensor for a star of H magnitude ``magnitude``."""
        return cls(magnitude_noise_mas(magnitude, **noise_kwargs), delay_frames, seed)

    def measure(self, positions_mas: np.ndarray) -> np.ndarray:
        """Telemetry (T, 2) in mas: row k is ``positions[k - delay] + noise``."""
        x = _delayed(positions_mas, self.delay_frames)
        return x + self.noise_mas * np.random.default_rng(self.seed).standard_normal(x.shape)


class Accelerometer:
    """X/Y accelerometer of the pointing: delayed acceleration with white noise (§4.4).

    Values are the angular acceleration of the pointing on the sky in mas/s², the second time
    derivative of the position: a real accelerometer reads m/s² on the structure, and the
    fixed conversion factor is irrelevant to the linear filter, which learns any scale.

    The default noise, 3e4 mas/s² RMS per axis per frame, is a position-equivalent noise
    ``noise / ω²`` of 0.56 mas at 37 Hz (the middle of the 15–92 Hz band), 3.4 mas at 15 Hz
    and 0.09 mas at 92 Hz: against the 1.6 mas tip-tilt sensor of §4.3, the accelerometer is
    the better sensor above ~20 Hz, the worse one below.

    Parameters
    ----------
    noise_mas_s2 : float
        Single-axis noise per frame in mas/s².
    delay_s : float
        Delay of the reading in s (4 ms in §4.4).
    rate_hz : float
        Sampling rate in Hz; ``delay_s * rate_hz`` must be a whole number of frames.
    seed : int
        Noise seed.
    """

    def __init__(self, noise_mas_s2: float = 3.0e4, delay_s: float = 0.004,
                 rate_hz: float = 1000.0, seed: int = 0):
        frames = delay_s * rate_hz
        if abs(frames - round(frames)) > 1e-9:
            raise ValueError(f"delay_s * rate_hz must be whole frames, got {frames}")
        self.noise_mas_s2 = float(noise_mas_s2)
        self.delay_frames = int(round(frames))
        self.rate_hz = float(rate_hz)
        self.seed = seed

    def measure(self, accelerations_mas_s2: np.ndarray) -> np.ndarray:
        """Readings (T, 2) in mas/s²: row k is ``accelerations[k - delay] + noise``."""
        a = _delayed(accelerations_mas_s2, self.delay_frames)
        return a + self.noise_mas_s2 * np.random.default_rng(self.seed).standard_normal(a.shape)

    def measure_positions(self, positions_mas: np.ndarray) -> np.ndarray:
        """Readings from sampled positions (central second difference × rate², in mas/s²)."""
        x = np.asarray(positions_mas, dtype=float)
        a = np.empty_like(x)
        a[1:-1] = (x[2:] - 2 * x[1:-1] + x[:-2]) * self.rate_hz**2
        a[0], a[-1] = a[1], a[-2]
        return self.measure(a)


def _pulse(t_s: np.ndarray, start_s: float, width_s: float) -> np.ndarray:
    """sin² bump: 0 outside [start, start + width], 1 at its middle, smooth at both ends."""
    u = (t_s - start_s) / width_s
    return np.where((u > 0) & (u < 1), np.sin(np.pi * u) ** 2, 0.0)


class Transients:
    """Two recurring, non-periodic 2D patterns at random times (§4.5).

    Pattern 1 (40 ms): a rapid positive X excursion (+0.5 A, 4 ms long, shorter than a 3 ms
    lag can follow), then a strong negative X peak (−A at 16 ms) and a negative Y peak
    (−A at 25 ms). Pattern 2 (100 ms): a circular oscillation, 2.5 revolutions (25 Hz),
    whose radius grows and shrinks as ``A sin(π τ / 100 ms)``.

    Occurrences never overlap: the first onset and each gap between the end of one pattern
    and the onset of the next are exponential with mean ``mean_gap_s`` (a Poisson process
    with the patterns as dead time), and each occurrence is pattern 1 or 2 with equal odds.
    Onsets are continuous times, not whole frames.

    Parameters
    ----------
    amplitude_mas : float
        A, the patterns' amplitude in mas (≈ 2 mas in §4.5).
    mean_gap_s : float
        Mean quiet time between patterns in s.
    seed : int
        Draws the onsets and the pattern of each.
    """

    #: Duration of pattern 1 and pattern 2, in s.
    DURATIONS_S = (0.04, 0.1)

    def __init__(self, amplitude_mas: float = 2.0, mean_gap_s: float = 0.02, seed: int = 0):
        self.amplitude_mas = float(amplitude_mas)
        self.mean_gap_s = float(mean_gap_s)
        self.seed = seed

    def pattern(self, kind: int, tau_s: np.ndarray) -> np.ndarray:
        """Pattern ``kind`` (1 or 2) at times ``tau_s`` after its onset, shape (len, 2) in mas."""
        tau_s = np.asarray(tau_s, dtype=float)
        a = self.amplitude_mas
        if kind == 1:
            x = 0.5 * a * _pulse(tau_s, 0.0, 0.004) - a * _pulse(tau_s, 0.006, 0.02)
            y = -a * _pulse(tau_s, 0.01, 0.03)
            return np.stack([x, y], axis=1)
        if kind == 2:
            d = self.DURATIONS_S[1]
            inside = (tau_s > 0) & (tau_s < d)
            r = np.where(inside, a * np.sin(np.pi * tau_s / d), 0.0)
            phase = 2 * np.pi * 2.5 * tau_s / d
            return np.stack([r * np.cos(phase), r * np.sin(phase)], axis=1)
        raise ValueError(f"kind must be 1 or 2, got {kind}")

    def occurrences(self, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Onset times in s and pattern kinds (1 or 2) of every pattern that starts before
        ``duration_s``; the same for a given seed whatever the duration asked."""
        rng = np.random.default_rng(self.seed)
        onsets, kinds = [], []
        t = 0.0
        while True:
            t += rng.exponential(self.mean_gap_s)
            kind = int(rng.integers(1, 3))
            if t >= duration_s:
                break
            onsets.append(t)
            kinds.append(kind)
            t += self.DURATIONS_S[kind - 1]
        return np.array(onsets), np.array(kinds, dtype=int)

    def positions(self, n_frames: int, rate_hz: float = 1000.0) -> np.ndarray:
        """True (x, y) position in mas at each frame, shape (n_frames, 2)."""
        t_s = np.arange(n_frames) / rate_hz
        out = np.zeros((n_frames, 2))
        for onset, kind in zip(*self.occurrences(n_frames / rate_hz)):
            lo = int(np.floor(onset * rate_hz))
            hi = min(n_frames, int(np.ceil((onset + self.DURATIONS_S[kind - 1]) * rate_hz)) + 1)
            out[lo:hi] += self.pattern(kind, t_s[lo:hi] - onset)
        return out
