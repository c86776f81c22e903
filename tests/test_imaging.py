"""Tests of aopredict.sim.imaging and aopredict.paper.hci (§6 high-contrast imaging)."""

import numpy as np
import pytest
from scipy.special import j1

from aopredict.sim.imaging import (WAVELENGTH_M, Imager, PerfectCoronagraph, contrast_noise,
                                   decorrelation_time, radial_profile, wavefront_correlation)
from aopredict.sim.pupil import Pupil

PUPIL = Pupil()


@pytest.fixture(scope="module")
def imager():
    return Imager(PUPIL, q=4, r_max_lod=16.0)


def ripple_nm(k_cycles, amplitude_nm):
    """``h cos(2π k x / D)`` at the element centres: k cycles across the diameter."""
    x = PUPIL.centres_m[:, 0]
    return amplitude_nm * np.cos(2 * np.pi * k_cycles * x / PUPIL.diameter_m)


# --- coronagraph and normalisation ---

@pytest.mark.parametrize("interpolation", ["nearest", "linear"])
def test_flat_wavefront_peak_one_and_dark_coronagraph(interpolation):
    im = Imager(PUPIL, q=3, interpolation=interpolation)
    full, ec, c = im.focal_fields(np.zeros((2, PUPIL.n_elements)))
    centre = im.focal.n // 2
    intensity = np.abs(full) ** 2
    assert intensity[0, centre, centre] == pytest.approx(1.0, abs=1e-6)
    assert intensity.max() == pytest.approx(1.0, abs=1e-6)
    assert np.max(np.abs(ec)) < 1e-7
    np.testing.assert_allclose(c, 1.0, atol=1e-7)
    # A piston changes nothing either.
    _, ec, _ = im.focal_fields(np.full((1, PUPIL.n_elements), 123.0))
    assert np.max(np.abs(ec)) < 1e-6


def test_coronagraph_removes_exactly_the_projection(imager):
    a = imager.sampling.aperture
    rng = np.random.default_rng(0)
    e = a * (rng.standard_normal(a.shape) + 1j * rng.standard_normal(a.shape) + 0.5)
    out = PerfectCoronagraph(a).forward(e)
    c = np.sum(e * a) / np.sum(a * a)
    np.testing.assert_allclose(e - out, c * a, atol=1e-12)
    assert abs(np.sum(out * a)) < 1e-9  # nothing of A is left
    np.testing.assert_allclose(PerfectCoronagraph(a).forward(out), out, atol=1e-12)


def test_long_exposure_of_flat_sequence(imager):
    le = imager.long_exposures(np.zeros((10, PUPIL.n_elements)), n_parts=2)
    c = imager.focal.n // 2
    assert le["psf"].shape == (2, imager.focal.n, imager.focal.n)
    np.testing.assert_allclose(le["psf"][:, c, c], 1.0, atol=1e-6)
    assert le["coronagraphic"].max() < 1e-13
    np.testing.assert_allclose(le["strehl"], 1.0, atol=1e-9)


# --- a sinusoidal ripple: symmetric speckles at k λ/D ---

@pytest.mark.parametrize("interpolation,k", [("nearest", 2), ("nearest", 7), ("linear", 4)])
def test_ripple_speckles(interpolation, k):
    """φ = a cos(2π k x/D) gives speckles at ±k λ/D of contrast J1(a)² ≈ (a/2)² = (πh/λ)².

    e^{iφ} = Σ_n iⁿ J_n(a) e^{i 2π n k x / D}: the n = ±1 terms are copies of the PSF, amplitude
    J1(a), centred on ±k λ/D. Element sampling multiplies each by the transform of the element
    response at k λ/D: sinc(k/24) for piecewise constant, sinc²(k/24) for bilinear (24
    elements across). The coronagraph also removes the speckles' overlap with the aperture:
    with P(u) the unaberrated amplitude (P(0) = 1, real), the speckle amplitude becomes
    J1 (1 + P(2k) − 2 P(k)²), a 13% intensity loss at 2 λ/D. Without the coronagraph the real
    PSF wing J0 P(k) adds in quadrature to the imaginary speckle. What is left (≤ 3%) comes from
    the edge elements and the higher orders.
    """
    im = Imager(PUPIL, q=4, interpolation=interpolation)
    h_nm = 8.0
    a = 2 * np.pi * h_nm * 1e-9 / WAVELENGTH_M
    full, ec, _ = im.focal_fields(ripple_nm(k, h_nm)[None])
    ic, i = np.abs(ec[0]) ** 2, np.abs(full[0]) ** 2
    c, dk = im.focal.n // 2, 4 * k
    p = im.unaberrated.real[c]
    envelope = np.sinc(k / 24) ** (1 if interpolation == "nearest" else 2)
    speckle = (j1(a) * envelope) ** 2
    assert speckle == pytest.approx((np.pi * h_nm * 1e-9 / WAVELENGTH_M * envelope) ** 2,
                                    rel=1e-3)
    assert ic[c, c + dk] == pytest.approx(ic[c, c - dk], rel=1e-4)  # symmetric pair
    coro = speckle * (1 + p[c + 2 * dk] - 2 * p[c + dk] ** 2) ** 2
    assert ic[c, c + dk] == pytest.approx(coro, rel=0.03)
    assert i[c, c + dk] == pytest.approx(speckle + p[c + dk] ** 2, rel=0.03)
    # The pair is the brightest thing in the coronagraphic image, on the x axis.
    row, col = np.unravel_index(np.argmax(ic), ic.shape)
    assert row == c and abs(col - c) == dk


# --- contrast noise ---

def test_contrast_noise_of_identical_halves_is_zero(imager):
    rng = np.random.default_rng(1)
    half = rng.standard_normal((64, PUPIL.n_elements)) * 30.0
    le = imager.long_exposures(np.concatenate([half, half]), n_parts=2)
    seps = np.arange(1.0, 15.0, 1.0)
    noise = contrast_noise(le["coronagraphic"][0], le["coronagraphic"][1],
                           imager.separation_lod, seps, duration_s=0.128)
    assert le["coronagraphic"][0].mean() > 1e-6
    np.testing.assert_array_equal(noise, 0.0)


def test_contrast_noise_scaling():
    """std of the difference in the annulus, times √(duration / 1 h)."""
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[-64:65, -64:65] / 4.0
    sep = np.hypot(xx, yy)
    diff = rng.standard_normal(sep.shape) * 1e-6
    noise = contrast_noise(diff, np.zeros_like(diff), sep, np.array([5.0]), duration_s=60.0)
    ring = np.abs(sep - 5.0) <= 0.25
    assert noise[0] == pytest.approx(np.std(diff[ring]) * np.sqrt(60 / 3600), rel=1e-12)
    assert np.sqrt(60 / 3600) == pytest.approx(0.13, abs=0.002)  # the paper's factor


def test_radial_profile_of_the_separation_map(imager):
    s = np.array([2.0, 5.0, 10.0])
    prof = radial_profile(imager.separation_lod, imager.separation_lod, s, width_lod=0.5)
    np.testing.assert_allclose(prof, s, rtol=0.01)


def test_frame_step_and_parts(imager):
    rng = np.random.default_rng(3)
    x = rng.standard_normal((40, PUPIL.n_elements)) * 20.0
    a = imager.long_exposures(x, n_parts=2, frame_step=2)
    b = imager.long_exposures(x[:20:2], n_parts=1)
    np.testing.assert_allclose(a["coronagraphic"][0], b["coronagraphic"][0], rtol=1e-6)


# --- wavefront correlation ---

def test_white_sequence_decorrelates_in_one_frame():
    rng = np.random.default_rng(4)
    c = wavefront_correlation(rng.standard_normal((4000, PUPIL.n_elements)), max_lag=50)
    assert c[0] == pytest.approx(1.0)
    assert np.max(np.abs(c[1:])) < 0.01
    # 1/e crossing interpolated between C(0) = 1 and C(1) ≈ 0: 1 − 1/e frames.
    assert decorrelation_time(c, 1e-3) == pytest.approx((1 - np.exp(-1)) * 1e-3, rel=0.02)


def test_translating_pattern_decorrelation_time():
    """A frozen ripple moving across the pupil: C(τ) = cos(2π τ / period) (piston removed).

    Averaged over whole periods, the piston-removed cross-product of
    cos(kx − ωt) and cos(kx − ω(t+τ)) summed over the pupil is cos(ωτ) times the τ = 0 value,
    so the 1/e time is arccos(1/e) / ω.
    """
    period = 200  # frames for the pattern to move one wavelength
    t = np.arange(20000)[:, None]
    x = PUPIL.centres_m[:, 0] + 0.3 * PUPIL.centres_m[:, 1]
    r = np.cos(2 * np.pi * (x / 2.0 - t / period))  # 2 m wavelength, moving at 10 m/s
    c = wavefront_correlation(r, max_lag=400)
    np.testing.assert_allclose(c, np.cos(2 * np.pi * np.arange(401) / period), atol=0.02)
    expected = np.arccos(np.exp(-1)) * period / (2 * np.pi)
    assert decorrelation_time(c, 1.0) == pytest.approx(expected, abs=0.3)


# --- the HCIPy reference ---

def test_matches_hcipy(imager):
    hp = pytest.importorskip("hcipy")
    s, fp = imager.sampling, imager.focal
    lam, d = WAVELENGTH_M, PUPIL.diameter_m
    pupil_grid = hp.make_pupil_grid(s.n_px, d)
    assert np.allclose(np.unique(pupil_grid.x), s.coords_m)
    step = lam / d / fp.q
    half = fp.n // 2
    focal_grid = hp.CartesianGrid(hp.RegularCoords([step, step], [fp.n, fp.n],
                                                   [-half * step, -half * step]))
    prop = hp.FraunhoferPropagator(pupil_grid, focal_grid, focal_length=1.0)
    aperture = hp.Field(s.aperture.ravel(), pupil_grid)
    coro = hp.PerfectCoronagraph(aperture, order=2)
    peak = prop(hp.Wavefront(aperture, lam)).power.max()

    rng = np.random.default_rng(5)
    opd = rng.standard_normal((3, PUPIL.n_elements)) * 25.0
    full, ec, _ = imager.focal_fields(opd)
    phase = 2 * np.pi * 1e-9 / lam * s.opd_map_nm(opd)
    for f in range(len(opd)):
        wf = hp.Wavefront(aperture * np.exp(1j * phase[f].ravel()), lam)
        ref = prop(wf).power.shaped / peak
        ref_c = prop(coro(wf)).power.shaped / peak
        ours, ours_c = np.abs(full[f]) ** 2, np.abs(ec[f]) ** 2
        assert np.max(np.abs(ours - ref)) < 1e-6 * ref.max()
        assert np.max(np.abs(ours_c - ref_c)) < 1e-4 * ref_c.max()
        assert ref_c.max() > 1e-5


# --- the §6 driver ---

def test_paper_hci_run(tmp_path):
    from aopredict.paper import hci

    integ, pred = hci.synthetic_residuals(PUPIL, 1200, seed=0)
    assert np.sqrt(np.mean(integ.astype(float) ** 2)) == pytest.approx(35.0, rel=1e-3)
    results, data = hci.run(integ, pred, PUPIL, tmp_path, quick=True, progress=False)
    got = {r.key: r.value for r in results}
    for key in ("hci_raw_contrast_gain_2_5_lod", "hci_contrast_noise_gain_2_lod",
                "decorrelation_time_ratio"):
        assert np.isfinite(got[key]) and got[key] > 1.0
    assert all(r.section == "§6" for r in results)
    for name in ("hci_contrast_images", "hci_contrast_noise", "hci_raw_contrast",
                 "hci_wf_correlation"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000
