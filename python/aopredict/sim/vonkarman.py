"""Von Kármán turbulence statistics: phase spectrum, covariance and structure function.

All phases are in radians at the wavelength that ``r0_m`` refers to. The spectrum is

    Φ(f) = c · r0^(−5/3) · (f² + 1/L0²)^(−11/6)    [rad² m²],  c = 0.022896...

with ``f`` the spatial frequency in cycles per metre and ``L0`` the outer scale.
"""
from __future__ import annotations

import numpy as np
from scipy.special import gamma, kv

#: Spectrum constant c: Γ(11/6)² / (2 π^(11/3)) · (24/5 · Γ(6/5))^(5/6) ≈ 0.0229.
PSD_CONSTANT = gamma(11 / 6) ** 2 / (2 * np.pi ** (11 / 3)) * (24 / 5 * gamma(6 / 5)) ** (5 / 6)


def von_karman_psd(f_per_m, r0_m: float, outer_scale_m: float = np.inf):
    """Phase power spectral density Φ(f) in rad² m² (2D, per unit area of frequency)."""
    f2 = np.asarray(f_per_m, dtype=float) ** 2 + 1.0 / outer_scale_m**2
    with np.errstate(divide="ignore"):
        return PSD_CONSTANT * r0_m ** (-5 / 3) * f2 ** (-11 / 6)


def von_karman_variance(r0_m: float, outer_scale_m: float) -> float:
    """Point phase variance in rad²: ``6/5 · π · c · (L0/r0)^(5/3)`` ≈ 0.0863 (L0/r0)^(5/3)."""
    return 1.2 * np.pi * PSD_CONSTANT * (outer_scale_m / r0_m) ** (5 / 3)


def von_karman_covariance(r_m, r0_m: float, outer_scale_m: float):
    """Phase covariance B(r) in rad², via the modified Bessel function K_5/6."""
    r = np.asarray(r_m, dtype=float)
    z = 2 * np.pi * np.maximum(r, 1e-300) / outer_scale_m
    # B(r) = σ² · 2^(1/6) / Γ(5/6) · z^(5/6) K_5/6(z); z^(5/6) K_5/6(z) → 2^(-1/6) Γ(5/6) at 0.
    b = 2 ** (1 / 6) / gamma(5 / 6) * z ** (5 / 6) * kv(5 / 6, z)
    return von_karman_variance(r0_m, outer_scale_m) * np.where(r > 0, b, 1.0)


def von_karman_structure_function(r_m, r0_m: float, outer_scale_m: float = np.inf):
    """Phase structure function D(r) = ⟨(φ(x) − φ(x + r))²⟩ in rad².

    With an infinite outer scale this is Kolmogorov's ``6.88 (r/r0)^(5/3)``.
    """
    r = np.asarray(r_m, dtype=float)
    if np.isinf(outer_scale_m):
        return 2 * (24 / 5 * gamma(6 / 5)) ** (5 / 6) * (r / r0_m) ** (5 / 3)
    return 2 * (von_karman_variance(r0_m, outer_scale_m)
                - von_karman_covariance(r, r0_m, outer_scale_m))
