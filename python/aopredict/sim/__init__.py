"""Simulated disturbances and measurements (paper §4–§6)."""
from .tiptilt import LineVibrations, photon_noise_mas
from .tiptilt import (Accelerometer, TipTiltSensor, Transients, magnitude_noise_mas,
                      photons_per_frame)
from .imaging import FocalPlane, Imager, PerfectCoronagraph, PupilSampling
from .atmosphere import PAPER_PROFILE, FrozenFlowAtmosphere, Layer, rms_nm, scale_to_rms_nm
from .frozen_flow import FrozenFlowLayer
from .evolving import Boiling, EvolvingAtmosphere, LayerOnset, WindChange
from .paper_phase import paper_phase_nm

__all__ = ["LineVibrations", "photon_noise_mas"]
__all__ += ["Accelerometer", "TipTiltSensor", "Transients", "magnitude_noise_mas",
            "photons_per_frame"]
__all__ += ["FocalPlane", "Imager", "PerfectCoronagraph", "PupilSampling"]

__all__ += ["Layer", "PAPER_PROFILE", "FrozenFlowAtmosphere", "FrozenFlowLayer", "rms_nm",
            "scale_to_rms_nm"]
__all__ += ["Boiling", "EvolvingAtmosphere", "LayerOnset", "WindChange", "paper_phase_nm"]
