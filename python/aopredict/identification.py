"""Loop delay and optical gain identified from closed-loop telemetry (issue 9, point 3).

The loop's model (:mod:`aopredict.sim.loop`, :mod:`aopredict.stability`): the WFS measures

    s(t) = g·IM·(φ(t) − u_a(t)) + n(t),    u_a(t) = (1 − f)·u(t − i) + f·u(t − i − 1),

``d = i + f`` the true delay in frames and ``g`` the optical gain (the scale of IM that makes
POL consistent). In closed loop the commands ``u`` are made from past measurements, so they are
correlated with ``φ``: a plain regression of ``s`` on past ``u`` is biased, and with a linear
time-invariant controller and no excitation every (d, g) explains the data (``w = S(d, g)⁻¹ s``
is a self-consistent POL for any of them). What breaks the ambiguity is a known excitation
independent of ``φ`` and ``n``: a small pseudo-random probe ``p`` added to the commands (the
daemon's ``probe_rms``), the continuous form of cacao's open-loop latency test and of the
dithering used to track a pyramid's optical gain.

:func:`identify` uses the probe as an instrumental variable. The relation
``s = −g·D(z)·IM·u + e`` (``e = g·IM·φ + n``) holds for any filter applied to both sides, so
``s``, ``u`` and ``p`` are first differenced (``DIFFERENCES``): that removes most of the slow,
large turbulence in ``e`` and of the loop's correction in ``u``, which would otherwise swamp
the probe's response. With ``v_k(t) = IM·Δu(t − k)`` and ``z_j(t) = IM·Δp(t − j)``
(j, k = 1 … K) it solves ``Σ_t ⟨z_j, Δs⟩ = Σ_k β_k Σ_t ⟨z_j, v_k⟩``. The probe is independent
of the disturbance, so ``β_k → −g·D_k`` (the plant's response to a command) whatever the
controller did with the probe's effect. (d, g) is the two-tap delay model closest to β
(:func:`_two_tap`). Uncertainties are the delete-one-block jackknife over contiguous blocks of
frames, so they include the disturbance's own correlation in time. Measured
(``tests/test_identification.py`` and an unseen atmosphere seed, 76 elements, integrator loop,
20 s at 1 kHz, probe at 1% of the residual RMS, true delays 1.0–3.5 with POL at the integer
part, gains 0.7–1.3): delay within 0.043 frame, gain within 4.9%, each error within 2.1 of
its reported σ.

Without a probe nothing in the data is known to be independent of the disturbance, and the
reported uncertainties are infinite: the estimate (a plain regression) is shown but not
trusted.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Longest delay searched [frames] by default; the response is estimated for lags 1 … K,
#: K = ``max_delay_frames + 2``.
MAX_DELAY_FRAMES = 6
#: Contiguous blocks of the jackknife.
BLOCKS = 10
#: Order of the difference applied to residuals and commands before the regression.
DIFFERENCES = 1


@dataclass(frozen=True)
class Identification:
    """What :func:`identify` found.

    Attributes
    ----------
    delay_frames : float
        Command-to-measurement delay in frames (fractional: ``i + f``).
    gain : float
        Optical gain: the measured response is ``gain`` times the interaction matrix's.
    delay_uncertainty, gain_uncertainty : float
        One standard deviation (jackknife); ``inf`` without a probe.
    response : ndarray (K,)
        ``β_k``, k = 1 … K: the measured response to a command k frames earlier, in units of
        IM (``−g·D_k`` for the two-tap model).
    probe : bool
        Whether a probe was used.
    n_frames : int
        Frames used.
    """

    delay_frames: float
    gain: float
    delay_uncertainty: float
    gain_uncertainty: float
    response: np.ndarray
    probe: bool
    n_frames: int

    def describe(self) -> str:
        """One line for a log."""
        return (f"delay {self.delay_frames:.3f} ± {self.delay_uncertainty:.3f} frames, "
                f"gain {self.gain:.3f} ± {self.gain_uncertainty:.3f}"
                + ("" if self.probe else " (no probe: not identifiable)"))


def _two_tap(beta: np.ndarray) -> tuple[float, float]:
    """(delay, gain) of the model ``β_k = −g·D_k(d)`` closest to ``β`` (k = 1 … K).

    The pair of adjacent taps that leaves the least of β outside it holds the delay; on it
    ``g = −(β_i + β_{i+1})`` and ``d = i + β_{i+1}/(β_i + β_{i+1})``, unclipped, so that the
    estimate is continuous across integer delays (both neighbouring pairs then agree)."""
    a = -np.asarray(beta, dtype=np.float64)
    total = float(np.sum(a * a))
    best = None
    for i in range(len(a) - 1):
        pair = a[i] + a[i + 1]
        if pair <= 0:
            continue
        misfit = total - a[i] ** 2 - a[i + 1] ** 2
        if best is None or misfit < best[0]:
            best = (misfit, i + 1 + a[i + 1] / pair, pair)
    if best is None:
        return float("nan"), 0.0
    return float(best[1]), float(best[2])


def _lagged_sums(x: np.ndarray, y: np.ndarray, lags_x, lags_y, start: int, stop: int):
    """``S[a, b] = Σ_{t=start}^{stop−1} ⟨x(t − lags_x[a]), y(t − lags_y[b])⟩``."""
    out = np.empty((len(lags_x), len(lags_y)))
    for a, lx in enumerate(lags_x):
        xa = x[start - lx : stop - lx]
        for b, ly in enumerate(lags_y):
            out[a, b] = np.vdot(xa, y[start - ly : stop - ly])
    return out


def identify(residual, commands, probe=None, interaction_matrix=None, *,
             max_delay_frames: int = MAX_DELAY_FRAMES, blocks: int = BLOCKS,
             segments=None) -> Identification:
    """Identify the loop delay and optical gain from closed-loop telemetry.

    Parameters
    ----------
    residual : array_like (T, n_wfs)
        WFS measurements ``s(t)``, one row per frame, in the units IM maps commands to.
    commands : array_like (T, n_act)
        Commands ``u(t)`` sent at each frame (the probe included), in command units.
    probe : array_like (T, n_act), optional
        The probe part of ``commands``: white, zero-mean and independent of the disturbance
        (the daemon's ``probe_rms``). Without it the uncertainties are infinite.
    interaction_matrix : array_like (n_wfs, n_act), optional
        IM; the identity by default (zonal loop, n_wfs = n_act).
    max_delay_frames : int
        Longest delay considered (≥ 1).
    blocks : int
        Contiguous blocks of the jackknife (≥ 3; about that many, each within a segment).
    segments : sequence of (int, int), optional
        Row ranges ``[start, stop)`` of consecutive frames (between them frames were lost or
        refused): differences and lags never cross a boundary. Default: all rows are one.

    Returns
    -------
    Identification

    Raises
    ------
    ValueError
        On inconsistent shapes, non-finite values, too few frames, or a probe that is zero.
    """
    s = _finite_2d(residual, "residual")
    u = _finite_2d(commands, "commands")
    n_frames = len(s)
    if u.shape[0] != n_frames:
        raise ValueError(f"residual has {n_frames} frames, commands {u.shape[0]}")
    if interaction_matrix is None:
        if s.shape[1] != u.shape[1]:
            raise ValueError(f"without an interaction matrix residual and commands need the "
                             f"same width, got {s.shape[1]} and {u.shape[1]}")
        im = None
    else:
        im = _finite_2d(interaction_matrix, "interaction_matrix")
        if im.shape != (s.shape[1], u.shape[1]):
            raise ValueError(f"interaction matrix must be ({s.shape[1]}, {u.shape[1]}), got "
                             f"{im.shape}")
    if int(max_delay_frames) != max_delay_frames or max_delay_frames < 1:
        raise ValueError(f"max_delay_frames must be an integer ≥ 1, got {max_delay_frames}")
    if int(blocks) != blocks or blocks < 3:
        raise ValueError(f"blocks must be an integer ≥ 3, got {blocks}")
    n_lags = int(max_delay_frames) + 2
    lags = list(range(1, n_lags + 1))
    if n_frames < blocks * 10 * n_lags:
        raise ValueError(f"{n_frames} frames are too few: need at least {blocks * 10 * n_lags}")
    if segments is not None and sum(b - a for a, b in _segments(segments, n_frames)) < \
            blocks * 10 * n_lags:
        raise ValueError(f"the segments hold too few frames: need at least "
                         f"{blocks * 10 * n_lags}")
    if probe is not None:
        p = _finite_2d(probe, "probe")
        if p.shape != u.shape:
            raise ValueError(f"probe shape {p.shape} differs from the commands' {u.shape}")
        if not np.any(p):
            raise ValueError("the probe is zero")
    else:
        p = None
    # Prewhitening: s = −g·D·IM·u + e holds for any common filter of s and u, and a
    # difference removes most of e (the turbulence) and of u (the loop's correction), whose
    # slow, large values would otherwise swamp the probe's response. Within each segment.
    spans = _jackknife_spans(_segments(segments, n_frames), blocks, n_lags)
    a_blocks, b_blocks = [], []
    for lo, hi, first in spans:  # rows [lo, hi) of one segment starting at `first`
        seg = slice(first, hi)
        ds = np.diff(s[seg], n=DIFFERENCES, axis=0)
        du = np.diff(u[seg], n=DIFFERENCES, axis=0)
        instrument = du if p is None else np.diff(p[seg], n=DIFFERENCES, axis=0)
        # In WFS space: ⟨IM a, IM b⟩ = aᵀ (IMᵀ IM) b and ⟨IM a, s⟩ = aᵀ (IMᵀ s).
        metric = instrument if im is None else instrument @ (im.T @ im)
        ds_act = ds if im is None else ds @ im
        start, stop = lo - first - DIFFERENCES, hi - first - DIFFERENCES
        a_blocks.append(_lagged_sums(metric, du, lags, lags, start, stop))
        b_blocks.append(_lagged_sums(instrument, ds_act, lags, [0], start, stop)[:, 0])
    a_blocks, b_blocks = np.array(a_blocks), np.array(b_blocks)
    blocks = len(spans)
    a_all, b_all = a_blocks.sum(axis=0), b_blocks.sum(axis=0)
    beta = np.linalg.lstsq(a_all, b_all, rcond=None)[0]
    delay, gain = _two_tap(beta)
    if p is None:
        return Identification(delay, gain, float("inf"), float("inf"), beta, False, n_frames)
    leave_out = np.array([_two_tap(np.linalg.lstsq(a_all - a_blocks[k], b_all - b_blocks[k],
                                                   rcond=None)[0]) for k in range(blocks)])
    scale = (blocks - 1) / blocks
    spread = np.sqrt(scale * np.sum((leave_out - leave_out.mean(axis=0)) ** 2, axis=0))
    if not np.isfinite(delay):
        spread[:] = np.inf
    return Identification(delay, gain, float(spread[0]), float(spread[1]), beta, True, n_frames)


def _segments(segments, n_frames: int) -> list[tuple[int, int]]:
    if segments is None:
        return [(0, n_frames)]
    out, last = [], 0
    for a, b in segments:
        a, b = int(a), int(b)
        if not last <= a < b <= n_frames:
            raise ValueError(f"segments must be increasing, disjoint row ranges within "
                             f"[0, {n_frames}), got ({a}, {b})")
        out.append((a, b))
        last = b
    return out


def _jackknife_spans(segments, blocks: int, n_lags: int) -> list[tuple[int, int, int]]:
    """About ``blocks`` spans ``(lo, hi, first)`` of rows with a full lag history inside
    their segment ``[first, …)``; segments too short for one are skipped."""
    usable = [(a, b) for a, b in segments if b - a > n_lags + DIFFERENCES + 10]
    total = sum(b - a for a, b in usable)
    spans = []
    for a, b in usable:
        k = max(1, round(blocks * (b - a) / total))
        edges = np.linspace(a + n_lags + DIFFERENCES, b, k + 1).astype(int)
        spans += [(lo, hi, a) for lo, hi in zip(edges[:-1], edges[1:]) if hi > lo]
    if len(spans) < 3:
        raise ValueError(f"the frames make {len(spans)} usable blocks; need at least 3")
    return spans


def probe_sequence(n_frames: int, n_act: int, rms: float, seed: int = 0) -> np.ndarray:
    """A white pseudo-random ±``rms`` probe (T, n_act), float32 (binary: the least peak
    amplitude for its power)."""
    rng = np.random.default_rng(seed)
    return (rms * (2 * rng.integers(0, 2, (n_frames, n_act)) - 1)).astype(np.float32)


def _finite_2d(x, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"{name} must be a non-empty 2-D array, got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} holds NaN or Inf")
    return a
