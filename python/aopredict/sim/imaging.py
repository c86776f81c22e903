"""High-contrast imaging from residual wavefronts (paper §6).

The wavefront loop gives residuals as optical path per pupil element (nm). Here they become
pupil-plane complex fields on a finer pixel grid, pass an ideal coronagraph, and are imaged at
λ = 2.11 µm by a matrix Fourier transform onto a focal grid in λ/D. Images are in contrast
units: the peak of the unaberrated, non-coronagraphic PSF is 1.

Coordinates: pupil ``x`` is the column axis and ``y`` the row axis, as in
:meth:`~aopredict.sim.pupil.Pupil.to_map`; focal images follow the same axes.
"""
from __future__ import annotations

import numpy as np

from .pupil import Pupil

WAVELENGTH_M = 2.11e-6  # §6: images and contrasts at 2.11 µm


class PupilSampling:
    """The annular aperture on a pixel grid, and the map from element values to pixels.

    The grid spans exactly the outer diameter with ``px_per_element`` pixels per element, so
    each element covers a square block of pixels. The aperture is the true annulus (grey pixels
    on its edges, from supersampling), not the union of element squares.

    Parameters
    ----------
    pupil : Pupil
        Elements (their grid indices) and the aperture geometry.
    px_per_element : int
        Pixels across one element (4 → 96 × 96 pixels for the default pupil).
    interpolation : {"nearest", "linear"}
        ``"nearest"``: piecewise constant per element, the paper's model (only the element
        phases exist). ``"linear"``: bilinear between element centres, a smoother DM-like
        surface with less light scattered beyond the control radius. Either way, grid cells
        with no element (on the aperture edge) take the value of the nearest element.
    supersampling : int
        Sub-samples per pixel side used to grey the aperture edges.
    """

    def __init__(self, pupil: Pupil, px_per_element: int = 4, interpolation: str = "nearest",
                 supersampling: int = 4):
        if interpolation not in ("nearest", "linear"):
            raise ValueError("interpolation must be 'nearest' or 'linear'")
        self.pupil = pupil
        self.px_per_element = int(px_per_element)
        self.interpolation = interpolation
        n = pupil.n_across * self.px_per_element
        self.n_px = n
        self.pixel_m = pupil.diameter_m / n
        self.coords_m = (np.arange(n) - (n - 1) / 2) * self.pixel_m
        self.aperture = _annulus(n, pupil.obstruction, supersampling)
        self.fill_index = _nearest_element_fill(pupil)
        self.interp = _interp_matrix(pupil.n_across, self.px_per_element, interpolation)

    def opd_map_nm(self, values_nm: np.ndarray) -> np.ndarray:
        """Element values (..., n_elements) as pixel maps (..., n_px, n_px), zero outside."""
        v = np.asarray(values_nm)
        interp = self.interp.astype(v.dtype) if v.dtype == np.float32 else self.interp
        g = v[..., self.fill_index]
        g = g.reshape(g.shape[:-1] + (self.pupil.n_across, self.pupil.n_across))
        return (interp @ g @ interp.T) * (self.aperture > 0)

    def field(self, opd_nm: np.ndarray, wavelength_m: float = WAVELENGTH_M) -> np.ndarray:
        """Complex field ``A exp(2πi OPD / λ)`` (..., n_px, n_px) for element values in nm."""
        phase = (2 * np.pi * 1e-9 / wavelength_m) * self.opd_map_nm(opd_nm)
        return self.aperture * np.exp(1j * phase)


class PerfectCoronagraph:
    """Removes the on-axis unperturbed component of the pupil field (§6).

    ``E → E − (⟨E, A⟩ / ⟨A, A⟩) A``: the field's projection onto the aperture ``A`` (the
    field of an unaberrated on-axis point source) is subtracted. This is HCIPy's
    ``PerfectCoronagraph(aperture, order=2)``. A flat wavefront gives zero light.

    Parameters
    ----------
    aperture : ndarray
        Real aperture amplitude (any shape; the last two axes are the pupil).
    """

    def __init__(self, aperture: np.ndarray):
        self.aperture = np.asarray(aperture, dtype=float)
        self._norm = float(np.sum(self.aperture**2))

    def coefficient(self, field: np.ndarray) -> np.ndarray:
        """``⟨E, A⟩ / ⟨A, A⟩`` for each field (complex, shape ``field.shape[:-2]``)."""
        return np.einsum("...ij,ij->...", field, self.aperture) / self._norm

    def forward(self, field: np.ndarray) -> np.ndarray:
        """The post-coronagraph pupil field."""
        c = self.coefficient(field)
        return field - c[..., None, None] * self.aperture


class FocalPlane:
    """Fraunhofer imaging by a matrix Fourier transform onto a square grid in λ/D.

    The focal field is normalised so that the unaberrated aperture gives amplitude 1 at the
    centre (intensity in contrast units). The grid has ``2 q r_max_lod + 1`` pixels across,
    centred on the optical axis (pixel ``(n // 2, n // 2)``).

    Parameters
    ----------
    sampling : PupilSampling
        The pupil grid and aperture.
    q : int
        Pixels per λ/D (2 is Nyquist for intensity).
    r_max_lod : float
        Half-width of the field in λ/D.
    dtype : numpy dtype
        Complex type of the transform (``complex64`` is ample: see :class:`Imager`).
    """

    def __init__(self, sampling: PupilSampling, q: int = 4, r_max_lod: float = 16.0,
                 dtype=np.complex64):
        self.q = int(q)
        half = int(round(r_max_lod * self.q))
        self.n = 2 * half + 1
        self.coords_lod = np.arange(-half, half + 1) / self.q
        self.dtype = np.dtype(dtype)
        x_d = sampling.coords_m / sampling.pupil.diameter_m  # pupil coordinate in units of D
        self._norm = float(np.sum(sampling.aperture))
        # E(u) = Σ A e^{iφ} e^{-2πi u·x / D} / Σ A, separable in rows and columns.
        self.matrix = np.exp(-2j * np.pi * np.outer(self.coords_lod, x_d)) / np.sqrt(self._norm)
        self._mt = np.ascontiguousarray(self.matrix.T.astype(self.dtype))
        yy, xx = np.meshgrid(self.coords_lod, self.coords_lod, indexing="ij")
        self.separation_lod = np.hypot(xx, yy)

    def forward(self, field: np.ndarray) -> np.ndarray:
        """Focal fields (..., n, n) of pupil fields (..., n_px, n_px)."""
        f = np.asarray(field, dtype=self.dtype)
        shape, (ny, nx) = f.shape[:-2], f.shape[-2:]
        f = f.reshape(-1, ny, nx)
        b, n = len(f), self.n
        # Two plain GEMMs (faster than stacked matmul): contract x, then y.
        t = (f.reshape(b * ny, nx) @ self._mt).reshape(b, ny, n)
        t = np.ascontiguousarray(t.transpose(0, 2, 1)).reshape(b * n, ny) @ self._mt
        return t.reshape(b, n, n).transpose(0, 2, 1).reshape(shape + (n, n))


class Imager:
    """Long-exposure PSFs at λ with and without the perfect coronagraph.

    Each frame's element OPD becomes a pupil field ``E = A exp(iφ)``; the coronagraph leaves
    ``E_c = E − c A``. Only ``E_c = A (e^{iφ} − c)`` is transformed (its small values keep
    full relative precision in complex64); the non-coronagraphic focal field is
    ``F(E_c) + c F(A)``, with ``F(A)`` computed once in double precision.

    Parameters
    ----------
    pupil : Pupil
        The telescope pupil and its elements.
    wavelength_m : float
        Imaging wavelength (2.11 µm in §6).
    px_per_element, interpolation : see :class:`PupilSampling`.
    q, r_max_lod : see :class:`FocalPlane`.
    batch : int
        Frames transformed together.
    """

    def __init__(self, pupil: Pupil, wavelength_m: float = WAVELENGTH_M,
                 px_per_element: int = 4, interpolation: str = "nearest", q: int = 4,
                 r_max_lod: float = 16.0, batch: int = 128):
        self.wavelength_m = wavelength_m
        self.sampling = PupilSampling(pupil, px_per_element, interpolation)
        self.coronagraph = PerfectCoronagraph(self.sampling.aperture)
        self.focal = FocalPlane(self.sampling, q, r_max_lod)
        self.batch = int(batch)
        a = self.sampling.aperture
        self.unaberrated = self.focal.matrix @ a @ self.focal.matrix.T  # F(A), complex128
        self._fa32 = self.unaberrated.astype(np.complex64)
        self._a32 = a.astype(np.float32)
        self._a2 = (a**2 / np.sum(a**2)).ravel().astype(np.float64)

    @property
    def separation_lod(self) -> np.ndarray:
        """Separation of each focal pixel from the axis in λ/D."""
        return self.focal.separation_lod

    def focal_fields(self, opd_nm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Focal fields for frames (B, n_elements) in nm.

        Returns the fields without and with the coronagraph, (B, n, n) complex64 each, and
        the coronagraph coefficients ``c`` (B,) (``|c|²`` is the coherent energy fraction).
        """
        s = self.sampling
        k = np.float32(2 * np.pi * 1e-9 / self.wavelength_m)
        phase = k * s.opd_map_nm(np.asarray(opd_nm, dtype=np.float32))
        cos, sin = np.cos(phase), np.sin(phase)
        b = len(phase)
        # c = ⟨E, A⟩ / ⟨A, A⟩, accumulated in double precision.
        a2 = self._a2
        c = (cos.reshape(b, -1) @ a2 + 1j * (sin.reshape(b, -1) @ a2)).astype(complex)
        pupil_c = np.empty(phase.shape, np.complex64)  # A (e^{iφ} − c), in complex64
        a = self._a32
        pupil_c.real = a * (cos - c.real.astype(np.float32)[:, None, None])
        pupil_c.imag = a * (sin - c.imag.astype(np.float32)[:, None, None])
        ec = self.focal.forward(pupil_c)
        full = ec + c.astype(np.complex64)[:, None, None] * self._fa32
        return full, ec, c

    def long_exposures(self, opd_nm: np.ndarray, n_parts: int = 1, frame_step: int = 1,
                       progress: bool = False) -> dict:
        """Mean intensities over consecutive parts of a residual sequence.

        Parameters
        ----------
        opd_nm : ndarray, shape (T, n_elements)
            Residual optical path per element and frame, nm.
        n_parts : int
            Number of equal consecutive parts (2 for the first-half/second-half difference).
        frame_step : int
            Use every ``frame_step``-th frame (subsampling; see docs/paper.md (§6)).
        progress : bool
            Show a tqdm bar.

        Returns
        -------
        dict
            ``"psf"`` and ``"coronagraphic"``: arrays (n_parts, n, n) in contrast units;
            ``"strehl"``: mean ``|c|²`` per part (the coherent energy fraction).
        """
        opd_nm = np.asarray(opd_nm)
        t = opd_nm.shape[0] // n_parts * n_parts
        n = self.focal.n
        psf = np.zeros((n_parts, n, n))
        cor = np.zeros((n_parts, n, n))
        strehl = np.zeros(n_parts)
        per_part = t // n_parts
        starts = [(k, i) for k in range(n_parts)
                  for i in range(k * per_part, (k + 1) * per_part, self.batch * frame_step)]
        it = starts
        if progress:
            from tqdm import tqdm
            it = tqdm(starts, desc="long exposures", unit="batch", leave=False)
        counts = np.zeros(n_parts)
        for k, i in it:
            stop = min(i + self.batch * frame_step, (k + 1) * per_part)
            frames = opd_nm[i:stop:frame_step]
            full, ec, coef = self.focal_fields(frames)
            psf[k] += _intensity_sum(full)
            cor[k] += _intensity_sum(ec)
            strehl[k] += np.sum(np.abs(coef) ** 2)
            counts[k] += len(frames)
        c = counts[:, None, None]
        return {"psf": psf / c, "coronagraphic": cor / c, "strehl": strehl / counts}


def radial_profile(image: np.ndarray, separation_lod: np.ndarray, separations_lod: np.ndarray,
                   width_lod: float = 0.5, statistic: str = "mean") -> np.ndarray:
    """Azimuthal mean (or std) of an image in annuli ``|r − s| ≤ width/2`` around each ``s``."""
    fn = {"mean": np.mean, "std": np.std}[statistic]
    out = np.full(len(separations_lod), np.nan)
    for i, s in enumerate(separations_lod):
        sel = np.abs(separation_lod - s) <= width_lod / 2
        if sel.any():
            out[i] = fn(image[sel])
    return out


def annulus_mean(image: np.ndarray, separation_lod: np.ndarray, r_in_lod: float,
                 r_out_lod: float) -> float:
    """Mean of an image over ``r_in ≤ r ≤ r_out`` (λ/D)."""
    sel = (separation_lod >= r_in_lod) & (separation_lod <= r_out_lod)
    return float(np.mean(image[sel]))


def contrast_noise(first: np.ndarray, second: np.ndarray, separation_lod: np.ndarray,
                   separations_lod: np.ndarray, duration_s: float, target_s: float = 3600.0,
                   width_lod: float = 0.5) -> np.ndarray:
    """1σ contrast noise after PSF subtraction, scaled to an exposure of ``target_s``.

    The paper's §6 method: the azimuthal standard deviation, per annulus, of the difference of
    the long exposures of the two halves of a sequence of total duration ``duration_s``,
    multiplied by ``√(duration_s / target_s)`` (no wavefront correlation beyond the sequence).
    """
    diff = np.asarray(first) - np.asarray(second)
    scale = np.sqrt(duration_s / target_s)
    return scale * radial_profile(diff, separation_lod, separations_lod, width_lod, "std")


def wavefront_correlation(residual: np.ndarray, max_lag: int | None = None) -> np.ndarray:
    """Normalised wavefront cross-product against time interval (§6, the paper's WF correlation).

    ``C(τ) = ⟨r(t)·r(t+τ)⟩_t / ⟨r(t)·r(t)⟩_t``, the dot product running over the pupil elements
    after removing each frame's piston, the mean over all ``t`` with both frames present.

    Parameters
    ----------
    residual : ndarray, shape (T, n_elements)
    max_lag : int, optional
        Largest lag in frames (default ``T // 2``).

    Returns
    -------
    ndarray, shape (max_lag + 1,)
        ``C`` at lags 0, 1, ..., max_lag frames (``C[0] = 1``).
    """
    r = np.asarray(residual, dtype=float)
    r = r - r.mean(axis=1, keepdims=True)
    t = r.shape[0]
    max_lag = t // 2 if max_lag is None else min(int(max_lag), t - 1)
    nfft = 1 << int(np.ceil(np.log2(2 * t - 1)))
    acc = np.zeros(max_lag + 1)
    for j in range(0, r.shape[1], 64):  # chunks of elements bound the FFT memory
        f = np.fft.rfft(r[:, j:j + 64], n=nfft, axis=0)
        acc += np.fft.irfft(np.abs(f) ** 2, n=nfft, axis=0)[:max_lag + 1].sum(axis=1)
    acc /= t - np.arange(max_lag + 1)  # mean over the overlapping frames
    return acc / acc[0]


def decorrelation_time(correlation: np.ndarray, frame_s: float = 1e-3,
                       threshold: float = np.exp(-1)) -> float:
    """First time interval where the correlation drops below ``threshold`` (1/e), in s.

    Linear interpolation between the two lags that bracket the crossing; NaN if it never
    crosses.
    """
    c = np.asarray(correlation)
    below = np.nonzero(c < threshold)[0]
    if len(below) == 0:
        return float("nan")
    k = below[0]
    if k == 0:
        return 0.0
    frac = (c[k - 1] - threshold) / (c[k - 1] - c[k])
    return float((k - 1 + frac) * frame_s)


def _intensity_sum(field: np.ndarray) -> np.ndarray:
    """Σ_frames |E|² (float32 within a batch, returned as float64)."""
    return np.einsum("bij,bij->ij", field.real, field.real, dtype=np.float32).astype(float) \
        + np.einsum("bij,bij->ij", field.imag, field.imag, dtype=np.float32).astype(float)


def _annulus(n: int, obstruction: float, supersampling: int) -> np.ndarray:
    """Grey annulus of outer diameter ``n`` pixels (pixel-area fractions)."""
    s = supersampling
    c = (np.arange(n * s) - (n * s - 1) / 2) / (n * s / 2)  # in units of the outer radius
    r = np.hypot(*np.meshgrid(c, c))
    inside = (r <= 1.0) & (r >= obstruction)
    return inside.reshape(n, s, n, s).mean(axis=(1, 3))


def _nearest_element_fill(pupil: Pupil) -> np.ndarray:
    """For each cell of the n_across² grid (row-major), the index of the nearest element."""
    n = pupil.n_across
    cells = np.argwhere(np.ones((n, n), bool))
    d = ((cells[:, None, :] - pupil.grid_index[None, :, :]) ** 2).sum(axis=-1)
    return np.argmin(d, axis=1)


def _interp_matrix(n_across: int, k: int, interpolation: str) -> np.ndarray:
    """1D map (n_across·k, n_across) from element values to pixel values."""
    pos = (np.arange(n_across * k) + 0.5) / k - 0.5  # pixel centres in element-index units
    if interpolation == "nearest":
        m = np.zeros((n_across * k, n_across))
        m[np.arange(n_across * k), np.arange(n_across * k) // k] = 1.0
        return m
    pos = np.clip(pos, 0, n_across - 1)
    m = np.maximum(0.0, 1.0 - np.abs(pos[:, None] - np.arange(n_across)[None, :]))
    return m
