"""Turbulence that changes during a run: winds that turn and change speed, boiling, and
layers that appear (issue 9, point 6).

:class:`~aopredict.sim.atmosphere.FrozenFlowAtmosphere` is exact frozen flow under a constant
wind, computed by one FFT per element along the wind. A wind that turns has no such axis, so
here each layer is a sum of plane waves of fixed 2-D spatial frequencies ``f_k``, evaluated
at the screen's displacement ``s(t)``, the running sum of the wind::

    φ(x, t) = Re Σ_k c_k(t) · a_k · exp(2πi f_k·(x − s(t)))

- **Spectrum.** The ``f_k`` tile a log-polar grid from ``1/largest_scale`` to the cutoff
  (``3/pitch``, as the frozen-flow layers), one random point per cell (stratified sampling);
  ``a_k² = Φ(f_k) · cell area`` with the Von Kármán Φ of :mod:`.vonkarman`, times the element
  average ``sinc(p fx) sinc(p fy)``. With complex Gaussian ``c_k`` the field is Gaussian, with
  the quadrature's covariance: :meth:`EvolvingAtmosphere.expected_rms_nm` is exact for it.
- **Frozen flow** is exact for any path ``s(t)``: no screen, no interpolation, no wrap-around.
- **Boiling** renews a fraction β of each wave's power as a complex Ornstein–Uhlenbeck process
  of time constant τ: ``c_k(t) = √(1−β) ξ_k + √β η_k(t)``, so the field's correlation at a
  fixed point decays to ``1 − β`` as ``β e^(−Δt/τ)`` (without wind).
- **A layer that appears** is multiplied by a linear ramp from 0 at its start to 1 after its
  ramp time.

A plane-wave sum has a line spectrum in time at constant wind (one line per wave, ~1000 per
layer by default); the frozen-flow FFT is continuous to the run's resolution. Use
:class:`FrozenFlowAtmosphere` for stationary runs and this class when the turbulence changes.
Cost: one complex product per wave, element and frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from .atmosphere import PAPER_PROFILE, Layer
from .pupil import Pupil
from .vonkarman import von_karman_psd

#: Frames computed at a time (transient memory ~ frames × waves × 16 bytes).
CHUNK_FRAMES = 1024


def _finite(value, name: str, low: float | None = None, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or (low is not None and (
                value <= low if strict else value < low)):
        bound = "" if low is None else f" {'>' if strict else '≥'} {low:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class WindChange:
    """Every layer's wind turns by ``rotation_rad`` and its speed is multiplied by
    ``speed_factor``, both as linear ramps from ``start_s`` over ``duration_s`` (seconds),
    then held."""

    start_s: float
    duration_s: float
    rotation_rad: float = 0.0
    speed_factor: float = 1.0

    def __post_init__(self):
        _finite(self.start_s, "start_s", 0.0)
        _finite(self.duration_s, "duration_s", 0.0)
        _finite(self.rotation_rad, "rotation_rad")
        _finite(self.speed_factor, "speed_factor", 0.0)

    def progress(self, t_s: np.ndarray) -> np.ndarray:
        """Fraction of the change done at times ``t_s`` (0 before, 1 after)."""
        t = np.asarray(t_s, dtype=float) - self.start_s
        if self.duration_s == 0:
            return (t >= 0).astype(float)
        return np.clip(t / self.duration_s, 0.0, 1.0)


@dataclass(frozen=True)
class Boiling:
    """A ``fraction`` of each layer's power renewed with time constant ``time_constant_s``."""

    fraction: float
    time_constant_s: float

    def __post_init__(self):
        if not 0.0 <= _finite(self.fraction, "fraction", 0.0) <= 1.0:
            raise ValueError(f"fraction must be in [0, 1], got {self.fraction!r}")
        _finite(self.time_constant_s, "time_constant_s", 0.0, strict=True)


@dataclass(frozen=True)
class LayerOnset:
    """A layer absent until ``start_s``, ramped linearly to its full strength over
    ``ramp_s`` (seconds). Its ``cn2_fraction`` is relative to the profile present from the
    start: it adds turbulence (the total r0 falls)."""

    layer: Layer
    start_s: float
    ramp_s: float = 0.0

    def __post_init__(self):
        _finite(self.start_s, "start_s", 0.0)
        _finite(self.ramp_s, "ramp_s", 0.0)
        _finite(self.layer.cn2_fraction, "cn2_fraction", 0.0, strict=True)
        _finite(self.layer.speed_mps, "speed_mps", 0.0)
        _finite(self.layer.direction_rad, "direction_rad")
        if not self.layer.outer_scale_m > 0:  # inf (Kolmogorov) is allowed
            raise ValueError(f"outer_scale_m must be > 0, got {self.layer.outer_scale_m!r}")

    def envelope(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float) - self.start_s
        if self.ramp_s == 0:
            return (t >= 0).astype(float)
        return np.clip(t / self.ramp_s, 0.0, 1.0)


class EvolvingAtmosphere:
    """Multi-layer turbulence over the pupil's elements, with changing wind, boiling and
    layers that appear.

    Parameters
    ----------
    pupil : Pupil
        The elements (squares of side ``pupil.pitch_m``).
    layers : sequence of Layer
        The profile present from the start; default the paper's table 1.
    r0_m : float
        Fried parameter of ``layers`` at ``wavelength_m`` (m); layer i has
        ``r0 · fraction_i^(−3/5)`` with the fractions normalised over ``layers``.
    wavelength_m : float
        The wavelength ``r0_m`` refers to; outputs are optical path (nm), achromatic.
    rate_hz : float
        Frame rate (Hz).
    seed : int
        Layer i draws from ``numpy.random.default_rng([seed, i])``, onset j from
        ``[seed, 1000 + j]``: adding an onset leaves the other layers unchanged.
    wind_change : WindChange, optional
        Applied to every layer (the onsets too).
    boiling : Boiling, optional
        Applied to every layer.
    onsets : sequence of LayerOnset
        Layers that appear during the run.
    radial_cells, angular_cells : int
        Cells of the log-polar frequency grid per layer (waves per layer = their product).
    element_average : bool
        Average over the element squares (as a WFS measures) or sample at their centres.
    max_frequency_per_m : float, optional
        Spatial-frequency cutoff; default ``3 / pupil.pitch_m``.
    """

    def __init__(self, pupil: Pupil | None = None, layers=PAPER_PROFILE, r0_m: float = 0.2,
                 wavelength_m: float = 0.5e-6, rate_hz: float = 1000.0, seed: int = 0,
                 wind_change: WindChange | None = None, boiling: Boiling | None = None,
                 onsets=(), radial_cells: int = 40, angular_cells: int = 24,
                 element_average: bool = True, max_frequency_per_m: float | None = None):
        self.pupil = pupil if pupil is not None else Pupil()
        self.layers = tuple(layers)
        self.onsets = tuple(onsets)
        fractions = np.array([la.cn2_fraction for la in self.layers], dtype=float)
        if not self.layers or np.any(~(fractions > 0)):
            raise ValueError("need at least one layer, each with cn2_fraction > 0")
        for name, obj, kind in (("wind_change", wind_change, WindChange),
                                ("boiling", boiling, Boiling)):
            if obj is not None and not isinstance(obj, kind):
                raise TypeError(f"{name} must be a {kind.__name__} or None, got {obj!r}")
        if not all(isinstance(o, LayerOnset) for o in self.onsets):
            raise TypeError("onsets must be LayerOnset instances")
        if int(radial_cells) < 1 or int(angular_cells) < 1:
            raise ValueError("radial_cells and angular_cells must be ≥ 1")
        self.r0_m = _finite(r0_m, "r0_m", 0.0, strict=True)
        self.wavelength_m = _finite(wavelength_m, "wavelength_m", 0.0, strict=True)
        self.rate_hz = _finite(rate_hz, "rate_hz", 0.0, strict=True)
        self.seed, self.wind_change, self.boiling = int(seed), wind_change, boiling
        self.element_average = bool(element_average)
        self.max_frequency_per_m = float(max_frequency_per_m or 3.0 / self.pupil.pitch_m)
        total = fractions.sum()
        for la in self.layers:
            LayerOnset(la, 0.0)  # the same checks of speed, direction and outer scale
        all_layers = self.layers + tuple(o.layer for o in self.onsets)
        self.layer_r0_m = np.array([self.r0_m * (la.cn2_fraction / total) ** (-3 / 5)
                                    for la in all_layers])
        extent = np.ptp(self.pupil.centres_m, axis=0).max() + self.pupil.pitch_m
        self._waves = []
        for i, (la, r0) in enumerate(zip(all_layers, self.layer_r0_m)):
            key = [self.seed, i] if i < len(self.layers) else [self.seed, 1000 + i - len(
                self.layers)]
            rng = np.random.default_rng(key)
            largest = 4.0 * max(la.outer_scale_m if math.isfinite(la.outer_scale_m) else 0.0,
                                extent)
            if not self.max_frequency_per_m > 1.0 / largest:
                raise ValueError(f"max_frequency_per_m must exceed 1/{largest:g} m, got "
                                 f"{self.max_frequency_per_m!r}")
            self._waves.append(self._layer_waves(la, r0, 1.0 / largest, int(radial_cells),
                                                 int(angular_cells), rng))

    @property
    def nm_per_rad(self) -> float:
        """Optical path in nm per radian of phase at the reference wavelength."""
        return self.wavelength_m * 1e9 / (2 * np.pi)

    def _layer_waves(self, layer: Layer, r0_m: float, f_min: float, n_r: int, n_a: int,
                     rng: np.random.Generator) -> dict:
        """Frequencies (K, 2), element-filtered amplitudes (K,) and the static Gaussian
        coefficients (K,) of one layer."""
        f_max = self.max_frequency_per_m
        edges = np.geomspace(f_min, f_max, n_r + 1)
        lo, hi = edges[:-1, None], edges[1:, None]
        u = rng.uniform(size=(2, n_r, n_a))
        radius = np.exp(np.log(lo) + u[0] * np.log(hi / lo))  # uniform in ln f within a cell
        angle = (np.arange(n_a)[None, :] + u[1]) * (2 * np.pi / n_a)
        f = np.stack([radius * np.cos(angle), radius * np.sin(angle)], -1).reshape(-1, 2)
        # ∫_cell Φ d²f = ∫ Φ f² d(ln f) dθ: one ln-uniform point estimates it without bias.
        weight = radius**2 * np.log(hi / lo) * (2 * np.pi / n_a)
        power = von_karman_psd(radius.ravel(), r0_m, layer.outer_scale_m) * weight.ravel()
        amp = np.sqrt(power)
        if self.element_average:
            p = self.pupil.pitch_m
            amp = amp * np.sinc(p * f[:, 0]) * np.sinc(p * f[:, 1])
        # E|c|² = 2: the real part of c·a·e^{iθ} has variance a² (the wave stands for ±f).
        coeff = rng.standard_normal(len(amp)) + 1j * rng.standard_normal(len(amp))
        return {"f": f, "amp": amp, "coeff": coeff, "layer": layer,
                "noise_key": rng.integers(2**63)}

    def expected_rms_nm(self, remove_piston: bool = False, onsets: bool = False) -> float:
        """Ensemble RMS (nm) of the element values, as :func:`~.atmosphere.rms_nm` measures
        it: exact for the quadrature, with or without the onset layers at full strength."""
        n = len(self.layers) + (len(self.onsets) if onsets else 0)
        var = 0.0
        for waves in self._waves[:n]:
            a2 = waves["amp"] ** 2
            if remove_piston:
                mean = np.exp(2j * np.pi * self.pupil.centres_m @ waves["f"].T).mean(0)
                a2 = a2 * (1.0 - np.abs(mean) ** 2)
            var += float(np.sum(a2))
        return math.sqrt(var) * self.nm_per_rad

    def wind(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Speed factor and added rotation (rad) of every layer's wind at times ``t_s``."""
        t = np.asarray(t_s, dtype=float)
        if self.wind_change is None:
            return np.ones_like(t), np.zeros_like(t)
        g = self.wind_change.progress(t)
        return 1.0 + g * (self.wind_change.speed_factor - 1.0), g * self.wind_change.rotation_rad

    def displacement_m(self, layer: Layer, n_frames: int) -> np.ndarray:
        """Screen displacement ``s(t)`` (m) of a layer at frames 0..n−1, shape (n, 2):
        ``s(0) = 0``, ``s(t+1) = s(t) + v(t)/rate``."""
        t_s = np.arange(n_frames) / self.rate_hz
        factor, rotation = self.wind(t_s)
        theta = layer.direction_rad + rotation
        v = layer.speed_mps * factor[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)
        s = np.zeros((n_frames, 2))
        np.cumsum(v[:-1] / self.rate_hz, axis=0, out=s[1:])
        return s

    def phases_nm(self, n_frames: int, dtype=np.float64) -> np.ndarray:
        """Optical path (nm) summed over layers, shape (n_frames, n_elements)."""
        n_frames = int(n_frames)
        if n_frames < 1:
            raise ValueError("n_frames must be >= 1")
        out = np.zeros((n_frames, self.pupil.n_elements))
        t_s = np.arange(n_frames) / self.rate_hz
        onset_of = {len(self.layers) + j: o for j, o in enumerate(self.onsets)}
        for i, waves in enumerate(self._waves):
            envelope = onset_of[i].envelope(t_s) if i in onset_of else None
            self._add_layer(out, waves, envelope)
        return np.ascontiguousarray(out, dtype=dtype)

    def _add_layer(self, out: np.ndarray, waves: dict, envelope: np.ndarray | None) -> None:
        n_frames = len(out)
        f, amp = waves["f"], waves["amp"]
        # Spatial part at each element (n_el, K), amplitudes and nm folded in.
        spatial = (np.exp(2j * np.pi * self.pupil.centres_m @ f.T) * (amp * self.nm_per_rad)
                   ).astype(np.complex64)
        s = self.displacement_m(waves["layer"], n_frames)
        beta = 0.0 if self.boiling is None else self.boiling.fraction
        static = (math.sqrt(1.0 - beta) * waves["coeff"]).astype(np.complex64)
        if beta > 0:
            rho = math.exp(-1.0 / (self.boiling.time_constant_s * self.rate_hz))
            noise_rng = np.random.default_rng(waves["noise_key"])
            # η(0) as ξ (stationary from the start); innovations keep E|η|² = 2.
            state = noise_rng.standard_normal(len(amp)) + 1j * noise_rng.standard_normal(len(amp))
        for a in range(0, n_frames, CHUNK_FRAMES):
            b = min(a + CHUNK_FRAMES, n_frames)
            turns = s[a:b] @ f.T  # f·s(t) in cycles, float64, then its fraction in float32
            turns -= np.floor(turns)
            angle = turns.astype(np.float32) * np.float32(-2 * np.pi)
            time_part = np.empty(angle.shape, np.complex64)
            np.cos(angle, out=time_part.real)
            np.sin(angle, out=time_part.imag)
            if beta > 0:
                innov = (noise_rng.standard_normal((b - a, len(amp)))
                         + 1j * noise_rng.standard_normal((b - a, len(amp)))) * math.sqrt(
                    1 - rho**2)
                innov[0] += rho * state
                eta = scipy.signal.lfilter([1.0], [1.0, -rho], innov, axis=0)
                state = eta[-1]
                time_part *= (static + math.sqrt(beta) * eta).astype(np.complex64)
            else:
                time_part *= static
            if envelope is not None:
                time_part *= envelope[a:b, None].astype(np.float32)
            out[a:b] += (time_part @ spatial.T).real
