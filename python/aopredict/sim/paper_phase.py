"""The §5 open-loop phase, the one recipe: the table 1 profile in frozen flow (or changing,
with :mod:`aopredict.sim.evolving`), scaled to the paper's "2 µm RMS input"."""
from __future__ import annotations

import numpy as np

from .atmosphere import PAPER_PROFILE, FrozenFlowAtmosphere, rms_nm
from .pupil import Pupil

__all__ = ["paper_phase_nm"]


def paper_phase_nm(pupil: Pupil, duration_s: float, rate_hz: float = 1000.0,
                   r0_m: float = 0.2, seed: int = 1, input_rms_nm: float | None = 2000.0,
                   wind_change=None, boiling=None, onsets=(), directions_rad=None) -> np.ndarray:
    """The paper's §5 open-loop phase on ``pupil`` (Guyon & Males 2017, §5.1, table 1).

    Parameters
    ----------
    pupil : Pupil
        The elements.
    duration_s, rate_hz : float
        Sequence length in s and frame rate in Hz.
    r0_m : float
        Fried parameter at 0.5 µm, m.
    seed : int
        Atmosphere seed.
    input_rms_nm : float or None
        Piston-removed RMS of the sequence, nm (None: unscaled). With ``onsets`` it is
        measured on the frames before the first layer appears (an onset adds turbulence).
    wind_change, boiling, onsets : optional
        :class:`~aopredict.sim.evolving.WindChange`, :class:`~aopredict.sim.evolving.Boiling`
        and :class:`~aopredict.sim.evolving.LayerOnset` s: the profile changes during the run
        (:class:`~aopredict.sim.evolving.EvolvingAtmosphere`).
    directions_rad : array_like (n_directions, 2), optional
        Sky directions (θx, θy) in rad: the same atmosphere seen in each, with the layers at
        the altitudes of :data:`~aopredict.sim.atmosphere.PAPER_PROFILE` (anisoplanatism;
        frozen flow only). All are scaled by the factor that brings the first to
        ``input_rms_nm``.

    Returns
    -------
    ndarray (round(duration_s · rate_hz), n_elements) float32, nm; with ``directions_rad``,
    (n_directions, round(duration_s · rate_hz), n_elements).

    Notes
    -----
    Generated in float64 and scaled there. The whole duration is generated at once (the
    screens are sized for the run, so chunks would not join).
    """
    n_frames = int(round(duration_s * rate_hz))
    if n_frames < 1:
        raise ValueError(f"duration_s · rate_hz must be ≥ 1 frame, got {duration_s}, {rate_hz}")
    if directions_rad is not None:
        if wind_change is not None or boiling is not None or onsets:
            raise ValueError("directions_rad is for frozen flow: not with wind_change, "
                             "boiling or onsets")
        phases = FrozenFlowAtmosphere(pupil, PAPER_PROFILE, r0_m=r0_m, rate_hz=rate_hz,
                                      seed=seed, directions_rad=directions_rad
                                      ).direction_phases_nm(n_frames)
        if input_rms_nm is not None:
            phases *= input_rms_nm / rms_nm(phases[0], remove_piston=True)
        return phases.astype(np.float32)
    if wind_change is None and boiling is None and not onsets:
        atmosphere = FrozenFlowAtmosphere(pupil, PAPER_PROFILE, r0_m=r0_m, rate_hz=rate_hz,
                                          seed=seed)
    else:
        from .evolving import EvolvingAtmosphere

        atmosphere = EvolvingAtmosphere(pupil, PAPER_PROFILE, r0_m=r0_m, rate_hz=rate_hz,
                                        seed=seed, wind_change=wind_change, boiling=boiling,
                                        onsets=onsets)
    phase = atmosphere.phases_nm(n_frames)
    if input_rms_nm is not None:
        before = min([int(o.start_s * rate_hz) for o in onsets] + [n_frames])
        reference = phase[:before] if before >= 1 else phase
        phase *= input_rms_nm / rms_nm(reference, remove_piston=True)
    return phase.astype(np.float32)
