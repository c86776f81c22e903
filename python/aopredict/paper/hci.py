"""§6: high-contrast imaging with the §5 residuals (paper figures 5 and 6).

Long exposures at 2.11 µm with and without a perfect coronagraph, the 1 h contrast noise after
PSF subtraction (first half minus second half of the sequence), and the wavefront correlation
against time interval. See docs/paper.md (§6) for the choices.
"""
from __future__ import annotations

import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..sim.imaging import (Imager, annulus_mean, contrast_noise, decorrelation_time,  # noqa: E402
                           radial_profile, wavefront_correlation)
from ..sim.pupil import Pupil  # noqa: E402
from .report import Result  # noqa: E402

SECTION = "§6"
HOUR_S = 3600.0


def run(residual_integrator_nm: np.ndarray, residual_predictive_nm: np.ndarray, pupil: Pupil,
        out_dir, quick: bool = False, rate_hz: float = 1000.0,
        open_loop_nm: np.ndarray | None = None, progress: bool = True
        ) -> tuple[list[Result], dict]:
    """Figures 5 and 6 and the §6 numbers from two residual sequences.

    Parameters
    ----------
    residual_integrator_nm, residual_predictive_nm : ndarray, shape (T, n_elements)
        Closed-loop residual optical path per element and frame, nm (every frame is used).
    pupil : Pupil
        The pupil the elements belong to.
    out_dir : path
        Where the PNG figures go.
    quick : bool
        Coarser focal sampling (2 px per λ/D instead of 4); all frames are still used.
    rate_hz : float
        Frame rate; sets the sequence duration (for the 1 h scaling) and the time axis.
    open_loop_nm : ndarray, optional
        Open-loop input, drawn in the correlation figure if given.
    progress : bool
        tqdm bars for the long exposures.

    Returns
    -------
    results : list of Result
    data : dict
        Images, profiles, correlation curves and timings.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    imager = Imager(pupil, q=2 if quick else 4, r_max_lod=16.0)
    sep_map = imager.separation_lod
    seps = np.arange(0.5, 15.51, 0.25)
    cases = {"integrator": residual_integrator_nm, "predictive": residual_predictive_nm}
    data: dict = {"separations_lod": seps, "coords_lod": imager.focal.coords_lod,
                  "timing_s": {}}
    for name, res in cases.items():
        t1 = time.perf_counter()
        le = imager.long_exposures(res, n_parts=2, progress=progress)
        duration_s = 2 * (len(res) // 2) / rate_hz
        d = {"strehl": float(le["strehl"].mean()), "duration_s": duration_s}
        for kind in ("psf", "coronagraphic"):
            halves = le[kind]
            image = halves.mean(axis=0)
            d[f"{kind}_image"] = image
            d[f"{kind}_raw"] = radial_profile(image, sep_map, seps)
            d[f"{kind}_noise_1h"] = contrast_noise(halves[0], halves[1], sep_map, seps,
                                                   duration_s, HOUR_S)
        data[name] = d
        data["timing_s"][f"images_{name}"] = time.perf_counter() - t1

    t1 = time.perf_counter()
    max_lag = min(len(residual_integrator_nm) // 2, int(5 * rate_hz))
    corr = {name: wavefront_correlation(res, max_lag) for name, res in cases.items()}
    if open_loop_nm is not None:
        corr["open loop"] = wavefront_correlation(open_loop_nm, max_lag)
    tau_s = {name: decorrelation_time(c, 1.0 / rate_hz) for name, c in corr.items()}
    data["correlation"], data["decorrelation_time_s"] = corr, tau_s
    data["timing_s"]["correlation"] = time.perf_counter() - t1

    _images_figure(data, out / "hci_contrast_images.png")
    _profiles_figure(data, "noise_1h", "1σ contrast noise, 1 h (after PSF subtraction)",
                     out / "hci_contrast_noise.png")
    _profiles_figure(data, "raw", "raw contrast (azimuthal mean)",
                     out / "hci_raw_contrast.png")
    _correlation_figure(corr, rate_hz, out / "hci_wf_correlation.png")
    data["timing_s"]["total"] = time.perf_counter() - t0
    return _results(data, sep_map), data


def _at(d: dict, key: str, seps: np.ndarray, s_lod: float) -> float:
    return float(d[key][int(np.argmin(np.abs(seps - s_lod)))])


def _results(data: dict, sep_map: np.ndarray) -> list[Result]:
    seps, i, p = data["separations_lod"], data["integrator"], data["predictive"]
    raw_i = annulus_mean(i["coronagraphic_image"], sep_map, 2.0, 5.0)
    raw_p = annulus_mean(p["coronagraphic_image"], sep_map, 2.0, 5.0)
    n_i2 = _at(i, "coronagraphic_noise_1h", seps, 2.0)
    n_p2 = _at(p, "coronagraphic_noise_1h", seps, 2.0)
    n_i6 = _at(i, "coronagraphic_noise_1h", seps, 6.0)
    tau = data["decorrelation_time_s"]
    r = [
        ("hci_raw_contrast_gain_2_5_lod",
         "raw coronagraphic contrast 2–5 λ/D, integrator / predictive", raw_i / raw_p,
         "≈ 100 (100–1000)", "×"),
        ("hci_contrast_noise_gain_2_lod",
         "1 h contrast noise at 2 λ/D with coronagraph, integrator / predictive", n_i2 / n_p2,
         "approaching 1e4", "×"),
        ("decorrelation_time_ratio",
         "WF decorrelation time (1/e), integrator / predictive",
         tau["integrator"] / tau["predictive"], "≈ 10", "×"),
        ("hci_raw_contrast_integrator_2_5_lod",
         "raw coronagraphic contrast 2–5 λ/D, integrator", raw_i, "—", ""),
        ("hci_raw_contrast_predictive_2_5_lod",
         "raw coronagraphic contrast 2–5 λ/D, predictive", raw_p, "—", ""),
        ("hci_contrast_noise_integrator_2_lod",
         "1 h contrast noise at 2 λ/D, integrator, coronagraph", n_i2, "1e-5", ""),
        ("hci_contrast_noise_integrator_6_lod_ratio",
         "1 h contrast noise, integrator, 2 λ/D / 6 λ/D", n_i2 / n_i6, "≈ 10", "×"),
        ("hci_contrast_noise_predictive_2_lod",
         "1 h contrast noise at 2 λ/D, predictive, coronagraph", n_p2, "—", ""),
        ("hci_coronagraph_noise_gain_integrator_2_lod",
         "1 h noise at 2 λ/D, integrator, no coronagraph / coronagraph",
         _at(i, "psf_noise_1h", seps, 2.0) / n_i2, "small (≈ 1)", "×"),
        ("hci_coronagraph_noise_gain_predictive_2_lod",
         "1 h noise at 2 λ/D, predictive, no coronagraph / coronagraph",
         _at(p, "psf_noise_1h", seps, 2.0) / n_p2, "significant (> 1)", "×"),
        ("decorrelation_time_integrator_ms", "WF decorrelation time (1/e), integrator",
         1e3 * tau["integrator"], "—", "ms"),
        ("decorrelation_time_predictive_ms", "WF decorrelation time (1/e), predictive",
         1e3 * tau["predictive"], "—", "ms"),
        ("hci_strehl_integrator", "Strehl at 2.11 µm, integrator", i["strehl"], "—", ""),
        ("hci_strehl_predictive", "Strehl at 2.11 µm, predictive", p["strehl"], "—", ""),
    ]
    return [Result(k, desc, float(v), paper, unit, SECTION) for k, desc, v, paper, unit in r]


# --- figures ---

def _images_figure(data: dict, path: Path) -> None:
    panels = [("(a) no coronagraph, integrator", data["integrator"]["psf_image"]),
              ("(b) coronagraph, integrator", data["integrator"]["coronagraphic_image"]),
              ("(c) coronagraph, predictive", data["predictive"]["coronagraphic_image"])]
    c = data["coords_lod"]
    ext = [c[0], c[-1], c[0], c[-1]]
    vmax = np.log10(max(np.max(im) for _, im in panels[1:]))
    vmin = np.log10(np.percentile(panels[2][1], 1.0))
    fig, axes = plt.subplots(1, 3, figsize=(13, 4.4), constrained_layout=True)
    for ax, (title, im) in zip(axes, panels):
        h = ax.imshow(np.log10(np.maximum(im, 1e-30)), origin="lower", extent=ext,
                      vmin=vmin, vmax=vmax, cmap="inferno")
        ax.set_title(title)
        ax.set_xlabel("x separation (λ/D)")
    axes[0].set_ylabel("y separation (λ/D)")
    fig.colorbar(h, ax=axes, label="log10 raw contrast (2.11 µm)", shrink=0.9)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _profiles_figure(data: dict, what: str, ylabel: str, path: Path) -> None:
    s = data["separations_lod"]
    fig, ax = plt.subplots(figsize=(6.4, 4.6), constrained_layout=True)
    styles = [("integrator", "psf", "(a) integrator, no coronagraph", "C0", "--"),
              ("integrator", "coronagraphic", "(b) integrator, coronagraph", "C0", "-"),
              ("predictive", "psf", "predictive, no coronagraph", "C3", "--"),
              ("predictive", "coronagraphic", "(c) predictive, coronagraph", "C3", "-")]
    for name, kind, label, color, ls in styles:
        ax.semilogy(s, data[name][f"{kind}_{what}"], color=color, ls=ls, label=label)
    ax.set_xlabel("angular separation (λ/D)")
    ax.set_ylabel(ylabel)
    ax.axvline(12, color="0.6", lw=0.8, ls=":")  # control radius: 24 elements across
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _correlation_figure(corr: dict, rate_hz: float, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.4), constrained_layout=True)
    colors = {"integrator": "C0", "predictive": "C3", "open loop": "0.4"}
    for name, c in corr.items():
        ax.plot(np.arange(len(c)) * 1e3 / rate_hz, c, color=colors.get(name), label=name)
    ax.set_xscale("symlog", linthresh=1e3 / rate_hz)  # linear over the first frame, then log
    ax.set_xlim(0, len(next(iter(corr.values()))) * 1e3 / rate_hz)
    ax.axhline(np.exp(-1), color="0.5", lw=0.8, ls=":", label="1/e")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("time interval (ms)")
    ax.set_ylabel("wavefront correlation (normalised cross-product)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# --- synthetic residuals, for development before the §5 loop ---

def synthetic_residuals(pupil: Pupil, n_frames: int, seed: int = 0, rate_hz: float = 1000.0,
                        integrator_rms_nm: float = 35.0, predictive_rms_nm: float = 5.0,
                        lag_frames: float = 2.0, n_modes: int = 400
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Stand-ins for the §5 residuals, shape (n_frames, n_elements), nm.

    Integrator-like: the lag error ``φ(t) − φ(t − lag)`` of frozen-flow Fourier modes (two
    winds from the paper's table: 6.5 m/s at 1.47 rad, 22 m/s at 3.1 rad; von Kármán
    amplitudes, L0 = 20 m; spatial frequencies within the control radius), scaled to
    ``integrator_rms_nm``. Predictive-like: white per element and frame, ``predictive_rms_nm``.
    """
    rng = np.random.default_rng(seed)
    f_max = 0.5 / pupil.pitch_m  # cycles per metre
    f = rng.uniform(-f_max, f_max, (n_modes, 2))
    amp = (np.sum(f**2, axis=1) + 1 / 20.0**2) ** (-11 / 12)
    fast = rng.random(n_modes) < 0.2
    wind = np.where(fast[:, None], 22.0 * np.array([np.cos(3.1), np.sin(3.1)]),
                    6.5 * np.array([np.cos(1.47), np.sin(1.47)]))
    omega = 2 * np.pi * np.sum(f * wind, axis=1) / rate_hz  # rad per frame
    amp = amp * np.abs(1 - np.exp(-1j * omega * lag_frames))
    spatial = (amp * rng.uniform(0.5, 1.5, n_modes))[:, None] \
        * np.exp(2j * np.pi * (f @ pupil.centres_m.T) + 2j * np.pi * rng.random((n_modes, 1)))
    integ = np.empty((n_frames, pupil.n_elements), np.float32)
    for a in range(0, n_frames, 4096):
        t = np.arange(a, min(a + 4096, n_frames))[:, None]
        integ[a:a + len(t)] = (np.exp(-1j * omega * t) @ spatial).real
    integ -= integ.mean(axis=1, keepdims=True)
    integ *= integrator_rms_nm / np.sqrt(np.mean(integ.astype(float) ** 2))
    pred = rng.standard_normal((n_frames, pupil.n_elements)).astype(np.float32)
    return integ, pred * np.float32(predictive_rms_nm)
