"""§4 tip-tilt: sensors, disturbances and small versions of the paper's cases."""
import numpy as np
import pytest

from aopredict.paper import tiptilt as paper
from aopredict.sim import (Accelerometer, LineVibrations, TipTiltSensor, Transients,
                           magnitude_noise_mas, photon_noise_mas, photons_per_frame)

SMALL = {"train_s": 12.0, "eval_s": 6.0, "order": 100}


def test_photon_noise_from_magnitude():
    assert photons_per_frame(9.05) == pytest.approx(6991, rel=2e-3)
    assert photon_noise_mas(1.63e-6, 8.0, 6991) == pytest.approx(0.16, abs=0.001)
    assert magnitude_noise_mas(9.05) == pytest.approx(0.16, abs=0.001)
    assert magnitude_noise_mas(14.05) == pytest.approx(1.6, abs=0.01)


def test_line_vibrations_amplitudes():
    vib = LineVibrations(seed=1)
    amp = np.sort(vib.amplitudes_mas)[::-1]
    assert len(amp) == 20 and amp[0] == pytest.approx(1.0) and amp[-1] == pytest.approx(1e-4)
    assert np.all((vib.frequencies_hz >= 15) & (vib.frequencies_hz <= 92))
    x = vib.positions(20000)
    assert np.sqrt(np.mean(np.sum(x**2, axis=1))) == pytest.approx(vib.rms_mas, rel=0.02)


def test_tiptilt_sensor_delay_and_noise():
    x = LineVibrations(seed=2).positions(5000)
    w = TipTiltSensor(0.0, delay_frames=3).measure(x)
    np.testing.assert_allclose(w[3:], x[:-3])
    err = TipTiltSensor(0.5, delay_frames=3, seed=1).measure(x)[3:] - x[:-3]
    assert np.std(err) == pytest.approx(0.5, rel=0.03)


def test_accelerometer_delay_and_scale():
    """A known sinusoid reads as −ω² A sin, delayed by 4 frames at 1 kHz."""
    f_hz, a_mas = 40.0, 1.5
    vib = LineVibrations(n=1, f_min_hz=f_hz, f_max_hz=f_hz, max_amplitude_mas=a_mas, seed=0)
    vib.phases_rad[:] = 0.0
    vib.angles_rad[:] = 0.0                       # along X
    t = np.arange(2000) / 1000.0
    expected = -(2 * np.pi * f_hz) ** 2 * a_mas * np.sin(2 * np.pi * f_hz * (t - 0.004))
    acc = Accelerometer(noise_mas_s2=0.0)
    assert acc.delay_frames == 4
    got = acc.measure(vib.accelerations(2000))
    np.testing.assert_allclose(got[4:, 0], expected[4:], atol=1e-6 * np.abs(expected).max())
    np.testing.assert_allclose(got[:, 1], 0.0, atol=1e-9)
    # from sampled positions (second difference): the same within 1% at 40 Hz
    got = acc.measure_positions(vib.positions(2000))
    np.testing.assert_allclose(got[6:-2, 0], expected[6:-2], atol=0.01 * np.abs(expected).max())
    noisy = Accelerometer(noise_mas_s2=3e4, seed=2).measure(vib.accelerations(2000))
    assert np.std(noisy[4:, 0] - expected[4:]) == pytest.approx(3e4, rel=0.05)
    with pytest.raises(ValueError):
        Accelerometer(delay_s=0.0045)


def test_transient_timing_statistics():
    tr = Transients(mean_gap_s=0.02, seed=5)
    onsets, kinds = tr.occurrences(600.0)
    durations = np.array(tr.DURATIONS_S)[kinds - 1]
    gaps = onsets[1:] - (onsets[:-1] + durations[:-1])
    assert np.all(gaps > 0)                                   # never overlapping
    assert np.mean(gaps) == pytest.approx(0.02, rel=0.05)    # exponential gaps
    assert np.std(gaps) == pytest.approx(0.02, rel=0.08)
    assert np.mean(kinds == 1) == pytest.approx(0.5, abs=0.03)
    rate = len(onsets) / 600.0
    assert rate == pytest.approx(1 / (0.02 + np.mean(tr.DURATIONS_S)), rel=0.05)
    # the same schedule whatever the duration asked
    o2, k2 = tr.occurrences(60.0)
    np.testing.assert_array_equal(o2, onsets[: len(o2)])
    np.testing.assert_array_equal(k2, kinds[: len(k2)])


def test_transient_pattern_shapes():
    tr = Transients(amplitude_mas=2.0)
    tau = np.arange(0, 0.1, 1e-4)
    p1 = tr.pattern(1, tau)
    assert np.argmax(p1[:, 0]) < np.argmin(p1[:, 0]) < np.argmin(p1[:, 1])
    assert p1[:, 0].max() > 0.5 and p1[:, 0].min() == pytest.approx(-2.0, abs=0.01)
    assert p1[:, 1].min() == pytest.approx(-2.0, abs=0.01)
    assert np.all(p1[tau >= 0.04] == 0.0)
    p2 = tr.pattern(2, tau)
    r = np.hypot(p2[:, 0], p2[:, 1])
    assert r.max() == pytest.approx(2.0, abs=0.01) and abs(tau[np.argmax(r)] - 0.05) < 1e-3
    turns = np.unwrap(np.arctan2(p2[1:, 1], p2[1:, 0]))
    assert (turns[-1] - turns[0]) / (2 * np.pi) == pytest.approx(2.5, abs=0.01)
    x = tr.positions(20000)
    assert 1.5 < np.abs(x).max() < 2.5


def test_low_noise_prediction_beats_last_measurement():
    case = paper.vibration_case(0.16, **SMALL)
    assert np.isfinite(case["predicted_mas"]).all()
    assert case["rms2d_lag_free_mas"] == pytest.approx(0.16 * np.sqrt(2), rel=0.05)
    assert case["rms2d_predictive_mas"] < case["rms2d_last_measurement_mas"] / 5
    assert case["rms2d_predictive_mas"] < 0.5 * case["rms2d_lag_free_mas"]  # noise averaged


def test_high_noise_and_fusion():
    base = paper.vibration_case(1.6, **SMALL)
    fused = paper.vibration_case(1.6, accelerometer=True, **SMALL)
    assert base["rms2d_predictive_mas"] < 0.5 * base["rms2d_lag_free_mas"]
    assert base["rms2d_predictive_mas"] > 1.5 * fused["rms2d_predictive_mas"]


def test_transients_tracked_after_identification():
    results, data = paper.transients(train_s=15.0, eval_s=5.0)
    r = {x.key: x.value for x in results}
    assert r["transient_patterns_evaluated"] > 30
    assert r["transient_residual_ratio"] <= 0.5
    assert data["identified_mask"].mean() > 0.3


def test_uninformative_accelerometer_is_ignored():
    """§1.2: a sensor without information is ignored (its penalty weight is tuned too)."""
    base = paper.vibration_case(1.6, **SMALL)
    useless = Accelerometer(noise_mas_s2=1e6, seed=3)
    fused = paper.vibration_case(1.6, accelerometer=useless, **SMALL)
    assert fused["rms2d_predictive_mas"] <= 1.05 * base["rms2d_predictive_mas"]
