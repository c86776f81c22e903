"""The command line: `aopredict bench core --json` prints one JSON object with every figure."""
import json

from aopredict.cli import main

KEYS = ("fit_s", "fit_peak_rss_mb", "fit_speedup_vs_numpy_svd", "predict_p50_us",
        "predict_p99_us", "frame_cost_us", "memory_floor_us", "numpy_matvec_us")


def test_bench_core_json(capsys):
    assert main(["bench", "core", "--json", "--quick"]) == 0
    figures = json.loads(capsys.readouterr().out)
    for key in KEYS:
        assert figures[key] > 0, key
    assert figures["predict_p50_us"] <= figures["predict_p99_us"]
