"""Sensitivity of the predictive gain to model errors, noise, training length and a wind
change (issue 9).

``aopredict robustness --out DIR [--quick]`` runs :func:`run`: figures, ``results.json`` and
``results.md``. The loop and the filter it deploys are :mod:`.case`'s; see docs/robustness.md.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from . import plots, study, wind
from .case import RobustnessCase

DELAY_ERRORS = np.round(np.arange(-0.7, 0.71, 0.1), 2)
GAINS = np.round(np.arange(0.5, 1.61, 0.1), 2)
NOISE_NM = (0.5, 1.51, 5.0, 15.0, 50.0)
TRAIN_S = (2.0, 4.0, 8.0, 15.0)
#: Length of the wind-change run (s): the change is its middle 40% (:func:`.wind.scenario`).
WIND_RUN_S = 90.0
QUICK_WIND_RUN_S = 40.0


def run(out_dir, quick: bool = False, case: RobustnessCase | None = None) -> dict:
    """Run every sweep; return ``results.json``'s content (``case``: another loop than
    :class:`RobustnessCase`'s, for tests)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if case is None:
        case = RobustnessCase.quick() if quick else RobustnessCase()
    delays = DELAY_ERRORS[::2] if quick else DELAY_ERRORS
    gains = GAINS[::2] if quick else GAINS
    t0 = time.perf_counter()
    steps = tqdm(total=4, desc="robustness", unit="sweep")
    steps.set_postfix_str("delay and gain errors")
    errors = study.model_errors(case, delays, gains)
    steps.update()
    steps.set_postfix_str("noise")
    noise = study.noise_levels(case, NOISE_NM[1:4] if quick else NOISE_NM)
    steps.update()
    steps.set_postfix_str("training length")
    training = study.training_lengths(case, TRAIN_S[:3] if quick else TRAIN_S)
    steps.update()
    steps.set_postfix_str("wind change")
    turning = wind.wind_change(case, QUICK_WIND_RUN_S if quick else WIND_RUN_S)
    steps.update()
    steps.close()
    plots.model_errors(errors, out)
    plots.gains(noise, training, out)
    plots.wind_change(turning, out)
    results = {
        "stable_delay_error_frames": study._stable_range(errors["delay"]["values"],
                                                         errors["delay"]["stable"]),
        "stable_gain_error": [g - 1.0 for g in study._stable_range(errors["gain"]["values"],
                                                                   errors["gain"]["stable"])],
        "gain_at_nominal": _nominal_gain(errors),
        "unchecked_stable_delay_error_frames": study._stable_range(
            errors["unchecked"]["delay"]["values"], errors["unchecked"]["delay"]["stable"]),
        "unchecked_gain_at_nominal": _nominal_gain(errors["unchecked"]),
        "gain_by_noise": dict(zip(map(str, noise["noise_nm"]), noise["gain"])),
        "min_gain_short_training": float(min(training["gain"])),
        "gain_by_training_s": dict(zip(map(str, training["train_s"]), training["gain"])),
        "wind_change_min_gain": turning["min_gain"],
        "wind_change_worse_than_integrator_s": turning["worse_than_integrator_s"],
        "wind_change_gain": turning["gain"],
        # Once the loop has converged: from the first 1 s window at 3× the integrator on.
        "wind_change_reached_3x_s": turning["reached_target_s"],
        "wind_change_min_gain_after_3x": turning["min_gain_after_reached"],
        "runtime_s": time.perf_counter() - t0,
    }
    detail = {"case": case.__dict__, "model_errors": errors, "noise": noise,
              "training": training, "wind_change": turning}
    (out / "results.json").write_text(json.dumps(_json(results), indent=1) + "\n")
    (out / "results_detail.json").write_text(json.dumps(_json(detail), indent=1) + "\n")
    (out / "results.md").write_text(_markdown(results, detail, quick))
    return results


def _json(value):
    """``value`` with numpy scalars as floats and non-finite numbers (a diverged loop's
    residual) as null: strict JSON."""
    if isinstance(value, dict):
        return {str(k): _json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json(v) for v in value]
    if isinstance(value, (bool, str)) or value is None:
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    value = float(value)
    return value if np.isfinite(value) else None


def _nominal_gain(errors: dict) -> float:
    d = errors["delay"]
    k = int(np.argmin(np.abs(np.asarray(d["values"]))))
    return float(d["integrator_rms_nm"][k] / d["predictive_rms_nm"][k])


def _maybe(value, fmt: str) -> str:
    return "never" if value is None else format(value, fmt)


def _change(w: dict) -> str:
    c = w["change"]
    return (f"{c['rotation_deg']:.0f}° and ×{c['speed_factor']:g} from {c['start_s']:g} s over "
            f"{c['duration_s']:g} s of a {w['duration_s']:g} s run; the live trainer deciding "
            f"every {w['decide_every_s']:g} s")


def _markdown(results: dict, detail: dict, quick: bool) -> str:
    case, errors = detail["case"], detail["model_errors"]
    lo, hi = results["stable_delay_error_frames"]
    glo, ghi = results["stable_gain_error"]
    lines = [
        "# Robustness of the predictive loop",
        "",
        f"{'Quick' if quick else 'Full'} run, {results['runtime_s']:.0f} s. Loop: "
        f"{case['n_across']} elements across, order {case['order']}, lag {case['lag']:g}, "
        f"pol_delay {case['pol_delay']:g}, {case['train_s']:g} s of training, "
        f"{case['eval_s']:g} s of evaluation. Deployed filter: {errors['filter']}.",
        "",
        "| quantity | value | key |",
        "|---|---|---|",
        f"| stable delay error (closed-loop radius < 1.001) | {lo:+.2f} … {hi:+.2f} frames "
        f"| `stable_delay_error_frames` |",
        f"| stable optical-gain error | {glo:+.0%} … {ghi:+.0%} | `stable_gain_error` |",
        f"| gain at the nominal model | {results['gain_at_nominal']:.2f} | `gain_at_nominal` |",
        f"| without the stability check: stable delay error | "
        f"{results['unchecked_stable_delay_error_frames'][0]:+.2f} … "
        f"{results['unchecked_stable_delay_error_frames'][1]:+.2f} frames | "
        f"`unchecked_stable_delay_error_frames` |",
        f"| without the stability check: gain at the nominal model | "
        f"{results['unchecked_gain_at_nominal']:.2f} ({errors['unchecked']['filter']}) | "
        f"`unchecked_gain_at_nominal` |",
        f"| smallest gain over the training lengths | {results['min_gain_short_training']:.2f} "
        f"| `min_gain_short_training` |",
        f"| wind change ({_change(detail['wind_change'])}): smallest gain over "
        f"{wind.GAIN_WINDOW_S:g} s windows | {_maybe(results['wind_change_min_gain'], '.2f')} | "
        f"`wind_change_min_gain` |",
        f"| wind change: longest span worse than the integrator | "
        f"{results['wind_change_worse_than_integrator_s']:.1f} s | "
        f"`wind_change_worse_than_integrator_s` |",
        f"| wind change: gain over the run | {_maybe(results['wind_change_gain'], '.2f')} | "
        f"`wind_change_gain` |",
        f"| wind change: s from the first filter to a 3× window, smallest gain from there | "
        f"{_maybe(results['wind_change_reached_3x_s'], '.0f')} s, "
        f"{_maybe(results['wind_change_min_gain_after_3x'], '.2f')} | "
        f"`wind_change_reached_3x_s`, `wind_change_min_gain_after_3x` |",
        "",
        "| noise [nm] | gain |", "|---|---|",
    ]
    lines += [f"| {k} | {v:.2f} |" for k, v in results["gain_by_noise"].items()]
    lines += ["", "| training [s] | gain | filter |", "|---|---|---|"]
    lines += [f"| {s:g} | {g:.2f} | {f} |" for s, g, f in zip(
        detail["training"]["train_s"], detail["training"]["gain"], detail["training"]["filter"])]
    return "\n".join(lines) + "\n"
