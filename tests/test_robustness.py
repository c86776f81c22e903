"""aopredict robustness (issue 9, point 7) on a small loop: the keys, a deployed filter that
passes the stability check, stable ranges that contain the nominal model, strict JSON."""
import json

import numpy as np
import pytest

from aopredict import robustness
from aopredict.robustness import study
from aopredict.robustness.case import RobustnessCase, deployed_filter, phases_nm
from aopredict.stability import check

SMALL = RobustnessCase(n_across=6, order=4, train_s=3.0, eval_s=1.0)


def test_stable_range_is_contiguous_around_zero():
    errors = [-0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3]
    assert study._stable_range(errors, [0, 1, 1, 1, 1, 0, 1]) == [-0.2, 0.1]
    assert study._stable_range(errors, [1, 1, 1, 0, 1, 1, 1]) == [0.0, 0.0]
    assert study._stable_range(errors, [1] * 7) == [-0.3, 0.3]


def test_deployed_filter_passes_the_check_or_is_the_integrator():
    phase = phases_nm(SMALL, 3000)
    pol = phase + np.random.default_rng(0).normal(0, SMALL.noise_nm, phase.shape)
    filt, how = deployed_filter(pol.astype(np.float32), SMALL)
    assert filt.method == "identity" or check(filt, SMALL.pol_delay).stable, how


def test_run_writes_every_key(tmp_path, monkeypatch):
    monkeypatch.setattr(robustness, "DELAY_ERRORS", np.array([-0.6, -0.3, 0.0, 0.3, 0.6]))
    monkeypatch.setattr(robustness, "GAINS", np.array([0.6, 1.0, 1.4]))
    monkeypatch.setattr(robustness, "NOISE_NM", (1.51, 15.0))
    monkeypatch.setattr(robustness, "TRAIN_S", (1.0, 3.0))
    monkeypatch.setattr(robustness, "WIND_RUN_S", 12.0)
    results = robustness.run(tmp_path, case=SMALL)
    saved = json.loads((tmp_path / "results.json").read_text())  # strict JSON
    json.loads((tmp_path / "results_detail.json").read_text())
    for key in ("stable_delay_error_frames", "stable_gain_error", "min_gain_short_training",
                "gain_by_noise", "wind_change_min_gain", "wind_change_worse_than_integrator_s",
                "unchecked_stable_delay_error_frames", "gain_at_nominal"):
        assert key in saved
    lo, hi = results["stable_delay_error_frames"]
    assert lo <= 0 <= hi
    glo, ghi = results["stable_gain_error"]
    assert glo <= 0 <= ghi
    # Never worse than the integrator over the training lengths (within the run's noise).
    assert results["min_gain_short_training"] > 0.95
    assert (tmp_path / "robustness_model_errors.png").stat().st_size > 0
    assert (tmp_path / "robustness_gain.png").stat().st_size > 0
    assert (tmp_path / "robustness_wind_change.png").stat().st_size > 0
    assert saved["wind_change_min_gain"] > 0 and saved["wind_change_worse_than_integrator_s"] >= 0
    assert "stable delay error" in (tmp_path / "results.md").read_text()


def test_live_trainer_keeps_the_gain_through_a_wind_change():
    """A small loop (6 elements across, where prediction gains little) through a 90° turn and
    a doubling of the wind: the live trainer publishes, and its filters never lose to the
    integrator for more than a second (the gain target is the 5-minute live run of
    docs/robustness.md)."""
    from aopredict.robustness import wind
    r = wind.wind_change(SMALL, 16.0)
    assert r["change"]["rotation_deg"] == pytest.approx(90.0)
    assert r["published_blocks"], "nothing published"
    assert r["gain"] >= 0.99, r["gain"]
    assert r["worse_than_integrator_s"] <= 1.0, r["worse_than_integrator_s"]
