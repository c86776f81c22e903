"""Figures of §4 (paper figures 1–4) from the arrays of :mod:`aopredict.paper.tiptilt`."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: The figures' 0.1 s (vibrations) and 0.25 s (transients) windows start this far into
#: the evaluation.
WINDOW_START_S = 1.0

#: The paper's colours: true red, last measurement green, lag-free purple, predicted blue.
COLORS = {"truth": "tab:red", "measured": "tab:green", "lag_free": "tab:purple",
          "predicted": "tab:blue", "uncorrected": "tab:red", "last_measurement": "tab:green",
          "predictive": "tab:blue"}
SCATTER_POINTS = 3000


def _rate_hz(data: dict) -> float:
    """The frame rate of a case, from its time axis."""
    t = data["time_s"]
    return 1.0 / float(t[1] - t[0])


def _window(data: dict, length_s: float) -> slice:
    rate = _rate_hz(data)
    start = int(WINDOW_START_S * rate)
    return slice(start, start + int(length_s * rate))


def plot_vibrations(case: dict, path: Path, title: str) -> None:
    """Figure 1–3 layout: X over 0.1 s (top), 2D track (bottom left), 2D residuals (right).

    With an accelerometer, its X reading is drawn under the top panel.
    """
    w = _window(case, 0.1)
    t = case["time_s"][w]
    acc = "acceleration_mas_s2" in case
    fig = plt.figure(figsize=(11, 9.5 if acc else 8.5))
    grid = fig.add_gridspec(3 if acc else 2, 2, height_ratios=[1, 0.6, 1.6] if acc else [1, 1.6])
    ax = fig.add_subplot(grid[0, :])
    ax.plot(t, case["truth_mas"][w, 0], "o-", color=COLORS["truth"], ms=3, label="true")
    ax.plot(t, case["measured_mas"][w, 0], "o", color=COLORS["measured"], ms=3, mfc="none",
            label="last measurement")
    ax.plot(t, case["predicted_mas"][w, 0], "o", color=COLORS["predicted"], ms=3, mfc="none",
            label="predicted")
    ax.set(xlabel="time (s)", ylabel="X (mas)", title=title)
    ax.legend(loc="upper right", fontsize=8)
    row = 1
    if acc:
        ax = fig.add_subplot(grid[1, :])
        ax.plot(t, case["true_acceleration_mas_s2"][w, 0] / 1e3, "-", color=COLORS["truth"],
                label="true X acceleration")
        ax.plot(t, case["acceleration_mas_s2"][w, 0] / 1e3, "o", color="tab:orange", ms=3,
                mfc="none", label="accelerometer (4 ms delay)")
        ax.set(xlabel="time (s)", ylabel="X accel. (mas/ms²)")
        ax.legend(loc="upper right", fontsize=8)
        row = 2
    ax = fig.add_subplot(grid[row, 0])
    for key, label, style in (("truth_mas", "true", "o-"), ("measured_mas", "measured", "o"),
                              ("predicted_mas", "predicted", "o")):
        c = COLORS[key.split("_")[0]]
        xy = case[key][w]
        ax.plot(xy[:, 0], xy[:, 1], style, color=c, ms=3, lw=0.8, label=label,
                mfc=c if style == "o-" else "none")
    ax.set(xlabel="X (mas)", ylabel="Y (mas)", title="2D track, same 0.1 s", aspect="equal")
    ax.legend(fontsize=8)
    ax = fig.add_subplot(grid[row, 1])
    n = len(case["time_s"])
    pick = np.linspace(0, n - 1, min(SCATTER_POINTS, n)).astype(int)
    scenarios = (("uncorrected", "no correction"), ("last_measurement", "last measurement"),
                 ("lag_free", "lag-free measurement"), ("predictive", "predictive"))
    # widest scatter first so that every one stays visible
    for key, label in sorted(scenarios, key=lambda s: -case[f"rms2d_{s[0]}_mas"]):
        r = case[f"residual_{key}_mas"][pick]
        ax.plot(r[:, 0], r[:, 1], ".", ms=1.5, color=COLORS[key],
                label=f"{label}: {case[f'rms2d_{key}_mas']:.3g} mas")
    ax.set(xlabel="X residual (mas)", ylabel="Y residual (mas)",
           title="2D residual (2D RMS over the evaluation)", aspect="equal")
    ax.legend(fontsize=7, markerscale=6, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_transients(data: dict, path: Path) -> None:
    """Figure 4 layout: X and Y over 0.25 s, then X around one pattern-2 onset."""
    t_all = data["time_s"]
    fig, axes = plt.subplots(3, 1, figsize=(11, 10))
    w = _window(data, 0.25)
    for ax, axis, name in ((axes[0], 0, "X"), (axes[1], 1, "Y")):
        _track(ax, data, w, axis)
        ax.set(xlabel="time (s)", ylabel=f"{name} (mas)",
               title=f"{name} track over 0.25 s (patterns: dotted lines, 1 = red, 2 = blue)")
    # detail: the first pattern 2 starting after the 0.25 s window's start
    t0 = t_all[0] + WINDOW_START_S
    later = [o for o, k in zip(data["onsets_s"], data["kinds"]) if k == 2 and o >= t0]
    onset = later[0] if later else t0
    rate = _rate_hz(data)
    lo = int(round((onset - 0.005 - t_all[0]) * rate))
    lo = max(lo, 0)
    _track(axes[2], data, slice(lo, lo + int(0.1 * rate)), 0)
    axes[2].set(xlabel="time (s)", ylabel="X (mas)",
                title=f"detail: pattern 2 from t = {onset:.3f} s; shaded: scored frames "
                      "(identified)")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _track(ax, data: dict, w: slice, axis: int) -> None:
    t = data["time_s"][w]
    ax.plot(t, data["truth_mas"][w, axis], "o-", color=COLORS["truth"], ms=3, lw=0.8,
            label="true")
    ax.plot(t, data["measured_mas"][w, axis], "o", color=COLORS["measured"], ms=3, mfc="none",
            label="last measurement")
    ax.plot(t, data["predicted_mas"][w, axis], "o", color=COLORS["predicted"], ms=3,
            mfc="none", label="predicted")
    for onset, kind in zip(data["onsets_s"], data["kinds"]):
        if t[0] <= onset <= t[-1]:
            ax.axvline(onset, ls=":", color="tab:red" if kind == 1 else "tab:blue")
    mask = data["identified_mask"][w]
    ax.fill_between(t, 0, 1, where=mask, color="0.9", transform=ax.get_xaxis_transform(),
                    zorder=0)
