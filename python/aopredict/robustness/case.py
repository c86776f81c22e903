"""The loop the robustness study perturbs, and the filter it deploys (issue 9, point 7).

A 100-element zonal loop in the §5 recipe (frozen flow, 2000 nm input, 1.51 nm WFS noise,
1 kHz, order 12, 2-frame lag and POL delay). The filter deployed is the one the live system
would publish: :func:`aopredict.fit` with ``"auto"`` (the integrator when nothing beats it),
then the stability check of :mod:`aopredict.stability`, and, if that fails, the
least-regularised filter that passes, toward zero or toward the integrator, whichever predicts
the held-out rows better, kept only if it beats the integrator there.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np

from ..filter import Filter
from ..gram import normal_equations, row_range
from ..sim.paper_phase import paper_phase_nm
from ..sim.loop import AOLoop, OpenLoopIntegrator, PredictiveController
from ..sim.pupil import Pupil
from ..stability import check, least_regularised_stable
from ..solve import PRIORS
from ..training import fit, fit_normal_equations, holdout_split


@dataclass(frozen=True)
class RobustnessCase:
    """Parameters of the perturbed loop (seconds, nm, frames)."""

    n_across: int = 12
    rate_hz: float = 1000.0
    order: int = 12
    lag: float = 2.0
    pol_delay: float = 2.0
    input_rms_nm: float = 2000.0
    noise_nm: float = 1.51
    train_s: float = 15.0
    eval_s: float = 4.0
    seed: int = 1

    @classmethod
    def quick(cls) -> "RobustnessCase":
        return cls(train_s=8.0, eval_s=2.0)

    def with_(self, **changes) -> "RobustnessCase":
        return replace(self, **changes)


def phases_nm(case: RobustnessCase, n_frames: int) -> np.ndarray:
    """Open-loop phase (T, m) scaled to ``input_rms_nm`` of piston-removed WFE."""
    return paper_phase_nm(Pupil(n_across=case.n_across), n_frames / case.rate_hz, case.rate_hz,
                          0.2, case.seed, case.input_rms_nm)


def deployed_filter(pol: np.ndarray, case: RobustnessCase,
                    checked: bool = True) -> tuple[Filter, str]:
    """The filter the live system would publish for POL telemetry ``pol``, and how it came
    (``checked=False``: :func:`aopredict.fit`'s, without the stability check)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the identity is reported as the method
        filt = fit(pol, order=case.order, lag=case.lag)
    if filt.method == "identity":
        return filt, "identity (nothing beat the integrator)"
    if not checked or check(filt, case.pol_delay).stable:
        return filt, f"{filt.method}, λ = {filt.regularization:.3g}"
    start, stop = row_range(len(pol), case.order, case.lag)
    m = pol.shape[1]
    neq = normal_equations(pol, m, case.order, case.lag, start, stop)
    # Held out as fit does: each λ fitted on the oldest 80% of the rows, scored on the rest.
    split = holdout_split(start, stop)
    early = normal_equations(pol, m, case.order, case.lag, start, split)
    held = normal_equations(pol, m, case.order, case.lag, split, stop)
    identity = Filter.identity(m, case.order, case.lag)
    best = (np.sum(held.residual_power(identity.matrix)), identity,
            "identity (no stable filter beat the integrator)")
    for prior in PRIORS:
        stiff, lam, _ = least_regularised_stable(
            lambda x, p=prior: fit_normal_equations(neq, x, prior=p),
            math.log10(max(filt.regularization, 1e-12)), lambda f: check(f, case.pol_delay))
        if stiff is None:
            continue
        try:
            score = np.sum(held.residual_power(fit_normal_equations(early, lam,
                                                                    prior=prior).matrix))
        except np.linalg.LinAlgError:
            continue
        if score < best[0]:
            best = (score, stiff, f"stabilised toward {prior}, λ = {lam:.3g}")
    return best[1], best[2]


def closed_loop_rms_nm(phase: np.ndarray, filt: Filter, case: RobustnessCase, true_delay: float,
                       optical_gain: float = 1.0, noise_nm: float | None = None) -> dict:
    """True residual RMS (nm, the second half of the run) of the predictive loop and of the
    integrator, with the DM's true delay and the WFS's optical gain; inf if it diverged."""
    loop = AOLoop(lag=true_delay, pol_delay=case.pol_delay, optical_gain=optical_gain,
                  noise_nm=case.noise_nm if noise_nm is None else noise_nm, seed=case.seed + 7)
    out = {}
    for name, controller in (("predictive", PredictiveController(filt)),
                             ("integrator", OpenLoopIntegrator())):
        with np.errstate(over="ignore", invalid="ignore"):
            r = loop.run(phase, controller).rms_nm(len(phase) // 2)
        out[name] = r if math.isfinite(r) and r < 1e6 else math.inf
    return out
