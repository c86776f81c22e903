"""Benchmark: the paper's §5.1 atmosphere sequence, ours against HCIPy.

Ours: ``FrozenFlowAtmosphere(Pupil(), PAPER_PROFILE).phases_nm(120_000)`` — 120 s at 1 kHz,
7 layers, 404 element averages. HCIPy 0.7: a ``MultiLayerAtmosphere`` of 7
``InfiniteAtmosphericLayer`` on a pupil grid of 4 pixels per element (96 × 96), its phase
averaged into the same 404 elements by a sparse matrix; it is timed over a few hundred frames
and extrapolated (linear: each frame costs the same). Each run is a fresh process, so peak RSS
is that run's own. Prints a markdown section.

    python benchmarks/bench_atmosphere.py [--frames 120000] [--repeats 3] [--hcipy-frames 500]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from aopredict.bench_report import machine_line, min_median_max

OURS = r"""
import json, resource, time
import numpy as np
from aopredict.sim.atmosphere import FrozenFlowAtmosphere, rms_nm
atm = FrozenFlowAtmosphere(r0_m=0.2, seed={seed})
t = time.perf_counter()
x = atm.phases_nm({frames})
dt = time.perf_counter() - t
print(json.dumps(dict(seconds=dt, rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      rms_nm=rms_nm(x), rms_tt_nm=rms_nm(x, True),
                      expected_nm=atm.expected_rms_nm(),
                      expected_tt_nm=atm.expected_rms_nm(True))))
"""

HCIPY = r"""
import json, resource, time
import numpy as np, scipy.sparse as sp, hcipy
from aopredict.sim.atmosphere import PAPER_PROFILE
from aopredict.sim.pupil import Pupil
pupil, k, wl, r0, rate = Pupil(), {px}, 500e-9, 0.2, 1000.0
n = pupil.n_across * k
grid = hcipy.make_pupil_grid(n, pupil.diameter_m)
cn2 = hcipy.Cn_squared_from_fried_parameter(r0, wl)
t = time.perf_counter()
layers = [hcipy.InfiniteAtmosphericLayer(
    grid, cn2 * la.cn2_fraction, la.outer_scale_m,
    velocity=la.speed_mps * np.array([np.cos(la.direction_rad), np.sin(la.direction_rad)]),
    seed={seed} + i) for i, la in enumerate(PAPER_PROFILE)]
atm = hcipy.MultiLayerAtmosphere(layers, scintillation=False)
setup = time.perf_counter() - t
# Element averages: pixel (row, col) belongs to element (row // k, col // k).
rc = np.arange(n) // k
cell = (rc[:, None] * pupil.n_across + rc[None, :]).ravel()
index = -np.ones(pupil.n_across**2, int)
rows, cols = pupil.grid_index.T
index[rows * pupil.n_across + cols] = np.arange(pupil.n_elements)
e = index[cell]
keep = e >= 0
avg = sp.csr_matrix((np.full(keep.sum(), 1.0 / k**2), (e[keep], np.flatnonzero(keep))),
                    shape=(pupil.n_elements, n * n))
nm_per_rad = wl * 1e9 / (2 * np.pi)
out = np.empty(({frames}, pupil.n_elements))
t = time.perf_counter()
for f in range({frames}):
    atm.t = (f + 1) / rate
    out[f] = avg @ np.asarray(atm.phase_for(wl)) * nm_per_rad
dt = time.perf_counter() - t
print(json.dumps(dict(seconds=dt, setup_s=setup,
                      rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
"""


def run(code: str) -> dict:
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if res.returncode:
        raise RuntimeError(res.stderr)
    return json.loads(res.stdout.strip().splitlines()[-1])


def stats(xs):
    m = min_median_max(xs)
    return m["min"], m["median"], m["max"]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=120_000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--hcipy-frames", type=int, default=500)
    ap.add_argument("--hcipy-px", type=int, default=4, help="HCIPy pixels per element")
    ap.add_argument("--no-hcipy", action="store_true")
    a = ap.parse_args(argv)

    ours = [run(OURS.format(seed=i, frames=a.frames)) for i in range(a.repeats)]
    o_min, o_med, o_max = stats([r["seconds"] for r in ours])
    lines = [
        "## Atmosphere simulation (paper §5.1 sequence)",
        "",
        f"{a.frames} frames (1 kHz) × 7 layers (table 1) × 404 element averages, r0 = 0.2 m; "
        f"{machine_line()}; "
        f"each run in a fresh process, {a.repeats} repeats.",
        "",
        "| simulator | frames timed | min (s) | median (s) | max (s) | per frame (ms) "
        "| full sequence (s) | peak RSS (MB) |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
        f"| aopredict `FrozenFlowAtmosphere` | {a.frames} | {o_min:.1f} | {o_med:.1f} | "
        f"{o_max:.1f} | {1e3 * o_med / a.frames:.3f} | {o_med:.1f} | "
        f"{max(r['rss_mb'] for r in ours):.0f} |",
    ]
    if not a.no_hcipy:
        theirs = [run(HCIPY.format(seed=i, frames=a.hcipy_frames, px=a.hcipy_px))
                  for i in range(a.repeats)]
        h_min, h_med, h_max = stats([r["seconds"] for r in theirs])
        per = h_med / a.hcipy_frames
        lines.append(
            f"| HCIPy {_hcipy_version()} `MultiLayerAtmosphere` ({a.hcipy_px} px/element) | "
            f"{a.hcipy_frames} | {h_min:.2f} | {h_med:.2f} | {h_max:.2f} | {1e3 * per:.2f} | "
            f"{per * a.frames:.0f} (extrapolated) | {max(r['rss_mb'] for r in theirs):.0f} |")
        lines += ["", f"Speed-up (median, full sequence): **{per * a.frames / o_med:.0f}×**. "
                  f"HCIPy setup (layers' matrices, median "
                  f"{stats([r['setup_s'] for r in theirs])[1]:.1f} s) is not counted; its time is extrapolated linearly from the frames timed."]
    r = ours[0]
    lines += ["", f"RMS of the sequence at r0 = 0.2 m (seed 0): {r['rms_nm']:.0f} nm with piston, "
              f"{r['rms_tt_nm']:.0f} nm piston removed; ensemble {r['expected_nm']:.0f} and "
              f"{r['expected_tt_nm']:.0f} nm. RMS scales as r0^(−5/6): 2 µm RMS needs "
              f"r0 = {0.2 * (r['expected_nm'] / 2000) ** 1.2:.3f} m (with piston) or "
              f"{0.2 * (r['expected_tt_nm'] / 2000) ** 1.2:.3f} m (piston removed)."]
    print("\n".join(lines))


def _hcipy_version() -> str:
    try:
        import hcipy
        return hcipy.__version__
    except Exception:  # pragma: no cover
        return "?"


if __name__ == "__main__":
    main()
