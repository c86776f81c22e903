"""Simulated disturbances and measurements (paper §4–§6)."""
from .tiptilt import LineVibrations, photon_noise_mas

__all__ = ["LineVibrations", "photon_noise_mas"]
