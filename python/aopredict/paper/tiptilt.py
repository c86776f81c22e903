"""§4: 2D tip-tilt prediction (paper figures 1–4).

Twenty line vibrations seen by a noisy tip-tilt sensor with a 3-frame lag at 1 kHz: a filter
trained on 60 s is applied to the next 60 s by the C++ :class:`~aopredict.Predictor`, at low
(m_H = 9.05, 0.16 mas) and high (m_H = 14.05, 1.6 mas) noise (§4.1–4.3), with an
accelerometer as extra input (§4.4), also read at 4× the WFS rate, and on recurring transient
patterns (§4.5).
See docs/paper.md (§4) for the choices.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..realtime import Predictor
from ..sim.tiptilt import (Accelerometer, LineVibrations, TipTiltSensor, Transients,
                           magnitude_noise_mas)
from ..multirate import on_wfs_clock
from ..training import fit
from .report import Result

RATE_HZ = 1000.0
LAG_FRAMES = 3
#: Full run (the paper's) and quick run: training and evaluation lengths, filter orders.
FULL = {"train_s": 60.0, "eval_s": 60.0, "order": 800, "transient_order": 200}
QUICK = {"train_s": 20.0, "eval_s": 10.0, "order": 300, "transient_order": 200}
LOW_NOISE_MAGNITUDE = 9.05
HIGH_NOISE_MAGNITUDE = 14.05
TRANSIENT_NOISE_MAS = 0.2
#: A pattern counts as identified this long after its onset (§4.5: pattern 2 starts at
#: t = 1.108 s and is tracked by t = 1.119 s).
IDENTIFIED_AFTER_S = 0.010
VIBRATION_SEED = 1
#: Frames simulated before frame 0 so that delayed sensors never read before the start.
_PAD = 16


def _settings(quick: bool, override: dict) -> dict:
    s = dict(QUICK if quick else FULL)
    unknown = set(override) - set(s)
    if unknown:
        raise TypeError(f"unknown settings: {sorted(unknown)}")
    s.update(override)
    return s


def _rms2d(err: np.ndarray) -> float:
    """2D RMS: sqrt of the mean of x² + y² (√2 × the per-axis RMS)."""
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def predict_sequence(telemetry: np.ndarray, n_train: int, order: int,
                     inputs: np.ndarray | None = None) -> tuple[np.ndarray, object, dict]:
    """Train on the first ``n_train`` frames, predict the rest with the C++ Predictor.

    The Predictor is first fed the last ``order - 1`` training frames, so every evaluation
    frame has a full history. Row k of the returned predictions (k counted from
    ``n_train``) predicts ``telemetry[n_train + k + LAG_FRAMES]`` from frames up to
    ``n_train + k``.

    Returns
    -------
    predicted : ndarray (T - n_train, 2)
    filter : Filter
    timing_s : dict
        ``fit`` and ``predict`` wall times in s.
    """
    t0 = time.perf_counter()
    filt = fit(telemetry[:n_train], order=order, lag=LAG_FRAMES,
               inputs=None if inputs is None else inputs[:n_train])
    t1 = time.perf_counter()
    start = n_train - (order - 1)
    ins = None if inputs is None else np.ascontiguousarray(inputs[start:], dtype=np.float32)
    pred = Predictor(filt).run(np.ascontiguousarray(telemetry[start:], dtype=np.float32), ins)
    t2 = time.perf_counter()
    return np.asarray(pred[order - 1:], dtype=float), filt, {"fit": t1 - t0, "predict": t2 - t1}


def vibration_case(noise_mas: float, *, quick: bool = False,
                   accelerometer: bool | Accelerometer = False,
                   seed: int = VIBRATION_SEED, accelerometer_ratio: int = 1,
                   join_rule: str = "mean", **override) -> dict:
    """One §4 vibration run: simulate, train, predict; residuals of the four scenarios.

    Parameters
    ----------
    noise_mas : float
        Tip-tilt sensor noise per axis and frame, in mas.
    quick : bool
        Shorter sequences and a smaller filter (:data:`QUICK`).
    accelerometer : bool or Accelerometer
        Add an accelerometer as filter input: ``True`` for the §4.4 one
        (:class:`~aopredict.sim.Accelerometer` defaults, noise seed ``seed + 2``).
    accelerometer_ratio : int
        Accelerometer readings per WFS frame (§4.4 at its own rate): the ``True`` one is then
        read at ``accelerometer_ratio`` kHz, with the same noise per reading, and joins the
        WFS clock by ``join_rule`` (:func:`aopredict.multirate.on_wfs_clock`).
    join_rule : {"mean", "samples"}
    seed : int
        Vibration seed; the sensor noises use ``seed + 1`` and ``seed + 2``.
    **override
        Replace ``train_s``, ``eval_s`` or ``order`` of :data:`FULL` / :data:`QUICK`.

    Returns
    -------
    dict
        ``time_s`` (evaluation frames), ``truth_mas``, ``measured_mas`` (the last available
        measurement), ``predicted_mas``, ``acceleration_mas_s2`` (if any), residual arrays
        ``residual_<scenario>_mas`` and their 2D RMS ``rms2d_<scenario>_mas`` for
        ``uncorrected``, ``last_measurement``, ``lag_free`` and ``predictive``, with
        ``noise_mas``, ``order``, ``regularization``, ``noise_gain`` and ``timing_s``.
    """
    s = _settings(quick, override)
    n_train, n_eval = int(s["train_s"] * RATE_HZ), int(s["eval_s"] * RATE_HZ)
    n = n_train + n_eval + LAG_FRAMES
    vib = LineVibrations(seed=seed)
    truth = vib.positions(n + _PAD, RATE_HZ, start_frame=-_PAD)
    w = TipTiltSensor(noise_mas, LAG_FRAMES, seed=seed + 1).measure(truth)[_PAD:]
    acc = None
    if accelerometer is not False:
        r = int(accelerometer_ratio)
        if r != accelerometer_ratio or r < 1 or (r > 1 and accelerometer is not True):
            raise ValueError("accelerometer_ratio is a whole number ≥ 1 of readings per frame, "
                             "for accelerometer=True")
        sensor = (accelerometer if isinstance(accelerometer, Accelerometer)
                  else Accelerometer(rate_hz=RATE_HZ * r, seed=seed + 2))
        readings = sensor.measure(vib.accelerations((n + _PAD) * r, RATE_HZ * r,
                                                    start_frame=-_PAD * r))[_PAD * r:]
        acc = readings if r == 1 else on_wfs_clock(readings, r, join_rule)
    truth = truth[_PAD:]

    pred, filt, timing = predict_sequence(w[: n - LAG_FRAMES], n_train, s["order"],
                                          None if acc is None else acc[: n - LAG_FRAMES])
    ev = slice(n_train, n_train + n_eval)
    x = truth[ev]
    out = {
        "time_s": np.arange(n_train, n_train + n_eval) / RATE_HZ,
        "truth_mas": x,
        "measured_mas": w[ev],
        "predicted_mas": pred,
        "residual_uncorrected_mas": x,
        "residual_last_measurement_mas": x - w[ev],
        # the measurement of x[k] applied with no lag: noise only
        "residual_lag_free_mas": x - w[n_train + LAG_FRAMES: n_train + n_eval + LAG_FRAMES],
        "residual_predictive_mas": x - pred,
        "noise_mas": noise_mas,
        "order": s["order"],
        "regularization": filt.regularization,
        "noise_gain": filt.noise_gain,
        "timing_s": timing,
    }
    if acc is not None:
        out["acceleration_mas_s2"] = acc[ev]
        out["true_acceleration_mas_s2"] = vib.accelerations(n, RATE_HZ)[ev]
    for k in ("uncorrected", "last_measurement", "lag_free", "predictive"):
        out[f"rms2d_{k}_mas"] = _rms2d(out[f"residual_{k}_mas"])
    return out


def lag_and_noise(out_dir=None, quick: bool = False) -> tuple[list[Result], dict]:
    """§4.2–4.3, figures 1 and 2: low- and high-noise vibration prediction.

    Returns the results and ``{"low": case, "high": case}`` (see :func:`vibration_case`).
    """
    data, results = {}, []
    for name, mag, fig in (("low", LOW_NOISE_MAGNITUDE, "Fig. 1"),
                           ("high", HIGH_NOISE_MAGNITUDE, "Fig. 2")):
        noise = magnitude_noise_mas(mag)
        case = vibration_case(noise, quick=quick)
        data[name] = case
        results += _vibration_results(f"tiptilt_{name}_noise", case, f"m_H = {mag}, {fig}",
                                      "§4.3" if name == "high" else "§4.2")
        if out_dir is not None:
            from .tiptilt_plots import plot_vibrations
            plot_vibrations(case, Path(out_dir) / f"tiptilt_{name}_noise.png",
                            f"{fig}: m_H = {mag}, noise {noise:.2f} mas, lag 3 frames")
    lo, hi = data["low"], data["high"]
    results += [
        Result("tiptilt_low_noise_residual_mas", "low-noise predictive residual, per axis "
               "(the paper sets its 0.02 against the 0.16 mas per-axis noise)",
               lo["rms2d_predictive_mas"] / np.sqrt(2), "0.02", "mas", "§4.3"),
        Result("tiptilt_high_noise_residual_mas", "high-noise predictive residual, 2D RMS "
               "(the paper's 0.23 mas figure, std over 60 s)",
               hi["rms2d_predictive_mas"], "0.23", "mas", "§4.3"),
        Result("tiptilt_low_noise_noise_mas", "photon noise per axis, m_H = 9.05",
               lo["noise_mas"], "0.16", "mas", "§4.1"),
        Result("tiptilt_high_noise_noise_mas", "photon noise per axis, m_H = 14.05",
               hi["noise_mas"], "1.6", "mas", "§4.3"),
        Result("tiptilt_high_noise_averaging_frames", "frames to average to reach the "
               "high-noise per-axis residual, (noise / residual)²",
               (hi["noise_mas"] / (hi["rms2d_predictive_mas"] / np.sqrt(2))) ** 2, "106", "",
               "§4.3"),
    ]
    return results, data


def _vibration_results(prefix: str, case: dict, label: str, section: str) -> list[Result]:
    r2 = case["rms2d_predictive_mas"]
    paper_axis = {"tiptilt_low_noise": "0.02", "tiptilt_high_noise": "0.16",
                  "tiptilt_fusion": "0.085 (0.12/√2)"}[prefix]
    paper_2d = {"tiptilt_low_noise": "0.028 (0.02·√2)", "tiptilt_high_noise": "0.23",
                "tiptilt_fusion": "0.12"}[prefix]
    return [
        Result(f"{prefix}_residual_per_axis_mas", f"predictive residual per axis, {label}",
               r2 / np.sqrt(2), paper_axis, "mas", section),
        Result(f"{prefix}_residual_2d_mas", f"predictive residual 2D RMS, {label}",
               r2, paper_2d, "mas", section),
        Result(f"{prefix}_last_measurement_mas", f"last-measurement residual 2D RMS, {label}",
               case["rms2d_last_measurement_mas"], "marginally below uncorrected", "mas",
               section),
        Result(f"{prefix}_uncorrected_mas", f"uncorrected 2D RMS, {label}",
               case["rms2d_uncorrected_mas"], "—", "mas", section),
        Result(f"{prefix}_gain", f"last-measurement / predictive residual, {label}",
               case["rms2d_last_measurement_mas"] / r2, "—", "×", section),
    ]


def sensor_fusion(out_dir=None, quick: bool = False,
                  baseline: dict | None = None) -> tuple[list[Result], dict]:
    """§4.4, figure 3: the high-noise case with the accelerometer as extra filter input.

    ``baseline`` is the high-noise case without accelerometer (from :func:`lag_and_noise`,
    same settings); it is computed when not given.
    """
    noise = magnitude_noise_mas(HIGH_NOISE_MAGNITUDE)
    if baseline is None:
        baseline = vibration_case(noise, quick=quick)
    case = vibration_case(noise, quick=quick, accelerometer=True)
    if out_dir is not None:
        from .tiptilt_plots import plot_vibrations
        plot_vibrations(case, Path(out_dir) / "tiptilt_fusion.png",
                        f"Fig. 3: m_H = {HIGH_NOISE_MAGNITUDE} with accelerometer input")
    label = "high noise + accelerometer, Fig. 3"
    results = _vibration_results("tiptilt_fusion", case, label, "§4.4")
    results += [
        Result("tiptilt_fusion_residual_mas", "high-noise + accelerometer predictive "
               "residual, 2D RMS (the paper's 0.23 → 0.12 mas)",
               case["rms2d_predictive_mas"], "0.12", "mas", "§4.4"),
        Result("tiptilt_fusion_improvement", "high-noise residual without / with the "
               "accelerometer (2D RMS)",
               baseline["rms2d_predictive_mas"] / case["rms2d_predictive_mas"],
               "1.9 (0.23/0.12)", "×", "§4.4"),
    ]
    return results, {"fusion": case, "baseline": baseline}


#: Accelerometer readings per WFS frame in the multirate case (§4.4 at 4 kHz).
MULTIRATE_RATIO = 4


def multirate_fusion(out_dir=None, quick: bool = False,
                     same_rate: dict | None = None) -> tuple[list[Result], dict]:
    """§4.4 with the accelerometer at 4× the WFS rate, its readings binned onto the WFS clock
    (:func:`aopredict.multirate.on_wfs_clock`, rule ``"mean"``), against the same
    accelerometer read at the WFS rate (``same_rate``, from :func:`sensor_fusion`; computed
    when not given). The noise per reading is the same at both rates."""
    noise = magnitude_noise_mas(HIGH_NOISE_MAGNITUDE)
    if same_rate is None:
        same_rate = vibration_case(noise, quick=quick, accelerometer=True)
    case = vibration_case(noise, quick=quick, accelerometer=True,
                          accelerometer_ratio=MULTIRATE_RATIO, join_rule="mean")
    if out_dir is not None:
        from .tiptilt_plots import plot_vibrations
        plot_vibrations(case, Path(out_dir) / "tiptilt_multirate.png",
                        f"m_H = {HIGH_NOISE_MAGNITUDE}, accelerometer at "
                        f"{MULTIRATE_RATIO}× the WFS rate (binned)")
    return [
        Result("tiptilt_multirate_residual_mas", f"high-noise predictive residual with the "
               f"accelerometer at {MULTIRATE_RATIO} kHz, binned, 2D RMS",
               case["rms2d_predictive_mas"], "—", "mas", "§4.4"),
        Result("multirate_fusion_gain", f"residual with the accelerometer at 1 kHz / at "
               f"{MULTIRATE_RATIO} kHz (same noise per reading)",
               same_rate["rms2d_predictive_mas"] / case["rms2d_predictive_mas"],
               "— (§4.4: rates need not match)", "×", "§4.4"),
    ], {"multirate": case}


def pattern_windows(onsets_s: np.ndarray, kinds: np.ndarray, first_frame: int, n_frames: int,
                    after_s: float = IDENTIFIED_AFTER_S) -> np.ndarray:
    """Boolean mask over ``n_frames`` frames from ``first_frame``: True from ``after_s``
    after each pattern's onset to its end (the frames scored "after identification")."""
    mask = np.zeros(n_frames, dtype=bool)
    for onset, kind in zip(onsets_s, kinds):
        lo = int(np.ceil((onset + after_s) * RATE_HZ)) - first_frame
        hi = int(np.floor((onset + Transients.DURATIONS_S[kind - 1]) * RATE_HZ)) - first_frame
        lo, hi = max(lo, 0), min(hi + 1, n_frames)
        if hi > lo:
            mask[lo:hi] = True
    return mask


def transients(out_dir=None, quick: bool = False, seed: int = 3,
               **override) -> tuple[list[Result], dict]:
    """§4.5, figure 4: recurring transient patterns, 200-step filter, 0.2 mas noise.

    ``transient_residual_ratio`` is the 2D RMS of the predictive residual over the frames
    from :data:`IDENTIFIED_AFTER_S` after each pattern onset to the pattern's end, over the
    same for the last-measurement residual, in the evaluation part. ``override`` replaces
    ``train_s``, ``eval_s`` or ``transient_order``.
    """
    s = _settings(quick, override)
    n_train, n_eval = int(s["train_s"] * RATE_HZ), int(s["eval_s"] * RATE_HZ)
    n = n_train + n_eval + LAG_FRAMES
    tr = Transients(seed=seed)
    truth = tr.positions(n, RATE_HZ)
    w = TipTiltSensor(TRANSIENT_NOISE_MAS, LAG_FRAMES, seed=seed + 1).measure(truth)
    pred, filt, timing = predict_sequence(w[: n - LAG_FRAMES], n_train, s["transient_order"])
    ev = slice(n_train, n_train + n_eval)
    x = truth[ev]
    onsets, kinds = tr.occurrences(n / RATE_HZ)
    mask = pattern_windows(onsets, kinds, n_train, n_eval)
    during = pattern_windows(onsets, kinds, n_train, n_eval, after_s=0.0)
    res_p, res_l = x - pred, x - w[ev]
    data = {
        "time_s": np.arange(n_train, n_train + n_eval) / RATE_HZ,
        "truth_mas": x, "measured_mas": w[ev], "predicted_mas": pred,
        "onsets_s": onsets, "kinds": kinds, "identified_mask": mask, "pattern_mask": during,
        "order": s["transient_order"], "regularization": filt.regularization,
        "timing_s": timing,
    }
    ratio = _rms2d(res_p[mask]) / _rms2d(res_l[mask])
    in_eval = (onsets * RATE_HZ >= n_train) & (onsets * RATE_HZ < n_train + n_eval)
    results = [
        Result("transient_residual_ratio", "predictive / last-measurement 2D RMS residual, "
               f"{IDENTIFIED_AFTER_S * 1e3:.0f} ms after each pattern onset to its end",
               ratio, "tracks after ≈ 11 ms (no figure)", "", "§4.5"),
        Result("transient_residual_mas", "predictive 2D RMS residual after identification",
               _rms2d(res_p[mask]), "—", "mas", "§4.5"),
        Result("transient_last_measurement_mas", "last-measurement 2D RMS residual after "
               "identification", _rms2d(res_l[mask]), "—", "mas", "§4.5"),
        Result("transient_whole_pattern_ratio", "predictive / last-measurement 2D RMS "
               "residual over whole patterns (onset included)",
               _rms2d(res_p[during]) / _rms2d(res_l[during]), "—", "", "§4.5"),
        Result("transient_sequence_ratio", "predictive / last-measurement 2D RMS residual "
               "over the whole evaluation", _rms2d(res_p) / _rms2d(res_l), "—", "", "§4.5"),
        Result("transient_patterns_evaluated", "pattern onsets in the evaluation",
               float(in_eval.sum()), "—", "", "§4.5"),
    ]
    if out_dir is not None:
        from .tiptilt_plots import plot_transients
        plot_transients(data, Path(out_dir) / "tiptilt_transients.png")
    return results, data


def run(out_dir=None, quick: bool = False, progress: bool = True) -> tuple[list[Result], dict]:
    """Every §4 case: figures 1–4 into ``out_dir`` (if given), results and arrays.

    Returns the results and ``{"low", "high", "fusion", "multirate", "transients"}`` case dicts with
    ``timing_s`` (wall time of each case in s).
    """
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
    results, data, timing = [], {}, {}
    steps = tqdm(total=4, desc="§4 tip-tilt", disable=not progress)
    t0 = time.perf_counter()
    r, d = lag_and_noise(out_dir, quick)
    results += r
    data.update(d)
    timing["lag_and_noise"] = time.perf_counter() - t0
    steps.update()
    t0 = time.perf_counter()
    r, d = sensor_fusion(out_dir, quick, baseline=data["high"])
    results += r
    data["fusion"] = d["fusion"]
    timing["sensor_fusion"] = time.perf_counter() - t0
    steps.update()
    t0 = time.perf_counter()
    r, d = multirate_fusion(out_dir, quick, same_rate=data["fusion"])
    results += r
    data.update(d)
    timing["multirate_fusion"] = time.perf_counter() - t0
    steps.update()
    t0 = time.perf_counter()
    r, data["transients"] = transients(out_dir, quick)
    results += r
    timing["transients"] = time.perf_counter() - t0
    steps.update()
    steps.close()
    data["timing_s"] = timing
    return results, data
