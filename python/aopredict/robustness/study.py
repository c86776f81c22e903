"""The sweeps of ``aopredict robustness``: delay error, optical-gain error, noise, training length."""
from __future__ import annotations

import numpy as np

from ..stability import TOLERANCE, closed_loop_radius, integrator_radius
from .case import RobustnessCase, closed_loop_rms_nm, deployed_filter, phases_nm


def _noise(case: RobustnessCase, shape, noise_nm=None) -> np.ndarray:
    rng = np.random.default_rng(case.seed + 100)
    sigma = case.noise_nm if noise_nm is None else noise_nm
    return (sigma * rng.standard_normal(shape)).astype(np.float32)


def _stable_range(errors, stable) -> list[float]:
    """The contiguous range of errors around 0 over which ``stable`` holds ([0, 0] if not
    even at 0)."""
    errors, stable = np.asarray(errors), np.asarray(stable, dtype=bool)
    zero = int(np.argmin(np.abs(errors)))
    if not stable[zero]:
        return [0.0, 0.0]
    lo = hi = zero
    while lo > 0 and stable[lo - 1]:
        lo -= 1
    while hi < len(errors) - 1 and stable[hi + 1]:
        hi += 1
    return [float(errors[lo]), float(errors[hi])]


def model_errors(case: RobustnessCase, delay_errors, gains) -> dict:
    """Closed-loop radius and residual against the DM's true delay and the WFS's optical gain,
    for the deployed filter trained on ``train_s`` of exact POL (``"unchecked"``: the same
    for :func:`aopredict.fit`'s filter without the stability check)."""
    n_train, n_eval = int(case.train_s * case.rate_hz), int(case.eval_s * case.rate_hz)
    phase = phases_nm(case, n_train + n_eval)
    pol = phase[:n_train] + _noise(case, (n_train, phase.shape[1]))
    filt, how = deployed_filter(pol, case)
    evaluation = phase[n_train:]
    out = _sweeps(case, filt, evaluation, delay_errors, gains)
    out["filter"] = how
    raw, raw_how = deployed_filter(pol, case, checked=False)
    out["unchecked"] = _sweeps(case, raw, evaluation, delay_errors, gains)
    out["unchecked"]["filter"] = raw_how
    return out


def _sweeps(case, filt, evaluation, delay_errors, gains) -> dict:
    out = {}
    for name, values, cases in (
            ("delay", delay_errors, [(case.pol_delay + e, 1.0) for e in delay_errors]),
            ("gain", gains, [(case.pol_delay, g) for g in gains])):
        radius = closed_loop_radius(filt, case.pol_delay, cases)
        reference = np.array([integrator_radius(case.pol_delay, d, g) for d, g in cases])
        rms = [closed_loop_rms_nm(evaluation, filt, case, d, g) for d, g in cases]
        out[name] = {
            "values": [float(v) for v in values],
            "radius": radius.tolist(),
            "integrator_radius": reference.tolist(),
            "predictive_rms_nm": [r["predictive"] for r in rms],
            "integrator_rms_nm": [r["integrator"] for r in rms],
            "stable": [bool(r < 1 + TOLERANCE) for r in radius],
        }
    return out


def noise_levels(case: RobustnessCase, noise_nm) -> dict:
    """Integrator/predictive residual ratio (the gain) against the WFS noise."""
    n_train, n_eval = int(case.train_s * case.rate_hz), int(case.eval_s * case.rate_hz)
    phase = phases_nm(case, n_train + n_eval)
    gains, how = [], []
    for sigma in noise_nm:
        pol = phase[:n_train] + _noise(case, (n_train, phase.shape[1]), sigma)
        filt, made = deployed_filter(pol, case)
        rms = closed_loop_rms_nm(phase[n_train:], filt, case, case.pol_delay, noise_nm=sigma)
        gains.append(rms["integrator"] / rms["predictive"])
        how.append(made)
    return {"noise_nm": [float(s) for s in noise_nm], "gain": gains, "filter": how}


def training_lengths(case: RobustnessCase, lengths_s) -> dict:
    """The gain against the training length (the same evaluation sequence for each)."""
    n_eval = int(case.eval_s * case.rate_hz)
    longest = int(max(lengths_s) * case.rate_hz)
    phase = phases_nm(case, longest + n_eval)
    evaluation = phase[longest:]
    noise = _noise(case, (longest, phase.shape[1]))
    gains, how = [], []
    for length in lengths_s:
        n = int(length * case.rate_hz)
        pol = phase[longest - n : longest] + noise[:n]
        filt, made = deployed_filter(pol, case)
        rms = closed_loop_rms_nm(evaluation, filt, case, case.pol_delay)
        gains.append(rms["integrator"] / rms["predictive"])
        how.append(made)
    return {"train_s": [float(s) for s in lengths_s], "gain": gains, "filter": how}
