"""§5 in small: a 20 s full-wavefront run must give a predictive gain ≥ 4."""
import numpy as np
import pytest

from aopredict.paper.wavefront import WavefrontCase, simulate, wfe_nm


@pytest.mark.xfail(strict=True, reason=(
    "known open problem: filters trained on this atmosphere fit their training window almost "
    "exactly but fail on the following frames (worse than the integrator); see docs/paper.md"))
def test_twenty_second_wavefront_run_gains_at_least_4():
    sim = simulate(WavefrontCase(train_s=15.0, eval_s=5.0))
    skip = 2 * sim["filter"].order
    integ = np.sqrt(np.mean(wfe_nm(sim["integrator"][skip:]) ** 2))
    pred = np.sqrt(np.mean(wfe_nm(sim["predictive"][skip:]) ** 2))
    assert integ / pred >= 4
