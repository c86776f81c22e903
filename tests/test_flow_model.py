"""The frozen-flow model identified from telemetry (aopredict.flow_model, issue 12 part 3)."""
import numpy as np
import pytest

from aopredict.filter import Filter
from aopredict.flow_model import identify_flow, physical_filter, shift_matrix
from aopredict.sim.atmosphere import FrozenFlowAtmosphere, Layer
from aopredict.sim.pupil import Pupil

RATE = 1000.0


def layer_phase(n_frames, layers, n_across=16, seed=0):
    pupil = Pupil(n_across=n_across)
    atm = FrozenFlowAtmosphere(pupil, layers, r0_m=0.2, rate_hz=RATE, seed=seed)
    return atm.phases_nm(n_frames).astype(np.float64), pupil.grid_index[:, ::-1].astype(float), \
        pupil


def velocity_of(layer, pupil):
    """A layer's velocity in pitches per frame."""
    speed = layer.speed_mps / (pupil.pitch_m * RATE)
    return speed * np.array([np.cos(layer.direction_rad), np.sin(layer.direction_rad)])


@pytest.mark.parametrize("speed_pitch, direction", [(0.3, 0.5), (0.05, 2.4), (0.011, -1.2)])
def test_identifies_the_velocity_of_one_layer(speed_pitch, direction):
    """One frozen layer at 0.011–0.3 pitch per frame in three directions: the velocity is
    recovered to 3% of the speed (the time lag adapts: about 1.5 pitches of travel)."""
    pupil = Pupil(n_across=16)
    layer = Layer(1.0, speed_pitch * pupil.pitch_m * RATE, direction, 20.0)
    w, xy, _ = layer_phase(4000, [layer])
    found = identify_flow(w, xy)
    truth = velocity_of(layer, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.03 * np.hypot(*truth), (found, truth)
    assert found.peak > 0.8
    assert 1.5 <= np.hypot(*truth) * found.lag_frames <= 4.0


def test_dominant_layer_of_two():
    """Two layers, 80% and 20% of the power, in different directions: the dominant one's
    velocity, to 10% of its speed."""
    pupil = Pupil(n_across=16)
    strong = Layer(0.8, 0.1 * pupil.pitch_m * RATE, 0.3, 20.0)
    weak = Layer(0.2, 0.25 * pupil.pitch_m * RATE, 2.5, 20.0)
    w, xy, _ = layer_phase(4000, [strong, weak])
    found = identify_flow(w, xy)
    truth = velocity_of(strong, pupil)
    assert np.hypot(*(found.velocity - truth)) < 0.1 * np.hypot(*truth), (found, truth)


def test_physical_predictor_beats_the_integrator_on_frozen_flow():
    """The identified shift, applied to the newest frame, predicts 2 frames ahead better than
    the integrator on a frozen layer moving 0.2 pitch per frame, with no training: 0.55× its
    residual (what is left is the bilinear interpolation of element averages, and the edge)."""
    pupil = Pupil(n_across=16)
    layer = Layer(1.0, 0.2 * pupil.pitch_m * RATE, 1.0, 20.0)
    w, xy, _ = layer_phase(3000, [layer])
    found = identify_flow(w[:2000], xy)
    model = physical_filter(xy, found.velocity, order=4, lag=2.0)
    integrator = Filter.identity(len(xy), 4, 2.0)
    test = w[2000:]

    def rms(filt):
        pred = filt.predict(test)[3:-2]
        return np.sqrt(np.mean((pred - test[5:]) ** 2))

    assert rms(model) < 0.6 * rms(integrator)


def test_shift_matrix_is_exact_for_whole_pitches_and_renormalised_at_the_edge():
    xy = Pupil(n_across=12).grid_index[:, ::-1].astype(float)
    s0 = shift_matrix(xy, [0.0, 0.0])
    np.testing.assert_array_equal(s0, np.eye(len(xy)))
    s = shift_matrix(xy, [1.0, 0.0])
    np.testing.assert_allclose(s.sum(axis=1), 1.0)
    where = {tuple(p): i for i, p in enumerate(xy)}
    for k, p in enumerate(xy):
        j = where.get((p[0] - 1.0, p[1]))
        if j is not None:  # inside: w(x − d) exactly
            assert s[k, j] == 1.0
    half = shift_matrix(xy, [0.5, 0.25])
    assert np.all(half >= 0) and np.allclose(half.sum(axis=1), 1.0)


def test_refusals():
    xy = Pupil(n_across=8).grid_index[:, ::-1].astype(float)
    w = np.random.default_rng(0).standard_normal((100, len(xy)))
    with pytest.raises(ValueError, match="grid"):
        identify_flow(w, xy * 1.5)
    bad = w.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match="finite"):
        identify_flow(bad, xy)
    with pytest.raises(ValueError, match="shape"):
        identify_flow(w[:, :-1], xy)
    with pytest.raises(ValueError, match="finite"):
        shift_matrix(xy, [np.inf, 0.0])
