"""Delay and optical gain identified live from the daemon's telemetry with its probe on.

With ``probe_rms > 0`` each telemetry frame is ``[w (n_wfs) | u (n_act) | p (n_act)]``: the POL
frame, the command sent (probe included) and the probe. The daemon built ``w = s + IM·D̂u``
with its ``pol_delay`` model ``D̂`` (:mod:`aopredict.stability`), so the WFS residual is
recovered exactly as ``s = w − IM·D̂u`` (with ``dm_ack`` the daemon used the acknowledged
commands instead, which agree with the model unless commands came late). Windows of valid
frames go to :func:`aopredict.identify`, as segments of consecutive frames: a lost or flagged
frame starts a new segment (lags never cross it) instead of discarding the window.
"""
from __future__ import annotations

import numpy as np

from ..identification import Identification, identify
from ..stability import delay_taps

#: Seconds of telemetry per identification (the issue's accuracy target is for 20 s).
WINDOW_S = 20.0
#: Largest difference [frames] between the identified delay and ``pol_delay`` left unwarned.
DELAY_TOLERANCE_FRAMES = 0.2


class LiveIdentifier:
    """Collects windows of consecutive telemetry frames and identifies each.

    Parameters
    ----------
    n_wfs, n_act : int
        Values of w and of u (and p) per telemetry frame.
    pol_delay : float
        The daemon's POL delay [frames].
    window_frames : int
        Frames per identification.
    interaction_matrix : array_like (n_wfs, n_act), optional
        The daemon's IM; the identity by default (zonal, n_wfs = n_act).
    invalid_flags : int
        Frame flags that end a window (a made-up or reset POL frame).
    """

    def __init__(self, n_wfs: int, n_act: int, pol_delay: float, window_frames: int,
                 interaction_matrix=None, invalid_flags: int = 0):
        if interaction_matrix is None and n_wfs != n_act:
            raise ValueError(f"identification needs the interaction matrix: n_wfs = {n_wfs}, "
                             f"n_act = {n_act}")
        self.im = None if interaction_matrix is None else np.asarray(interaction_matrix,
                                                                     dtype=np.float64)
        if self.im is not None and self.im.shape != (n_wfs, n_act):
            raise ValueError(f"interaction matrix must be ({n_wfs}, {n_act}), got "
                             f"{self.im.shape}")
        self.n_wfs, self.n_act, self.pol_delay = int(n_wfs), int(n_act), float(pol_delay)
        self.window_frames, self.invalid_flags = int(window_frames), int(invalid_flags)
        self._taps = delay_taps(self.pol_delay, int(np.floor(self.pol_delay)) + 2)
        self._segments: list[list[np.ndarray]] = [[]]  # runs of consecutive valid frames
        self._count = 0  # residual rows they give
        self._last_tag: int | None = None

    @property
    def frame_width(self) -> int:
        """Values per telemetry frame with the probe on."""
        return self.n_wfs + 2 * self.n_act

    def add(self, values, tags, flags=None) -> list[Identification]:
        """Feed telemetry rows (k, ≥ frame_width) with their tags (frame numbers) and flags;
        returns an identification for each window completed."""
        values = np.asarray(values, dtype=np.float64)
        tags = np.asarray(tags, dtype=np.int64)
        flags = np.zeros(len(tags), dtype=np.int64) if flags is None else np.asarray(flags,
                                                                                  dtype=np.int64)
        if values.ndim != 2 or values.shape[1] < self.frame_width or len(tags) != len(values):
            raise ValueError(f"expected ({len(tags)}, ≥ {self.frame_width}) telemetry, got "
                             f"{values.shape}")
        reach = len(self._taps) - 1  # frames before a segment's first residual row
        out = []
        for k in range(len(values)):
            valid = not (flags[k] & self.invalid_flags) and np.isfinite(values[k]).all()
            follows = self._last_tag is None or tags[k] == self._last_tag + 1
            self._last_tag = int(tags[k])
            if (not valid or not follows) and self._segments[-1]:
                self._segments.append([])
            if not valid:
                continue
            run = self._segments[-1]
            run.append(values[k, : self.frame_width])
            self._count += len(run) > reach
            if self._count >= self.window_frames:
                out.append(self._identify())
                self._segments, self._count = [[]], 0
        return out

    def _identify(self) -> Identification:
        n, a = self.n_wfs, self.n_act
        reach = len(self._taps) - 1
        s_rows, u_rows, p_rows, bounds = [], [], [], []
        for run in self._segments:
            if len(run) <= reach:
                continue
            frames = np.array(run)
            w, u, p = frames[:, :n], frames[:, n : n + a], frames[:, n + a : n + 2 * a]
            applied = sum(self._taps[k] * u[reach - k : len(u) - k] for k in range(reach + 1))
            first = sum(len(r) for r in s_rows)
            s_rows.append(w[reach:] - (applied if self.im is None else applied @ self.im.T))
            u_rows.append(u[reach:])
            p_rows.append(p[reach:])
            bounds.append((first, first + len(s_rows[-1])))
        return identify(np.concatenate(s_rows), np.concatenate(u_rows), np.concatenate(p_rows),
                        self.im, segments=bounds)

    def warning(self, found: Identification) -> str | None:
        """A warning when the identified delay differs from ``pol_delay`` by more than
        :data:`DELAY_TOLERANCE_FRAMES` (and by more than twice its uncertainty)."""
        error = found.delay_frames - self.pol_delay
        if abs(error) > DELAY_TOLERANCE_FRAMES and abs(error) > 2 * found.delay_uncertainty:
            return (f"warning: the identified delay {found.delay_frames:.3f} ± "
                    f"{found.delay_uncertainty:.3f} frames differs from the daemon's pol_delay "
                    f"{self.pol_delay:g} by {error:+.2f} frames: set pol_delay to it")
        return None
