"""What prediction would have given on recorded telemetry: integrator against predictive filter.

Both controllers are scored as predictors of the pseudo-open-loop measurement ``lag`` frames
ahead (paper §2): the integrator predicts ``w(t + lag)`` by ``w(t)``, the filter by
``F·h(t)``. The residual is the measured future minus the prediction, so the WFS noise of the
measured future is in both (once); on noisy telemetry the true gain is larger than the one
reported here. This is the offline comparison van Kooten et al. (2020, 2021) made by hand on
SPHERE and Keck telemetry.
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import scipy.signal

from . import local_form
from .filter import Filter
from .gram import row_range, target_rows
from .telemetry import as_frames, join_inputs

__all__ = ["Evaluation", "evaluate"]

#: Welch segment length [frames] of the temporal PSDs (shorter sequences use their length).
PSD_SEGMENT_FRAMES = 1024
#: Predicted values scored at a time (memory: a few arrays of T × this many values).
MODES_PER_BLOCK = 32


@dataclasses.dataclass
class Evaluation:
    """Integrator and predictive residuals of one filter on one telemetry sequence.

    Attributes
    ----------
    integrator_rms, predictive_rms : float
        Residual RMS over every evaluated frame and value, in telemetry units.
    gain : float
        ``integrator_rms / predictive_rms``: above 1, prediction helps.
    integrator_rms_per_mode, predictive_rms_per_mode, gain_per_mode : ndarray (m_out,)
        The same for each predicted value (mode, actuator or slope).
    frequency : ndarray
        Frequencies of the PSDs: Hz with a frame rate, else cycles per frame.
    psd_telemetry, psd_integrator, psd_predictive : ndarray
        Temporal PSDs, mean over the predicted values, of the telemetry and of the two
        residuals [units² per frequency unit] (Welch, :data:`PSD_SEGMENT_FRAMES`).
    n_frames : int
        Frames scored (predictions with a full history and a known future).
    order, lag, method : int, float, str
        Of the filter.
    rate_hz : float or None
    n_train : int or None
        Training rows of the filter, when known.
    """

    integrator_rms: float
    predictive_rms: float
    gain: float
    integrator_rms_per_mode: np.ndarray
    predictive_rms_per_mode: np.ndarray
    gain_per_mode: np.ndarray
    frequency: np.ndarray
    psd_telemetry: np.ndarray
    psd_integrator: np.ndarray
    psd_predictive: np.ndarray
    n_frames: int
    order: int
    lag: float
    method: str | None
    rate_hz: float | None
    n_train: int | None

    def summary(self) -> dict:
        """The scalar results and the per-mode gains, JSON-ready (an infinite gain, a
        perfect prediction, is None)."""
        def finite(x):
            return float(x) if np.isfinite(x) else None
        return {
            "integrator_rms": self.integrator_rms, "predictive_rms": self.predictive_rms,
            "gain": finite(self.gain), "n_frames": self.n_frames, "order": self.order,
            "lag": self.lag, "method": self.method, "rate_hz": self.rate_hz,
            "n_train": self.n_train, "gain_per_mode": [finite(g) for g in self.gain_per_mode],
        }

    def save(self, directory, *, title: str = "", extra: dict | None = None) -> list[str]:
        """Write ``evaluate.json`` (with ``extra`` keys) and ``evaluate.png`` into
        ``directory``; return the paths."""
        os.makedirs(directory, exist_ok=True)
        paths = [os.path.join(directory, "evaluate.json"), os.path.join(directory, "evaluate.png")]
        with open(paths[0], "w") as f:
            json.dump({**self.summary(), **(extra or {})}, f, indent=1, allow_nan=False)
        self.plot(paths[1], title=title)
        return paths

    def plot(self, path, *, title: str = "") -> None:
        """Per-mode RMS and gain, and the temporal PSDs, in one PNG."""
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, (ax_m, ax_f) = plt.subplots(1, 2, figsize=(11, 4.2))
        modes = np.arange(len(self.gain_per_mode))
        ax_m.semilogy(modes, self.integrator_rms_per_mode, ".", ms=3, label="integrator")
        ax_m.semilogy(modes, self.predictive_rms_per_mode, ".", ms=3, label="predictive")
        ax_m.set_xlabel("predicted value (mode)")
        ax_m.set_ylabel("residual RMS")
        ax_g = ax_m.twinx()
        ax_g.plot(modes, self.gain_per_mode, "k-", lw=0.6, alpha=0.5)
        ax_g.set_ylabel("gain (integrator / predictive)")
        ax_m.legend(loc="upper right", fontsize=8)
        unit = "Hz" if self.rate_hz else "cycles/frame"
        f = self.frequency[1:]
        ax_f.loglog(f, self.psd_telemetry[1:], color="0.6", lw=0.8, label="telemetry (POL)")
        ax_f.loglog(f, self.psd_integrator[1:], lw=0.8, label="integrator residual")
        ax_f.loglog(f, self.psd_predictive[1:], lw=0.8, label="predictive residual")
        ax_f.set_xlabel(f"frequency [{unit}]")
        ax_f.set_ylabel(f"PSD [units²/{unit}], mean over modes")
        ax_f.legend(fontsize=8)
        fig.suptitle(title or (f"integrator {self.integrator_rms:.4g}, predictive "
                               f"{self.predictive_rms:.4g}: gain {self.gain:.3g}× over "
                               f"{self.n_frames} frames (order {self.order}, lag {self.lag:g})"),
                     fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)


def evaluate(telemetry, filt: Filter, *, inputs=None, rate_hz: float | None = None,
             targets=None) -> Evaluation:
    """Score ``filt`` and the integrator on a telemetry sequence it was not trained on.

    Parameters
    ----------
    telemetry : array_like (T, m_telemetry)
        Pseudo-open-loop measurements, oldest first.
    filt : Filter
    inputs : array_like (T, m_extra), optional
        The filter's other sensors, when it has them.
    rate_hz : float, optional
        Frame rate, for the PSDs' frequency axis.
    targets : array_like (T, m_out), optional
        For a filter of targets (``filt.targets``, §2.5), required: what it predicts. The
        integrator then predicts target j by the newest telemetry value j, and
        ``psd_telemetry`` is the targets'.

    Raises
    ------
    ValueError
        On a shape mismatch, NaN or Inf, too few frames for one prediction, or targets
        missing for a filter of targets (or given for one that has none).
    """
    w, _ = join_inputs(telemetry, inputs, m_out=filt.m_telemetry, m_extra=filt.m_extra)
    m_out = filt.m_out
    if filt.targets != (targets is not None):
        raise ValueError("a filter of targets is scored against its targets: give them"
                         if filt.targets else
                         "targets are for a filter of targets (fit(targets=...)); this one "
                         "predicts its telemetry")
    y = w if targets is None else as_frames(targets, "targets", width=m_out)
    if len(y) != len(w):
        raise ValueError(f"targets has {len(y)} frames, telemetry has {len(w)}")
    start, stop = row_range(len(w), filt.order, filt.lag)
    if stop - start < 2:
        raise ValueError(f"{len(w)} frames are too few to score a filter of order "
                         f"{filt.order} and lag {filt.lag}")
    if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz}")
    fs = 1.0 if rate_hz is None else float(rate_hz)
    nperseg = min(PSD_SEGMENT_FRAMES, stop - start)
    if filt.is_local:  # one sparse (m_out, m_in) block per delay
        delay_blocks = [local_form.to_sparse(*filt.neighbours, filt.coefficients, filt.m_in,
                                             delay=j) for j in range(filt.order)]
    else:
        blocks = filt.blocks()  # (m_out, order, m_in)
    sum_i, sum_p = np.zeros(m_out), np.zeros(m_out)
    psd_w = psd_i = psd_p = 0.0
    # A few outputs at a time: memory of a few (T, MODES_PER_BLOCK) arrays, not of (T, m_out).
    for a in range(0, m_out, MODES_PER_BLOCK):
        b = min(m_out, a + MODES_PER_BLOCK)
        future = target_rows(y[:, a:b], filt.lag, start, stop)
        predictive = future.copy()
        for j in range(filt.order):
            if filt.is_local:
                predictive -= (delay_blocks[j][a:b] @ w[start - j:stop - j].T).T
            else:
                predictive -= w[start - j:stop - j] @ blocks[a:b, j, :].T
        integrator = future - w[start:stop, a:b]
        sum_i[a:b] = np.sum(integrator ** 2, axis=0)
        sum_p[a:b] = np.sum(predictive ** 2, axis=0)
        freq, p = scipy.signal.welch(y[start:stop, a:b], fs=fs, nperseg=nperseg, axis=0)
        psd_w = psd_w + p.sum(axis=1)
        psd_i = psd_i + scipy.signal.welch(integrator, fs=fs, nperseg=nperseg, axis=0)[1].sum(axis=1)
        psd_p = psd_p + scipy.signal.welch(predictive, fs=fs, nperseg=nperseg, axis=0)[1].sum(axis=1)
    n_rows = stop - start
    rms_i, rms_p = np.sqrt(sum_i / n_rows), np.sqrt(sum_p / n_rows)
    total_i, total_p = float(np.sqrt(np.mean(rms_i ** 2))), float(np.sqrt(np.mean(rms_p ** 2)))
    with np.errstate(divide="ignore", invalid="ignore"):
        per_mode = np.where(rms_p > 0, rms_i / rms_p, np.where(rms_i > 0, np.inf, 1.0))
    psd_w, psd_i, psd_p = psd_w / m_out, psd_i / m_out, psd_p / m_out
    return Evaluation(
        integrator_rms=total_i, predictive_rms=total_p,
        gain=total_i / total_p if total_p > 0 else float("inf"),
        integrator_rms_per_mode=rms_i, predictive_rms_per_mode=rms_p, gain_per_mode=per_mode,
        frequency=freq, psd_telemetry=psd_w, psd_integrator=psd_i,
        psd_predictive=psd_p, n_frames=n_rows, order=filt.order,
        lag=float(filt.lag), method=filt.method, rate_hz=rate_hz, n_train=filt.n_train)
