"""§5: full-wavefront frozen-flow prediction, 404 zonal elements, 2-frame lag, 1 kHz."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..training import fit
from ..sim.paper_phase import paper_phase_nm
from ..sim.loop import AOLoop, OpenLoopIntegrator, PredictiveController
from ..sim.pupil import Pupil
from . import local, wavefront_plots as figures
from .report import Result


@dataclass(frozen=True)
class WavefrontCase:
    """Parameters of the §5 case (defaults: the paper's; see docs/paper.md)."""

    rate_hz: float = 1000.0
    train_s: float = 60.0
    eval_s: float = 60.0
    lag: float = 2.0
    order: int = 12
    input_rms_nm: float = 2000.0
    noise_nm: float = 1.51
    r0_m: float = 0.2
    seed: int = 1

    @classmethod
    def quick(cls) -> "WavefrontCase":
        return cls(train_s=60.0, eval_s=5.0)


def wfe_nm(x: np.ndarray) -> np.ndarray:
    """Wavefront error of each frame: RMS over the elements with piston removed, nm."""
    x = np.asarray(x, dtype=np.float64)
    return np.sqrt(np.var(x, axis=-1))


def simulate(case: WavefrontCase, pupil: Pupil | None = None) -> dict:
    """Train on ``train_s`` of open-loop telemetry, then close the loop for ``eval_s``.

    Returns the evaluation phase, the training telemetry and the residuals (nm, frames ×
    elements) of both controllers, the filter, and timings.
    """
    pupil = pupil or Pupil()
    n_train = int(case.train_s * case.rate_hz)
    n_eval = int(case.eval_s * case.rate_hz)
    t0 = time.perf_counter()
    phase = paper_phase_nm(pupil, (n_train + n_eval) / case.rate_hz, case.rate_hz, case.r0_m,
                           case.seed, case.input_rms_nm)
    t_atm = time.perf_counter() - t0

    # Training telemetry: the open-loop (POL) measurements, with WFS noise.
    train_loop = AOLoop(lag=case.lag, noise_nm=case.noise_nm, seed=case.seed + 100)
    telemetry = phase[:n_train] + train_loop.noise((n_train, pupil.n_elements))
    t0 = time.perf_counter()
    filt = fit(telemetry, order=case.order, lag=case.lag)
    t_fit = time.perf_counter() - t0

    loop = AOLoop(lag=case.lag, noise_nm=case.noise_nm, seed=case.seed + 200)
    evaluation = phase[n_train:]
    t0 = time.perf_counter()
    integrator = loop.run(evaluation, OpenLoopIntegrator())
    predictive = loop.run(evaluation, PredictiveController(filt))
    t_loop = time.perf_counter() - t0
    return {
        "pupil": pupil, "filter": filt, "phase": evaluation, "telemetry": telemetry,
        "integrator": integrator.residual, "predictive": predictive.residual,
        "timing_s": {"atmosphere": t_atm, "fit": t_fit, "loops": t_loop},
    }


def run(out_dir: Path, quick: bool = False) -> tuple[list[Result], dict]:
    """The §5 case with its figures; returns the results and the simulated sequences."""
    case = WavefrontCase.quick() if quick else WavefrontCase()
    sim = simulate(case)
    skip = 2 * case.order  # frames before the predictor's history is full
    wfe = {k: wfe_nm(sim[k][skip:]) for k in ("phase", "integrator", "predictive")}
    rms = {k: float(np.sqrt(np.mean(v**2))) for k, v in wfe.items()}
    out_dir = Path(out_dir)
    figures.wavefront_error(wfe, case.rate_hz, out_dir / "wavefront_error.png")
    figures.residual_maps(sim["pupil"], sim["integrator"], sim["predictive"],
                          out_dir / "wavefront_residual_maps.png")
    figures.kernel(sim["pupil"], sim["filter"], out_dir / "wavefront_kernel.png")
    local_results = local.run(case, sim, out_dir, quick=quick)
    figures.residual_std_maps(sim["pupil"], sim["integrator"][skip:], sim["predictive"][skip:],
                              out_dir / "wavefront_residual_std.png")
    results = [
        Result("wavefront_input_nm", "open-loop input WFE (piston removed)", rms["phase"],
               "2000", "nm", "§5.1"),
        Result("wavefront_integrator_nm", "residual WFE, unity-gain integrator",
               rms["integrator"], "35.3", "nm", "§5.1.3"),
        Result("wavefront_predictive_nm", "residual WFE, EOF predictive filter (order 12)",
               rms["predictive"], "5.03", "nm", "§5.1.3"),
        Result("wavefront_gain", "integrator / predictive residual",
               rms["integrator"] / rms["predictive"], "7.0", "×", "§5.1.3"),
        Result("wavefront_regularization", f"automatic Tikhonov λ (relative), method "
               f"{sim['filter'].method}", sim["filter"].regularization, "—", "", "§2.4"),
        Result("wavefront_fit_s", "training time (60 s × 404 values)" if not quick
               else "training time (quick)", sim["timing_s"]["fit"], "—", "s", "§5.1.1"),
    ] + local_results
    return results, sim
