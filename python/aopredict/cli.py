"""The ``aopredict`` command line."""
from __future__ import annotations

import argparse
import json
import sys


def _bench(args) -> int:
    from . import benchmark

    if args.target == "core":
        result = benchmark.core(quick=args.quick)
    else:  # argparse restricts the choices
        raise AssertionError(args.target)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:28s} {value}")
    return 0


def _demo(args) -> int:
    from . import demo

    demo.main()
    return 0


def _paper(args) -> int:
    from . import paper

    results = paper.run(args.out, quick=args.quick)
    print(f"wrote figures, results.json and results.md to {args.out} "
          f"({results['runtime_s']:.0f} s)")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="aopredict", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    bench = sub.add_parser("bench", help="measure speed and memory")
    bench.add_argument("target", choices=["core"], help="core: training and predictor latency")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--quick", action="store_true", help="smaller sizes, for a smoke test")
    bench.set_defaults(func=_bench)

    demo = sub.add_parser("demo", help="train and predict on a simulated tip-tilt sequence")
    demo.set_defaults(func=_demo)

    paper = sub.add_parser("paper", help="reproduce every result of Guyon & Males (2017)")
    paper.add_argument("--out", required=True, help="output directory for figures and results")
    paper.add_argument("--quick", action="store_true", help="shorter sequences, every step")
    paper.set_defaults(func=_paper)

    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
