"""Write BENCHMARKS.md: training and predictor figures of ``aopredict bench core``.

Usage: python benchmarks/bench_core.py [--out BENCHMARKS.md] [--repeats 3] [--quick]

Not a test: CI does not run it. Every figure is min/median/max over repeated runs, each next
to a baseline measured in the same run (numpy's SVD, one read pass over the filter matrix,
numpy's F @ h), because the machine is shared and noisy.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os

import numpy as np

from aopredict import benchmark
from aopredict.bench_report import MARKER, commit as head_commit, machine_line

TARGETS = {
    "fit_s": ("≤ 20 s", lambda v: v <= 20),
    "fit_peak_rss_mb": ("≤ 2048 MB", lambda v: v <= 2048),
    "fit_speedup_vs_numpy_svd": ("≥ 4×", lambda v: v >= 4),
    "predict_p50_us": ("≤ 15 µs", lambda v: v <= 15),
}


def row(name, stats, unit, target=""):
    if isinstance(stats, dict):
        cells = f"{stats['min']:.3g} | {stats['median']:.3g} | {stats['max']:.3g}"
    else:
        cells = f"| {stats:.3g} |"
    return f"| {name} | {cells} | {unit} | {target} |"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="BENCHMARKS.md")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()

    d = benchmark.core_detail(quick=args.quick, repeats=args.repeats)
    s = d["summary"]
    size = d["fit_size"]
    svd = d["svd"]
    mark = {k: ("met" if ok(s[k]["median"] if isinstance(s[k], dict) else s[k]) else "**missed**")
            for k, (_, ok) in TARGETS.items()}
    ratio = s["frame_cost_us"]["median"] / s["memory_floor_us"]["median"]
    commit = head_commit()
    lines = [
        "# Benchmarks",
        "",
        f"Written by `benchmarks/bench_core.py` on {datetime.date.today()} at commit `{commit}`.",
        f"Machine: {machine_line()}.",
        "",
        "Shared 2-core VM: compare ratios measured in the same run rather than absolute times.",
        "",
        "## Core (`aopredict bench core`)",
        "",
        f"Training set: {size['n_frames']} frames × {size['m']} values, order {size['order']}, "
        f"lag {size['lag']} frames, `regularization=\"auto\"`, telemetry from "
        "`benchmark.translating_modes` (drifting Kolmogorov-like Fourier modes plus noise). "
        f"{args.repeats} fits, each in a fresh process; the peak RSS includes the "
        f"{d['fit_runs'][0]['telemetry_mb']:.0f} MB telemetry array.",
        "",
        "| figure | min | median | max | unit | target |",
        "|---|---|---|---|---|---|",
        row("fit wall time", s["fit_s"], "s", f"{TARGETS['fit_s'][0]}: {mark['fit_s']}"),
        row("fit peak RSS", s["fit_peak_rss_mb"], "MB",
            f"{TARGETS['fit_peak_rss_mb'][0]}: {mark['fit_peak_rss_mb']}"),
        row("predict() latency p50 (newest frame in → prediction out)", s["predict_p50_us"], "µs",
            f"{TARGETS['predict_p50_us'][0]}: {mark['predict_p50_us']}"),
        row("predict() latency p99", s["predict_p99_us"], "µs"),
        row("full per-frame cost (push = predict + prepare), median", s["frame_cost_us"], "µs"),
        row("memory floor: one read pass over F (400×4800 float32)", s["memory_floor_us"], "µs"),
        row("numpy `F @ h` (float32, OpenBLAS, all cores)", s["numpy_matvec_us"], "µs"),
        row("numpy `F @ h` (float32, OpenBLAS, 1 thread)", s["numpy_matvec_1thread_us"], "µs"),
        row("POL with a dense 400×400 IM, per frame (PolReconstructor, row-major)",
            s["pol_dense_im_us"], "µs"),
        row("numpy `IM @ u` (float32, 400×400)", s["numpy_im_matvec_us"], "µs"),
        "",
        f"- Per-frame cost / memory floor (medians): **{ratio:.2f}** (target ≤ 1.2).",
        f"- numpy `F @ h` / per-frame cost (medians): {s['numpy_matvec_us']['median'] / s['frame_cost_us']['median']:.2f} "
        f"on all cores, {s['numpy_matvec_1thread_us']['median'] / s['frame_cost_us']['median']:.2f} on one thread "
        "(the predictor runs on one core).",
        f"- Speed-up of `fit` over `numpy.linalg.svd(D)`: **{svd['speedup']:.1f}×** "
        f"({TARGETS['fit_speedup_vs_numpy_svd'][0]}: {mark['fit_speedup_vs_numpy_svd']}), measured on a "
        f"reduced set of {svd['n_frames']} frames (D is {svd['data_matrix_shape'][0]} × "
        f"{svd['data_matrix_shape'][1]}) because the full 60,000-frame D is 2.3 GB and its SVD "
        f"takes minutes: numpy SVD {svd['numpy_svd_s']:.1f} s, fit {svd['fit_s']:.2f} s "
        "(fit includes the automatic λ search; the SVD alone yields no filter yet).",
        "",
        "Raw figures:",
        "",
        "```json",
        json.dumps(d, indent=1, default=float),
        "```",
        "",
    ]
    # Sections written by the other benchmark scripts follow MARKER and are kept.
    kept = ""
    if os.path.exists(args.out):
        old = open(args.out).read()
        if MARKER in old:
            kept = old[old.index(MARKER):]
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines) + "\n" + (kept or MARKER + "\n"))
    print("\n".join(lines[:30]))


if __name__ == "__main__":
    main()
