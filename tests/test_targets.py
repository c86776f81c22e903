"""Targets outside the history (§2.5, §7.1): fit(targets=Y), the Filter of targets, its file,
the C++ Predictor, evaluate, the command line and the off-axis example."""
import pickle
import warnings

import numpy as np
import pytest

from aopredict import Filter, FilterError, fit
from aopredict.evaluation import evaluate
from aopredict.realtime import Predictor
from aopredict.sim.atmosphere import FrozenFlowAtmosphere, Layer
from aopredict.sim.pupil import Pupil


def known_process(T=3000, m=6, k=4, p=0, seed=0):
    """Telemetry w (and p other sensors), and targets y(t + 2) = A w(t) + B w(t − 1) + C s(t)
    exactly (k values): a filter of order ≥ 2 and lag 2 recovers A, B and C."""
    rng = np.random.default_rng(seed)
    w = rng.standard_normal((T, m))
    s = rng.standard_normal((T, p)) if p else None
    a, b = rng.standard_normal((k, m)), rng.standard_normal((k, m))
    c = rng.standard_normal((k, p))
    y = np.zeros((T, k))
    y[2:] = w[:-2] @ a.T + (s[:-2] @ c.T if p else 0)
    y[3:] += w[:-3] @ b.T
    return w, s, y, a, b, c


@pytest.mark.parametrize("solver", ["gram", "svd"])
def test_least_squares_recovers_a_known_map_to_targets(solver):
    w, _, y, a, b, _ = known_process()
    f = fit(w, order=3, lag=2, targets=y, regularization=0.0, solver=solver)
    assert (f.m_out, f.m_in, f.m_telemetry, f.targets) == (4, 6, 6, True)
    blocks = f.blocks()
    np.testing.assert_allclose(blocks[:, 0], a, atol=1e-12)
    np.testing.assert_allclose(blocks[:, 1], b, atol=1e-12)
    np.testing.assert_allclose(blocks[:, 2], 0.0, atol=1e-12)


def test_other_sensors_join_the_history_of_a_filter_of_targets():
    w, s, y, a, b, c = known_process(p=2)
    f = fit(w, order=2, lag=2, inputs=s, targets=y, regularization=0.0)
    assert (f.m_out, f.m_telemetry, f.m_extra) == (4, 6, 2)
    np.testing.assert_allclose(f.blocks()[:, 0, :6], a, atol=1e-12)
    np.testing.assert_allclose(f.blocks()[:, 0, 6:], c, atol=1e-12)
    np.testing.assert_allclose(f.predict(w, s)[1:-2], y[3:], atol=1e-10)


@pytest.mark.parametrize("lag", [1.5, 2.0, 2.25])
def test_gram_and_svd_solvers_agree_on_targets(lag):
    rng = np.random.default_rng(1)
    w = rng.standard_normal((800, 5))
    y = rng.standard_normal((800, 3)) + w[:, :3]
    for lam in (0.0, 1e-2):
        for prior in ("zero", "integrator"):
            g = fit(w, order=4, lag=lag, targets=y, regularization=lam, prior=prior)
            v = fit(w, order=4, lag=lag, targets=y, regularization=lam, prior=prior,
                    solver="svd")
            np.testing.assert_allclose(g.matrix, v.matrix, atol=1e-9)


def test_file_and_pickle_keep_the_target_space(tmp_path):
    w, _, y, *_ = known_process()
    f = fit(w, order=3, lag=2, targets=y, regularization=1e-6)
    f.save(tmp_path / "f.fits")
    g = Filter.load(tmp_path / "f.fits")
    assert (g.targets, g.m_telemetry, g.m_out) == (True, 6, 4)
    np.testing.assert_array_equal(g.matrix, f.matrix)
    h = pickle.loads(pickle.dumps(f))
    assert (h.targets, h.m_telemetry) == (True, 6)
    from astropy.io import fits

    assert fits.getheader(tmp_path / "f.fits")["AOPFMT"] == 2  # an older reader refuses it
    # A filter of the telemetry writes no AOPMTEL card and loads as one.
    plain = Filter.identity(4, 3, 2.0)
    plain.save(tmp_path / "p.fits")
    assert not Filter.load(tmp_path / "p.fits").targets


def test_a_corrupt_target_card_is_refused(tmp_path):
    from astropy.io import fits

    w, _, y, *_ = known_process()
    fit(w, order=3, lag=2, targets=y, regularization=1e-6).save(tmp_path / "f.fits")
    for bad in (7, 3, "six"):  # above m_in, below m_out, not an int
        with fits.open(tmp_path / "f.fits") as hdul:
            hdul[0].header["AOPMTEL"] = bad
            hdul.writeto(tmp_path / "bad.fits", overwrite=True, checksum=True)
        with pytest.raises(FilterError):
            Filter.load(tmp_path / "bad.fits")
    with fits.open(tmp_path / "f.fits") as hdul:  # version 1 with AOPMTEL: refused
        hdul[0].header["AOPFMT"] = 1
        hdul.writeto(tmp_path / "v1.fits", overwrite=True, checksum=True)
    with pytest.raises(FilterError, match="AOPFMT = 2"):
        Filter.load(tmp_path / "v1.fits")


def test_filter_refuses_an_inconsistent_target_space():
    m = np.zeros((4, 12))
    with pytest.raises(FilterError, match="needs m_telemetry"):
        Filter(m, 2, 2.0, targets=True)
    with pytest.raises(FilterError, match="between m_out"):
        Filter(m, 2, 2.0, m_telemetry=7, targets=True)
    with pytest.raises(FilterError, match="between m_out"):
        Filter(m, 2, 2.0, m_telemetry=3, targets=True)
    with pytest.raises(FilterError, match="only a filter of targets"):
        Filter(m, 2, 2.0, m_telemetry=5)
    with pytest.raises(FilterError, match="True or False"):
        Filter(m, 2, 2.0, m_telemetry=5, targets="yes")
    import scipy.sparse

    with pytest.raises(FilterError, match="a filter of targets is dense"):
        Filter(scipy.sparse.csr_array(np.eye(2, 8)), 2, 2.0, m_telemetry=4, targets=True)


def test_the_stability_check_refuses_fewer_targets_than_telemetry():
    from aopredict import stability

    fewer = Filter(np.hstack([np.eye(2, 4), np.zeros((2, 4))]), 2, 2.0, m_telemetry=4,
                   targets=True)
    with pytest.raises(ValueError, match="2 target values from 4 telemetry values"):
        stability.check(fewer, pol_delay=2.0)
    same = Filter(np.hstack([0.5 * np.eye(4), np.zeros((4, 4))]), 2, 2.0, m_telemetry=4,
                  targets=True)
    assert stability.check(same, pol_delay=2.0).stable


def test_fit_refuses_bad_targets():
    w, _, y, *_ = known_process(T=400)
    with pytest.raises(ValueError, match="targets has 399 frames"):
        fit(w, order=3, lag=2, targets=y[:-1])
    bad = y.copy()
    bad[50, 1] = np.nan
    with pytest.raises(ValueError, match="targets frame 50 holds NaN"):
        fit(w, order=3, lag=2, targets=bad)
    with pytest.raises(ValueError, match="more than the telemetry's 6"):
        fit(w, order=3, lag=2, targets=np.hstack([y, y]))
    with pytest.raises(ValueError, match="1-D"):
        fit(w, order=3, lag=2, targets=y[:, 0])
    with pytest.raises(ValueError, match="dense filters"):
        fit(w, order=3, lag=2, targets=y, neighbourhood=2.0, positions=np.zeros((6, 2)))
    with pytest.raises(ValueError, match="frozen-flow"):
        fit(w, order=3, lag=2, targets=y, prior="frozen-flow", positions=np.zeros((6, 2)))
    with pytest.raises(ValueError, match="prior 'telemetry' is for targets"):
        fit(w, order=3, lag=2, prior="telemetry")
    with pytest.raises(ValueError, match="Gram path"):
        fit(w, order=3, lag=2, targets=y, prior="telemetry", solver="svd")
    with pytest.raises(ValueError, match="truncated SVD"):
        fit(w, order=3, lag=2, targets=y, prior="telemetry", rank=3)


def test_cpp_predictor_matches_python_on_a_filter_of_targets():
    w, s, y, *_ = known_process(p=2)
    f = fit(w, order=3, lag=2, inputs=s, targets=y, regularization=1e-4)
    p = Predictor(f)
    assert (p.m_out, p.m_telemetry, p.m_in) == (4, 6, 8)
    out = p.run(w.astype(np.float32), s.astype(np.float32))
    ref = f.predict(w, s)
    np.testing.assert_allclose(out[2:], ref[2:], rtol=0, atol=2e-5 * np.abs(ref[2:]).max())
    # Before the history is full: the integrator in target space, telemetry value j.
    np.testing.assert_allclose(out[:2], w[:2, :4], rtol=1e-6)
    p.reset()
    with pytest.raises(ValueError, match="frame"):
        p.push(np.zeros(4, np.float32), np.zeros(2, np.float32))  # m_out, not m_telemetry


def test_evaluate_scores_a_filter_of_targets_against_them():
    w, _, y, *_ = known_process()
    f = fit(w[:2000], order=3, lag=2, targets=y[:2000], regularization=1e-8)
    ev = evaluate(w[2000:], f, targets=y[2000:])
    assert ev.predictive_rms < 1e-6 < ev.integrator_rms
    # The integrator predicts target j by telemetry value j.
    future, newest = y[2000 + 4:], w[2000 + 2:-2, :4]
    assert ev.integrator_rms == pytest.approx(np.sqrt(np.mean((future - newest) ** 2)))
    with pytest.raises(ValueError, match="give them"):
        evaluate(w[2000:], f)
    w, s, y, *_ = known_process(p=2)  # with other sensors too
    g = fit(w[:2000], order=2, lag=2, inputs=s[:2000], targets=y[:2000], regularization=1e-8)
    assert evaluate(w[2000:], g, inputs=s[2000:], targets=y[2000:]).predictive_rms < 1e-6
    with pytest.raises(ValueError, match="targets are for a filter of targets"):
        evaluate(w, Filter.identity(6, 3, 2.0), targets=y)


def test_auto_returns_the_integrator_in_target_space_when_nothing_beats_it():
    """Random walks, far too little data for 60 inputs, toward zero only, and targets that
    are the walks' first values plus noise: every fitted filter loses held out to the newest
    telemetry value, so fit returns [I, 0] of the target space."""
    rng = np.random.default_rng(6)
    walk = np.cumsum(rng.standard_normal((160, 20)), axis=0)
    y = walk[:, :5] + 0.1 * rng.standard_normal((160, 5))
    with pytest.warns(UserWarning, match="no trained filter beats the integrator"):
        f = fit(walk, order=3, lag=2, targets=y, prior="zero")
    assert (f.method, f.targets, f.m_telemetry, f.m_out) == ("identity", True, 20, 5)
    np.testing.assert_array_equal(f.matrix, Filter.identity(5, 3, 2.0, m_telemetry=20).matrix)


def one_layer_two_directions(altitude_m, shift_pitches, n_frames=300):
    pupil = Pupil(n_across=12)
    theta = shift_pitches * pupil.pitch_m / max(altitude_m, 1.0)
    atm = FrozenFlowAtmosphere(pupil, [Layer(1.0, 5.0, 0.4, 20.0, altitude_m)], seed=3,
                               directions_rad=[(0.0, 0.0), (theta, 0.0)])
    return pupil, atm.direction_phases_nm(n_frames)


def test_a_layer_at_altitude_is_seen_shifted_off_axis():
    """Off axis by θ, a layer at altitude h is the on-axis screen shifted by h·θ: one pitch
    along x makes each element equal to its on-axis right-hand neighbour, exactly."""
    pupil, (on, off) = one_layer_two_directions(10_000.0, 1.0)
    where = {tuple(g): k for k, g in enumerate(pupil.grid_index)}
    pairs = [(k, where[(r, c + 1)]) for k, (r, c) in enumerate(pupil.grid_index)
             if (r, c + 1) in where]
    assert len(pairs) > 60
    k, j = np.array(pairs).T
    np.testing.assert_allclose(off[:, k], on[:, j], atol=1e-9 * np.abs(on).max())
    assert np.abs(off - on).max() > 0.1 * np.abs(on).max()  # not the same screen everywhere


def test_a_ground_layer_is_the_same_in_every_direction():
    _, (on, off) = one_layer_two_directions(0.0, 1.0)
    np.testing.assert_allclose(off, on, rtol=0, atol=1e-12 * np.abs(on).max())


def test_the_science_direction_gains_from_its_own_predictor(tmp_path):
    """§7.1 in small (100 elements, 1" off axis, 15 s of training): the off-axis predictor
    beats the on-axis predictor and the integrator in the science direction."""
    from aopredict.paper import offaxis
    from aopredict.paper.wavefront import WavefrontCase

    case = WavefrontCase()
    small = offaxis.OffAxisCase(train_s=15.0, eval_s=4.0)
    sim = offaxis.simulate(case, small, Pupil(n_across=12))
    skip = 2 * case.order
    rms = {k: np.sqrt(np.mean(np.var(v[skip:], axis=1))) for k, v in sim["science"].items()}
    assert sim["offaxis_filter"].targets
    assert rms["offaxis_predictive"] < rms["onaxis_predictive"] < rms["integrator"]
    assert rms["onaxis_predictive"] / rms["offaxis_predictive"] > 1.05


def test_offaxis_figure_and_keys(tmp_path, monkeypatch):
    from aopredict.paper import offaxis
    from aopredict.paper.wavefront import WavefrontCase

    monkeypatch.setattr(offaxis.OffAxisCase, "quick",
                        classmethod(lambda cls: cls(train_s=6.0, eval_s=2.0)))
    results = {r.key: r.value for r in offaxis.run(WavefrontCase(), tmp_path, quick=True,
                                                      pupil=Pupil(n_across=10))}
    assert (tmp_path / "offaxis_residual.png").stat().st_size > 10_000
    assert {"offaxis_gain", "offaxis_integrator_nm", "offaxis_onaxis_predictive_nm",
            "offaxis_predictive_nm", "offaxis_gain_over_integrator"} <= set(results)
    assert results["offaxis_gain_over_integrator"] > 1
    assert results["offaxis_gain"] > 1


def test_cli_fits_and_evaluates_targets(tmp_path, capsys):
    from aopredict.cli import main

    w, _, y, *_ = known_process(T=2500)
    np.save(tmp_path / "w.npy", w)
    np.save(tmp_path / "y.npy", y)
    out = tmp_path / "f.fits"
    assert main(["fit", str(tmp_path / "w.npy"), "--targets", str(tmp_path / "y.npy"),
                 "--order", "3", "--lag", "2", "-o", str(out)]) == 0
    f = Filter.load(out)
    assert f.targets and f.m_out == 4
    assert "predicts 4 target values" in capsys.readouterr().out
    assert main(["evaluate", str(tmp_path / "w.npy"), "--filter", str(out), "--out",
                 str(tmp_path)]) == 2
    assert "--targets" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "w.npy"), "--filter", str(out), "--targets",
                 str(tmp_path / "y.npy"), "--out", str(tmp_path)]) == 0
    np.save(tmp_path / "short.npy", y[:-5])
    assert main(["fit", str(tmp_path / "w.npy"), "--targets", str(tmp_path / "short.npy"),
                 "--order", "3", "--lag", "2", "-o", str(tmp_path / "g.fits")]) == 2
    assert "frames" in capsys.readouterr().err


def test_lambda_search_from_the_top_finds_the_prior_end_of_two_minima():
    """A held-out curve with least squares at small λ and a better minimum near the prior at
    large λ (as measured off axis at 6 s of training): the plain downhill walk from 1e-6 ends
    at 1e-12; from_top also walks down from the top and finds the other."""
    from aopredict.tuning import search_lambda

    def curve(lam):
        x = np.log10(lam)
        return 60.0 - 6.0 * np.exp(-((x + 12.0) / 3.0) ** 2) - 12.0 * np.exp(-((x - 0.5) / 1.5) ** 2)

    plain, _ = search_lambda(curve)
    both, seen = search_lambda(curve, from_top=True)
    assert plain == pytest.approx(1e-12)
    assert abs(np.log10(both) - 0.5) < 0.3 and len(seen) <= 12
    assert curve(both) < curve(plain)
