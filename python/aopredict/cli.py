"""The ``aopredict`` command line: a table of subcommands, each a module's ``add_arguments``
and ``main``."""
from __future__ import annotations

import argparse
import json
import sys

from . import offline
from .rtc import bench as rtc_bench
from .rtc import config, demo, plant, shm_tool, trainer


def _bench_core(args) -> int:
    from . import benchmark

    result = benchmark.core(quick=args.quick)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:28s} {value}")
    return 0


def _bench_core_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke test")


def _bench_scale(args) -> int:
    from . import bench_scale

    result = bench_scale.scale(quick=args.quick, repeats=args.repeats,
                               progress=lambda line: print(line, file=sys.stderr, flush=True))
    if args.json:
        print(json.dumps({k: v for k, v in result.items() if k != "runs"}))
    else:
        for key, value in result.items():
            if key != "runs":
                print(f"{key:20s} {value}")
    return 0


def _bench_scale_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="m = 1,000 and 2,000 on 10 s only")
    p.add_argument("--repeats", type=int, default=1,
                   help="runs of the m = 5,000 case (min/median/max)")


def _study_arguments(p) -> None:
    p.add_argument("--out", required=True, help="output directory for figures and results")
    p.add_argument("--quick", action="store_true", help="shorter runs and coarser sweeps")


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


def _train_arguments(p) -> None:
    p.add_argument("--live", action="store_true", required=True,
                   help="train continuously on the daemon's telemetry ring")
    trainer.add_arguments(p)


def _exit_code(main):
    """A subcommand's main; some return their result (a dict): that is success."""
    return lambda args: (lambda rc: rc if isinstance(rc, int) else 0)(main(args))


#: (command words, help, add_arguments, main).
COMMANDS = [
    (("bench", "core"), "training and predictor latency", _bench_core_arguments, _bench_core),
    (("bench", "scale"), "local filters from m = 1,000 to 10,000 on a Dask LocalCluster",
     _bench_scale_arguments, _bench_scale),
    (("bench", "rtc"), "daemon latency: WFS frame written -> DM command visible",
     rtc_bench.add_arguments, rtc_bench.main),
    (("demo",), "plant, daemon and live trainer together for ~90 s", demo.add_arguments, demo.main),
    (("rtc",), "start the aopredict-rtc daemon from a loop TOML file", config.add_arguments,
     config.main),
    (("plant",), "simulated AO bench (frozen flow, WFS noise, DM lag)", plant.add_arguments,
     plant.main),
    (("train",), "live trainer: telemetry -> filters -> filter channel", _train_arguments,
     trainer.main),
    (("shm",), "list, show or remove shared-memory segments and ImageStreamIO streams",
     shm_tool.add_arguments, shm_tool.main),
    (("fit",), "train a filter from telemetry files (FITS, .npy, AOT)",
     offline.add_fit_arguments, offline.fit_main),
    (("evaluate",), "integrator against predictive filter on telemetry files",
     offline.add_evaluate_arguments, offline.evaluate_main),
    (("paper",), "reproduce every result of Guyon & Males (2017)", _study_arguments, _paper),
    (("robustness",), "sensitivity of the gain to delay and gain errors, noise, training "
                      "length and wind changes", _study_arguments, _robustness),
]
#: Help of the command groups.
GROUPS = {"bench": "measure speed and memory"}


def parser() -> argparse.ArgumentParser:
    """The ``aopredict`` parser, built from :data:`COMMANDS`."""
    top = argparse.ArgumentParser(prog="aopredict", description="Predictive wavefront control for "
                                  "adaptive optics (Guyon & Males 2017).")
    subs = {(): top.add_subparsers(dest="command", required=True)}
    for words, help_, add_arguments, main in COMMANDS:
        for depth in range(1, len(words)):  # the group parsers, once
            group = words[:depth]
            if group not in subs:
                p = subs[group[:-1]].add_parser(group[-1], help=GROUPS.get(group[-1]))
                subs[group] = p.add_subparsers(dest="_".join(group), required=True)
        p = subs[words[:-1]].add_parser(words[-1], help=help_)
        add_arguments(p)
        p.set_defaults(func=_exit_code(main))
    return top


def main(argv=None) -> int:
    args = parser().parse_args(sys.argv[1:] if argv is None else list(argv))
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
