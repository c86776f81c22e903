"""A one-process example: train on tip-tilt telemetry, predict through the C++ core.

``python examples/tiptilt_prediction.py``. The real-time demo (plant, daemon and live trainer as
separate processes) is ``aopredict demo`` (aopredict.rtc.demo).
"""
from __future__ import annotations

import time

import numpy as np

from aopredict import fit
from aopredict import Predictor
from aopredict.sim import LineVibrations


def run(seconds: float = 20.0, rate_hz: float = 1000.0, lag: int = 3, order: int = 60,
        noise_mas: float = 0.16, seed: int = 1) -> dict:
    """Train on the first half of a vibration sequence and predict the second half.

    Returns the RMS residuals (mas, 2D) of no correction, the last measurement (the
    integrator baseline) and the predictive filter applied frame by frame by the C++
    Predictor, with the training time in seconds.
    """
    n = int(seconds * rate_hz)
    truth = LineVibrations(seed=seed).positions(n, rate_hz)
    measured = truth + noise_mas * np.random.default_rng(seed).standard_normal(truth.shape)
    half = n // 2
    t0 = time.perf_counter()
    filt = fit(measured[:half], order=order, lag=lag)
    fit_s = time.perf_counter() - t0

    pred = Predictor(filt).run(measured[half:].astype(np.float32))
    future = truth[half + lag :]
    rows = slice(order - 1, len(future))

    def rms(err):
        return float(np.sqrt(np.mean(np.sum(err[rows] ** 2, axis=1))))

    return {
        "frames": n,
        "order": order,
        "lag_frames": lag,
        "noise_mas": noise_mas,
        "regularization": filt.regularization,
        "fit_s": fit_s,
        "uncorrected_mas": rms(future),
        "last_measurement_mas": rms(future - measured[half : n - lag]),
        "predictive_mas": rms(future - pred[: n - half - lag]),
    }


def main() -> None:
    r = run()
    print(f"tip-tilt demo: {r['frames']} frames at 1 kHz, lag {r['lag_frames']} frames, "
          f"noise {r['noise_mas']} mas per axis")
    print(f"  filter: order {r['order']}, auto λ = {r['regularization']:.2e}, "
          f"trained in {r['fit_s']:.2f} s")
    print(f"  residual (2D RMS): uncorrected {r['uncorrected_mas']:.3f} mas, "
          f"last measurement {r['last_measurement_mas']:.3f} mas, "
          f"predictive (C++ Predictor) {r['predictive_mas']:.3f} mas")
    print(f"  gain over the last-measurement controller: "
          f"{r['last_measurement_mas'] / r['predictive_mas']:.1f}x")


if __name__ == "__main__":
    main()
