"""Write the "## Automatic filter choice" section of BENCHMARKS.md (issue 9, point 2).

For each case and training length, ``fit(regularization="auto")`` is scored against the best
filter of each class chosen in hindsight on the test data: Tikhonov toward zero and toward the
integrator (λ on a grid of half decades), and truncated SVD (every rank to 48, then auto's
own grid), each with the other sensors' penalty weight on a grid of two decades when there
are any; auto's own λ and weight are added to the grids, so the best in hindsight is never
worse than auto's filter with the same settings refitted. The score is the true
residual RMS on the 10 s after the training set: the prediction against the noise-free value
of the telemetry it predicts. Target: auto within 5% of the best in hindsight.

Cases (the project's own §4–§5 recipes, seeds unseen by the tests):
- §4 tip-tilt vibrations, m_H = 9.05 and 14.05, order 300 (the paper's quick order), lag 3;
- the same at m_H = 14.05 with the §4.4 accelerometer as extra input;
- §5 frozen flow on a 100-element pupil (the robustness loop's) and on the paper's 404-element
  pupil (issue 9's own case), order 12, lag 2, open-loop telemetry with 1.51 nm WFS noise.

Usage: python benchmarks/bench_fit_choice.py [--quick] [--out BENCHMARKS.md]
"""
from __future__ import annotations

import argparse
import datetime
import pathlib
import sys
import time
import warnings

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import aopredict as ao  # noqa: E402
from aopredict.gram import data_matrix, normal_equations, row_range  # noqa: E402
from aopredict.robustness.case import RobustnessCase, phases_nm  # noqa: E402
from aopredict.sim.tiptilt import (Accelerometer, LineVibrations, TipTiltSensor,  # noqa: E402
                                   magnitude_noise_mas)
from aopredict.solve import tikhonov_priors, truncated_path  # noqa: E402
from aopredict.telemetry import join_inputs  # noqa: E402
from aopredict.training import rank_grid  # noqa: E402
from aopredict.bench_report import commit as head_commit, machine_line, replace_section  # noqa: E402

HEADING = "## Automatic filter choice"
RATE_HZ = 1000.0
TEST_S = 10.0
LOG_LAMBDAS = np.arange(-12.0, 2.01, 0.5)
LOG_WEIGHTS = np.arange(-6.0, 6.01, 2.0)
N_RANKS = 48
TARGET = 1.05


def tiptilt_case(magnitude: float, accelerometer: bool, n_frames: int, seed: int = 11):
    """(telemetry, inputs, noise-free telemetry, order, lag) of the §4 vibration recipe."""
    vib = LineVibrations(seed=seed)
    pad = 16
    truth = vib.positions(n_frames + pad, RATE_HZ, start_frame=-pad)
    noise = magnitude_noise_mas(magnitude)
    w = TipTiltSensor(noise, 3, seed=seed + 1).measure(truth)[pad:]
    clean = TipTiltSensor(0.0, 3, seed=seed + 1).measure(truth)[pad:]
    acc = None
    if accelerometer:
        acc = Accelerometer(rate_hz=RATE_HZ, seed=seed + 2).measure(
            vib.accelerations(n_frames + pad, RATE_HZ, start_frame=-pad))[pad:]
    return w, acc, clean, 300, 3.0


def wavefront_case(n_frames: int, n_across: int = 12, seed: int = 11):
    case = RobustnessCase(seed=seed, n_across=n_across)
    phase = phases_nm(case, n_frames).astype(float)
    noise = case.noise_nm * np.random.default_rng(seed + 1).standard_normal(phase.shape)
    return phase + noise, None, phase, case.order, case.lag


CASES = {
    "§4 tip-tilt, m_H 9.05": lambda n: tiptilt_case(9.05, False, n),
    "§4 tip-tilt, m_H 14.05": lambda n: tiptilt_case(14.05, False, n),
    "§4.4 tip-tilt, m_H 14.05 + accelerometer": lambda n: tiptilt_case(14.05, True, n),
    "§5 frozen flow, 100 elements": wavefront_case,
    "§5 frozen flow, 404 elements": lambda n: wavefront_case(n, n_across=24),
}


def one(name: str, train_s: float) -> dict:
    n_train, n_test = int(train_s * RATE_HZ), int(TEST_S * RATE_HZ)
    w, acc, clean, order, lag = CASES[name](n_train + n_test + 8)
    joined, m = join_inputs(w, acc)
    clean_joined, _ = join_inputs(clean, acc)
    d_test, _ = data_matrix(joined, m, order, lag, n_train, n_train + n_test)
    _, p_test = data_matrix(clean_joined, m, order, lag, n_train, n_train + n_test)

    def rms(matrix) -> float:
        return float(np.sqrt(np.mean((d_test @ matrix.T - p_test) ** 2)))

    train = slice(0, n_train)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        auto = ao.fit(w[train], order=order, lag=lag, inputs=None if acc is None else acc[train])
    fit_s = time.perf_counter() - t0

    neq = normal_equations(joined[train], m, order, lag, *row_range(n_train, order, lag))
    q = neq.gram.shape[0]
    # A superset of what auto can choose: its own λ, weight and rank grid are included.
    weights = [1.0] if acc is None else sorted(set(10.0 ** LOG_WEIGHTS) | {auto.input_weight})
    log_lambdas = sorted(set(LOG_LAMBDAS) | ({np.log10(auto.regularization)}
                                             if auto.regularization > 0 else set()))
    ranks = sorted(set(range(1, min(q, N_RANKS) + 1)) | set(rank_grid(q)))
    best = {}

    def offer(cls, score, setting):
        if cls not in best or score < best[cls][0]:
            best[cls] = (score, setting)

    for weight in weights:
        for x in log_lambdas:
            try:
                sols = tikhonov_priors(neq, 10.0 ** x, weight)
            except np.linalg.LinAlgError:
                continue
            label = f"λ {10.0 ** x:.2g}" + ("" if acc is None else f", w {weight:.2g}")
            offer("tikhonov", rms(sols["zero"]), label)
            offer("tikhonov-integrator", rms(sols["integrator"]), label)
        for r, matrix in truncated_path(neq, ranks, 0.0, weight).items():
            offer("truncated-svd", rms(matrix),
                  f"rank {r}" + ("" if acc is None else f", w {weight:.2g}"))
    hindsight = min(best, key=lambda c: best[c][0])
    integrator = rms(ao.Filter.identity(m, order, lag, m_extra=joined.shape[1] - m).matrix)
    setting = {"tikhonov": f"λ {auto.regularization:.2g}",
               "tikhonov-integrator": f"λ {auto.regularization:.2g}",
               "truncated-svd": f"rank {auto.rank}", "least-squares": "λ 0",
               "identity": ""}[auto.method]
    if auto.input_weight is not None and auto.method != "identity":
        setting += f", w {auto.input_weight:.2g}"
    return {"case": name, "train_s": train_s, "q": q, "auto": rms(auto.matrix),
            "auto_method": f"{auto.method} {setting}".strip(), "fit_s": fit_s,
            "best": best[hindsight][0], "best_method": f"{hindsight} {best[hindsight][1]}",
            "by_class": {c: v[0] for c, v in best.items()}, "integrator": integrator}


def section(rows: list[dict], commit: str, quick: bool) -> str:
    unit = {True: "mas", False: "nm"}
    lines = [
        f"{HEADING} (`benchmarks/bench_fit_choice.py{' --quick' if quick else ''}`, "
        f"{datetime.date.today()}, commit `{commit}`)", "",
        f"Machine: {machine_line()}. One run per row (the figures are residuals, not times; "
        "the fit time is one measurement).", "",
        "True residual RMS on the 10 s after training, of `fit(regularization=\"auto\")` and of "
        "the best filter of each class chosen in hindsight on those 10 s (Tikhonov toward zero "
        "and toward the integrator: λ every half decade from 1e-12 to 1e2; truncated SVD: every "
        "rank to 48, then a geometric grid; other sensors' penalty weight every two decades from 1e-6 to 1e6; auto's own settings added). "
        f"Target: auto / best ≤ {TARGET}.", "",
        "| case | training (s) | q | integrator | auto | auto chose | best in hindsight | "
        "best is | auto / best | fit (s) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in rows:
        u = unit["tip-tilt" in r["case"]]
        ratio = r["auto"] / r["best"]
        mark = "" if ratio <= TARGET else " **missed**"
        lines.append(
            f"| {r['case']} | {r['train_s']:g} | {r['q']} | {r['integrator']:.4g} {u} | "
            f"{r['auto']:.4g} {u} | {r['auto_method']} | {r['best']:.4g} {u} | "
            f"{r['best_method']} | {ratio:.3f}{mark} | {r['fit_s']:.1f} |")
    met = sum(r["auto"] / r["best"] <= TARGET for r in rows)
    lines += ["", f"Within {100 * (TARGET - 1):.0f}% of the best in hindsight: {met} of "
              f"{len(rows)} rows. Never worse than the integrator: "
              f"{sum(r['auto'] <= r['integrator'] * 1.0001 for r in rows)} of {len(rows)}.", ""]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="4 s and 15 s of training only")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    ap.add_argument("--case", help="only the cases whose name contains this (no file written)")
    args = ap.parse_args()
    lengths = (4.0, 15.0) if args.quick else (4.0, 15.0, 60.0)
    commit = head_commit(ROOT)
    rows = []
    names = [n for n in CASES if args.case is None or args.case in n]
    for name in names:
        for train_s in lengths:
            r = one(name, train_s)
            print(f"{name}, {train_s:g} s: auto {r['auto']:.4g} ({r['auto_method']}), best "
                  f"{r['best']:.4g} ({r['best_method']}), integrator {r['integrator']:.4g}, "
                  f"ratio {r['auto'] / r['best']:.3f}, fit {r['fit_s']:.1f} s", flush=True)
            rows.append(r)
    text = section(rows, commit, args.quick)
    if args.case is not None:
        print(text)
        return
    path = pathlib.Path(args.out)
    path.write_text(replace_section(path.read_text() if path.exists() else "", HEADING, text))
    print(text)


if __name__ == "__main__":
    main()
