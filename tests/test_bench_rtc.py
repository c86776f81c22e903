"""Smoke test of ``aopredict bench rtc`` (python/aopredict/rtc/bench.py) on a tiny loop.

Runs the real daemon and WFS emulator (installed next to the interpreter); checks the JSON
object's keys and that no segment or process is left behind. Latency targets are not
asserted: the machine is shared. The short soak asserts the soak targets (missed frames
<= 0.1 %, flat RSS).
"""
import json
import os
import shutil
import sys
from pathlib import Path

import pytest

from aopredict.rtc import bench

KEYS = {"p50_us", "p99_us", "p999_us", "max_rate_hz", "missed_frames", "frames"}


def _have(name):
    p = Path(sys.executable).parent / name
    return p.is_file() or shutil.which(name) is not None


pytestmark = pytest.mark.skipif(
    not (_have("aopredict-rtc") and _have("aopredict-wfs-emulator")) or not os.path.isdir("/dev/shm"),
    reason="aopredict-rtc / aopredict-wfs-emulator not installed")


def _children_of(pid):
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d))
    return out


def _ours(loops_before):
    return sorted(n for n in os.listdir("/dev/shm")
                  if n.startswith(f"aopredict.bench{os.getpid()}-") and n not in loops_before)


def test_quick_json(capsys, tmp_path):
    before = set(os.listdir("/dev/shm"))
    children = set(_children_of(os.getpid()))  # e.g. multiprocessing's helpers, from other tests
    png = tmp_path / "lat.png"
    result = bench.main(["--quick", "--json", "--n-wfs", "16", "--order", "2",
                         "--frames", "2000", "--png", str(png)])
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for r in (result, printed):
        assert KEYS <= set(r)
        assert r["frames"] == 2000
        assert 0 < r["p50_us"] <= r["p99_us"] <= r["p999_us"]
        assert r["max_rate_hz"] > 0
        assert 0 <= r["missed_frames"] <= r["frames"]
    d = result["detail"]
    assert d["daemon_exit_code"] == 0 and d["futex"]["daemon_exit_code"] == 0
    assert d["control"]["daemon_exit_code"] == 0 and d["control"]["order"] == 1
    assert d["machine"]["cores"] >= 1
    assert png.stat().st_size > 0
    assert _ours(before) == []
    assert set(_children_of(os.getpid())) - children == set()


def test_histogram_png(tmp_path):
    import numpy as np
    p = bench.histogram_png(np.random.default_rng(0).lognormal(3, 0.5, 1000), tmp_path / "h.png",
                            other_us=np.full(10, 40.0))
    assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def rss_slope_kb_per_min(samples):
    """Least-squares slope of the daemon's RSS samples [[t_s, kB], ...], kB/min."""
    import numpy as np
    t, kb = np.array([(t, k) for t, k in samples if k is not None], dtype=float).T
    return float(np.polyfit(t, kb, 1)[0]) * 60.0


def test_soak_short():
    """3 s at 1 kHz with a filter swap every second. The issue's soak targets, on a short run:
    missed frames <= 0.1 % (emulator timeouts + the daemon's own count), and a flat RSS (a
    line fitted to samples every 0.25 s: slope < 1 MB/min and growth < 1 %). A daemon that
    leaked per frame (>= ~20 bytes) or per swap, or that stalled on a swap, fails.

    RSS here is VmRSS with the daemon's memory locked (mlockall, MCL_FUTURE): every heap page
    it ever touches counts at once. Where mlockall is refused (the daemon warns), its shm
    rings fault in on first write and VmRSS grows for a while without any leak."""
    children = set(_children_of(os.getpid()))
    s = bench.soak(duration_s=3, n_wfs=16, order=2, rss_period_s=0.25)
    assert s["frames"] == 3000 and s["daemon_exit_code"] == 0
    assert s["published"] >= 1 and s["swaps"] >= 1 and s["rejects"] == 0
    assert s["rss_kb"]["first"] is not None
    assert s["missed_pct"] <= 0.1, (
        f"missed {s['missed_frames']} of {s['frames']} frames ({s['missed_pct']:.3f} %): "
        f"emulator {s['emulator_missed']}, daemon {s['daemon_missed']}; latency {s['latency']}; "
        f"load average at start {s['machine']['loadavg_at_start']}")
    samples = s["rss_kb"]["samples"]
    assert len(samples) >= 8, samples
    slope = rss_slope_kb_per_min(samples)
    growth = s["rss_kb"]["growth"] / s["rss_kb"]["first"]
    assert slope < 1024 and growth < 0.01, (
        f"RSS slope {slope:.0f} kB/min, growth {100 * growth:.2f} % over {s['duration_s']} s: {samples}")
    assert not [n for n in os.listdir("/dev/shm") if n.startswith(f"aopredict.soak{os.getpid()}-")]
    assert set(_children_of(os.getpid())) - children == set()
