"""Write the "## Scale: local filters on Dask" section of BENCHMARKS.md (issue 11, part 3) and
its log-log figure (docs/figures/bench_scale.png).

Runs :func:`aopredict.bench_scale.scale` (``aopredict bench scale``): synthetic frozen-flow
telemetry recorded at m = 1,000, 2,000, 5,000 and 10,000, a local filter of the default radius
trained from the file on a 2-worker LocalCluster, and the C++ LocalPredictor timed against the
memory floor of its coefficients in the same run.

Usage: python benchmarks/bench_scale.py [--quick] [--repeats 3] [--out BENCHMARKS.md]
"""
from __future__ import annotations

import argparse
import datetime
import json
import pathlib

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from aopredict.bench_report import commit as head_commit, machine_line, replace_section  # noqa: E402
from aopredict.bench_scale import scale  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parents[1]
HEADING = "## Scale: local filters on Dask"
TARGETS = {  # at m ≈ 5,000
    "fit_s": ("≤ 120 s", lambda v: v <= 120),
    "fit_peak_rss_mb": ("≤ 4096 MB", lambda v: v <= 4096),
    "predict_p50_us": ("≤ 50 µs", lambda v: v <= 50),
}


def figure(result: dict, path: pathlib.Path) -> None:
    ms = sorted(int(m) for m in result["fit_s_by_m"])
    fit = [result["fit_s_by_m"][str(m)] for m in ms]
    frame = [result["frame_cost_us_by_m"][str(m)] for m in ms]
    floor = [result["runs_floor_by_m"][str(m)] for m in ms]
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    ax[0].loglog(ms, fit, "o-", label="fit (LocalCluster, 2 workers)")
    ax[0].loglog(ms, [fit[0] * m / ms[0] for m in ms], "k:", label="∝ m")
    ax[0].set_xlabel("elements m")
    ax[0].set_ylabel("fit time [s]")
    ax[0].legend(fontsize=8)
    ax[1].loglog(ms, frame, "o-", label="per-frame cost (predict + prepare)")
    ax[1].loglog(ms, floor, "s--", label="memory floor of the coefficients")
    ax[1].set_xlabel("elements m")
    ax[1].set_ylabel("µs per frame")
    ax[1].legend(fontsize=8)
    for a in ax:
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"Local filters, order {result['order']}, R = 2, "
                 f"{result['train_s']:g} s of 1 kHz telemetry", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(result: dict, commit: str) -> str:
    lines = [f"{HEADING} (`benchmarks/bench_scale.py`, {datetime.date.today()}, commit "
             f"`{commit}`)", "", machine_line(), ""]
    lines.append(f"Synthetic frozen-flow telemetry (three layers, `aopredict.bench_scale`), "
                 f"{result['train_s']:g} s at 1 kHz, recorded to a `.npy` file; a local filter "
                 f"of order {result['order']}, lag {result['lag']:g}, R = 2 pitches "
                 f"({result['neighbours_mean']:.1f} inputs per output at m = {result['m']}) "
                 f"trained from the file on a LocalCluster of {result['dask_workers']} worker "
                 f"processes (one BLAS thread each), each fit in a fresh process; peak RSS is "
                 f"the sum of every process's own peak. The predictor is the C++ "
                 f"LocalPredictor; its memory floor is one read pass over the same "
                 f"coefficients, measured in the same run.")
    lines += ["", f"At m = {result['m']}:", "",
              "| figure | min | median | max | target |", "|---|---|---|---|---|"]
    names = {"fit_s": "fit wall time [s]", "fit_peak_rss_mb": "fit peak RSS, all processes [MB]",
             "predict_p50_us": "newest-frame critical path p50 [µs]",
             "frame_cost_us": "full per-frame cost p50 [µs]",
             "memory_floor_us": "memory floor of the coefficients [µs]",
             "swap_frame_us": "swap_filter() and the next frame, p50 [µs]"}
    for key, name in names.items():
        if key not in result:  # a result written before the key existed
            continue
        s = result[key]
        target = ""
        if key in TARGETS:
            text, ok = TARGETS[key]
            target = f"{text}: {'met' if ok(s['median']) else 'not met'}"
        lines.append(f"| {name} | {s['min']:.3g} | {s['median']:.3g} | {s['max']:.3g} | {target} |")
    ratio = result["frame_cost_us"]["median"] / result["memory_floor_us"]["median"]
    fits = {int(k): v for k, v in result["fit_s_by_m"].items()}
    ms = sorted(fits)
    growth = fits[ms[-1]] / fits[ms[-2]]
    lines += ["", f"- Per-frame cost / memory floor (medians): **{ratio:.2f}** (target ≤ 1.3: "
              f"{'met' if ratio <= 1.3 else 'not met'}).",
              f"- fit_s at m = {ms[-1]} / at m = {ms[-2]}: **{growth:.2f}** for "
              f"{ms[-1] / ms[-2]:.2f}× the elements (target ≤ 2.3: "
              f"{'met' if growth <= 2.3 else 'not met'}).", "",
              "| m | neighbours per output | fit [s] | peak RSS [MB] | predict p50 [µs] | "
              "frame [µs] | floor [µs] |", "|---|---|---|---|---|---|---|"]
    for nominal, runs in sorted(result["runs"].items(), key=lambda kv: int(kv[0])):
        r = runs[0]
        lines.append(f"| {r['m']} | {r['neighbours_mean']:.1f} | {r['fit_s']:.1f} | "
                     f"{r['fit_peak_rss_mb']:.0f} | {r['predict_p50_us']:.1f} | "
                     f"{r['frame_cost_us']:.1f} | {r['memory_floor_us']:.1f} |")
    lines += ["", "![fit time and per-frame cost against m](docs/figures/bench_scale.png)", "",
              "Raw figures:", "", "```json", json.dumps(result, indent=1), "```"]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    args = parser.parse_args()
    result = scale(quick=args.quick, repeats=args.repeats)
    result["runs_floor_by_m"] = {str(r[0]["m"]): r[0]["memory_floor_us"]
                                 for r in result["runs"].values()}
    figure(result, ROOT / "docs" / "figures" / "bench_scale.png")
    out = pathlib.Path(args.out)
    text = out.read_text() if out.exists() else "# Benchmarks\n"
    out.write_text(replace_section(text, HEADING, report(result, head_commit())))
    print(json.dumps({k: v for k, v in result.items() if k != "runs"}, indent=1))


if __name__ == "__main__":
    main()
