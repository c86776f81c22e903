"""Other sensors at their own rates (§4.4): the rules that join them to the WFS clock, exact
recovery through them, the C++ Predictor on joined inputs, and the 4 kHz accelerometer."""
import numpy as np
import pytest

from aopredict import fit
from aopredict.multirate import on_wfs_clock, reading_age
from aopredict.realtime import Predictor


def test_mean_bins_the_readings_each_frame_has():
    ramp = np.arange(40.0).reshape(-1, 1)  # reading j is j
    x = on_wfs_clock(ramp, 4, "mean")
    assert x.shape == (10, 1)
    assert x[0, 0] == 0.0  # before the first reading: reading 0 repeated
    np.testing.assert_array_equal(x[1:, 0], 4 * np.arange(1, 10) - 1.5)  # mean of 4k−3 … 4k


def test_samples_keeps_each_reading_oldest_first():
    two = np.stack([np.arange(13.0), -np.arange(13.0)], axis=1)
    x = on_wfs_clock(two, 4, "samples")
    assert x.shape == (4, 8)
    np.testing.assert_array_equal(x[2], [5, -5, 6, -6, 7, -7, 8, -8])
    np.testing.assert_array_equal(x[3], [9, -9, 10, -10, 11, -11, 12, -12])


def test_latest_holds_a_slower_reading_and_reports_its_age():
    slow = np.arange(5.0).reshape(-1, 1)
    x = on_wfs_clock(slow, 1 / 3, "latest")
    np.testing.assert_array_equal(x[:, 0], np.repeat(np.arange(5.0), 3))
    np.testing.assert_array_equal(reading_age(7, 1 / 3), [0, 1, 2, 0, 1, 2, 0])
    np.testing.assert_array_equal(reading_age(4, 4), 0)
    np.testing.assert_array_equal(on_wfs_clock(slow, 1, "latest"), slow)


@pytest.mark.parametrize("ratio, rule, match", [
    (2.5, "mean", "integer"), (0, "mean", "integer"), (0.4, "latest", "integer"),
    (4, "latest", "slower sensor"), (0.25, "mean", "faster sensor"), (4, "median", "rule"),
])
def test_bad_ratios_and_rules_are_refused(ratio, rule, match):
    with pytest.raises(ValueError, match=match):
        on_wfs_clock(np.zeros((8, 1)), ratio, rule)


def test_bad_readings_are_refused():
    bad = np.zeros((8, 2))
    bad[5, 1] = np.inf
    with pytest.raises(ValueError, match="readings frame 5"):
        on_wfs_clock(bad, 4, "mean")


def fast_sensor_process(n_frames=3000, ratio=4, seed=0):
    """A fast sensor a (white), and telemetry w(k + 1) = Σ_i c_i a(ratio·k − i): what happens
    within a frame drives the telemetry, with unequal weights."""
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n_frames * ratio, 1))
    c = np.array([0.5, -1.0, 2.0, 0.25])  # weights of readings 4k, 4k−1, 4k−2, 4k−3
    w = np.zeros((n_frames, 1))
    for k in range(1, n_frames):
        w[k, 0] = sum(c[i] * a[max(ratio * (k - 1) - i, 0), 0] for i in range(ratio))
    return w, a, c


def test_the_samples_rule_recovers_a_process_driven_within_frames():
    w, a, c = fast_sensor_process()
    samples = on_wfs_clock(a, 4, "samples")
    w, samples = w[1:], samples[1:]  # from the first frame with a whole window of readings
    f = fit(w, order=1, lag=1, inputs=samples, regularization=0.0)
    np.testing.assert_allclose(f.blocks()[0, 0, 1:], c[::-1], atol=1e-10)  # oldest first
    assert f.blocks()[0, 0, 0] == pytest.approx(0.0, abs=1e-10)
    # Binned, the unequal weights are lost: the fit explains only part of the variance.
    mean = on_wfs_clock(a, 4, "mean")[1:]
    binned = fit(w, order=1, lag=1, inputs=mean, regularization=0.0)
    resid = w[1:, 0] - binned.predict(w, mean)[:-1, 0]
    assert np.std(resid) > 0.5 * np.std(w)


def test_cpp_predictor_matches_python_on_joined_inputs():
    w, a, _ = fast_sensor_process(n_frames=600)
    samples = on_wfs_clock(a, 4, "samples")
    f = fit(w, order=3, lag=1, inputs=samples, regularization=1e-6)
    out = Predictor(f).run(w.astype(np.float32), samples.astype(np.float32))
    ref = f.predict(w, samples)
    np.testing.assert_allclose(out[2:], ref[2:], rtol=0, atol=1e-4 * np.abs(ref[2:]).max())


def test_an_accelerometer_read_four_times_per_frame_beats_one_read_once():
    """§4.4 in small: the same accelerometer (same noise per reading) at 4 kHz, binned onto
    the 1 kHz WFS clock, gives a smaller residual than at 1 kHz."""
    from aopredict.paper import tiptilt as paper

    small = {"train_s": 12.0, "eval_s": 6.0, "order": 100}
    same = paper.vibration_case(1.6, accelerometer=True, **small)
    fast = paper.vibration_case(1.6, accelerometer=True, accelerometer_ratio=4, **small)
    assert fast["acceleration_mas_s2"].shape[1] == 2
    assert fast["rms2d_predictive_mas"] < 0.95 * same["rms2d_predictive_mas"]
    with pytest.raises(ValueError, match="accelerometer_ratio"):
        paper.vibration_case(1.6, accelerometer=True, accelerometer_ratio=2.5, **small)
