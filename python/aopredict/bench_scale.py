"""ELT-sized local filters (``aopredict bench scale``): training time and memory on a Dask
LocalCluster, and the real-time cost of the LocalPredictor, against the number of elements.

For each m the benchmark records synthetic frozen-flow telemetry to a ``.npy`` file (three
layers, :class:`aopredict.sim.atmosphere.FrozenFlowAtmosphere`, on a circular pupil of
``n_across`` elements: 80 across gives m = 5,024), then, in a fresh process, trains a local
filter of the default radius from that file on a LocalCluster (:mod:`aopredict.distributed_fit`)
and times its C++ predictor. Peak RSS is summed over the process and every worker (each
process's own VmHWM: an upper bound of the peak of the whole). The per-frame cost is compared
with the memory floor of the same coefficients, measured in the same run.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .bench_report import min_median_max

#: Elements across a circular pupil (no obstruction) for each target m.
N_ACROSS = {1000: 36, 2000: 50, 5000: 80, 10000: 113}
QUICK_N_ACROSS = {1000: 36, 2000: 50}
ORDER, LAG = 12, 2.0
TRAIN_S, RATE_HZ = 60.0, 1000.0
QUICK_TRAIN_S = 10.0
#: The synthetic profile: three frozen-flow layers (fraction, speed m/s, direction rad, L0 m).
LAYERS = ((0.6, 8.0, 0.3, 20.0), (0.3, 15.0, 2.0, 30.0), (0.1, 25.0, 4.0, 40.0))
NOISE_FRACTION = 1e-3  # WFS noise RMS, relative to the phase RMS
WORKERS = 2


def record_telemetry(n_across: int, n_frames: int, path, seed: int = 0) -> tuple[int, Path]:
    """Write ``(n_frames, m)`` float32 frozen-flow telemetry to ``path`` (.npy) and the
    elements' positions (pitch units) beside it; returns m and the positions' path."""
    from .sim.atmosphere import FrozenFlowAtmosphere, Layer
    from .sim.pupil import Pupil

    pupil = Pupil(obstruction=0.0, n_across=n_across)
    layers = [Layer(*la) for la in LAYERS]
    phase = FrozenFlowAtmosphere(pupil, layers, r0_m=0.15, rate_hz=RATE_HZ,
                                 seed=seed).phases_nm(n_frames, dtype=np.float32)
    rng = np.random.default_rng(seed + 1)
    noise = NOISE_FRACTION * float(np.std(phase[: min(n_frames, 2000)]))
    for a in range(0, n_frames, 4096):
        block = phase[a:a + 4096]
        block += (noise * rng.standard_normal(block.shape)).astype(np.float32)
    np.save(path, phase)
    positions = Path(str(path) + ".positions.npy")
    np.save(positions, pupil.centres_m / pupil.pitch_m)
    return pupil.n_elements, positions


def peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM, MB): of its own memory since it started, unlike
    ``ru_maxrss``, which Linux carries over from the parent across fork and exec."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    raise OSError("no VmHWM in /proc/self/status")


def fit_child(path: str, positions: str, workers: int) -> dict:
    """Train from the file on a LocalCluster of ``workers`` processes, time the predictor;
    run in a fresh process (:func:`measure`)."""
    os.environ["OPENBLAS_NUM_THREADS"] = "1"  # one BLAS thread per worker: no oversubscription
    from distributed import Client, LocalCluster

    from . import _core, distributed_fit
    from .neighbourhood import DEFAULT_RADIUS
    from .training import fit

    xy = np.load(positions)
    frames = distributed_fit.NpyFrames(path)
    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        t0 = time.perf_counter()
        filt = fit(frames, order=ORDER, lag=LAG, neighbourhood=DEFAULT_RADIUS, positions=xy,
                   client=client)
        fit_s = time.perf_counter() - t0
        worker_rss = client.run(peak_rss_mb)
    own = peak_rss_mb()
    indptr, indices = filt.neighbours
    values = np.ascontiguousarray(filt.coefficients, np.float32)
    times = _core.time_local_predictor(indptr, indices, values, filt.m_in, 20000)
    return {
        "m": filt.m_out, "fit_s": fit_s,
        "fit_peak_rss_mb": own + sum(worker_rss.values()),
        "neighbours_mean": indices.size / filt.m_out, "method": filt.method,
        "predict_p50_us": float(np.percentile(times["predict_us"], 50)),
        "frame_cost_us": float(np.percentile(times["frame_us"], 50)),
        "memory_floor_us": float(np.percentile(times["memory_floor_us"], 50)),
        "swap_frame_us": float(np.percentile(times["swap_us"], 50)),
        "coefficient_mb": values.nbytes / 2**20,
    }


def measure(path, positions, workers: int = WORKERS) -> dict:
    """:func:`fit_child` in a fresh interpreter (its peak RSS is the fit's alone)."""
    code = ("import json; from aopredict.bench_scale import fit_child; "
            f"print(json.dumps(fit_child({str(path)!r}, {str(positions)!r}, {workers})))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def scale(quick: bool = False, repeats: int = 1, workdir=None, progress=print) -> dict:
    """Every size once (the largest-but-one, m ≈ 5,000, ``repeats`` times): the keys of
    ``aopredict bench scale --json``, with min/median/max where repeated."""
    sizes = QUICK_N_ACROSS if quick else N_ACROSS
    n_frames = int((QUICK_TRAIN_S if quick else TRAIN_S) * RATE_HZ)
    target = 2000 if quick else 5000
    runs = {}
    with tempfile.TemporaryDirectory(dir=workdir) as tmp:
        for nominal, n_across in sizes.items():
            path = Path(tmp) / f"telemetry_{nominal}.npy"
            t0 = time.perf_counter()
            m, positions = record_telemetry(n_across, n_frames, path)
            progress(f"m = {m}: {n_frames} frames recorded in {time.perf_counter() - t0:.0f} s")
            runs[nominal] = [measure(path, positions) for _ in range(repeats if nominal == target
                                                                      else 1)]
            progress(f"m = {m}: fit {runs[nominal][0]['fit_s']:.1f} s, "
                     f"frame {runs[nominal][0]['frame_cost_us']:.0f} µs")
            path.unlink()
    main = runs[target]
    keys = ("fit_s", "fit_peak_rss_mb", "predict_p50_us", "frame_cost_us", "memory_floor_us",
            "swap_frame_us")
    out = {"m": main[0]["m"], "order": ORDER, "lag": LAG, "train_s": n_frames / RATE_HZ,
           "neighbours_mean": main[0]["neighbours_mean"], "dask_workers": WORKERS}
    out.update({k: min_median_max([r[k] for r in main]) for k in keys})
    out["fit_s_by_m"] = {str(r[0]["m"]): r[0]["fit_s"] for r in runs.values()}
    out["frame_cost_us_by_m"] = {str(r[0]["m"]): r[0]["frame_cost_us"] for r in runs.values()}
    out["runs"] = {str(k): v for k, v in runs.items()}
    return out
