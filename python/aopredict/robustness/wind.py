"""The gain through a wind change (issue 9, points 6 and 7): the live trainer, offline.

The wind of every layer turns by 90° and doubles in speed (:class:`~aopredict.sim.evolving.
WindChange`). The live system is emulated without shared memory: the POL telemetry is fed to
the live trainer itself (:class:`~aopredict.rtc.trainer.LiveTrainer`, its defaults: 60 s and
10 s windows, stability check) ``DECIDE_EVERY`` blocks at a time, deciding on the newest only
as a trainer that takes about that long per decision does live; each filter it publishes is
applied from the next such period on. With exact POL the POL frames ``φ + n`` do not depend
on the controller, so one pass gives every filter's commands. The integrator runs on the same
frames; the gain is the ratio of their true residuals.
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
#: Windows of the residual series (s): the "worse than the integrator" span is counted in
#: these, the minimum gain over windows of GAIN_WINDOW_S.
WINDOW_S = 0.1
GAIN_WINDOW_S = 1.0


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
    first, published = None, []
    for a in range(0, n - chunk, chunk):
        for decision in trainer.add(pol[a:a + chunk]):
            if decision.published:
                current = decision.filter
                published.append(decision.block)
        b, c = a + chunk, min(a + 2 * chunk, n)
        if published and first is None:
            first = b
        if first is not None:
            command[b:c] = Predictor(current).run(np.ascontiguousarray(pol[b - history:c]))[
                history:]
    predictive = _window_rms(phase - loop.applied(command), rate)
    integrator = _window_rms(phase - loop.applied(pol), rate)
    t_s = (np.arange(len(predictive)) + 0.5) * WINDOW_S
    first = n if first is None else first
    after = t_s >= first / rate
    per = int(round(GAIN_WINDOW_S / WINDOW_S))
    k = (np.count_nonzero(after) // per) * per
    p1 = np.sqrt(np.mean(predictive[after][:k].reshape(-1, per) ** 2, axis=1))
    i1 = np.sqrt(np.mean(integrator[after][:k].reshape(-1, per) ** 2, axis=1))
    return {
        "duration_s": duration_s, "decide_every_s": chunk / rate,
        "window_s": trainer.window_blocks * trainer.block_frames / rate,
        "change": {"start_s": change.start_s, "duration_s": change.duration_s,
                   "rotation_deg": math.degrees(change.rotation_rad),
                   "speed_factor": change.speed_factor},
        "first_filter_s": first / rate, "published_blocks": published,
        "t_s": t_s.tolist(), "predictive_rms_nm": predictive.tolist(),
        "integrator_rms_nm": integrator.tolist(),
        "min_gain": float(np.min(i1 / p1)) if k else None,
        "gain": float(np.sqrt(np.mean(integrator[after] ** 2) / np.mean(predictive[after] ** 2)))
        if k else None,
        "worse_than_integrator_s": _longest(predictive[after] > integrator[after]) * WINDOW_S,
    }


def _window_rms(residual: np.ndarray, rate: float) -> np.ndarray:
    """RMS (nm) over elements and each WINDOW_S of frames."""
    per = int(round(WINDOW_S * rate))
    k = len(residual) // per * per
    r = residual[:k].astype(np.float64).reshape(-1, per * residual.shape[1])
    return np.sqrt(np.mean(r**2, axis=1))


def _longest(mask: np.ndarray) -> int:
    """Longest run of True."""
    best = run = 0
    for m in mask:
        run = run + 1 if m else 0
        best = max(best, run)
    return best
