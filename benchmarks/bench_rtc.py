"""Write the "## RTC latency" (and, with --soak, "## Soak") sections of BENCHMARKS.md.

Usage: python benchmarks/bench_rtc.py [--out BENCHMARKS.md] [--repeats 3] [--frames 20000]
                                      [--png docs/figures/rtc_latency.png] [--quick]
                                      [--soak] [--soak-s 600] [--isio]
                                      [--baseline PYTHON --baseline-commit C --pairs 3]
                                      [--new-settings JSON]

--baseline: the interpreter of another install of aopredict (e.g. a venv of an earlier commit);
the same latency benchmark then runs alternately with it and with this one, ``--pairs`` times,
on this machine, and the "## RTC against a baseline" section gives each figure of both with the
ratio new / baseline (min / median / max over the pairs).

Not a test: CI does not run it. Runs ``aopredict.rtc.bench.bench_rtc`` (400 × 12: the 1 kHz
latency ``--repeats`` times, the maximum rate, the futex-wait run) and, with ``--soak``, the
soak (``--soak-s`` seconds at 1 kHz, a filter swap every second). Each section is replaced in
place below the marker of bench_core.py, or appended; the other sections are kept.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess

from aopredict.bench_report import commit as head_commit, machine_line, min_median_max, replace_section
from aopredict.rtc import bench
LATENCY_HEADING = "## RTC latency"
SOAK_HEADING = "## Soak"
BASELINE_HEADING = "## RTC against a baseline"
ISIO_HEADING = "## RTC through ImageStreamIO streams"
DENSE_HEADING = "## RTC with dense interaction and control matrices"
# One latency benchmark in a given interpreter, printed as JSON (the API of bench_rtc is the
# same in the baseline).
# sys.argv[3], when given: daemon settings (JSON), for an install that knows them.
_ONE_RUN = ("import json, sys; from aopredict.rtc import bench; "
            "kw = {'settings': json.loads(sys.argv[3])} if len(sys.argv) > 3 else {}; "
            "r = bench.bench_rtc(frames=int(sys.argv[1]), repeats=int(sys.argv[2]), futex=False, "
            "control_order=None, **kw); print(json.dumps({k: r[k] for k in "
            "('p50_us', 'p99_us', 'p999_us', 'max_rate_hz', 'missed_frames', 'frames')}))")
BASELINE_FIGURES = (("p50", "p50_us", "µs"), ("p99", "p99_us", "µs"), ("p99.9", "p999_us", "µs"),
                    ("maximum rate", "max_rate_hz", "Hz"))


def run_one(python: str, frames: int, repeats: int, settings: dict | None = None) -> dict:
    """The latency figures of one ``bench_rtc`` run in interpreter ``python``."""
    extra = [json.dumps(settings)] if settings else []
    out = subprocess.run([python, "-c", _ONE_RUN, str(frames), str(repeats), *extra],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def against_baseline(baseline: str, pairs: int, frames: int, repeats: int,
                     settings: dict | None = None) -> list[tuple[dict, dict]]:
    """(baseline, new) figures of ``pairs`` alternating runs, baseline first in each pair;
    ``settings``: daemon settings of the new runs only."""
    import sys
    results = []
    for i in range(pairs):
        old = run_one(baseline, frames, repeats)
        new = run_one(sys.executable, frames, repeats, settings)
        print(f"pair {i + 1}/{pairs}: baseline {old}\n            new      {new}", flush=True)
        results.append((old, new))
    return results


def baseline_section(results, commit: str, baseline_commit: str, frames: int, repeats: int,
                     machine: str, note: str = "", settings: dict | None = None) -> str:
    def stats(values):
        m = min_median_max(values)
        return m["min"], m["median"], m["max"]

    lines = [
        f"{BASELINE_HEADING} (`benchmarks/bench_rtc.py --baseline`, {datetime.date.today()}, commit "
        f"`{commit}` against `{baseline_commit}`)",
        "",
        f"Machine: {machine}. Method: the latency benchmark above (400 × 12, spin wait, "
        f"{repeats} × {frames} frames at 1 kHz, then the closed-loop maximum rate), run "
        f"alternately by the baseline install and by this one, {len(results)} pairs, on the same "
        "machine in one session; each figure is pooled within a run. Ratio = new / baseline of "
        "the same pair (for the rate, above 1 is better; for latencies, below 1)."
        + (f" Daemon settings of the new runs: `{json.dumps(settings)}`." if settings else ""),
        "",
        *([note, ""] if note else []),
        "| figure | baseline min / median / max | new min / median / max | ratio min / median / max | unit |",
        "|---|---|---|---|---|",
    ]
    for label, key, unit in BASELINE_FIGURES:
        old = stats([o[key] for o, _ in results])
        new = stats([n[key] for _, n in results])
        ratio = stats([n[key] / o[key] for o, n in results])
        lines.append(f"| {label} | {old[0]:.1f} / {old[1]:.1f} / {old[2]:.1f} | {new[0]:.1f} / "
                     f"{new[1]:.1f} / {new[2]:.1f} | {ratio[0]:.2f} / {ratio[1]:.2f} / {ratio[2]:.2f} "
                     f"| {unit} |")
    missed = ", ".join(f"{o['missed_frames']}/{n['missed_frames']}" for o, n in results)
    lines += ["", f"Missed frames per pair (baseline/new, of {results[0][1]['frames']}): {missed}."]
    return "\n".join(lines)


def _met(ok: bool) -> str:
    return "met" if ok else "**missed**"


def latency_section(r: dict, png: str, commit: str, note: str = "") -> str:
    d = r["detail"]
    c = d["config"]
    rep = d["at_rate"].get("over_repeats", {})
    fx = d.get("futex")
    top = d["max_rate"]
    t = bench.TARGETS
    missed_pct = 100.0 * r["missed_frames"] / max(r["frames"], 1)
    lines = [
        f"{LATENCY_HEADING} (`benchmarks/bench_rtc.py`, {datetime.date.today()}, commit `{commit}`)",
        "",
        f"Machine: {machine_line(d['machine'])} (load average at end {d['loadavg_at_end'][0]:.2f}); "
        "shared 2-core VM, other jobs running: figures are noisy.",
        "",
        *([note, ""] if note else []),
        f"Method: `aopredict-rtc` ({c['n_wfs']} WFS values, {c['n_wfs']} actuators, order "
        f"{c['order']}, identity filter, {c['wait']} wait, pinned to CPU {c['daemon_cpu']}) and "
        f"`aopredict-wfs-emulator` (pinned to CPU {c['emulator_cpu']}) on a loop of their own. "
        "The emulator writes a WFS frame and spins on the `dm` stream until the command "
        "answering that frame is visible: latency = frame written → command visible, one "
        "clock (CLOCK_MONOTONIC), one process. "
        f"{c['repeats']} runs of {c['frames_per_run']} frames at {c['rate_hz']:g} Hz after "
        f"{c['warmup_frames']} warm-up frames; percentiles over the answered frames; missed = "
        "not answered within 5 ms plus the daemon's `missed_frames`. Maximum rate: closed "
        f"loop (`--rate-hz 0`, the next frame as soon as the command is seen), {top['frames']} "
        "frames. The futex-wait daemon is measured the same way (one run, its own daemon).",
        "",
        f"| figure ({c['rate_hz']:g} Hz, {c['wait']} wait) | min | median | max | pooled | unit | target |",
        "|---|---|---|---|---|---|---|",
    ]
    names = [("p50", "p50_us", f"≤ {t['p50_us']:g} µs: {_met(r['p50_us'] <= t['p50_us'])}"),
             ("p99", "p99_us", ""),
             ("p99.9", "p999_us", f"≤ {t['p999_us']:g} µs: {_met(r['p999_us'] <= t['p999_us'])}"),
             ("max", "max_us", "")]
    pooled = d["at_rate"]["pooled"]
    for label, key, target in names:
        s = rep.get(key, {"min": pooled[key], "median": pooled[key], "max": pooled[key]})
        lines.append(f"| frame written → command visible, {label} | {s['min']:.1f} | "
                     f"{s['median']:.1f} | {s['max']:.1f} | {pooled[key]:.1f} | µs | {target} |")
    lines += [
        f"| missed frames | | | | {r['missed_frames']} of {r['frames']} ({missed_pct:.3f} %) | | |",
        f"| maximum rate (closed loop) | | | | {r['max_rate_hz']:.0f} | Hz | "
        f"≥ {t['max_rate_hz']:g} Hz: {_met(r['max_rate_hz'] >= t['max_rate_hz'])} |",
        "",
        f"- Maximum-rate run: p50 {top['p50_us']:.1f} µs, p99 {top['p99_us']:.1f} µs, p99.9 "
        f"{top['p999_us']:.1f} µs, {top['missed']} frames not answered within 5 ms.",
    ]
    if fx:
        fp = fx["pooled"]
        lines.append(
            f"- Futex wait at {c['rate_hz']:g} Hz ({fx['frames']} frames): p50 {fp['p50_us']:.1f} µs, "
            f"p99 {fp['p99_us']:.1f} µs, p99.9 {fp['p999_us']:.1f} µs, max {fp['max_us']:.1f} µs, "
            f"missed {fx['missed_frames']}. Futex wake-ups are expensive on VMs; the targets apply "
            "to the spin-wait daemon.")
    ct = d.get("control")
    if ct:
        cp = ct["pooled"]
        lines.append(
            f"- Control in the same benchmark, order {ct['order']} (no partial sum to prepare), "
            f"{c['wait']} wait, {ct['frames']} frames at {c['rate_hz']:g} Hz: p50 {cp['p50_us']:.1f} µs, "
            f"p99 {cp['p99_us']:.1f} µs, p99.9 {cp['p999_us']:.1f} µs, missed {ct['missed_frames']}; "
            f"maximum rate {ct['max_rate_hz']:.0f} Hz. It separates the harness and the machine "
            "from the cost of the order.")
    lines.append("- Per run: " + "; ".join(
        f"p50 {x['p50_us']:.1f} / p99 {x['p99_us']:.1f} / p99.9 {x['p999_us']:.1f} µs, "
        f"missed {x['emulator_missed'] + x['daemon_missed']}, "
        f"{x.get('over_150us', 0)} frames over 150 µs, VM steal {x.get('steal_ms', 0):.0f} ms"
        for x in d["at_rate"]["runs"]) + ". VM steal is the CPU time the hypervisor took "
        "from this VM during the run (/proc/stat): the slow frames come in bursts while it "
        "steals.")
    if png:
        lines += ["", f"![latency histogram]({png})"]
    lines += ["", "Raw figures:", "", "```json", json.dumps(r, indent=1, default=float), "```"]
    return "\n".join(lines)


def isio_section(r: dict, commit: str, note: str = "") -> str:
    c = r["config"]
    s = r["p50_added_over_repeats"]
    lines = [
        f"{ISIO_HEADING} (`benchmarks/bench_rtc.py --isio`, {datetime.date.today()}, commit `{commit}`)",
        "", f"Machine: {machine_line(r['machine'])}. {c['n_wfs']} × order {c['order']}, "
        f"{c['repeats']} × {c['frames']} frames at {c['rate_hz']:g} Hz per stream kind, repeats "
        f"interleaved, emulator on CPU {c['emulator_cpu']}, daemons on CPU {c['daemon_cpu']}. "
        f"{r['method']}", "",
        "| streams | p50 (µs) | p99 (µs) | p99.9 (µs) | missed |", "| --- | --- | --- | --- | --- |"]
    for mode, label in (("own", "aopredict's own"), ("isio", "ImageStreamIO")):
        p = r[mode]["pooled"]
        lines.append(f"| {label} | {p['p50_us']:.1f} | {p['p99_us']:.1f} | {p['p999_us']:.1f} | "
                     f"{r[mode]['missed_frames']} |")
    lines += ["", f"Added at p50 by ImageStreamIO: {r['p50_added_us']:+.1f} µs pooled; per repeat "
              f"min {s['min']:+.1f}, median {s['median']:+.1f}, max {s['max']:+.1f} µs "
              f"(target ≤ +10 µs: {_met(r['p50_added_us'] <= 10.0)})."]
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def dense_section(r: dict, commit: str, note: str = "") -> str:
    c = r["config"]
    lines = [
        f"{DENSE_HEADING} (`benchmarks/bench_rtc.py --dense`, {datetime.date.today()}, commit `{commit}`)",
        "", f"Machine: {machine_line(r['machine'])}. {c['n_wfs']} × order {c['order']}, "
        f"{c['repeats']} × {c['frames']} frames at {c['rate_hz']:g} Hz per case, spin wait; the "
        "dense case has a full n × n IM (on the POL path, before the prediction) and CM (after it), "
        "both row-major.", "",
        "| IM and CM | p50 (µs) | p99 (µs) | p99.9 (µs) | missed |", "| --- | --- | --- | --- | --- |"]
    for mode in ("identity", "dense"):
        p = r[mode]["pooled"]
        lines.append(f"| {mode} | {p['p50_us']:.1f} | {p['p99_us']:.1f} | {p['p999_us']:.1f} | "
                     f"{r[mode]['missed_frames']} |")
    lines += ["", f"Added at p50 by the dense matrices: {r['p50_added_us']:+.1f} µs."]
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def soak_section(s: dict, commit: str, note: str = "") -> str:
    rss = s["rss_kb"]
    lat = s["latency"]
    ok_missed = s["missed_pct"] <= 0.1
    lines = [
        f"{SOAK_HEADING} (`benchmarks/bench_rtc.py --soak`, {datetime.date.today()}, commit `{commit}`)",
        "",
        f"Machine: {machine_line(s['machine'])}.",
        "",
        *([note, ""] if note else []),
        f"Method: `aopredict-rtc` (400 × 12, spin wait, CPU 1) and the WFS emulator (CPU 0) at "
        f"{s['rate_hz']:g} Hz for {s['duration_s']:g} s ({s['frames']} frames); the benchmark "
        "process publishes a finite random filter (two alternating matrices, entries ~1e-5) "
        "through the daemon's filter channel every second and samples the daemon's VmRSS every "
        "10 s.",
        "",
        "| figure | value | target |",
        "|---|---|---|",
        f"| missed frames | {s['missed_frames']} of {s['frames']} ({s['missed_pct']:.3f} %; "
        f"emulator {s['emulator_missed']}, daemon {s['daemon_missed']}) | ≤ 0.1 %: {_met(ok_missed)} |",
        f"| filters published / swapped / rejected | {s['published']} / {s['swaps']} / "
        f"{s['rejects']} | one swap per second |",
        f"| daemon RSS first / last / max | {rss['first']} / {rss['last']} / {rss['max']} kB "
        f"(growth {rss['growth']} kB) | flat: {_met(s['memory_flat'])} |",
        f"| latency p50 / p99 / p99.9 / max | {lat['p50_us']:.1f} / {lat['p99_us']:.1f} / "
        f"{lat['p999_us']:.1f} / {lat['max_us']:.1f} µs | |",
        f"| emulator rate | {s['emulator_rate_hz']:.1f} Hz | |",
        f"| daemon exit code after SIGTERM | {s['daemon_exit_code']} | 0 |",
        "",
        "RSS samples (s, kB): " + ", ".join(f"{t:g}: {k}" for t, k in rss["samples"]) + ".",
    ]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="BENCHMARKS.md")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=bench.FULL_FRAMES)
    ap.add_argument("--png", default="docs/figures/rtc_latency.png")
    ap.add_argument("--quick", action="store_true", help=f"{bench.QUICK_FRAMES} frames, 1 repeat")
    ap.add_argument("--soak", action="store_true", help="also run the soak")
    ap.add_argument("--soak-s", type=float, default=600.0)
    ap.add_argument("--soak-only", action="store_true", help="run the soak alone")
    ap.add_argument("--dense", action="store_true",
                    help="run only the dense IM/CM comparison (its own section)")
    ap.add_argument("--isio", action="store_true",
                    help="run only the ImageStreamIO comparison (its own section)")
    ap.add_argument("--note", default="", help="a paragraph added to each section written")
    ap.add_argument("--baseline", metavar="PYTHON",
                    help="interpreter of a baseline install: compare against it (only that section)")
    ap.add_argument("--baseline-commit", default="baseline", help="the baseline's commit, for the text")
    ap.add_argument("--pairs", type=int, default=3, help="alternating baseline/new runs")
    ap.add_argument("--new-settings", type=json.loads, default=None, metavar="JSON",
                    help='daemon settings of the new runs, e.g. \'{"catch_up_frames": 0}\'')
    args = ap.parse_args()
    commit = head_commit()
    sections = []
    if args.baseline:
        frames, repeats = (bench.QUICK_FRAMES, 1) if args.quick else (args.frames, args.repeats)
        res = against_baseline(args.baseline, args.pairs, frames, repeats, args.new_settings)
        sections.append((BASELINE_HEADING, baseline_section(res, commit, args.baseline_commit, frames,
                                                            repeats, machine_line(bench.machine()),
                                                            args.note, args.new_settings)))
    elif args.dense:
        frames, repeats = (bench.QUICK_FRAMES, 1) if args.quick else (args.frames, args.repeats)
        r = bench.bench_dense(frames=frames, repeats=repeats)
        sections.append((DENSE_HEADING, dense_section(r, commit, args.note)))
        print(bench._fmt_dense(r))
    elif args.isio:
        frames, repeats = (bench.QUICK_FRAMES, 1) if args.quick else (args.frames, args.repeats)
        r = bench.bench_isio(frames=frames, repeats=repeats)
        sections.append((ISIO_HEADING, isio_section(r, commit, args.note)))
        print(bench._fmt_isio(r))
    elif not args.soak_only:
        frames, repeats = (bench.QUICK_FRAMES, 1) if args.quick else (args.frames, args.repeats)
        r = bench.bench_rtc(frames=frames, repeats=repeats, png=args.png)
        sections.append((LATENCY_HEADING, latency_section(r, args.png, commit, args.note)))
        print(bench._fmt(r))
    if args.soak or args.soak_only:
        s = bench.soak(duration_s=args.soak_s)
        sections.append((SOAK_HEADING, soak_section(s, commit, args.note)))
        print(json.dumps({k: v for k, v in s.items() if k != "machine"}, default=float))
    text = open(args.out).read() if os.path.exists(args.out) else "# Benchmarks\n"
    for heading, body in sections:
        text = replace_section(text, heading, body)
    with open(args.out, "w") as fh:
        fh.write(text)
    print(f"wrote {', '.join(h for h, _ in sections)} in {args.out}")


if __name__ == "__main__":
    main()
