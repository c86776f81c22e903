"""§5 in small: a 20 s full-wavefront run (100 elements) gives a predictive gain ≥ 4."""
import numpy as np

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
