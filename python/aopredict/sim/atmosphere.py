"""Multi-layer frozen-flow atmosphere seen by the pupil's elements (paper §5.1, table 1).

Each layer is a Von Kármán screen carried by its own wind (:class:`FrozenFlowLayer`): exact
translation, exact element-area averages, no wrap-around within a run. See ``frozen_flow.py``
for the method.

The paper (§5.1) leaves out "spatial frequencies beyond the reach of the 400-element wavefront
corrector": the wavefront is discretised into the elements. We model this as a WFS does: each
value is the optical path averaged over its element's square (a sinc filter of the spectrum),
and spatial frequencies above ``3/pitch`` are dropped (negligible after the average). Power
between the elements' Nyquist frequency and the cutoff still aliases into the element values,
as it would in a real WFS.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .frozen_flow import FrozenFlowLayer
from .pupil import Pupil


@dataclass(frozen=True)
class Layer:
    """One turbulent layer.

    Parameters
    ----------
    cn2_fraction : float
        Share of the integrated Cn² (the fractions of a profile add to 1).
    speed_mps : float
        Wind speed in m/s.
    direction_rad : float
        Wind direction in the pupil x/y frame; the screen moves toward ``(cos θ, sin θ)``.
    outer_scale_m : float
        Von Kármán outer scale in metres.
    altitude_m : float
        Height above the telescope in metres: a direction θ (rad) off axis sees the layer
        shifted by ``altitude_m · θ`` (anisoplanatism). Only used off axis.
    """

    cn2_fraction: float
    speed_mps: float
    direction_rad: float
    outer_scale_m: float
    altitude_m: float = 0.0


#: The seven layers of the paper's table 1. The table gives no altitudes; off axis we use
#: those of the seven-layer Mauna Kea model (0, 0.5, 1, 2, 4, 8 and 16 km, in table order).
PAPER_PROFILE = (
    Layer(0.672, 6.5, 1.47, 2.0, 0.0),
    Layer(0.051, 6.55, 1.57, 20.0, 500.0),
    Layer(0.028, 6.6, 1.67, 20.0, 1000.0),
    Layer(0.106, 6.7, 1.77, 20.0, 2000.0),
    Layer(0.080, 22.0, 3.1, 30.0, 4000.0),
    Layer(0.052, 9.5, 3.2, 40.0, 8000.0),
    Layer(0.012, 5.6, 3.3, 40.0, 16000.0),
)


class FrozenFlowAtmosphere:
    """Frozen-flow turbulence averaged over each pupil element, summed over layers.

    Parameters
    ----------
    pupil : Pupil
        The elements (squares of side ``pupil.pitch_m`` at ``pupil.centres_m``).
    layers : sequence of Layer
        The profile; default the paper's table 1.
    r0_m : float
        Total Fried parameter at ``wavelength_m``; layer i has ``r0 · fraction_i^(−3/5)``.
    wavelength_m : float
        The wavelength ``r0_m`` refers to. Outputs are optical path, achromatic.
    rate_hz : float
        Frame rate.
    seed : int
        Layer i draws from ``numpy.random.default_rng([seed, i])``: each call with the same
        ``n_frames`` returns the same sequence (the screens are sized for the run, so a
        different ``n_frames`` gives a different realisation).
    element_average : bool
        Average over element squares (True, as a WFS measures) or sample at their centres.
    max_frequency_per_m : float, optional
        Spatial-frequency cutoff; default ``3 / pupil.pitch_m``.
    directions_rad : array_like (n_directions, 2), optional
        Sky directions ``(θx, θy)`` in radians from the axis: each layer is one screen seen by
        the pupil's elements in every direction (shifted by ``altitude_m · θ``), so the
        directions' sequences are correlated as on the sky (:meth:`direction_phases_nm`).
        Default: the axis alone. :meth:`phases_nm` returns the first direction.
    """

    def __init__(self, pupil: Pupil | None = None, layers=PAPER_PROFILE, r0_m: float = 0.2,
                 wavelength_m: float = 0.5e-6, rate_hz: float = 1000.0, seed: int = 0,
                 element_average: bool = True, max_frequency_per_m: float | None = None,
                 directions_rad=((0.0, 0.0),)):
        self.pupil = pupil if pupil is not None else Pupil()
        self.layers = tuple(layers)
        self.directions_rad = np.asarray(directions_rad, dtype=float).reshape(-1, 2)
        if not len(self.directions_rad) or not np.isfinite(self.directions_rad).all():
            raise ValueError("directions_rad must be finite (θx, θy) pairs, at least one")
        if not all(np.isfinite(la.altitude_m) and la.altitude_m >= 0 for la in self.layers):
            raise ValueError("layer altitudes must be finite and >= 0")
        fractions = np.array([la.cn2_fraction for la in self.layers], dtype=float)
        if not self.layers or np.any(fractions <= 0):
            raise ValueError("need at least one layer, each with cn2_fraction > 0")
        self.r0_m, self.wavelength_m = float(r0_m), float(wavelength_m)
        self.rate_hz, self.seed = float(rate_hz), int(seed)
        # Normalise so that the layers add up to r0 even if the fractions don't sum to 1.
        self.layer_r0_m = self.r0_m * (fractions / fractions.sum()) ** (-3 / 5)
        self._layers = [
            FrozenFlowLayer(np.concatenate([self.pupil.centres_m + la.altitude_m * d
                                            for d in self.directions_rad]),
                            self.pupil.pitch_m, r0, la.outer_scale_m,
                            la.speed_mps, la.direction_rad, rate_hz, element_average,
                            max_frequency_per_m)
            for r0, la in zip(self.layer_r0_m, self.layers)]

    @property
    def nm_per_rad(self) -> float:
        """Optical path in nm per radian of phase at the reference wavelength."""
        return self.wavelength_m * 1e9 / (2 * np.pi)

    def layer_phases_nm(self, layer_index: int, n_frames: int, dtype=np.float64) -> np.ndarray:
        """Optical path (nm) of one layer in the first direction, shape (n_frames, n_elements)."""
        return self._run([layer_index], n_frames, dtype)[0]

    def phases_nm(self, n_frames: int, dtype=np.float64) -> np.ndarray:
        """Optical path (nm) summed over layers in the first direction (the axis by default),
        shape (n_frames, n_elements)."""
        return self._run(range(len(self._layers)), n_frames, dtype)[0]

    def direction_phases_nm(self, n_frames: int, dtype=np.float64) -> np.ndarray:
        """Optical path (nm) summed over layers in each of ``directions_rad``, shape
        (n_directions, n_frames, n_elements)."""
        return self._run(range(len(self._layers)), n_frames, dtype)

    def expected_rms_nm(self, remove_piston: bool = False) -> float:
        """Ensemble RMS (nm) of the element values, as :func:`rms_nm` measures it (theory for
        the simulated spectrum; it scales as r0^(−5/6))."""
        first = slice(0, self.pupil.n_elements)  # the first direction's elements
        var = sum(la.expected_variance_rad2(remove_piston, first) for la in self._layers)
        return float(np.sqrt(var) * self.nm_per_rad)

    def _run(self, indices, n_frames: int, dtype) -> np.ndarray:
        if n_frames < 1:
            raise ValueError("n_frames must be >= 1")
        m, n_dir = self.pupil.n_elements, len(self.directions_rad)
        out = np.zeros((n_dir * m, n_frames))  # element-major while summing
        for i in indices:
            rng = np.random.default_rng([self.seed, i])
            self._layers[i].add_sequence(out, rng, scale=self.nm_per_rad)
        return np.ascontiguousarray(out.reshape(n_dir, m, n_frames).transpose(0, 2, 1),
                                    dtype=dtype)


def rms_nm(phases_nm: np.ndarray, remove_piston: bool = False) -> float:
    """RMS over frames and elements; with ``remove_piston`` each frame's mean is removed."""
    x = np.asarray(phases_nm, dtype=float)
    if remove_piston:
        x = x - x.mean(axis=-1, keepdims=True)
    return float(np.sqrt(np.mean(x**2)))


def scale_to_rms_nm(phases_nm: np.ndarray, target_rms_nm: float,
                    remove_piston: bool = False) -> np.ndarray:
    """The sequence scaled so that :func:`rms_nm` equals ``target_rms_nm`` (e.g. 2000 nm,
    the paper's "2 µm RMS input"). Frozen flow is linear, so scaling keeps it exact; it is the
    same as changing r0 by the factor^(−6/5)."""
    return np.asarray(phases_nm) * (target_rms_nm / rms_nm(phases_nm, remove_piston))
