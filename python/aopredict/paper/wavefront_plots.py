"""Figures of the §5 full-wavefront case (the paper's figures 4, 5 and 6 left)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..filter import Filter  # noqa: E402
from ..sim.pupil import Pupil  # noqa: E402


def wavefront_error(wfe_nm: dict, rate_hz: float, path: Path) -> None:
    """WFE against time for the open-loop input and both controllers (paper figure 4, left)."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    labels = {"phase": "open loop", "integrator": "integrator (non-predictive)",
              "predictive": "EOF predictive"}
    for key, label in labels.items():
        w = wfe_nm[key]
        t = np.arange(len(w)) / rate_hz
        ax.semilogy(t, w, lw=0.6, label=f"{label}: {np.sqrt(np.mean(w**2)):.2f} nm RMS")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("wavefront error [nm RMS]")
    ax.set_title("Residual wavefront error, 1 kHz loop, 2-frame lag")
    ax.legend(loc="center right", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _map_panel(ax, image, title, unit="nm", cmap="RdBu_r", symmetric=True):
    finite = image[np.isfinite(image)]
    vmax = np.abs(finite).max() if symmetric else finite.max()
    im = ax.imshow(image, origin="lower", cmap=cmap, vmin=-vmax if symmetric else finite.min(),
                   vmax=vmax)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("element x")
    ax.set_ylabel("element y")
    plt.colorbar(im, ax=ax, label=unit, fraction=0.046)


def residual_maps(pupil: Pupil, integ: np.ndarray, pred: np.ndarray, path: Path) -> None:
    """One frame of residual for each controller (paper figure 4, right)."""
    t = len(integ) // 2
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    _map_panel(axes[0], pupil.to_map(integ[t] - integ[t].mean()), "integrator residual")
    _map_panel(axes[1], pupil.to_map(pred[t] - pred[t].mean()), "predictive residual")
    fig.suptitle(f"Sample residual maps (frame {t} of the evaluation)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def average_kernel(pupil: Pupil, filt: Filter) -> np.ndarray:
    """Kernel averaged over output elements after re-centring each on its output element.

    Returns (order, 2n−1, 2n−1): slice j is the weight of the measurement at delay j as a
    function of the input element's grid offset from the output element (§5.2).
    """
    n = pupil.n_across
    idx = pupil.grid_index
    blocks = filt.blocks()[:, :, : pupil.n_elements]  # (m_out, order, m_in)
    total = np.zeros((filt.order, 2 * n - 1, 2 * n - 1))
    count = np.zeros((2 * n - 1, 2 * n - 1))
    for o in range(filt.m_out):
        dy = idx[:, 0] - idx[o, 0] + n - 1
        dx = idx[:, 1] - idx[o, 1] + n - 1
        np.add.at(total, (slice(None), dy, dx), blocks[o])
        np.add.at(count, (dy, dx), 1.0)
    with np.errstate(invalid="ignore"):
        return total / np.where(count > 0, count, np.nan)


def kernel(pupil: Pupil, filt: Filter, path: Path, half_width: int = 4) -> None:
    """Time slices of the average kernel and the kernel power map (paper figure 5)."""
    k = average_kernel(pupil, filt)
    c = pupil.n_across - 1
    crop = k[:, c - half_width : c + half_width + 1, c - half_width : c + half_width + 1]
    order = filt.order
    cols = min(order, 6)
    rows = int(np.ceil(order / cols))
    fig = plt.figure(figsize=(2.1 * cols + 4.5, 2.2 * rows))
    grid = fig.add_gridspec(rows, cols + 2)
    vmax = np.nanmax(np.abs(crop[1:])) if order > 1 else np.nanmax(np.abs(crop))
    lag = filt.lag
    for j in range(order):
        ax = fig.add_subplot(grid[j // cols, j % cols])
        ax.imshow(crop[j], origin="lower", cmap="gray", vmin=-vmax, vmax=vmax,
                  extent=[-half_width - 0.5, half_width + 0.5] * 2)
        ax.set_title(f"delay {j + lag:g} frames\ncentre {crop[j, half_width, half_width]:.2f}",
                     fontsize=7)
        ax.tick_params(labelsize=6)
    ax = fig.add_subplot(grid[:, cols:])
    power = pupil.to_map(np.sum(filt.matrix[:, :] ** 2, axis=1))
    im = ax.imshow(power, origin="lower", cmap="viridis")
    ax.set_title("kernel power ΣF² per output element", fontsize=9)
    ax.set_xlabel("element x")
    ax.set_ylabel("element y")
    plt.colorbar(im, ax=ax, fraction=0.046)
    fig.suptitle("Predictive kernel averaged over outputs (offsets in elements; grey scale "
                 "clipped to the older slices)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def residual_std_maps(pupil: Pupil, integ: np.ndarray, pred: np.ndarray, path: Path) -> None:
    """Residual standard deviation per element for each controller (paper figure 6)."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 4))
    _map_panel(axes[0], pupil.to_map(np.std(integ, axis=0)), "integrator: residual std",
               cmap="magma", symmetric=False)
    _map_panel(axes[1], pupil.to_map(np.std(pred, axis=0)), "predictive: residual std",
               cmap="magma", symmetric=False)
    fig.suptitle("Residual wavefront standard deviation (separate scales)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def local_radius(curves: dict, dense: dict, integrator_nm: float, full_s: float, short_s: float,
                 path: Path) -> None:
    """Residual of local filters against their radius R, beside the dense filter (§5.2)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    styles = {"full": (f"{full_s:g} s training", "C0"), "short": (f"{short_s:g} s training", "C1")}
    for name, (label, colour) in styles.items():
        r, v = zip(*curves[name])
        ax.semilogy(r, v, "o-", color=colour, label=f"local, {label}")
        ax.axhline(dense[name], color=colour, ls="--", lw=1,
                   label=f"dense, {label}: {dense[name]:.2f} nm")
    ax.axhline(integrator_nm, color="k", ls=":", lw=1, label=f"integrator: {integrator_nm:.1f} nm")
    ax.set_xlabel("neighbourhood radius R [pitches]")
    ax.set_ylabel("residual WFE [nm RMS]")
    ax.set_title("Local filters (§5.2): each element from its neighbours within R", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def offaxis_residual(wfe_nm: dict, rate_hz: float, offset_arcsec: float, path: Path) -> None:
    """WFE against time in the science direction for the three controllers (§2.5, §7.1), and
    the on-axis predictor's own on-axis residual."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    labels = {"integrator": ("on-axis integrator", "C0", "-"),
              "onaxis_predictive": ("on-axis EOF predictor", "C1", "-"),
              "offaxis_predictive": ("off-axis predictor (truth sensor in training)", "C2", "-"),
              "onaxis": ("on-axis predictor, on axis", "0.5", ":")}
    for key, (label, colour, style) in labels.items():
        w = wfe_nm[key]
        t = np.arange(len(w)) / rate_hz
        ax.semilogy(t, w, lw=0.6, color=colour, ls=style,
                    label=f"{label}: {np.sqrt(np.mean(w**2)):.2f} nm RMS")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("wavefront error [nm RMS]")
    ax.set_title(f'Science direction {offset_arcsec:g}" off axis, WFS on axis (§2.5, §7.1)')
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def hybrid_training_length(sim: dict, path: Path) -> None:
    """Residual against training length: EOF, hybrid (toward the frozen flow) and integrator
    (§7.2)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    t = sim["train_s"]
    ax.loglog(t, sim["eof"], "o-", label="EOF (auto)")
    ax.loglog(t, sim["hybrid"], "s-", label="hybrid: EOF toward the frozen flow")
    ax.axhline(sim["integrator"], color="k", ls=":", lw=1,
               label=f"integrator: {sim['integrator']:.1f} nm")
    ax.set_xlabel("training length [s]")
    ax.set_ylabel("residual WFE [nm RMS]")
    ax.set_title("EOF with a physical model (§7.2), against training length", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
