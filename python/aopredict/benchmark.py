"""Speed and memory figures of the core (``aopredict bench core``).

Each figure is measured in the same run as its baseline, because the machines are shared and
noisy: the fit against ``numpy.linalg.svd`` of the same data matrix, the predictor against one
read pass over the filter matrix (the memory floor) and against numpy's ``F @ h``.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from .bench_report import min_median_max

#: The paper's §5 training set: 60 s at 1 kHz, 400 values, order 12, lag 2 frames.
FIT_SIZE = dict(n_frames=60000, m=400, order=12, lag=2)
QUICK_FIT_SIZE = dict(n_frames=6000, m=100, order=12, lag=2)
#: Frames of the reduced problem on which fit and numpy's SVD are compared.
SVD_FRAMES = 8000
QUICK_SVD_FRAMES = 2000


def translating_modes(n_frames: int, m: int, seed: int = 0, noise: float = 1e-3) -> np.ndarray:
    """Telemetry-like test data: Fourier modes of a √m × √m grid drifting with three winds.

    Amplitudes follow a Kolmogorov-like ``k^(-11/6)`` law; white noise of relative RMS
    ``noise`` is added. Shape (n_frames, m), float64. Generated in chunks.
    """
    rng = np.random.default_rng(seed)
    side = int(round(np.sqrt(m)))
    y, x = np.divmod(np.arange(m), side)
    n_modes = 3 * m // 4
    k = rng.uniform(-np.pi / 2, np.pi / 2, (n_modes, 2))
    kk = np.hypot(k[:, 0], k[:, 1]) + 0.05
    amp = kk ** (-11 / 6)
    winds = rng.uniform(-0.3, 0.3, (3, 2))  # elements per frame
    wind = winds[rng.integers(0, 3, n_modes)]
    omega = k[:, 0] * wind[:, 0] + k[:, 1] * wind[:, 1]
    spatial = amp[:, None] * np.exp(1j * (np.outer(k[:, 0], x) + np.outer(k[:, 1], y)))
    phase0 = rng.uniform(0, 2 * np.pi, n_modes)
    out = np.empty((n_frames, m))
    for a in range(0, n_frames, 4096):
        t = np.arange(a, min(a + 4096, n_frames))[:, None]
        out[a : a + len(t)] = (np.exp(1j * (phase0 - omega * t)) @ spatial).real
    out /= out.std()
    out += noise * rng.standard_normal(out.shape)
    return out


def fit_child(n_frames: int, m: int, order: int, lag: float) -> dict:
    """Fit in this process and report wall time and peak RSS (telemetry included)."""
    import resource

    from .training import fit

    data = translating_modes(n_frames, m)
    t0 = time.perf_counter()
    filt = fit(data, order=order, lag=lag)
    fit_s = time.perf_counter() - t0
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    return {"fit_s": fit_s, "peak_rss_mb": rss_mb, "regularization": filt.regularization,
            "telemetry_mb": data.nbytes / 2**20}


def measure_fit(size: dict) -> dict:
    """Run :func:`fit_child` in a fresh interpreter so that its peak RSS is the fit's alone."""
    code = (f"import json; from aopredict.benchmark import fit_child; "
            f"print(json.dumps(fit_child(**{size!r})))")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True,
                         env=os.environ.copy())
    return json.loads(out.stdout.strip().splitlines()[-1])


def measure_svd_ratio(n_frames: int, m: int, order: int, lag: float) -> dict:
    """Time numpy's SVD of the data matrix D and ``fit`` on the same (reduced) data."""
    from .gram import data_matrix, row_range
    from .training import fit

    data = translating_modes(n_frames, m, seed=1)
    t0 = time.perf_counter()
    fit(data, order=order, lag=lag)
    fit_s = time.perf_counter() - t0
    d, _ = data_matrix(data, m, order, lag, *row_range(n_frames, order, lag))
    t0 = time.perf_counter()
    np.linalg.svd(d, full_matrices=False)
    svd_s = time.perf_counter() - t0
    return {"fit_s": fit_s, "numpy_svd_s": svd_s, "speedup": svd_s / fit_s,
            "n_frames": n_frames, "data_matrix_shape": list(d.shape)}


def measure_predictor(m: int = 400, order: int = 12, n_frames: int = 20000,
                      repeats: int = 5) -> dict:
    """Predictor latency (C++ timing loop) against the memory floor and numpy's ``F @ h``."""
    from . import _core

    rng = np.random.default_rng(2)
    matrix = (rng.standard_normal((m, order * m)) / (order * m)).astype(np.float32)
    runs = []
    for _ in range(repeats):
        r = _core.time_predictor(matrix, order, n_frames)
        runs.append({
            "predict_p50_us": np.percentile(r["predict_us"], 50),
            "predict_p99_us": np.percentile(r["predict_us"], 99),
            "frame_p50_us": np.percentile(r["frame_us"], 50),
            "memory_floor_us": np.percentile(r["memory_floor_us"], 50),
        })
    numpy_us = [numpy_matvec_us(m, order) for _ in range(repeats)]
    numpy_1t_us = [_in_child(f"numpy_matvec_us({m}, {order})", OPENBLAS_NUM_THREADS="1")
                   for _ in range(repeats)]
    return {
        "predict_p50_us": min_median_max([r["predict_p50_us"] for r in runs]),
        "predict_p99_us": min_median_max([r["predict_p99_us"] for r in runs]),
        "frame_cost_us": min_median_max([r["frame_p50_us"] for r in runs]),
        "memory_floor_us": min_median_max([r["memory_floor_us"] for r in runs]),
        "numpy_matvec_us": min_median_max(numpy_us),
        "numpy_matvec_1thread_us": min_median_max(numpy_1t_us),
    }


def measure_pol(m: int = 400, n_frames: int = 20000, repeats: int = 5) -> dict:
    """POL with a dense interaction matrix (m × m), per frame in the C++ loop of
    ``PolReconstructor.run``, against numpy's ``IM @ u`` (float32) in the same run."""
    from . import _core

    rng = np.random.default_rng(4)
    im = (rng.standard_normal((m, m)) / m).astype(np.float32)
    s = rng.standard_normal((n_frames, m)).astype(np.float32)
    u = rng.standard_normal((n_frames, m)).astype(np.float32)
    ours, theirs = [], []
    for _ in range(repeats):
        pol = _core.PolReconstructor(m, 2.0, im)
        t0 = time.perf_counter()
        pol.run(s, u)
        ours.append((time.perf_counter() - t0) / n_frames * 1e6)
        times = []
        for k in range(min(n_frames, 2000)):
            t0 = time.perf_counter()
            im @ u[k]
            times.append(time.perf_counter() - t0)
        theirs.append(float(np.median(times) * 1e6))
    return {"pol_dense_im_us": min_median_max(ours), "numpy_im_matvec_us": min_median_max(theirs)}


def numpy_matvec_us(m: int, order: int, n: int = 2000) -> float:
    """Median time of numpy's float32 ``F @ h`` for F (m, order*m), in µs."""
    rng = np.random.default_rng(3)
    f = rng.standard_normal((m, order * m)).astype(np.float32)
    h = rng.standard_normal(order * m).astype(np.float32)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        f @ h
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e6)


def _in_child(expr: str, **env) -> float:
    """Evaluate ``expr`` (a call in this module) in a fresh interpreter with extra env vars."""
    code = f"from aopredict.benchmark import *; print({expr})"
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True,
                         text=True, env={**os.environ, **env})
    return float(out.stdout.strip().splitlines()[-1])


def core(quick: bool = False) -> dict:
    """The figures of ``aopredict bench core --json`` (medians; see :func:`core_detail`)."""
    detail = core_detail(quick=quick, repeats=1 if quick else 3)
    return {key: value["median"] if isinstance(value, dict) else value
            for key, value in detail["summary"].items()}


def core_detail(quick: bool = False, repeats: int = 3) -> dict:
    """Every figure with min/median/max over ``repeats`` runs, and the sizes used."""
    size = QUICK_FIT_SIZE if quick else FIT_SIZE
    fits = [measure_fit(size) for _ in range(repeats)]
    svd_size = dict(size, n_frames=QUICK_SVD_FRAMES if quick else SVD_FRAMES)
    svd = measure_svd_ratio(**svd_size)
    pred = measure_predictor(m=100 if quick else 400, n_frames=2000 if quick else 20000,
                             repeats=repeats)
    pol = measure_pol(m=100 if quick else 400, n_frames=2000 if quick else 20000, repeats=repeats)
    summary = {
        "fit_s": min_median_max([f["fit_s"] for f in fits]),
        "fit_peak_rss_mb": min_median_max([f["peak_rss_mb"] for f in fits]),
        "fit_speedup_vs_numpy_svd": svd["speedup"],
        **pred,
        **pol,
    }
    return {"summary": summary, "fit_runs": fits, "svd": svd, "fit_size": size}
