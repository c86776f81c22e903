"""§2.5 and §7.1: predicting a sky direction without a WFS, from the on-axis WFS.

The §5 atmosphere with its layers at altitude (:data:`~aopredict.sim.atmosphere.PAPER_PROFILE`)
is seen on axis, where the WFS is, and in a science direction ``offset_arcsec`` away, where a
truth sensor (the same elements and noise) is present only during training (§7.1: "a sensor
should be deployed in the desired sky location to train the predictive filter"). The on-axis
loop runs with exact POL, so each controller's commands are its outputs on the on-axis POL
(:meth:`~aopredict.sim.loop.AOLoop.run_batch`), and the science direction's residual is its
phase minus the applied commands. Both sensors see no piston. Three controllers: the on-axis integrator, the on-axis EOF
predictor (the telemetry's own filter) and the off-axis predictor, trained with
``fit(targets=truth)``, which maps the on-axis POL history to the science direction's future.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..realtime import Predictor
from ..sim.loop import AOLoop
from ..sim.paper_phase import paper_phase_nm
from ..sim.pupil import Pupil
from ..training import fit
from . import wavefront_plots as figures
from .report import Result

ARCSEC_RAD = np.pi / 180 / 3600


@dataclass(frozen=True)
class OffAxisCase:
    """The off-axis case: the §5 loop, a science direction ``offset_arcsec`` away at
    ``position_angle_rad`` (x toward y), ``train_s`` of training and ``eval_s`` scored."""

    offset_arcsec: float = 1.0
    position_angle_rad: float = 0.5
    train_s: float = 30.0
    eval_s: float = 10.0

    @classmethod
    def quick(cls) -> "OffAxisCase":
        return cls(train_s=20.0, eval_s=5.0)

    @property
    def direction_rad(self) -> tuple[float, float]:
        r = self.offset_arcsec * ARCSEC_RAD
        return (r * np.cos(self.position_angle_rad), r * np.sin(self.position_angle_rad))


def simulate(case, offaxis: OffAxisCase, pupil: Pupil | None = None) -> dict:
    """Residuals (nm, frames × elements) in the science direction of the three controllers,
    and on axis of the on-axis predictor, with the two filters. ``case`` is the §5
    :class:`~aopredict.paper.wavefront.WavefrontCase` (rate, lag, order, noise, r0, seed)."""
    pupil = pupil or Pupil()
    n_train = int(offaxis.train_s * case.rate_hz)
    n_eval = int(offaxis.eval_s * case.rate_hz)
    on, off = paper_phase_nm(pupil, (n_train + n_eval) / case.rate_hz, case.rate_hz, case.r0_m,
                             case.seed, case.input_rms_nm,
                             directions_rad=[(0.0, 0.0), offaxis.direction_rad])
    loop = AOLoop(lag=case.lag, noise_nm=case.noise_nm, seed=case.seed + 300)
    pol = on + loop.noise(on.shape)  # exact POL: w = φ + n whatever the commands were
    truth = off + AOLoop(noise_nm=case.noise_nm, seed=case.seed + 301).noise(off.shape)
    # Both sensors are blind to piston, as wavefront sensors are; the residuals are scored
    # piston-removed (the WFE). Off axis, the piston differs from the axis's by much more than
    # the wavefront a filter can predict, and would otherwise dominate what fit minimises.
    pol -= pol.mean(axis=1, keepdims=True)
    truth -= truth.mean(axis=1, keepdims=True)
    onaxis_filter = fit(pol[:n_train], order=case.order, lag=case.lag)
    offaxis_filter = fit(pol[:n_train], order=case.order, lag=case.lag,
                         targets=truth[:n_train])
    evaluation = pol[n_train:]
    commands = {"integrator": evaluation,
                "onaxis_predictive": Predictor(onaxis_filter).run(evaluation),
                "offaxis_predictive": Predictor(offaxis_filter).run(evaluation)}
    science = {k: off[n_train:] - loop.applied(u) for k, u in commands.items()}
    return {"science": science, "onaxis": on[n_train:] - loop.applied(commands["onaxis_predictive"]),
            "onaxis_filter": onaxis_filter, "offaxis_filter": offaxis_filter,
            "science_phase": off[n_train:]}


def run(case, out_dir: Path, quick: bool = False, pupil: Pupil | None = None) -> list[Result]:
    """The off-axis case: figure ``offaxis_residual.png`` and the keys of results.json."""
    from .wavefront import wfe_nm

    offaxis = OffAxisCase.quick() if quick else OffAxisCase()
    sim = simulate(case, offaxis, pupil)
    skip = 2 * case.order
    wfe = {k: wfe_nm(v[skip:]) for k, v in sim["science"].items()}
    wfe["onaxis"] = wfe_nm(sim["onaxis"][skip:])
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in wfe.items()}
    figures.offaxis_residual(wfe, case.rate_hz, offaxis.offset_arcsec,
                             Path(out_dir) / "offaxis_residual.png")
    where = f'{offaxis.offset_arcsec:g}" off axis, {offaxis.train_s:g} s training'
    return [
        Result("offaxis_integrator_nm", f"science-direction WFE, on-axis integrator ({where})",
               rms["integrator"], "—", "nm", "§7.1"),
        Result("offaxis_onaxis_predictive_nm", "science-direction WFE, on-axis EOF predictor",
               rms["onaxis_predictive"], "—", "nm", "§7.1"),
        Result("offaxis_predictive_nm", "science-direction WFE, off-axis predictor trained "
               f"with a truth sensor (method {sim['offaxis_filter'].method})",
               rms["offaxis_predictive"], "—", "nm", "§2.5"),
        Result("offaxis_gain", "on-axis predictor / off-axis predictor, science direction",
               rms["onaxis_predictive"] / rms["offaxis_predictive"], "> 1 (§7.1)", "", "§7.1"),
        Result("offaxis_gain_over_integrator", "integrator / off-axis predictor, science "
               "direction", rms["integrator"] / rms["offaxis_predictive"], "—", "", "§7.1"),
    ]
