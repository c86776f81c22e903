"""Changing turbulence (issue 9, point 6): statistics, exact translation along a turning
wind, boiling's correlation, a layer that appears, bad input refused."""
import math

import numpy as np
import pytest

from aopredict.sim.atmosphere import PAPER_PROFILE, FrozenFlowAtmosphere, Layer, rms_nm
from aopredict.sim.evolving import Boiling, EvolvingAtmosphere, LayerOnset, WindChange
from aopredict.sim.pupil import Pupil

PUPIL = Pupil(n_across=8)
SMALL = dict(radial_cells=24, angular_cells=12)


def shifted(pupil, dx_m, dy_m):
    """Pairs (e, e') of elements with centre(e') = centre(e) − (dx, dy)."""
    key = {tuple(np.floor(c / pupil.pitch_m).astype(int)): i
           for i, c in enumerate(pupil.centres_m)}
    step = (round(dx_m / pupil.pitch_m), round(dy_m / pupil.pitch_m))
    pairs = [(i, key[(k[0] - step[0], k[1] - step[1])]) for k, i in key.items()
             if (k[0] - step[0], k[1] - step[1]) in key]
    return np.array(pairs).T


def test_variance_matches_the_von_karman_quadrature_of_the_frozen_flow_layers():
    """The expected RMS is the frozen-flow atmosphere's (the same spectrum, another
    quadrature), and an ensemble of realisations reaches it."""
    ours = EvolvingAtmosphere(PUPIL, seed=0)
    for piston in (False, True):
        np.testing.assert_allclose(ours.expected_rms_nm(piston),
                                   FrozenFlowAtmosphere(PUPIL).expected_rms_nm(piston), rtol=0.04)
    one = PAPER_PROFILE[:1]
    var = [rms_nm(EvolvingAtmosphere(PUPIL, one, seed=s, **SMALL).phases_nm(20), True) ** 2
           for s in range(150)]
    expected = EvolvingAtmosphere(PUPIL, one, seed=0, **SMALL).expected_rms_nm(True)
    assert math.sqrt(np.mean(var)) == pytest.approx(expected, rel=0.06)


def test_constant_wind_is_exact_translation():
    layer = Layer(1.0, PUPIL.pitch_m * 1000.0 / 4, 0.0, 20.0)  # one pitch in 4 frames, +x
    x = EvolvingAtmosphere(PUPIL, [layer], seed=3, **SMALL).phases_nm(200)
    e, e_up = shifted(PUPIL, PUPIL.pitch_m, 0.0)
    np.testing.assert_allclose(x[4:, e], x[:-4, e_up], atol=2e-4 * x.std())
    assert np.abs(x[1:, e] - x[:-1, e_up]).max() > 0.1 * x.std()  # not any shift


def test_turned_and_faster_wind_is_exact_translation_along_the_new_direction():
    layer = Layer(1.0, PUPIL.pitch_m * 1000.0 / 4, 0.0, 20.0)
    change = WindChange(start_s=0.02, duration_s=0.05, rotation_rad=math.pi / 2, speed_factor=2)
    atm = EvolvingAtmosphere(PUPIL, [layer], seed=3, wind_change=change, **SMALL)
    x = atm.phases_nm(300)
    factor, rotation = atm.wind([0.0, 0.045, 0.1])
    np.testing.assert_allclose(factor, [1.0, 1.5, 2.0])
    np.testing.assert_allclose(rotation, [0.0, math.pi / 4, math.pi / 2])
    e, e_up = shifted(PUPIL, 0.0, PUPIL.pitch_m)  # now toward +y, one pitch in 2 frames
    late = slice(100, None)
    np.testing.assert_allclose(x[late][2:, e], x[late][:-2, e_up], atol=2e-4 * x.std())
    e, e_left = shifted(PUPIL, PUPIL.pitch_m, 0.0)
    np.testing.assert_allclose(x[4:20, e], x[:16, e_left], atol=2e-4 * x.std())  # before


@pytest.mark.parametrize("fraction", [1.0, 0.5])
def test_boiling_decorrelates_as_its_time_constant(fraction):
    """Without wind, the correlation at a fixed point after Δt is 1 − β + β e^(−Δt/τ): the
    temporal structure function is 2σ²β(1 − e^(−Δt/τ)) (the frozen part cancels)."""
    still = [Layer(1.0, 0.0, 0.0, 20.0)]
    tau_frames, lags = 20, (5, 20, 60)
    measured = []
    for seed in range(4):
        atm = EvolvingAtmosphere(PUPIL, still, seed=seed, boiling=Boiling(fraction, 0.02), **SMALL)
        x = atm.phases_nm(4000)
        var = atm.expected_rms_nm() ** 2
        measured.append([np.mean((x[d:] - x[:-d]) ** 2) / (2 * var) for d in lags])
    expected = [fraction * (1 - math.exp(-d / tau_frames)) for d in lags]
    np.testing.assert_allclose(np.mean(measured, 0), expected, rtol=0.1)


def test_a_layer_appears_without_changing_the_others():
    onset = LayerOnset(Layer(0.5, 15.0, 1.0, 30.0), start_s=0.05, ramp_s=0.02)
    base = EvolvingAtmosphere(PUPIL, seed=5, **SMALL)
    grown = EvolvingAtmosphere(PUPIL, seed=5, onsets=[onset], **SMALL)
    a, b = base.phases_nm(120), grown.phases_nm(120)
    np.testing.assert_array_equal(a[:50], b[:50])
    assert np.abs(b[51] - a[51]).max() > 0  # the ramp has begun
    layer_var = grown.expected_rms_nm(onsets=True) ** 2 - base.expected_rms_nm() ** 2
    solo = EvolvingAtmosphere(PUPIL, [onset.layer], seed=5, **SMALL).expected_rms_nm() ** 2
    assert layer_var == pytest.approx(0.5 * solo, rel=0.1)  # Cn² 0.5 of the start profile
    # At full strength the difference is the new layer alone: an ensemble reaches its variance.
    diffs = [rms_nm((EvolvingAtmosphere(PUPIL, seed=s, onsets=[onset], **SMALL).phases_nm(90)
                     - EvolvingAtmosphere(PUPIL, seed=s, **SMALL).phases_nm(90))[75:], True) ** 2
             for s in range(80)]
    piston_free = (grown.expected_rms_nm(True, onsets=True) ** 2
                   - base.expected_rms_nm(True) ** 2)
    assert np.mean(diffs) == pytest.approx(piston_free, rel=0.12)


@pytest.mark.parametrize("make", [
    lambda: WindChange(start_s=-1.0, duration_s=1.0),
    lambda: WindChange(start_s=0.0, duration_s=float("nan")),
    lambda: WindChange(start_s=0.0, duration_s=1.0, speed_factor=-2.0),
    lambda: Boiling(1.5, 1.0),
    lambda: Boiling(0.5, 0.0),
    lambda: LayerOnset(Layer(0.0, 10.0, 0.0, 20.0), start_s=1.0),
    lambda: EvolvingAtmosphere(PUPIL, wind_change=(1.0, 2.0)),
    lambda: EvolvingAtmosphere(PUPIL, r0_m=0.0),
    lambda: EvolvingAtmosphere(PUPIL, **SMALL).phases_nm(0),
])
def test_bad_input_is_refused(make):
    with pytest.raises((ValueError, TypeError)):
        make()
