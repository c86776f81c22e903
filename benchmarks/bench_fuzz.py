"""Fuzz every target of tests/fuzz_targets.py at length; write the "## Fuzzing" section of BENCHMARKS.md.

Usage: python benchmarks/bench_fuzz.py [--runs 100000] [--seed 1] [--targets stream,filter,fits]
                                       [--no-known] [--out BENCHMARKS.md] [--artifacts out/fuzz]

Not a test: CI runs the short version (tests/test_fuzz.py, 2000 inputs per target). Targets run
one after the other, each in its own process (libFuzzer ends the process). Bugs already
reported are let pass (the KNOWN list of tests/test_fuzz.py) so that a run looks for new ones;
--no-known stops at the first of them instead. A failing input is kept under --artifacts.
The section replaces an earlier "## Fuzzing" section below the marker of bench_core.py, or is
appended after the other sections.
"""
from __future__ import annotations

import argparse
import datetime
import glob
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
sys.path.insert(0, str(ROOT / "tests"))

from aopredict.bench_report import machine_line, replace_section  # noqa: E402

TARGETS = ("stream", "filter", "fits")
TITLE = "## Fuzzing"
DESCRIPTION = {
    "stream": "stream segment header + slots → `shm_inspect`, `ShmReader` (+ reads, re-attached writer)",
    "filter": "filter channel segment → `shm_inspect`, `FilterConsumer.poll` (+ re-attached publisher)",
    "fits": "filter FITS file (cards, keywords, bytes; 3/4 re-checksummed) → `Filter.load`",
}


def known_default() -> str:
    from test_fuzz import KNOWN  # the list the CI run uses

    return KNOWN


def fuzz(target: str, runs: int, seed: int, known: str, artifacts: pathlib.Path) -> dict:
    work = pathlib.Path(tempfile.mkdtemp(prefix=f"aopredict-bench-fuzz-{target}-"))
    env = dict(os.environ, AOPREDICT_FUZZ_WORK=str(work / "work"), AOPREDICT_FUZZ_KNOWN=known)
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "tests" / "fuzz_targets.py"), target, f"-runs={runs}", f"-seed={seed}",
         "-timeout=30", f"-artifact_prefix={work}/"],
        cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    out, _ = proc.communicate()
    wall = time.perf_counter() - t0
    for p in glob.glob(f"/dev/shm/aopredict.fz{proc.pid}.*"):
        os.unlink(p)
    done = re.search(r"Done (\d+) runs in (\d+) second", out)
    executed = int(done.group(1)) if done else max(
        [int(m) for m in re.findall(r"^#(\d+)\s", out, re.M)] or [0])
    found = []
    for f in sorted(work.glob("crash-*")) + sorted(work.glob("timeout-*")) + sorted(work.glob("oom-*")):
        artifacts.mkdir(parents=True, exist_ok=True)
        kept = artifacts / f"{target}-{f.name}"
        shutil.copy(f, kept)
        found.append(str(kept.relative_to(ROOT) if kept.is_relative_to(ROOT) else kept))
    error = ""
    if proc.returncode != 0:
        m = re.search(r"=== (?:Uncaught Python exception: ===\n(.+)|Timeout: .+ ===)", out)
        error = (m.group(1) or m.group(0)).strip() if m else f"exit {proc.returncode}"
    shutil.rmtree(work, ignore_errors=True)
    cov = re.findall(r"cov: (\d+) ft: (\d+)", out)
    return {"target": target, "runs": executed, "wall_s": wall, "rc": proc.returncode, "error": error,
            "artifacts": found, "cov": cov[-1] if cov else ("-", "-")}


def section(results: list[dict], args, known: str) -> str:
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=ROOT).stdout.strip()
    lines = [
        f"{TITLE} (`benchmarks/bench_fuzz.py`, {datetime.date.today()}, commit `{commit}`)",
        "",
        f"Machine: {machine_line()}.",
        "",
        f"atheris (libFuzzer), `-seed={args.seed}`, one process per target, run one after the other. "
        "Each input is a valid seed edited by the fuzzer's bytes (the compiled core is not "
        "instrumented, so coverage guides the Python side only). Bugs already reported are let pass: "
        f"`{known or 'none'}` (see tests/fuzz_targets.py).",
        "",
        "| target | what | inputs | wall time | inputs/s | coverage (cov / ft) | result |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        result = "no failure" if r["rc"] == 0 else f"**failed**: {r['error']}"
        if r["artifacts"]:
            result += " (input: " + ", ".join(f"`{a}`" for a in r["artifacts"]) + ")"
        rate = r["runs"] / r["wall_s"] if r["wall_s"] > 0 else 0
        lines.append(f"| `{r['target']}` | {DESCRIPTION[r['target']]} | {r['runs']} | {r['wall_s']:.0f} s | "
                     f"{rate:.0f} | {r['cov'][0]} / {r['cov'][1]} | {result} |")
    lines += [
        "",
        "Found by these targets, all fixed since and pinned by regression tests in tests/test_fuzz.py: "
        "`Filter.load` let astropy's `VerifyError` (unparsable card value) and `AttributeError` "
        "(second SIMPLE card) escape instead of `FilterError`, raised `MemoryError` for a header that "
        "declares a huge array (it allocated and checksummed whatever the header declared before "
        "comparing it with the file), and looped for minutes on `NAXIS = 1000000000` (commit `e4c72f5`); "
        "a `FilterPublisher` re-attached after a publisher died mid-write published into a slot whose "
        "seqlock was left odd, which the consumer refused as busy forever, so every other generation was "
        "lost (commit `fd24489`).",
        "",
    ]
    return "\n".join(lines)


def write_section(path: pathlib.Path, text: str) -> None:
    path.write_text(replace_section(path.read_text() if path.exists() else "", TITLE, text))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=100_000, help="inputs per target (100000)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--targets", default=",".join(TARGETS))
    ap.add_argument("--no-known", action="store_true", help="stop at already-reported bugs too")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    ap.add_argument("--artifacts", default=str(ROOT / "out" / "fuzz"))
    args = ap.parse_args()
    known = "" if args.no_known else known_default()
    results = []
    for t in args.targets.split(","):
        r = fuzz(t, args.runs, args.seed, known, pathlib.Path(args.artifacts))
        print(f"{t}: {r['runs']} inputs in {r['wall_s']:.0f} s, rc {r['rc']} {r['error']}", flush=True)
        results.append(r)
    text = section(results, args, known)
    write_section(pathlib.Path(args.out), text)
    print(text)
    sys.exit(0 if all(r["rc"] == 0 for r in results) else 1)


if __name__ == "__main__":
    main()
