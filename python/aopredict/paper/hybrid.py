"""§7.2: EOF constrained by a physical model, against training length.

"Where measurements are few or noisy, EOF may artificially fit measurement noise … This can be
mitigated with hybrid approaches, combining EOF with a physical model of wavefront evolution."
On the §5 case, three controllers are trained on the first ``train_s`` of the telemetry and
scored on the same later sequence, in the closed loop with exact POL
(:meth:`~aopredict.sim.loop.AOLoop.run_batch`): the EOF filter (``fit``'s ``"auto"``), the
hybrid (``prior="frozen-flow"``: Tikhonov toward the frozen-flow predictor identified on the
training rows, :mod:`aopredict.flow_model`, λ tuned held out) and the integrator.
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ..filter import Filter
from ..sim.loop import AOLoop
from ..sim.paper_phase import paper_phase_nm
from ..sim.pupil import Pupil
from ..training import fit
from . import wavefront_plots as figures
from .report import Result

#: Training lengths [s]: the issue's short ones, and a long one.
TRAIN_S = (2.0, 4.0, 15.0, 60.0)
QUICK_TRAIN_S = (2.0, 4.0, 15.0)
#: The short ones, over which hybrid_short_training_gain is taken.
SHORT_S = (2.0, 4.0, 15.0)
#: Scored sequence [s], after the longest training set.
EVAL_S = 5.0


def simulate(case, train_s=TRAIN_S, pupil: Pupil | None = None, eval_s: float = EVAL_S) -> dict:
    """Residual WFE (nm) of EOF, hybrid and integrator for each training length."""
    from .wavefront import wfe_nm

    pupil = pupil or Pupil()
    xy = pupil.centres_m / pupil.pitch_m
    n_longest, n_eval = int(max(train_s) * case.rate_hz), int(eval_s * case.rate_hz)
    phase = paper_phase_nm(pupil, (n_longest + n_eval) / case.rate_hz, case.rate_hz, case.r0_m,
                           case.seed, case.input_rms_nm)
    telemetry = phase[:n_longest] + AOLoop(noise_nm=case.noise_nm,
                                           seed=case.seed + 400).noise((n_longest, pupil.n_elements))
    loop = AOLoop(lag=case.lag, noise_nm=case.noise_nm, seed=case.seed + 401)
    skip = 2 * case.order

    def residual_nm(filt: Filter) -> float:
        r = loop.run_batch(phase[n_longest:], filt).residual[skip:]
        return float(np.sqrt(np.mean(wfe_nm(r) ** 2)))

    out = {"train_s": list(train_s), "eof": [], "hybrid": [], "eof_method": [],
           "hybrid_regularization": [],
           "integrator": residual_nm(Filter.identity(pupil.n_elements, case.order, case.lag))}
    for seconds in train_s:
        data = telemetry[-int(seconds * case.rate_hz):]  # the most recent: next to the scored
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # a fit that returns the integrator
            eof = fit(data, order=case.order, lag=case.lag)
            hybrid = fit(data, order=case.order, lag=case.lag, prior="frozen-flow", positions=xy)
        out["eof"].append(residual_nm(eof))
        out["hybrid"].append(residual_nm(hybrid))
        out["eof_method"].append(eof.method)
        out["hybrid_regularization"].append(hybrid.regularization)
    return out


def run(case, out_dir: Path, quick: bool = False, pupil: Pupil | None = None) -> list[Result]:
    """Figure ``hybrid_training_length.png`` and the keys of results.json."""
    train_s = QUICK_TRAIN_S if quick else TRAIN_S
    sim = simulate(case, train_s, pupil)
    figures.hybrid_training_length(sim, Path(out_dir) / "hybrid_training_length.png")
    short = [k for k, s in enumerate(sim["train_s"]) if s in SHORT_S]
    gains = [min(sim["eof"][k], sim["integrator"]) / sim["hybrid"][k] for k in short]
    results = [
        Result("hybrid_short_training_gain", "smallest over 2, 4 and 15 s of training: the "
               "better of EOF and integrator / hybrid (EOF toward the frozen flow)",
               min(gains), "> 1 (§7.2)", "×", "§7.2"),
    ]
    for k, seconds in enumerate(sim["train_s"]):
        tag = f"{seconds:g}s".replace(".", "_")
        results += [
            Result(f"hybrid_{tag}_nm", f"residual WFE, hybrid, {seconds:g} s of training",
                   sim["hybrid"][k], "—", "nm", "§7.2"),
            Result(f"hybrid_eof_{tag}_nm", f"residual WFE, EOF (auto: {sim['eof_method'][k]}), "
                   f"{seconds:g} s of training", sim["eof"][k], "—", "nm", "§7.2"),
        ]
    results.append(Result("hybrid_integrator_nm", "residual WFE, integrator (same sequence)",
                          sim["integrator"], "—", "nm", "§7.2"))
    return results
