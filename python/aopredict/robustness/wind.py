"""The gain through a wind change (issue 9, points 6 and 7): the live trainer, offline.

The wind of every layer turns by 90° and doubles in speed (:class:`~aopredict.sim.evolving.
WindChange`). The live system is emulated without shared memory: the POL telemetry is fed to
the live trainer itself (:class:`~aopredict.rtc.trainer.LiveTrainer`, its defaults: 60 s and
10 s windows, stability check) ``DECIDE_EVERY`` blocks at a time, deciding on the newest only
as a trainer that takes about that long per decision does live; each filter it publishes is
applied one period after the frames it was decided on (the decision's own time). With exact POL the POL frames ``φ + n`` do not depend
on the controller, so one pass gives every filter's commands. The integrator runs on the same
frames; the gain is the ratio of their true residuals (:func:`compare`, which the live
``aopredict demo`` uses too).
"""
from __future__ import annotations

import math

import numpy as np

from ..filter import Filter
from ..realtime import Predictor
from ..rtc.trainer import LiveTrainer
from ..sim.atmosphere import scale_to_rms_nm
from ..sim.evolving import EvolvingAtmosphere, WindChange
from ..sim.loop import AOLoop
from ..sim.pupil import Pupil
from .case import RobustnessCase

#: Blocks (1 s each) per trainer decision: the live trainer's decisions take ~2 s at 100
#: elements on the 2-core VM (docs/rtc.md).
DECIDE_EVERY = 2
#: Windows (s) of the comparison with the integrator: the span worse than the integrator is
#: counted in WINDOW_S, the gain over GAIN_WINDOW_S.
WINDOW_S = 0.1
GAIN_WINDOW_S = 1.0
#: Gain the summary counts from once reached (issue 9's 5-minute target: 3×).
TARGET_GAIN = 3.0


def scenario(duration_s: float) -> WindChange:
    """90° and 2× speed, over the middle 40% of the run."""
    return WindChange(start_s=0.3 * duration_s, duration_s=0.4 * duration_s,
                      rotation_rad=math.pi / 2, speed_factor=2.0)


def wind_change(case: RobustnessCase, duration_s: float, change: WindChange | None = None,
                decide_every: int = DECIDE_EVERY) -> dict:
    """True residual series of the live-trained predictive loop and of the integrator through
    ``change`` (default :func:`scenario`), with the keys of ``aopredict robustness``."""
    change = scenario(duration_s) if change is None else change
    rate = case.rate_hz
    n = int(round(duration_s * rate))
    atmosphere = EvolvingAtmosphere(Pupil(n_across=case.n_across), r0_m=0.2, rate_hz=rate,
                                    seed=case.seed, wind_change=change)
    phase = scale_to_rms_nm(atmosphere.phases_nm(n, np.float32), case.input_rms_nm,
                            remove_piston=True).astype(np.float32)
    loop = AOLoop(lag=case.lag, noise_nm=case.noise_nm, seed=case.seed + 7)
    pol = phase + loop.noise(phase.shape)
    m = pol.shape[1]
    trainer = LiveTrainer(m, case.order, case.lag, rate_hz=rate, pol_delay=case.pol_delay)
    trainer.latest_only = True
    chunk = decide_every * trainer.block_frames
    if n < 4 * chunk:
        raise ValueError(f"duration_s {duration_s} too short: four decisions need "
                         f"{4 * chunk / rate:g} s")
    current = Filter.identity(m, case.order, case.lag)
    command = pol.copy()  # the identity filter's commands (the integrator)
    history = case.order - 1
    first, published, pending = None, [], []
    for a in range(0, n, chunk):
        if pending and pending[0][0] <= a:  # a filter whose decision is done is in use
            current = pending.pop(0)[1]
            first = a if first is None else first
        # The decision on the frames up to a + chunk takes the next period: its filter is in
        # use from a + 2·chunk on, as that of a live trainer deciding every period would be.
        for decision in trainer.add(pol[a:a + chunk]):
            if decision.published:
                pending.append((a + 2 * chunk, decision.filter))
                published.append(decision.block)
        if first is not None:
            b = min(a + chunk, n)
            command[a:b] = Predictor(current).run(np.ascontiguousarray(pol[a - history:b]))[
                history:]
    live = _frame_rms(phase - loop.applied(command))
    integrator = _frame_rms(phase - loop.applied(pol))
    first = n if first is None else first
    per = int(round(WINDOW_S * rate))
    k = n // per * per
    return {
        "duration_s": duration_s, "decide_every_s": chunk / rate,
        "window_s": trainer.window_blocks * trainer.block_frames / rate,
        "change": {"start_s": change.start_s, "duration_s": change.duration_s,
                   "rotation_deg": math.degrees(change.rotation_rad),
                   "speed_factor": change.speed_factor},
        "first_filter_s": first / rate, "published_blocks": published,
        "t_s": ((np.arange(k // per) + 0.5) * WINDOW_S).tolist(),
        "predictive_rms_nm": np.sqrt(np.mean(live[:k].reshape(-1, per) ** 2, 1)).tolist(),
        "integrator_rms_nm": np.sqrt(np.mean(integrator[:k].reshape(-1, per) ** 2, 1)).tolist(),
        **compare(np.arange(n), live, integrator, rate, first),
    }


def _frame_rms(residual: np.ndarray) -> np.ndarray:
    """Per-frame RMS over the elements, piston removed (nm): the demo's measure of the live
    loop's true residual."""
    return np.sqrt(np.var(residual.astype(np.float64), axis=1))


def compare(steps: np.ndarray, live_rms: np.ndarray, reference: np.ndarray, rate_hz: float,
            from_step: int) -> dict:
    """The live loop against the integrator reference, both per frame, from ``from_step``:
    the smallest gain over GAIN_WINDOW_S windows, the first of them at TARGET_GAIN (s after
    ``from_step``) and the smallest gain from there, and the longest span (s) of WINDOW_S
    windows where the live residual is above the integrator's. Windows that most frames did
    not reach are gaps: no span runs across one, and no gain window holds one."""
    keep = (steps >= from_step) & (steps < len(reference))
    per = max(1, int(round(WINDOW_S * rate_hz)))
    window = (steps[keep] - from_step) // per
    n = int(window.max()) + 1 if np.any(keep) else 0
    live = np.zeros(n)
    ref = np.zeros(n)
    count = np.bincount(window, minlength=n)
    np.add.at(live, window, live_rms[keep] ** 2)
    np.add.at(ref, window, reference[steps[keep]] ** 2)
    full = count > 0.5 * per  # windows that most frames reached; the others are gaps
    index = np.flatnonzero(full)
    live, ref = np.sqrt(live[full] / count[full]), np.sqrt(ref[full] / count[full])
    worse = best = 0
    for i, above in enumerate(live > ref):
        contiguous = i > 0 and index[i] == index[i - 1] + 1
        worse = (worse + 1 if contiguous else 1) if above else 0
        best = max(best, worse)
    # Gain windows of g consecutive 0.1 s windows, only those with none missing.
    g = max(1, int(round(GAIN_WINDOW_S / WINDOW_S)))
    group = index // g
    groups = [k for k in np.unique(group) if np.count_nonzero(group == k) == g]
    gains = np.array([np.sqrt(np.mean(ref[group == k] ** 2) / np.mean(live[group == k] ** 2))
                      for k in groups])
    reached = np.flatnonzero(gains >= TARGET_GAIN)
    settled = gains[reached[0]:] if len(reached) else gains[:0]
    return {"min_gain": float(gains.min()) if len(gains) else None,
            # From the first window at TARGET_GAIN on (the loop has converged).
            "target_gain": TARGET_GAIN,
            "reached_target_s": float(groups[reached[0]] * GAIN_WINDOW_S) if len(reached)
            else None,
            "min_gain_after_reached": float(settled.min()) if len(settled) else None,
            "gain": float(np.sqrt(np.mean(ref**2) / np.mean(live**2))) if len(live) else None,
            "worse_than_integrator_s": best * WINDOW_S,
            "gain_per_window": gains.tolist()}
