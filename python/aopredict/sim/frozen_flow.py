"""One turbulent layer in exact frozen flow, sampled by the pupil's elements.

The layer's phase is a finite sum of random plane waves with a Von Kármán spectrum (a
spectral quadrature of the Gaussian field). Each plane wave is translated and averaged over an
element *analytically*, so

- frozen flow is exact: every frame is the same continuous screen, shifted by ``v/fs``; there
  is no resampling or interpolation, so no "boiling" at any speed or angle;
- the element average is exact: a plane wave ``exp(2πi f·x)`` averaged over a square of side
  ``p`` centred on ``x_e`` is ``exp(2πi f·x_e) · sinc(p fx) · sinc(p fy)``.

Frequencies live in the layer's wind frame: ``fa`` along the wind, ``fc`` across it.

- Along the wind, ``fa`` is the uniform grid ``j / L``. The period ``L = N·v/fs`` exceeds the
  whole run plus the pupil, so the screen never wraps within a run, and each element's time
  series is one inverse real FFT of length ``N``. Temporal aliasing (``v/fs`` large) is exact
  too: frequencies are folded onto the FFT bins. ``L`` is also at least ``largest_scale_m``
  = 4 × max(L0, pupil extent), so short runs still get the low orders (very slow winds, whose
  FFT would be far longer than the run, use direct sums instead).
- Across the wind, ``fc`` is an explicit, graded grid (no FFT, no periodicity constraint): step
  ``1/W`` (``W`` = 2× the pupil's cross-wind extent) at high ``|fc|``, shrinking as ``|fc|/8``
  down to ``1/largest_scale_m`` near zero. This plays the role of subharmonics (Lane et al.
  1992; Johansson & Gavel 1994) and keeps the low orders right for finite outer scales
  (Kolmogorov, ``L0 = inf``, is only approximate: scales beyond ``largest_scale_m`` are missing).
- Spatial frequencies above ``max_frequency_per_m`` (default ``3/p``) are left out. With the
  element average this drops < 1e-5 of the variance of neighbour differences.
"""
from __future__ import annotations

import numpy as np
import scipy.fft

from .vonkarman import PSD_CONSTANT

_CHUNK_BYTES = 256 * 2**20  # transient memory per element chunk


def _graded_cells(f_max: float, fine: float, coarse: float, ratio: float = 8.0):
    """Centres and widths of cells tiling [−f_max, f_max]: width ``fine`` near 0, growing as
    ``|f|/ratio``, capped at ``coarse``. The centre cell is at 0."""
    edges = [fine / 2]
    while edges[-1] < f_max:
        f = edges[-1]
        edges.append(f + min(max(f / ratio, fine), coarse))
    e = np.asarray(edges)
    c, w = (e[1:] + e[:-1]) / 2, np.diff(e)
    return (np.concatenate([-c[::-1], [0.0], c]), np.concatenate([w[::-1], [fine], w]))


class FrozenFlowLayer:
    """A Von Kármán layer blown across a set of square elements (or points).

    Parameters
    ----------
    centres_m : ndarray (n_elements, 2)
        Element centres (x, y) in metres, pupil frame.
    pitch_m : float
        Element side in metres (the averaging square; also sets the default cutoff).
    r0_m : float
        This layer's Fried parameter at the reference wavelength.
    outer_scale_m : float
        Von Kármán outer scale L0 (``np.inf`` for Kolmogorov).
    speed_mps, direction_rad : float
        Wind speed and direction; the screen moves toward ``(cos θ, sin θ)``.
    rate_hz : float
        Frame rate.
    element_average : bool
        Average each plane wave over the element square (True) or sample at the centre.
    max_frequency_per_m : float, optional
        Spatial-frequency cutoff (disk); default ``3 / pitch_m``.
    """

    def __init__(self, centres_m, pitch_m: float, r0_m: float, outer_scale_m: float,
                 speed_mps: float, direction_rad: float, rate_hz: float = 1000.0,
                 element_average: bool = True, max_frequency_per_m: float | None = None):
        if not (r0_m > 0 and outer_scale_m > 0 and speed_mps >= 0 and rate_hz > 0):
            raise ValueError("need r0_m > 0, outer_scale_m > 0, speed_mps >= 0, rate_hz > 0")
        self.centres_m = np.asarray(centres_m, dtype=float).reshape(-1, 2)
        self.pitch_m, self.r0_m, self.outer_scale_m = float(pitch_m), float(r0_m), outer_scale_m
        self.speed_mps, self.direction_rad = float(speed_mps), float(direction_rad)
        self.rate_hz, self.element_average = float(rate_hz), bool(element_average)
        self.max_frequency_per_m = float(max_frequency_per_m or 3.0 / pitch_m)
        c, s = np.cos(direction_rad), np.sin(direction_rad)
        x, y = self.centres_m.T
        self.along_m, self.across_m = x * c + y * s, -x * s + y * c
        foot = pitch_m * (abs(c) + abs(s)) if element_average else 0.0
        self.extent_along_m = np.ptp(self.along_m) + foot
        self.extent_across_m = np.ptp(self.across_m) + foot
        big = max(outer_scale_m if np.isfinite(outer_scale_m) else 0.0,
                  self.extent_along_m, self.extent_across_m, pitch_m)
        #: Largest scale represented (1 / finest frequency step): 4 × max(L0, pupil).
        self.largest_scale_m = 4.0 * big

    @property
    def step_m(self) -> float:
        """Screen motion per frame in metres, ``v / fs``."""
        return self.speed_mps / self.rate_hz

    def screen_length(self, n_frames: int) -> tuple[float, int]:
        """Along-wind period ``L`` of the screen (m) and FFT length ``N`` (0: direct sums).

        ``L`` exceeds the run plus the pupil (no wrap-around) and ``largest_scale_m``; with
        wind, ``L = N·v/fs`` so that the time series is one inverse FFT of length ``N``.
        """
        if self.step_m == 0:
            return self.largest_scale_m, 0
        span_m = self.extent_along_m + n_frames * self.step_m + self.pitch_m
        n = scipy.fft.next_fast_len(
            int(np.ceil(max(span_m, self.largest_scale_m) / self.step_m)), real=True)
        length_m = n * self.step_m
        # Direct sums when the FFT would be much longer than the run (very slow wind).
        n_fa = self.max_frequency_per_m * length_m
        direct = 8.0 * n_frames * n_fa < 5.0 * n * np.log2(n)
        return length_m, 0 if direct else n

    def frequency_grid(self, n_frames: int):
        """The quadrature: ``(fa, wa, fc, wc, n_fft)``.

        ``fa`` ≥ 0 (cycles/m) on the uniform grid ``j / L`` along the wind, with cell widths
        ``wa``; ``fc``, ``wc`` the graded grid across the wind; ``n_fft`` from
        :meth:`screen_length`.
        """
        f_max = self.max_frequency_per_m
        length_m, n_fft = self.screen_length(n_frames)
        fa = np.arange(int(np.floor(f_max * length_m)) + 1) / length_m
        wa = np.full(len(fa), 1.0 / length_m)
        coarse = 1.0 / (2.0 * self.extent_across_m)
        fc, wc = _graded_cells(f_max, min(1.0 / self.largest_scale_m, coarse), coarse)
        return fa, wa, fc, wc, n_fft

    def _amplitudes(self, fa, wa, fc, wc):
        """Real amplitude (rad) of each plane wave, shape (n_fc, n_fa): the square root of
        PSD × cell area, times the element filter. The f = 0 cell (the mean of the infinite
        screen, a constant) is left out."""
        fa2, fc2 = fa[None, :], fc[:, None]
        f2 = fa2**2 + fc2**2
        # fa > 0 cells stand for their mirror −f too: twice the variance (real part taken).
        area = np.where(fa > 0, 2.0, 1.0) * wa
        with np.errstate(divide="ignore"):  # f = 0 with L0 = inf; zeroed below
            amp = (f2 + 1.0 / self.outer_scale_m**2) ** (-11 / 12)  # sqrt of the PSD shape
        amp *= np.sqrt(PSD_CONSTANT * self.r0_m ** (-5 / 3) * area)[None, :]
        amp *= np.sqrt(wc)[:, None]
        amp[(f2 > self.max_frequency_per_m**2) | (f2 == 0)] = 0.0
        if self.element_average:
            c, s, p = np.cos(self.direction_rad), np.sin(self.direction_rad), self.pitch_m
            amp *= _sinc(p * (fa2 * c - fc2 * s))
            amp *= _sinc(p * (fa2 * s + fc2 * c))
        return amp

    def expected_variance_rad2(self, remove_piston: bool = False, elements=slice(None)) -> float:
        """Ensemble variance (rad²) of the element values, averaged over elements (exact for
        this quadrature); with ``remove_piston``, of the values minus their mean over
        ``elements`` (an index of the centres: the pupil's in one direction)."""
        fa, wa, fc, wc, _ = self.frequency_grid(1)
        a2 = self._amplitudes(fa, wa, fc, wc) ** 2
        if not remove_piston:
            return float(np.sum(a2))
        # Pupil mean of each plane wave: (1/n) Σ_e exp(2πi (fa a_e + fc b_e)).
        along, across_m = self.along_m[elements], self.across_m[elements]
        across = np.exp(2j * np.pi * across_m[None, :] * fc[:, None])
        mean = across @ _phase_table(along, fa[1], len(fa)) / len(along)
        return float(np.sum(a2 * (1.0 - np.abs(mean) ** 2)))

    def sequence_rad(self, n_frames: int, rng: np.random.Generator) -> np.ndarray:
        """Phase (rad) at each element and frame, shape (n_frames, n_elements)."""
        out = np.zeros((len(self.centres_m), n_frames))
        return np.ascontiguousarray(self.add_sequence(out, rng).T)

    def add_sequence(self, out: np.ndarray, rng: np.random.Generator,
                     scale: float = 1.0) -> np.ndarray:
        """Add ``scale`` × the phase sequence (rad) into ``out``, shape (n_elements, n_frames)
        (element-major: each element's time series is contiguous). Returns ``out``."""
        n_el, n_frames = out.shape
        fa, wa, fc, wc, n_fft = self.frequency_grid(n_frames)
        amp = self._amplitudes(fa, wa, fc, wc)  # (n_fc, n_fa)
        modes = np.empty(amp.shape, complex)
        modes.real = rng.standard_normal(amp.shape, dtype=np.float32)
        modes.imag = rng.standard_normal(amp.shape, dtype=np.float32)
        modes *= amp
        across = np.exp(2j * np.pi * self.across_m[:, None] * fc[None, :])  # (n_el, n_fc)
        df = fa[1] if len(fa) > 1 else 0.0
        chunk = max(1, int(_CHUNK_BYTES // (40 * max(n_fft, len(fa)))))
        for lo in range(0, n_el, chunk):
            el = slice(lo, min(lo + chunk, n_el))
            # Complex amplitude of each along-wind wave at each element, at frame 0.
            h = across[el] @ modes
            h *= _phase_table(self.along_m[el], df, len(fa))
            if self.step_m == 0:
                out[el] += scale * h.sum(1).real[:, None]
            elif n_fft:
                out[el] += scale * _fft_series(h, n_fft)[:, :n_frames]
            else:
                out[el] += scale * _direct_series(h, -df * self.step_m, n_frames)
        return out


def _sinc(x):
    """sin(πx)/(πx), 1 at 0."""
    y = np.pi * x
    y[y == 0] = 1e-300
    return np.sin(y) / y


def _phase_table(a_m, df, n, block=256):
    """``exp(2πi a_e · j df)`` for j < n, shape (len(a_m), n), as products of two small tables."""
    a = np.asarray(a_m, dtype=float)[:, None]
    n_blocks = -(-n // block)
    fine = np.exp(2j * np.pi * a * (np.arange(block) * df))
    coarse = np.exp(2j * np.pi * a * (np.arange(n_blocks) * block * df))
    return (coarse[:, :, None] * fine[:, None, :]).reshape(len(a), -1)[:, :n]


def _direct_series(h, dphase, n_frames, block=4096):
    """``Re Σ_j h_j exp(2πi j·dphase·t)`` for t < n_frames, one row per element."""
    out = np.empty((h.shape[0], n_frames))
    for t0 in range(0, n_frames, block):
        t = np.arange(t0, min(t0 + block, n_frames))
        out[:, t0:t0 + len(t)] = (h @ _phase_table(t, dphase, h.shape[1]).T).real
    return out


def _fft_series(h, n_fft):
    """``Re Σ_j h_j exp(−2πi j t / N)`` for t = 0..N−1, one row per element."""
    n_el, n = h.shape
    n_bins = n_fft // 2 + 1
    if n > n_bins:  # temporal aliasing (v/fs large): fold frequency j onto bin j mod N
        pad = np.zeros((n_el, -(-n // n_fft) * n_fft), complex)
        pad[:, :n] = h
        h = pad.reshape(n_el, -1, n_fft).sum(1)
        # bins N−b (b < N/2) hold Re(h e^{-iθ}) = Re(h* e^{+iθ}): move them to bin b.
        back = h[:, n_bins:][:, ::-1].conj()
        h = h[:, :n_bins].copy()
        h[:, 1:1 + back.shape[1]] += back
        n = n_bins
    # irfft (norm="forward") gives Y_0 + 2 Σ Re(Y_b e^{+2πi b t/N}) (+ Nyquist): Y = h*.
    y = np.zeros((n_el, n_bins), complex)
    np.conjugate(h, out=y[:, :n])
    y[:, 1:(n_fft + 1) // 2] *= 0.5
    return scipy.fft.irfft(y, n=n_fft, axis=1, norm="forward", workers=-1)
