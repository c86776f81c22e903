"""The ``aopredict`` command line."""
from __future__ import annotations

import argparse
import json
import sys


def _bench(args) -> int:
    from . import benchmark

    result = benchmark.core(quick=args.quick)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:28s} {value}")
    return 0




def _paper(args) -> int:
    from . import paper

    results = paper.run(args.out, quick=args.quick)
    print(f"wrote figures, results.json and results.md to {args.out} "
          f"({results['runtime_s']:.0f} s)")
    return 0


def _robustness(args) -> int:
    from . import robustness

    results = robustness.run(args.out, quick=args.quick)
    print(f"wrote figures, results.json and results.md to {args.out} "
          f"({results['runtime_s']:.0f} s)")
    return 0


def _hook(parser, module: str) -> None:
    """Arguments and entry point of aopredict.rtc.<module>, imported only when chosen."""
    import importlib

    if parser.prog.split()[-1] not in _chosen:
        return
    mod = importlib.import_module(f".rtc.{module}", __package__)
    mod.add_arguments(parser)
    # Some entry points return their result (a dict): that is success.
    parser.set_defaults(func=lambda args: (lambda rc: rc if isinstance(rc, int) else 0)(mod.main(args)))


_chosen: set[str] = set()


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    _chosen.clear()
    _chosen.update(a for a in argv[:2] if not a.startswith("-"))
    parser = argparse.ArgumentParser(prog="aopredict", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="measure speed and memory").add_subparsers(
        dest="target", required=True)
    core = bench.add_parser("core", help="training and predictor latency")
    core.add_argument("--json", action="store_true", help="print one JSON object")
    core.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke test")
    core.set_defaults(func=_bench)
    _hook(bench.add_parser("rtc", help="daemon latency: WFS frame written -> DM command visible"),
          "bench")

    _hook(sub.add_parser("demo", help="plant, daemon and live trainer together for ~90 s"), "demo")
    _hook(sub.add_parser("rtc", help="start the aopredict-rtc daemon from a loop TOML file"),
          "config")
    _hook(sub.add_parser("plant", help="simulated AO bench (frozen flow, WFS noise, DM lag)"),
          "plant")
    train = sub.add_parser("train", help="live trainer: telemetry -> filters -> filter channel")
    train.add_argument("--live", action="store_true", required=True,
                       help="train continuously on the daemon's telemetry ring")
    _hook(train, "trainer")
    _hook(sub.add_parser("shm", help="list, show or remove shared-memory segments"), "shm_tool")

    from . import offline
    offline.add_fit_arguments(sub.add_parser(
        "fit", help="train a filter from telemetry files (FITS, .npy, AOT)"))
    offline.add_evaluate_arguments(sub.add_parser(
        "evaluate", help="integrator against predictive filter on telemetry files"))

    paper = sub.add_parser("paper", help="reproduce every result of Guyon & Males (2017)")
    paper.add_argument("--out", required=True, help="output directory for figures and results")
    paper.add_argument("--quick", action="store_true", help="shorter sequences, every step")
    paper.set_defaults(func=_paper)

    robust = sub.add_parser("robustness", help="sensitivity of the gain to delay and gain "
                                               "errors, noise and training length")
    robust.add_argument("--out", required=True, help="output directory for figures and results")
    robust.add_argument("--quick", action="store_true", help="coarser sweeps, shorter runs")
    robust.set_defaults(func=_robustness)

    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
