"""Telemetry files, offline evaluation, and the ``aopredict fit`` / ``evaluate`` commands."""
import json
import warnings

import aotpy
import numpy as np
import pytest
from astropy.io import fits

import aopredict as ao
from aopredict import cli, telemetry_files
from aopredict.errors import TelemetryFileError
from aopredict.evaluation import evaluate


def _ar2(n_frames, m, seed=0, noise=0.05):
    """A damped oscillation per value (predictable) plus white noise."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n_frames, m))
    e = rng.standard_normal((n_frames, m))
    for t in range(2, n_frames):
        x[t] = 1.9 * x[t - 1] - 0.95 * x[t - 2] + e[t]
    return x + noise * x.std() * rng.standard_normal(x.shape)


# --- cubes ---

def test_fits_cube_time_is_the_last_fits_axis(tmp_path):
    cube = np.arange(5 * 3 * 4, dtype=np.float32).reshape(5, 3, 4)  # T=5 frames of 3x4
    fits.writeto(tmp_path / "c.fits", cube)
    assert fits.getheader(tmp_path / "c.fits")["NAXIS3"] == 5
    frames = telemetry_files.read_cube(tmp_path / "c.fits")
    assert frames.shape == (5, 12) and frames.dtype == np.float64
    np.testing.assert_array_equal(frames[2], cube[2].ravel())


def test_time_axis_and_mask(tmp_path):
    data = np.random.default_rng(1).standard_normal((3, 4, 50))  # time last
    np.save(tmp_path / "c.npy", data)
    mask = np.zeros((3, 4), bool)
    mask[1, 2] = mask[0, 0] = True
    frames = telemetry_files.read_cube(tmp_path / "c.npy", time_axis=-1, mask=mask)
    assert frames.shape == (50, 2)
    np.testing.assert_array_equal(frames[:, 0], data[0, 0])
    np.testing.assert_array_equal(frames[:, 1], data[1, 2])


def test_files_are_joined_in_order(tmp_path):
    w = np.random.default_rng(2).standard_normal((30, 6))
    np.save(tmp_path / "a.npy", w[:10])
    fits.writeto(tmp_path / "b.fits", w[10:])
    tel = telemetry_files.load([tmp_path / "a.npy", tmp_path / "b.fits"])
    np.testing.assert_array_equal(tel.frames, w)
    assert tel.rate_hz is None and tel.pol_delay is None


@pytest.mark.parametrize("case, field", [
    ("nan", "frame 7 holds NaN"),
    ("one_d", "needs a time axis"),
    ("garbage_fits", "not a readable FITS file"),
    ("garbage_npy", "not a readable .npy file"),
    ("suffix", "unknown format"),
    ("table", "no HDU holds an image cube"),
    ("strings", "must be real numbers"),
    ("time_axis", "time axis 3 out of range"),
])
def test_bad_cubes_are_refused_naming_file_and_field(tmp_path, case, field):
    path = tmp_path / {"garbage_npy": "x.npy", "suffix": "x.txt", "nan": "x.npy",
                       "strings": "x.npy", "one_d": "x.npy"}.get(case, "x.fits")
    if case == "nan":
        a = np.ones((20, 3))
        a[7, 1] = np.nan
        np.save(path, a)
    elif case == "one_d":
        np.save(path, np.ones(20))
    elif case == "garbage_fits":
        path.write_bytes(b"SIMPLE  = garbage" + bytes(3000))
    elif case == "garbage_npy":
        path.write_bytes(b"\x93NUMPY\x01\x00garbage")
    elif case == "suffix":
        path.write_text("1 2 3\n")
    elif case == "table":
        fits.HDUList([fits.PrimaryHDU(), fits.BinTableHDU.from_columns(
            [fits.Column(name="a", format="E", array=np.ones(4))])]).writeto(path)
    elif case == "strings":
        np.save(path, np.array([["a", "b"], ["c", "d"]]))
    elif case == "time_axis":
        fits.writeto(path, np.ones((4, 5)))
    with pytest.raises(TelemetryFileError, match=field) as info:
        telemetry_files.load(path, time_axis=3 if case == "time_axis" else 0)
    assert str(path) in str(info.value)


def test_mismatched_widths_and_missing_files_are_refused(tmp_path):
    np.save(tmp_path / "a.npy", np.ones((10, 3)))
    np.save(tmp_path / "b.npy", np.ones((10, 4)))
    with pytest.raises(TelemetryFileError, match="4 values per frame"):
        telemetry_files.load([tmp_path / "a.npy", tmp_path / "b.npy"])
    with pytest.raises(TelemetryFileError, match="no such file"):
        telemetry_files.load([tmp_path / "a.npy", tmp_path / "c.npy"])
    with pytest.raises(TelemetryFileError, match="selects no value"):
        telemetry_files.read_cube(tmp_path / "a.npy", mask=np.zeros(3, bool))


# --- AOT ---

def _closed_loop(n_frames=3000, n_sub=8, n_act=5, delay=2.3, seed=3):
    """An integrator loop in the AOT sign: s = w + IM·u_applied; returns (w, s, u, IM (d·s_v, a))."""
    rng = np.random.default_rng(seed)
    im = rng.standard_normal((2 * n_sub, n_act))
    cm = np.linalg.pinv(im)
    w = _ar2(n_frames, 2 * n_sub, seed=seed)
    i, f = int(delay), delay - int(delay)
    u = np.zeros((n_frames, n_act))
    s = np.zeros_like(w)
    for t in range(n_frames):
        ua = sum((c * u[t - k] for c, k in ((1 - f, i), (f, i + 1)) if t - k >= 0),
                 np.zeros(n_act))
        s[t] = w[t] + im @ ua
        u[t] = (u[t - 1] if t else 0) - 0.4 * cm @ s[t]
    return w, s, u, im


def _write_aot(path, s, u, im, *, delay=2.3, closed=True, framerate=1000.0, drop=None,
               im_axes=(1, 0, 2), frame_numbers=None):
    n_frames, d_sv = s.shape
    n_sub = d_sv // 2
    tel = aotpy.MainTelescope(uid="tel")
    src = aotpy.NaturalGuideStar(uid="ngs")
    times = [None, None]
    if frame_numbers:
        times = [aotpy.Time(uid=f"t{k}", frame_numbers=list(range(f0, f0 + n_frames)))
                 for k, f0 in enumerate(frame_numbers)]
    wfs = aotpy.ShackHartmann(
        uid="wfs", source=src, n_valid_subapertures=n_sub,
        measurements=aotpy.Image("slopes", s.reshape(n_frames, 2, n_sub), time=times[0]))
    dm = aotpy.DeformableMirror(uid="dm", telescope=tel, n_valid_actuators=u.shape[1])
    fields = dict(commands=aotpy.Image("cmd", u, time=times[1]),
                  interaction_matrix=aotpy.Image(
                      "im", np.transpose(im.reshape(2, n_sub, -1), im_axes).copy()),
                  framerate=framerate, delay=delay, closed=closed)
    if drop:
        fields[drop] = None
    loop = aotpy.ControlLoop(uid="loop", commanded_corrector=dm, input_sensor=wfs, **fields)
    aotpy.AOSystem(ao_mode="SCAO", main_telescope=tel, sources=[src], wavefront_sensors=[wfs],
                   wavefront_correctors=[dm], loops=[loop]).write_to_file(path, overwrite=True)


def test_aot_pol_recovers_the_open_loop_measurements(tmp_path):
    w, s, u, im = _closed_loop(n_frames=4000)
    # A recording that starts with the loop running: the commands before it are unknown.
    w, s, u = w[1000:], s[1000:], u[1000:]
    _write_aot(tmp_path / "t.fits", s, u, im)
    assert telemetry_files.is_aot(tmp_path / "t.fits")
    tel = telemetry_files.load(tmp_path / "t.fits")
    assert tel.rate_hz == 1000.0 and tel.pol_delay == 2.3 and "3 frames dropped" in tel.source
    scale = np.abs(w).max()
    np.testing.assert_allclose(tel.frames, w[3:], atol=1e-5 * scale)
    # A delay wrong by half a frame does not recover it; the other IM sign does not either.
    wrong = telemetry_files.load(tmp_path / "t.fits", delay=2.8).frames
    assert np.abs(wrong - w[3:]).max() > 1e-2 * scale
    flipped = telemetry_files.load(tmp_path / "t.fits", im_sign=-1.0).frames
    assert np.abs(flipped - w[3:]).max() > 1e-2 * scale


def test_aot_loop_state_must_be_known(tmp_path):
    w, s, u, im = _closed_loop(n_frames=400)
    _write_aot(tmp_path / "t.fits", s, u, im)
    with fits.open(tmp_path / "t.fits") as hdus:  # the STATUS cell left empty
        hdus["AOT_LOOPS"].data["STATUS"][0] = ""
        hdus.writeto(tmp_path / "t.fits", overwrite=True)
    with pytest.raises(TelemetryFileError, match="closed: the file does not say"):
        telemetry_files.load(tmp_path / "t.fits")
    np.testing.assert_allclose(telemetry_files.load(tmp_path / "t.fits", closed=True).frames,
                               w[3:], atol=1e-5 * np.abs(w).max())


def test_aot_interaction_matrix_in_another_axis_order_is_refused(tmp_path):
    w, s, u, im = _closed_loop(n_frames=200)
    _write_aot(tmp_path / "t.fits", s, u, im, im_axes=(0, 1, 2))  # (d, s_v, a_v)
    with pytest.raises(TelemetryFileError, match=r"interaction_matrix: shape \(2, 8, 5\)"):
        telemetry_files.load(tmp_path / "t.fits")


def test_aot_rows_of_different_frames_are_refused(tmp_path):
    w, s, u, im = _closed_loop(n_frames=200)
    _write_aot(tmp_path / "t.fits", s, u, im, frame_numbers=(100, 99))
    with pytest.raises(TelemetryFileError, match="frame numbers differ"):
        telemetry_files.load(tmp_path / "t.fits")
    _write_aot(tmp_path / "t.fits", s, u, im, frame_numbers=(100, 100))
    assert len(telemetry_files.load(tmp_path / "t.fits").frames) == 197


def test_aot_open_loop_is_read_as_is(tmp_path):
    w, s, u, im = _closed_loop(n_frames=400)
    _write_aot(tmp_path / "t.fits", w, u, im, closed=False)
    np.testing.assert_allclose(telemetry_files.load(tmp_path / "t.fits").frames, w, rtol=1e-12)


def test_aot_without_delay_is_refused_with_a_hint(tmp_path):
    """Closed-loop data without a probe cannot verify a delay: the user must give it."""
    w, s, u, im = _closed_loop(n_frames=4000, delay=2.0)
    _write_aot(tmp_path / "t.fits", s, u, im, delay=None)
    with pytest.raises(TelemetryFileError, match="delay: not stated.*give --delay"):
        telemetry_files.load(tmp_path / "t.fits")
    tel = telemetry_files.load(tmp_path / "t.fits", delay=2.0)
    np.testing.assert_allclose(tel.frames, w[3:], atol=1e-5 * np.abs(w).max())


@pytest.mark.parametrize("drop, field", [("commands", "commands: missing"),
                                         ("interaction_matrix", "interaction_matrix: missing")])
def test_aot_missing_fields_are_named(tmp_path, drop, field):
    w, s, u, im = _closed_loop(n_frames=200)
    _write_aot(tmp_path / "t.fits", s, u, im, drop=drop)
    with pytest.raises(TelemetryFileError, match=field):
        telemetry_files.load(tmp_path / "t.fits")


def test_aot_nan_in_commands_is_refused(tmp_path):
    w, s, u, im = _closed_loop(n_frames=200)
    u[50, 2] = np.nan
    _write_aot(tmp_path / "t.fits", s, u, im)
    with pytest.raises(TelemetryFileError, match="commands: frame 50 holds NaN"):
        telemetry_files.load(tmp_path / "t.fits")


# --- evaluation ---

def test_white_noise_gain_is_sqrt2():
    """On white telemetry the integrator's residual is √2·σ and the best predictor's σ."""
    w = np.random.default_rng(4).standard_normal((40000, 4))
    filt = ao.Filter(np.zeros((4, 8)), 2, 1.0)  # predicts 0: the best predictor of white noise
    r = evaluate(w, filt, rate_hz=500.0)
    assert r.integrator_rms == pytest.approx(np.sqrt(2), rel=0.02)
    assert r.predictive_rms == pytest.approx(1.0, rel=0.02)
    assert r.gain == pytest.approx(np.sqrt(2), rel=0.03)
    assert r.n_frames == 40000 - 2 and r.frequency[-1] == pytest.approx(250.0)
    # White telemetry of variance 1: one-sided PSD 2σ²/fs.
    assert np.median(r.psd_telemetry) == pytest.approx(2.0 / 500.0, rel=0.1)


def test_identity_filter_scores_the_integrator_exactly():
    w = _ar2(3000, 3, seed=5)
    r = evaluate(w, ao.Filter.identity(3, 4, 1.5))
    assert r.gain == 1.0
    i, f = 1, 0.5
    future = (1 - f) * w[3 + i:len(w) - 1] + f * w[3 + i + 1:]
    ref = np.sqrt(np.mean((future - w[3:len(w) - 2]) ** 2))
    assert r.integrator_rms == pytest.approx(ref, rel=1e-12)


def test_evaluate_refuses_wrong_width_and_nan():
    filt = ao.Filter.identity(3, 4, 1.0)
    with pytest.raises(ValueError):
        evaluate(np.ones((100, 4)), filt)
    bad = np.ones((100, 3))
    bad[10, 0] = np.inf
    with pytest.raises(ValueError, match="frame 10"):
        evaluate(bad, filt)


# --- command line ---

def test_fit_command_matches_fit(tmp_path, capsys):
    w = _ar2(6000, 3, seed=6)
    fits.writeto(tmp_path / "t.fits", w)
    out = tmp_path / "f.fits"
    assert cli.main(["fit", str(tmp_path / "t.fits"), "--order", "4", "--lag", "1",
                     "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    saved = ao.Filter.load(out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        direct = ao.fit(w, order=4, lag=1)
    np.testing.assert_array_equal(saved.matrix, direct.matrix)
    assert saved.method == direct.method and f"method {direct.method}" in printed


def test_fit_command_on_aot_records_the_delay(tmp_path):
    w, s, u, im = _closed_loop(n_frames=3000)
    _write_aot(tmp_path / "t.fits", s, u, im)
    assert cli.main(["fit", str(tmp_path / "t.fits"), "--order", "3", "--lag", "2",
                     "-o", str(tmp_path / "f.fits")]) == 0
    assert ao.Filter.load(tmp_path / "f.fits").pol_delay == pytest.approx(2.3)


def test_evaluate_perfect_prediction_writes_valid_json(tmp_path):
    ramp = np.outer(np.arange(500.0), [1.0, 2.0])
    filt = ao.Filter(np.array([[2.0, 0, -1.0, 0], [0, 2.0, 0, -1.0]]), 2, 1.0)  # exact on a ramp
    r = evaluate(ramp, filt)
    assert r.predictive_rms == 0 and r.gain == np.inf
    r.save(tmp_path)
    data = json.loads((tmp_path / "evaluate.json").read_text())
    assert data["gain"] is None and data["gain_per_mode"] == [None, None]


def test_evaluate_blocks_give_the_whole_answer():
    """Scored in blocks of modes: the same as one product over all of them."""
    w = _ar2(3000, 70, seed=9)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        filt = ao.fit(w[:2000], order=3, lag=1.5)
    r = evaluate(w[2000:], filt)
    pred = filt.predict(w[2000:])[2:-2]
    future = 0.5 * w[2000 + 3:-1] + 0.5 * w[2000 + 4:]
    np.testing.assert_allclose(r.predictive_rms_per_mode, np.sqrt(np.mean((future - pred) ** 2, 0)),
                               rtol=1e-10)


def test_evaluate_command_writes_json_and_png(tmp_path, capsys):
    w = _ar2(8000, 3, seed=7)
    np.save(tmp_path / "t.npy", w)
    assert cli.main(["evaluate", str(tmp_path / "t.npy"), "--order", "4", "--lag", "2",
                     "--out", str(tmp_path / "ev"), "--rate-hz", "1000"]) == 0
    result = json.loads((tmp_path / "ev" / "evaluate.json").read_text())
    for key in ("integrator_rms", "predictive_rms", "gain", "n_frames", "order", "lag", "method"):
        assert key in result
    assert result["gain"] > 2  # an oscillation is predictable
    assert result["n_frames"] == 2000 - 3 - 2
    assert (tmp_path / "ev" / "evaluate.png").stat().st_size > 10000
    # With a trained filter, every frame is scored.
    assert cli.main(["fit", str(tmp_path / "t.npy"), "--order", "4", "--lag", "2",
                     "-o", str(tmp_path / "f.fits")]) == 0
    assert cli.main(["evaluate", str(tmp_path / "t.npy"), "--filter", str(tmp_path / "f.fits"),
                     "--out", str(tmp_path / "ev2")]) == 0
    assert json.loads((tmp_path / "ev2" / "evaluate.json").read_text())["n_frames"] == 8000 - 5


def test_commands_refuse_bad_files_with_status_2(tmp_path, capsys):
    a = np.ones((100, 3))
    a[3, 0] = np.nan
    np.save(tmp_path / "t.npy", a)
    assert cli.main(["fit", str(tmp_path / "t.npy"), "--order", "2", "--lag", "1",
                     "-o", str(tmp_path / "f.fits")]) == 2
    assert "frame 3 holds NaN" in capsys.readouterr().err
    assert not (tmp_path / "f.fits").exists()
    assert cli.main(["evaluate", str(tmp_path / "t.npy")]) == 2
    assert "either --filter" in capsys.readouterr().err
    np.save(tmp_path / "ok.npy", _ar2(1000, 3))
    assert cli.main(["evaluate", str(tmp_path / "ok.npy"), "--order", "4", "--lag", "1",
                     "--holdout", "0.01"]) == 2
    assert "keeps 10 frames to score" in capsys.readouterr().err
    np.save(tmp_path / "transposed.npy", _ar2(1000, 3).T)
    assert cli.main(["fit", str(tmp_path / "transposed.npy"), "--order", "2", "--lag", "1",
                     "-o", str(tmp_path / "f.fits")]) == 2
    assert "is time the first axis" in capsys.readouterr().err
    (tmp_path / "exists.fits").write_bytes(b"")
    assert cli.main(["fit", str(tmp_path / "ok.npy"), "--order", "2", "--lag", "1",
                     "-o", str(tmp_path / "exists.fits")]) == 2
    assert "give --overwrite" in capsys.readouterr().err


def test_fit_command_with_inputs(tmp_path, capsys):
    """Sensor fusion from files: one input cube per telemetry file, lengths checked per pair."""
    w = _ar2(4000, 2, seed=12)
    acc = np.roll(w, -1, axis=0)[:, :1] + 0.01 * np.random.default_rng(3).standard_normal((4000, 1))
    np.save(tmp_path / "t1.npy", w[:1500])
    np.save(tmp_path / "t2.npy", w[1500:])
    np.save(tmp_path / "a1.npy", acc[:1500])
    np.save(tmp_path / "a2.npy", acc[1500:])
    assert cli.main(["fit", str(tmp_path / "t1.npy"), str(tmp_path / "t2.npy"), "--inputs",
                     str(tmp_path / "a1.npy"), str(tmp_path / "a2.npy"), "--order", "3",
                     "--lag", "1", "-o", str(tmp_path / "f.fits")]) == 0
    assert ao.Filter.load(tmp_path / "f.fits").m_extra == 1
    np.save(tmp_path / "a1.npy", acc[:2500])  # same total, wrong split
    np.save(tmp_path / "a2.npy", acc[2500:])
    assert cli.main(["fit", str(tmp_path / "t1.npy"), str(tmp_path / "t2.npy"), "--inputs",
                     str(tmp_path / "a1.npy"), str(tmp_path / "a2.npy"), "--order", "3",
                     "--lag", "1", "-o", str(tmp_path / "g.fits")]) == 2
    assert "a1.npy: 2500 frames, its telemetry file" in capsys.readouterr().err
    assert not (tmp_path / "g.fits").exists()


def test_fit_command_trains_a_local_filter_from_a_masked_cube(tmp_path, capsys):
    """Slope maps 6 × 7 through a mask: --neighbourhood takes the positions from the mask's
    valid pixels (or from --positions), and the file is the local filter fit() gives."""
    mask = np.zeros((6, 7), bool)
    mask[1:5, 1:6] = True
    mask[2, 3] = False
    w = _ar2(3000, int(mask.sum()), seed=8)
    cube = np.zeros((3000, 6, 7))
    cube[:, mask] = w
    np.save(tmp_path / "t.npy", cube)
    np.save(tmp_path / "mask.npy", mask)
    out = tmp_path / "local.fits"
    assert cli.main(["fit", str(tmp_path / "t.npy"), "--mask", str(tmp_path / "mask.npy"),
                     "--order", "3", "--lag", "1", "--neighbourhood", "1.5", "-o",
                     str(out)]) == 0
    printed = capsys.readouterr().out
    saved = ao.Filter.load(out)
    xy = np.argwhere(mask)[:, ::-1].astype(float)
    direct = ao.fit(w, order=3, lag=1, neighbourhood=1.5, positions=xy)
    assert saved.is_local and saved.radius == 1.5 and "local, R 1.5" in printed
    np.testing.assert_array_equal(saved.coefficients, direct.coefficients)
    np.save(tmp_path / "xy.npy", xy)
    assert cli.main(["fit", str(tmp_path / "t.npy"), "--mask", str(tmp_path / "mask.npy"),
                     "--order", "3", "--lag", "1", "--neighbourhood", "1.5", "--positions",
                     str(tmp_path / "xy.npy"), "-o", str(out), "--overwrite"]) == 0
    np.testing.assert_array_equal(ao.Filter.load(out).coefficients, direct.coefficients)
    # On a LocalCluster: the same filter, to float rounding.
    assert cli.main(["fit", str(tmp_path / "t.npy"), "--mask", str(tmp_path / "mask.npy"),
                     "--order", "3", "--lag", "1", "--neighbourhood", "1.5", "--scheduler",
                     "local", "-o", str(out), "--overwrite"]) == 0
    np.testing.assert_allclose(ao.Filter.load(out).coefficients, direct.coefficients, rtol=0,
                               atol=1e-7 * np.abs(direct.coefficients).max())
    capsys.readouterr()
    np.save(tmp_path / "flat.npy", w)
    for extra, reason in (([], "needs --positions"),
                          (["--positions", str(tmp_path / "mask.npy")], "positions: need a numeric"),
                          (["--rank", "2", "--positions", str(tmp_path / "xy.npy")], "rank")):
        assert cli.main(["fit", str(tmp_path / "flat.npy"), "--order", "3", "--lag", "1",
                         "--neighbourhood", "1.5", "-o", str(tmp_path / "x.fits"), *extra]) == 2
        assert reason in capsys.readouterr().err
    assert cli.main(["fit", str(tmp_path / "flat.npy"), "--order", "3", "--lag", "1",
                     "--scheduler", "local", "-o", str(tmp_path / "x.fits")]) == 2
    assert "--scheduler is for a local filter" in capsys.readouterr().err
    # --positions without --neighbourhood: only for the frozen-flow prior, which needs them
    # (given, or tried by the default --prior auto).
    assert cli.main(["fit", str(tmp_path / "flat.npy"), "--order", "3", "--lag", "1",
                     "--positions", str(tmp_path / "xy.npy"), "--prior", "zero",
                     "-o", str(tmp_path / "x.fits")]) == 2
    assert "--prior frozen-flow or auto" in capsys.readouterr().err
    assert cli.main(["fit", str(tmp_path / "flat.npy"), "--order", "3", "--lag", "1",
                     "--positions", str(tmp_path / "xy.npy"), "-o", str(tmp_path / "y.fits")]) == 0
    capsys.readouterr()
    assert cli.main(["fit", str(tmp_path / "flat.npy"), "--order", "3", "--lag", "1",
                     "--prior", "frozen-flow", "-o", str(tmp_path / "x.fits")]) == 2
    assert "needs --positions" in capsys.readouterr().err
    assert cli.main(["fit", str(tmp_path / "flat.npy"), "--order", "3", "--lag", "1",
                     "--prior", "frozen-flow", "--positions", str(tmp_path / "xy.npy"),
                     "-o", str(tmp_path / "ff.fits")]) == 0
    flow = ao.Filter.load(tmp_path / "ff.fits")
    direct_flow = ao.fit(w, order=3, lag=1.0, prior="frozen-flow", positions=xy)
    assert flow.method == "tikhonov-frozen-flow"
    np.testing.assert_allclose(flow.matrix, direct_flow.matrix, rtol=1e-6, atol=1e-9)
