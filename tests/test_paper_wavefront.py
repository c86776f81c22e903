"""§5 in small: a 20 s full-wavefront run (100 elements) gives a predictive gain ≥ 4."""
import numpy as np
import pytest

from aopredict.paper.wavefront import WavefrontCase, simulate, wfe_nm
from aopredict.sim.pupil import Pupil


def test_twenty_second_wavefront_run_gains_at_least_4():
    sim = simulate(WavefrontCase(train_s=15.0, eval_s=5.0), pupil=Pupil(n_across=12))
    skip = 2 * sim["filter"].order
    integ = np.sqrt(np.mean(wfe_nm(sim["integrator"][skip:]) ** 2))
    pred = np.sqrt(np.mean(wfe_nm(sim["predictive"][skip:]) ** 2))
    # The paper's 2 µm input, 2-frame lag and 1.51 nm noise; its integrator gives 35.3 nm.
    assert 20 < integ < 60
    assert integ / pred >= 4


def test_small_case_high_contrast_gains(tmp_path):
    """§6 in small: the loop's residuals through the coronagraph (100 elements, 5 s)."""
    from aopredict.paper import hci

    sim = simulate(WavefrontCase(train_s=15.0, eval_s=5.0), pupil=Pupil(n_across=12))
    skip = 2 * sim["filter"].order
    results, _ = hci.run(sim["integrator"][skip:], sim["predictive"][skip:], sim["pupil"],
                         tmp_path, quick=True, progress=False)
    got = {r.key: r.value for r in results}
    assert got["hci_raw_contrast_gain_2_5_lod"] >= 10
    assert got["hci_contrast_noise_gain_2_lod"] >= 10
    assert got["decorrelation_time_ratio"] >= 3


def test_small_case_local_filters_figure_and_keys(tmp_path, monkeypatch):
    """§5.2 in small: the residual-against-R figure and the local_* keys of results.json."""
    from aopredict.paper import local

    monkeypatch.setattr(local, "SHORT_TRAIN_S", 5.0)
    case = WavefrontCase(train_s=10.0, eval_s=3.0)
    sim = simulate(case, pupil=Pupil(n_across=10))
    results = {r.key: r.value for r in local.run(case, sim, tmp_path, quick=True)}
    assert (tmp_path / "wavefront_local_radius.png").stat().st_size > 10_000
    assert set(results) == {"local_residual_nm", "local_to_dense_60s", "local_to_dense_15s",
                            "local_fit_s"}
    assert results["local_to_dense_15s"] < 1.0  # 5 s of training: local beats dense
    assert results["local_to_dense_60s"] < 1.1


def test_small_case_hybrid_figure_and_keys(tmp_path, monkeypatch):
    """§7.2 in small: EOF, the hybrid toward the frozen flow and the integrator against
    training length (76 elements, 2 and 4 s): the figure, the keys, and a hybrid no worse
    than the integrator."""
    from aopredict.paper import hybrid

    monkeypatch.setattr(hybrid, "QUICK_TRAIN_S", (2.0, 4.0))
    monkeypatch.setattr(hybrid, "EVAL_S", 2.0)
    results = {r.key: r.value for r in hybrid.run(WavefrontCase(), tmp_path, quick=True,
                                                   pupil=Pupil(n_across=10))}
    assert (tmp_path / "hybrid_training_length.png").stat().st_size > 10_000
    assert {"hybrid_short_training_gain", "hybrid_2s_nm", "hybrid_4s_nm", "hybrid_eof_2s_nm",
            "hybrid_integrator_nm"} <= set(results)
    for s in ("2s", "4s"):
        assert results[f"hybrid_{s}_nm"] <= 1.02 * results["hybrid_integrator_nm"]
    expected = min(min(results[f"hybrid_eof_{s}_nm"], results["hybrid_integrator_nm"])
                   / results[f"hybrid_{s}_nm"] for s in ("2s", "4s"))
    assert results["hybrid_short_training_gain"] == pytest.approx(expected)
