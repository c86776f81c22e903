"""Figures of ``aopredict robustness``."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def model_errors(result: dict, out: Path) -> Path:
    """Closed-loop radius and residual against the delay and the gain error."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex="col")
    for col, (name, label) in enumerate((("delay", "delay error [frames]"),
                                         ("gain", "optical gain"))):
        r = result[name]
        x = r["values"]
        axes[0, col].plot(x, r["radius"], "o-", label="predictive (deployed)")
        axes[0, col].plot(x, result["unchecked"][name]["radius"], "^:",
                          label="predictive, no stability check")
        axes[0, col].plot(x, r["integrator_radius"], "s--", label="integrator")
        axes[0, col].axhline(1.0, color="k", lw=0.8)
        axes[0, col].set_ylabel("closed-loop spectral radius")
        axes[1, col].semilogy(x, r["predictive_rms_nm"], "o-", label="predictive")
        axes[1, col].semilogy(x, result["unchecked"][name]["predictive_rms_nm"], "^:",
                              label="no stability check")
        axes[1, col].semilogy(x, r["integrator_rms_nm"], "s--", label="integrator")
        axes[1, col].set_ylabel("true residual RMS [nm]")
        axes[1, col].set_xlabel(label)
        axes[0, col].legend(fontsize=8)
    fig.suptitle(f"deployed filter: {result['filter']}", fontsize=9)
    fig.tight_layout()
    path = out / "robustness_model_errors.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def gains(noise: dict, training: dict, out: Path) -> Path:
    """The gain (integrator / predictive residual) against noise and training length."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    axes[0].semilogx(noise["noise_nm"], noise["gain"], "o-")
    axes[0].set_xlabel("WFS noise RMS [nm]")
    axes[1].semilogx(training["train_s"], training["gain"], "o-")
    axes[1].set_xlabel("training length [s]")
    for ax in axes:
        ax.axhline(1.0, color="k", lw=0.8)
        ax.set_ylabel("gain: integrator / predictive residual")
    fig.tight_layout()
    path = out / "robustness_gain.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def wind_change(result: dict, out: Path) -> Path:
    """True residual of the retraining predictive loop and of the integrator through the
    wind change."""
    fig, ax = plt.subplots(figsize=(10, 3.8))
    ax.semilogy(result["t_s"], result["integrator_rms_nm"], lw=0.8, label="integrator")
    ax.semilogy(result["t_s"], result["predictive_rms_nm"], lw=0.8,
                label=f"predictive, live trainer deciding every {result['decide_every_s']:g} s")
    c = result["change"]
    ax.axvspan(c["start_s"], c["start_s"] + c["duration_s"], color="0.9",
               label=f"wind turns {c['rotation_deg']:.0f}°, speed ×{c['speed_factor']:g}")
    ax.axvline(result["first_filter_s"], color="k", ls=":", label="first trained filter")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("true residual RMS [nm], 0.1 s windows")
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "robustness_wind_change.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
