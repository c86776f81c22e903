"""The C++ real-time path reproduces the Python filter; the demo's gain is real."""
import numpy as np

import aopredict as ao
from aopredict.sim import LineVibrations


def _vibrations(noise_accel):
    rng = np.random.default_rng(0)
    truth = LineVibrations(seed=3).positions(6000)
    meas = truth + 0.05 * rng.standard_normal(truth.shape)
    accel = np.gradient(np.gradient(truth[:, :1], axis=0), axis=0) * 1e3
    accel += noise_accel * accel.std() * rng.standard_normal(accel.shape)
    return meas, accel


def _both_paths(meas, accel):
    filt = ao.fit(meas[:4000], inputs=accel[:4000], order=20, lag=2.5)
    ref = filt.predict(meas[4000:], inputs=accel[4000:])
    rt = ao.Predictor(filt)
    out = rt.run(meas[4000:].astype(np.float32), inputs=accel[4000:].astype(np.float32))
    rows = slice(filt.order - 1, None)
    return filt, rt, out, ref, rows


def test_predictor_equals_filter_predict_for_a_trained_filter():
    meas, accel = _vibrations(noise_accel=0.05)
    filt, rt, out, ref, rows = _both_paths(meas, accel)
    rel = np.linalg.norm(out[rows] - ref[rows]) / np.linalg.norm(ref[rows])
    assert rel < 1e-5
    # Frame by frame through push() gives the same numbers as the batch path.
    rt.reset()
    pushed = np.array([rt.push(m, a) for m, a in zip(meas[4000:4100], accel[4000:4100])])
    np.testing.assert_array_equal(pushed, out[:100])


def test_predictor_error_is_float32_rounding_when_the_filter_cancels():
    """A noiseless accelerometer makes the inputs collinear and the coefficients cancel
    (Σ|F||h| ≫ |F h|); the C++ error then stays within float32 rounding of Σ|F||h|."""
    meas, accel = _vibrations(noise_accel=0.0)
    filt, _, out, ref, rows = _both_paths(meas, accel)
    magnitude = ao.Filter(np.abs(filt.matrix), filt.order, filt.lag).predict(
        np.abs(meas[4000:]), inputs=np.abs(accel[4000:]))
    eps32 = np.finfo(np.float32).eps
    assert np.all(np.abs(out[rows] - ref[rows]) <= 4 * eps32 * magnitude[rows])


def test_identity_filter_is_the_integrator_in_real_time():
    x = np.random.default_rng(1).standard_normal((50, 4)).astype(np.float32)
    rt = ao.Predictor(ao.Filter.identity(4, 5, 2))
    np.testing.assert_array_equal(rt.run(x), x)


def test_example_prediction_beats_last_measurement():
    """examples/tiptilt_prediction.py, the one-process example, still works."""
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).parents[1] / "examples" / "tiptilt_prediction.py"
    spec = importlib.util.spec_from_file_location("tiptilt_prediction", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    r = example.run(seconds=8.0, order=40)
    assert r["predictive_mas"] < 0.5 * r["last_measurement_mas"]
    assert r["last_measurement_mas"] < r["uncorrected_mas"]
