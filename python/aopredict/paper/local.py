"""§5.2 made practical: local filters on the §5 case, residual against the radius R.

Each output predicted from the inputs within R pitches (:mod:`aopredict.local_fit`), trained
on the §5 telemetry (60 s) and on its first 15 s, beside the dense filter trained on the same
rows. All filters are scored on the same evaluation sequence, in the closed loop with exact
POL (:meth:`aopredict.sim.loop.AOLoop.run_batch`).
"""
from __future__ import annotations

import time
import warnings
from pathlib import Path

import numpy as np

from ..filter import Filter
from ..neighbourhood import DEFAULT_RADIUS
from ..sim.loop import AOLoop
from ..training import fit
from . import wavefront_plots as figures
from .report import Result

#: Radii tried [pitches] (the default is among them).
RADII = (1.0, 1.5, 2.0, 3.0)
QUICK_RADII = (1.0, 2.0, 3.0)
#: The short training set [s].
SHORT_TRAIN_S = 15.0


def run(case, sim: dict, out_dir: Path, quick: bool = False) -> list[Result]:
    """Residual against R (figure ``wavefront_local_radius.png``) and the keys of results.json."""
    from .wavefront import wfe_nm

    pupil, telemetry = sim["pupil"], sim["telemetry"]
    xy = pupil.centres_m / pupil.pitch_m
    loop = AOLoop(lag=case.lag, noise_nm=case.noise_nm, seed=case.seed + 200)
    skip = 2 * case.order

    def residual_nm(filt: Filter) -> float:
        r = loop.run_batch(sim["phase"], filt).residual[skip:]
        return float(np.sqrt(np.mean(wfe_nm(r) ** 2)))

    n_short = int(SHORT_TRAIN_S * case.rate_hz)
    sets = {"full": telemetry, "short": telemetry[:n_short]}
    dense = {"full": residual_nm(sim["filter"])}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # a dense fit that returns the integrator
        dense["short"] = residual_nm(fit(sets["short"], order=case.order, lag=case.lag))
    curves, fit_s = {}, {}
    for name, data in sets.items():
        curves[name] = []
        for radius in QUICK_RADII if quick else RADII:
            t0 = time.perf_counter()
            filt = fit(data, order=case.order, lag=case.lag, neighbourhood=radius, positions=xy)
            fit_s[(name, radius)] = time.perf_counter() - t0
            curves[name].append((radius, residual_nm(filt)))
    integrator = residual_nm(Filter.identity(pupil.n_elements, case.order, case.lag))
    figures.local_radius(curves, dense, integrator, case.train_s, SHORT_TRAIN_S,
                         Path(out_dir) / "wavefront_local_radius.png")
    at = {name: dict(curve)[DEFAULT_RADIUS] for name, curve in curves.items()}
    return [
        Result("local_residual_nm", f"residual WFE, local filter R = {DEFAULT_RADIUS:g} "
               f"(default), {case.train_s:g} s training", at["full"], "—", "nm", "§5.2"),
        Result("local_to_dense_60s", "local / dense residual, 60 s training", at["full"]
               / dense["full"], "≤ 1.1 (issue 11)", "", "§5.2"),
        Result("local_to_dense_15s", "local / dense residual, 15 s training", at["short"]
               / dense["short"], "≤ 1 (issue 11)", "", "§5.2"),
        Result("local_fit_s", f"local filter training time, R = {DEFAULT_RADIUS:g}, "
               f"{case.train_s:g} s", fit_s[("full", DEFAULT_RADIUS)], "—", "s", "§5.2"),
    ]
