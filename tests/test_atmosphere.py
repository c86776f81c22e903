"""Tests of the frozen-flow atmosphere (aopredict.sim.atmosphere, frozen_flow, vonkarman)."""

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j0

from aopredict.sim.atmosphere import (PAPER_PROFILE, FrozenFlowAtmosphere, Layer, rms_nm,
                                      scale_to_rms_nm)
from aopredict.sim.frozen_flow import FrozenFlowLayer, _direct_series, _fft_series
from aopredict.sim.pupil import Pupil
from aopredict.sim.vonkarman import (von_karman_psd, von_karman_structure_function,
                                     von_karman_variance)

P = 1 / 3  # element pitch (m) of the default pupil
K = np.arange(1, 13)  # separations in pitches: 0.33–4 m


def cross_points(n=12):
    """Points along x and along y through the origin, spaced P; their D(r) estimator."""
    k = np.arange(-n, n + 1)
    pts = np.concatenate([np.c_[k * P, 0 * k], np.c_[0 * k[k != 0], k[k != 0] * P]])

    def sf(s):
        x = s[:, :2 * n + 1]
        y = np.concatenate([s[:, 2 * n + 1:3 * n + 1], x[:, n:n + 1], s[:, 3 * n + 1:]], 1)
        return np.array([[np.mean((a[:, m:] - a[:, :-m]) ** 2) for m in K] for a in (x, y)])
    return pts, sf


def grid_structure_function(maps):
    """D at separations K·P along x and y from (frames, rows, cols) maps with NaN outside."""
    out = []
    for axis in (2, 1):
        d = []
        for m in K:
            a = np.take(maps, np.arange(m, maps.shape[axis]), axis)
            b = np.take(maps, np.arange(0, maps.shape[axis] - m), axis)
            d.append(np.nanmean((a - b) ** 2))
        out.append(d)
    return np.array(out)


def shifted(later, earlier, shift):
    """Overlapping parts of two map stacks with ``later[i, j]`` facing ``earlier[i+di, j+dj]``."""
    (di, dj), (h, w) = shift, later.shape[1:]
    return (later[:, max(-di, 0):h + min(-di, 0), max(-dj, 0):w + min(-dj, 0)],
            earlier[:, max(di, 0):h + min(di, 0), max(dj, 0):w + min(dj, 0)])


def neighbour_pairs(pupil):
    """Element index pairs (i, j) one pitch apart: along x, then along y."""
    where = {tuple(rc): k for k, rc in enumerate(pupil.grid_index)}
    out = []
    for dr, dc in ((0, 1), (1, 0)):
        pairs = [(k, where[(r + dr, c + dc)]) for (r, c), k in where.items()
                 if (r + dr, c + dc) in where]
        out.append(tuple(np.array(pairs).T))
    return out


def test_paper_profile_is_table_1():
    assert len(PAPER_PROFILE) == 7
    np.testing.assert_allclose([la.cn2_fraction for la in PAPER_PROFILE],
                               [.672, .051, .028, .106, .080, .052, .012])
    np.testing.assert_allclose([la.speed_mps for la in PAPER_PROFILE],
                               [6.5, 6.55, 6.6, 6.7, 22, 9.5, 5.6])
    np.testing.assert_allclose([la.direction_rad for la in PAPER_PROFILE],
                               [1.47, 1.57, 1.67, 1.77, 3.1, 3.2, 3.3])
    np.testing.assert_allclose([la.outer_scale_m for la in PAPER_PROFILE],
                               [2, 20, 20, 20, 30, 40, 40])
    assert sum(la.cn2_fraction for la in PAPER_PROFILE) == pytest.approx(1.0, abs=2e-3)  # 100.1%


def test_von_karman_closed_forms_match_the_spectrum():
    r0, L0 = 0.2, 20.0
    var = quad(lambda f: 2 * np.pi * f * von_karman_psd(f, r0, L0), 0, np.inf, limit=500)[0]
    assert von_karman_variance(r0, L0) == pytest.approx(var, rel=1e-6)
    for r in (0.1, 1.0, 4.0):
        d = quad(lambda f: 4 * np.pi * f * von_karman_psd(f, r0, L0) * (1 - j0(2 * np.pi * f * r)),
                 0, np.inf, limit=2000)[0]
        assert von_karman_structure_function(r, r0, L0) == pytest.approx(d, rel=1e-6)
    # Kolmogorov limit: 6.88 (r/r0)^(5/3).
    assert von_karman_structure_function(1.0, 0.2, np.inf) == pytest.approx(6.8839 * 5 ** (5 / 3),
                                                                            rel=1e-4)


@pytest.mark.parametrize("outer_scale_m, direction_rad", [(2.0, 0.0), (20.0, 0.7)])
def test_point_structure_function_matches_von_karman(outer_scale_m, direction_rad):
    pts, sf = cross_points()
    layer = FrozenFlowLayer(pts, P, 0.2, outer_scale_m, 10.0, direction_rad, rate_hz=20.0,
                            element_average=False)  # 0.5 m per frame: 2 km of screen
    d = np.mean([sf(layer.sequence_rad(4000, np.random.default_rng(s))) for s in (1, 2)], 0)
    ratio = d / von_karman_structure_function(K * P, 0.2, outer_scale_m)
    assert np.all(np.abs(ratio - 1) < 0.10), ratio


def averaged_structure_function(r_m, r0_m, outer_scale_m, pitch_m):
    """Theory for element averages: 2∫ Φ(f) sinc²(p fx) sinc²(p fy) (1 − cos 2π fx r) d²f."""
    f = np.geomspace(1e-4, 40.0, 2500)[:, None]
    th = np.linspace(0, np.pi / 2, 181)[None, :]  # one quadrant, ×4 by symmetry
    fx, fy = f * np.cos(th), f * np.sin(th)
    w = (von_karman_psd(f, r0_m, outer_scale_m) * (np.sinc(pitch_m * fx) * np.sinc(pitch_m * fy))
         ** 2 * f * np.gradient(f[:, 0])[:, None] * (th[0, 1] - th[0, 0]))
    w[:, [0, -1]] /= 2  # trapezoid ends in angle
    return np.array([8 * np.sum(w * (1 - np.cos(2 * np.pi * fx * r))) for r in r_m])


def test_element_averaged_structure_function_matches_theory():
    pupil = Pupil()
    layer = FrozenFlowLayer(pupil.centres_m, P, 0.2, 20.0, 10.0, 0.4, rate_hz=20.0)
    s = layer.sequence_rad(3000, np.random.default_rng(3))
    d = grid_structure_function(pupil.to_map(s))
    theory = averaged_structure_function(K * P, 0.2, 20.0, P)
    ratio = d / theory
    assert np.all(np.abs(ratio - 1) < 0.10), ratio
    # The averaging matters at one pitch: point theory is far off there.
    assert von_karman_structure_function(P, 0.2, 20.0) > 1.3 * theory[0]


def test_variance_scales_as_r0_to_minus_five_thirds():
    pupil = Pupil()
    a = FrozenFlowAtmosphere(pupil, r0_m=0.2, seed=4)
    b = FrozenFlowAtmosphere(pupil, r0_m=0.1, seed=4)
    xa, xb = a.phases_nm(300), b.phases_nm(300)
    assert np.var(xb) / np.var(xa) == pytest.approx(2 ** (5 / 3), rel=1e-10)
    np.testing.assert_allclose(xb, xa * 2 ** (5 / 6), rtol=1e-10, atol=1e-9)
    assert b.expected_rms_nm() / a.expected_rms_nm() == pytest.approx(2 ** (5 / 6), rel=1e-10)
    # Layer r0 split: r0_i = r0 · fraction_i^(−3/5), and the layers add back up to r0.
    assert np.sum(a.layer_r0_m ** (-5 / 3)) == pytest.approx(0.2 ** (-5 / 3))


def test_expected_rms_matches_a_long_run_and_theory():
    # One L0 = 2 m layer over 2 km of screen: its RMS converges within a few %.
    atm = FrozenFlowAtmosphere(Pupil(), [Layer(1.0, 10.0, 0.3, 2.0)], rate_hz=100.0, seed=5)
    x = atm.phases_nm(20000)
    for piston in (False, True):
        assert rms_nm(x, piston) == pytest.approx(atm.expected_rms_nm(piston), rel=0.05)
    # Point theory for the paper profile: the element average removes a little variance.
    atm = FrozenFlowAtmosphere(Pupil())
    point = np.sqrt(sum(von_karman_variance(r0, la.outer_scale_m)
                        for r0, la in zip(atm.layer_r0_m, atm.layers))) * atm.nm_per_rad
    assert 0.9 * point < atm.expected_rms_nm() < point


@pytest.mark.parametrize("direction_rad, shift, n", [
    (0.0, (0, -1), 4), (np.pi / 2, (-1, 0), 4), (np.pi, (0, 1), 20), (0.0, (0, -1), 1)])
def test_frozen_flow_is_an_exact_translation(direction_rad, shift, n):
    """One pitch every n frames: element (i, j) at t + n is element (i − di, j − dj) at t.
    n = 1 moves 0.33 m per frame, which exercises the temporal-aliasing fold."""
    pupil = Pupil()
    rate = 1000.0
    layers = [Layer(1.0, P * rate / n, direction_rad, 20.0)]
    atm = FrozenFlowAtmosphere(pupil, layers, rate_hz=rate, seed=6)
    maps = pupil.to_map(atm.phases_nm(200))
    later, earlier = shifted(maps[n:], maps[:-n], shift)
    ok = ~np.isnan(later) & ~np.isnan(earlier)
    assert ok.sum() > 150 * 300
    assert np.max(np.abs(later[ok] - earlier[ok])) < 1e-10 * np.nanstd(maps)


def test_no_loss_of_high_frequencies_with_sub_pixel_motion():
    """Arbitrary angle and speed: neighbour differences keep their variance over a long run
    and at every sub-pixel phase of the motion (interpolating simulators lose power at
    half-pixel shifts)."""
    pupil = Pupil()
    layer = FrozenFlowLayer(pupil.centres_m, P, 0.2, 2.0, 7.3, 0.83, rate_hz=1000.0)
    n = 90000
    s = layer.sequence_rad(n, np.random.default_rng(7))
    dx, dy = (np.mean((s[:, i] - s[:, j]) ** 2, axis=1) for i, j in neighbour_pairs(pupil))
    # Expected from the simulated spectrum: 2 Σ A² (1 − cos 2π f·Δ), Δ = one pitch.
    fa, wa, fc, wc, _ = layer.frequency_grid(n)
    a2 = layer._amplitudes(fa, wa, fc, wc) ** 2
    c, s = np.cos(0.83), np.sin(0.83)
    for d, (ux, uy) in ((dx, (1, 0)), (dy, (0, 1))):
        phase = 2 * np.pi * P * (fa[None, :] * (ux * c + uy * s) + fc[:, None] * (uy * c - ux * s))
        expected = 2 * np.sum(a2 * (1 - np.cos(phase)))
        first, last = d[: n // 3].mean(), d[-n // 3:].mean()
        assert first == pytest.approx(last, rel=0.05)
        assert first == pytest.approx(expected, rel=0.05)
        assert last == pytest.approx(expected, rel=0.05)
        sub_pixel = (np.arange(n) * 7.3e-3 / P) % 1.0
        bins = [d[(sub_pixel >= b / 4) & (sub_pixel < (b + 1) / 4)].mean() for b in range(4)]
        assert np.ptp(bins) < 0.01 * np.mean(bins), bins


def test_screen_never_wraps_within_a_run():
    pupil = Pupil()
    for la in PAPER_PROFILE:
        layer = FrozenFlowLayer(pupil.centres_m, P, 0.2, la.outer_scale_m, la.speed_mps,
                                la.direction_rad)
        for n in (10, 5000, 120000):
            length_m, _ = layer.screen_length(n)
            assert length_m > layer.extent_along_m + n * layer.step_m
    # A whole screen period later, a wrapped screen would repeat: ours decorrelates.
    layer = FrozenFlowLayer(pupil.centres_m, P, 0.2, 2.0, 10.0, 0.3, rate_hz=100.0)
    s = layer.sequence_rad(3000, np.random.default_rng(8))  # 300 m of screen
    s -= s.mean(1, keepdims=True)
    corr = (s @ s[0]) / np.sqrt(np.sum(s**2, 1) * np.sum(s[0] ** 2))
    assert np.max(corr[200:]) < 0.5


def test_fft_and_direct_time_series_agree():
    rng = np.random.default_rng(9)
    for n_fft, n_freq in ((64, 20), (63, 20), (64, 150), (65, 150)):  # 150: folded bins
        h = rng.standard_normal((3, n_freq)) + 1j * rng.standard_normal((3, n_freq))
        np.testing.assert_allclose(_fft_series(h, n_fft), _direct_series(h, -1 / n_fft, n_fft),
                                   atol=1e-11)


def test_slow_wind_uses_direct_sums_and_still_translates():
    pupil = Pupil()
    layer = FrozenFlowLayer(pupil.centres_m, P, 0.2, 20.0, P * 1000 / 400, 0.0)  # 0.83 m/s
    assert layer.screen_length(800)[1] == 0  # direct sums
    maps = pupil.to_map(layer.sequence_rad(800, np.random.default_rng(10)))
    later, earlier = shifted(maps[400:], maps[:400], (0, -1))
    ok = ~np.isnan(later) & ~np.isnan(earlier)
    assert np.max(np.abs(later[ok] - earlier[ok])) < 1e-10 * np.nanstd(maps)


def test_static_layer_is_constant():
    atm = FrozenFlowAtmosphere(Pupil(), [Layer(1.0, 0.0, 0.0, 20.0)], seed=11)
    x = atm.phases_nm(5)
    assert np.all(x == x[0]) and np.std(x[0]) > 100


def test_layers_add_up_and_seeds_repeat():
    profile = PAPER_PROFILE[:3]
    atm = FrozenFlowAtmosphere(Pupil(), profile, seed=12)
    x = atm.phases_nm(100)
    assert x.shape == (100, 404) and x.dtype == np.float64 and x.flags.c_contiguous
    np.testing.assert_allclose(x, sum(atm.layer_phases_nm(i, 100) for i in range(3)), atol=1e-9)
    np.testing.assert_array_equal(x, FrozenFlowAtmosphere(Pupil(), profile, seed=12).phases_nm(100))
    assert not np.allclose(x, FrozenFlowAtmosphere(Pupil(), profile, seed=13).phases_nm(100))
    assert atm.phases_nm(3, dtype=np.float32).dtype == np.float32
    with pytest.raises(ValueError):
        atm.phases_nm(0)


def test_rms_helpers():
    x = FrozenFlowAtmosphere(Pupil(), seed=14).phases_nm(50)
    for piston in (False, True):
        assert rms_nm(scale_to_rms_nm(x, 2000.0, piston), piston) == pytest.approx(2000.0)
    assert rms_nm(x, remove_piston=True) < rms_nm(x)
    assert rms_nm(x - x.mean(1, keepdims=True)) == pytest.approx(rms_nm(x, True))


def test_hcipy_infinite_layer_has_the_same_structure_function():
    hcipy = pytest.importorskip("hcipy")
    r0, L0, wl, npx = 0.2, 20.0, 500e-9, 48  # HCIPy pixels of 1/6 m: separations K·P = 2K px
    grid = hcipy.make_pupil_grid(npx, 8.0)
    cn2 = hcipy.Cn_squared_from_fried_parameter(r0, wl)
    layer = hcipy.InfiniteAtmosphericLayer(grid, cn2, L0, velocity=10.0, seed=1)
    maps = []
    for i in range(300):
        layer.t = 0.8 * (i + 1)  # 8 m further: a new stretch of screen
        maps.append(np.asarray(layer.phase_for(wl)).reshape(npx, npx))
    maps = np.array(maps)
    theirs = np.array([[np.mean((np.take(maps, np.arange(2 * m, npx), ax)
                                 - np.take(maps, np.arange(0, npx - 2 * m), ax)) ** 2)
                        for m in K] for ax in (2, 1)])
    pts, sf = cross_points()
    ours_layer = FrozenFlowLayer(pts, P, r0, L0, 10.0, 0.0, rate_hz=20.0, element_average=False)
    ours = np.mean([sf(ours_layer.sequence_rad(4000, np.random.default_rng(s))) for s in (1, 2)], 0)
    ratio = ours.mean(0) / theirs.mean(0)  # along and across the wind together
    assert np.all(np.abs(ratio - 1) < 0.15), ratio
