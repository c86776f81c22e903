"""Frame drops in the closed loop: the real plant (IM = identity) and the real daemon.

A predictive filter is fitted offline on the plant's open-loop phase (POL = phase + WFS noise:
what the daemon's POL reconstruction gives with IM = CM = identity and pol_delay = lag),
saved as a FITS Filter, and the daemon starts on it (``[matrices] filter``, frame_clock
"tag": it counts frames by the plant's step index, so it sees the frames the camera lost).
The loop then runs twice on the same atmosphere and noise (same seed): without drops and
with 1 % of the WFS frames dropped by the plant.

Issue 8's requirement: with 1 % drops the true residual stays within 10 % of the residual
without drops. Besides, the daemon must see every drop: every telemetry frame after a
dropped step carries the ``gap`` flag, and its gap / missed counters add up.
"""
import numpy as np
import pytest
from daemon_run import run_against_daemon

from aopredict import Filter, _core, fit
from aopredict.rtc import plant as plant_mod
from aopredict.rtc.config import LoopConfig
from aopredict.rtc.shm_tool import remove_loop
from aopredict.sim.atmosphere import rms_nm

N_ACROSS, ORDER, LAG = 10, 6, 2.0  # 76 elements
RATE_HZ, RUN_S, SETTLE_S = 1000.0, 9.0, 1.5
DROP_FRACTION, SEED = 0.01, 7
GAP = _core.FRAME_FLAGS["gap"]


class RecordingStreams(plant_mod.PlantStreams):
    """The plant's streams, remembering every step's wfs frame number (0: dropped) and
    true residual (the truth ring holds only 64)."""

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.frame_of_step, self.residuals = [], []

    def publish(self, t, wfs_nm, residual_nm, held_steps=(-1, -1)):
        frame = super().publish(t, wfs_nm, residual_nm, held_steps)
        self.frame_of_step.append(0 if frame is None else frame)
        self.residuals.append(np.array(residual_nm, dtype=np.float32))
        return frame


@pytest.fixture(scope="module")
def filter_file(tmp_path_factory):
    """The predictive filter, fitted on 6 s of another atmosphere (seed 101) plus WFS noise."""
    train = plant_mod.Plant(n_across=N_ACROSS, rate_hz=RATE_HZ, duration_s=6.0, seed=101)
    pol = train.phases_nm + train.noise(train.phases_nm.shape)
    fitted = fit(pol, order=ORDER, lag=LAG)
    path = tmp_path_factory.mktemp("drops") / "predictive.fits"
    Filter(fitted.matrix, ORDER, LAG, regularization=fitted.regularization,
           n_train=fitted.n_train, pol_delay=LAG).save(path)
    return path


def closed_loop(loop, tmp_path, filter_file, drop_fraction):
    """Plant + daemon for RUN_S; (residuals (T, n), frame_of_step, plant stats, final
    status, telemetry meta)."""
    plant = plant_mod.Plant(loop=loop, n_across=N_ACROSS, rate_hz=RATE_HZ, lag=LAG,
                            duration_s=RUN_S, seed=SEED, drop_fraction=drop_fraction)
    streams = RecordingStreams(loop, plant.n_wfs)  # creates wfs: the daemon starts on it
    config = LoopConfig(name=loop, n_wfs=plant.n_wfs, order=ORDER, lag=LAG, command_clip=20000.0,
                        frame_clock="tag", telemetry_slots=16384, filter=filter_file)
    stats, status, _, meta, err = run_against_daemon(config, plant, streams, tmp_path)
    assert "filter=" in err and "identity" not in err.split("filter=", 1)[1].split()[0]
    return np.array(streams.residuals), np.array(streams.frame_of_step), stats, status, meta


def test_one_percent_drops_keep_the_residual_and_are_all_flagged(loop, tmp_path, filter_file):
    """What a broken daemon would do to fail:
    * treat a gap as a reset, or fill the missed frames' POL with zeros: the predictor's
      history is wrong for `order` frames after each drop and the residual grows far beyond
      10 % (an offline emulation of this loop: x14 for a reset, x11 for zeros, against
      +0.6 % for the interpolation). Ignoring the drops (history shifted by a frame, as with
      frame_clock "stream") costs only ~1 % on this smooth frozen flow: the flag and counter
      checks below catch that one (measured: they fail with frame_clock "stream");
    * miss a drop (count frames on the WFS stream instead of the tag, or lose the flag):
      a telemetry frame after a dropped step without the gap flag, missed < dropped;
    * flag gaps that are not there: a gap flag without a hole in the steps."""
    runs = {}
    for p in (0.0, DROP_FRACTION):
        runs[p] = closed_loop(loop, tmp_path, filter_file, p)
        remove_loop(loop)  # the next run starts on fresh segments
    window = slice(int(SETTLE_S * RATE_HZ), None)
    rms = {p: rms_nm(r[0][window], remove_piston=True) for p, r in runs.items()}
    stats = {p: r[2] for p, r in runs.items()}
    report = (f"residual {rms[0.0]:.2f} nm without drops, {rms[DROP_FRACTION]:.2f} nm with "
              f"{100 * DROP_FRACTION:g} % ({stats[DROP_FRACTION]['dropped']} dropped); ratio "
              f"{rms[DROP_FRACTION] / rms[0.0]:.4f}; late commands {stats[0.0]['late_commands']} / "
              f"{stats[DROP_FRACTION]['late_commands']}; daemon missed "
              f"{runs[0.0][3]['missed_frames']:.0f} / {runs[DROP_FRACTION][3]['missed_frames']:.0f}")
    print(report)
    # The loop is closed and predictive: far below the 2000 nm input.
    assert rms[0.0] < 100.0, report
    assert rms[DROP_FRACTION] <= 1.10 * rms[0.0], report

    for p, (_, frame_of_step, st, status, meta) in runs.items():
        step_of = {int(f): t for t, f in enumerate(frame_of_step) if f}
        steps = np.array([step_of[int(tag)] for tag in meta[:, 3]])
        flags = meta[:, 5]
        assert len(steps) == status["frames"], "the telemetry ring must hold the whole run"
        assert np.all(np.diff(steps) >= 1), "telemetry steps out of order"
        jump = np.diff(steps)
        gap = (flags[1:] & GAP) != 0
        # The gap flag marks exactly the frames after a hole in the steps (plant drops and
        # frames the daemon itself missed), and nothing else.
        assert np.array_equal(gap, jump > 1), (
            f"p={p}: gap flag without a hole at steps {steps[1:][gap & (jump == 1)][:10]}, "
            f"hole without the flag at steps {steps[1:][~gap & (jump > 1)][:10]}")
        assert not flags[0] & GAP
        # Every telemetry frame that follows a plant-dropped step has the flag.
        dropped = np.flatnonzero(frame_of_step == 0)
        dropped = dropped[(dropped > steps[0]) & (dropped < steps[-1])]
        handled = set(steps.tolist())
        after = [int(d) + 1 for d in dropped if int(d) + 1 in handled]
        index = {int(t): i for i, t in enumerate(steps)}
        unflagged = [t for t in after if not flags[index[t]] & GAP]
        assert not unflagged, f"telemetry after dropped steps without the gap flag: {unflagged[:10]}"
        assert len(after) >= 0.5 * len(dropped)  # most steps after a drop were answered
        assert st["dropped"] == (0 if p == 0 else len(np.flatnonzero(frame_of_step == 0)))
        # Counters: missed frames and gaps are the holes the telemetry shows, and cover every
        # drop the daemon could see (it may miss frames of its own on a busy machine).
        assert status["missed_frames"] == int(np.sum(jump - 1))
        assert status["gaps"] == int(np.sum(jump > 1))
        assert status["missed_frames"] >= len(dropped)
        own = status["missed_frames"] - len(dropped)
        runs_of_drops = int(np.sum(np.diff(np.concatenate(([-2], dropped))) > 1)) if len(dropped) else 0
        assert status["gaps"] >= runs_of_drops - own
    assert stats[DROP_FRACTION]["dropped"] > 0.5 * DROP_FRACTION * RUN_S * RATE_HZ
