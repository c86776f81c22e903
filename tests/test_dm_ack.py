"""The DM acknowledgement (docs/rtc.md): the plant says which commands the DM held for each
WFS frame, and a daemon with ``dm_ack = true`` reconstructs POL from them.

- The plant's acknowledgement is the truth: ``u_applied`` is exactly the blend of the commands
  it names, with commands that came late (discarded) and frames dropped.
- Closed loop, real plant and daemon, no WFS noise, commands made late on purpose (held back
  until after their step was decided): with ``dm_ack`` every valid telemetry POL is the
  open-loop phase to float precision; without it, POL is off at the frames that follow each
  late command (what the ack fixes).
"""
import numpy as np
import pytest
from daemon_run import run_against_daemon

from aopredict import _core
from aopredict.rtc import plant as plant_mod
from aopredict.rtc.config import LoopConfig
from aopredict.rtc.shm_tool import remove_loop

N_ACROSS, RATE_HZ, RUN_S = 8, 1000.0, 3.0
LATE_EVERY = 7  # every 7th answer is held back until its step is decided


def test_ack_word_matches_the_core():
    for newer, older in [(0, 0), (1, 2), (2**32 - 1, 5), (2**32 + 7, 2**40 + 3)]:
        assert plant_mod.ack_word(newer, older) == _core.ack_word(newer, older)
    assert _core.ack_word(5, 9) == 5 | (9 << 32)


@pytest.mark.parametrize("lag", [2.0, 1.5, 3.25])
def test_plant_acknowledges_what_it_applied(lag):
    """Answers delivered in time, late (discarded), or never (dropped frames): applied_nm is
    always (1 − f)·e(held newer) + f·e(held older), from the steps it names."""
    rng = np.random.default_rng(3)
    phase = rng.standard_normal((400, 5)).astype(np.float32)
    plant = plant_mod.Plant(phases_nm=phase, lag=lag, noise_nm=0.0, drop_fraction=0.05, seed=4)
    answer = {}  # step -> the command sent in answer
    pending = []
    i, f = int(np.floor(lag)), lag - np.floor(lag)
    late = 0
    for t in range(400):
        keep = []
        for step, command in pending:  # earlier answers: most now, every 5th once too late
            if step % 5 != 2:
                assert plant.deliver(step, command)
            elif t > step + i:  # its step has been decided: discarded
                assert not plant.deliver(step, command)
                late += 1
            else:
                keep.append((step, command))
        pending = keep
        _, wfs = plant.step(t)
        newer, older = plant.held_steps

        def e(step):
            return np.zeros(5, np.float32) if step < 0 else answer[step]
        assert newer <= max(t - i, -1) and older <= newer
        np.testing.assert_allclose(plant.applied_nm, (1 - f) * e(newer) + f * e(older),
                                   atol=1e-6)
        if wfs is not None:
            answer[t] = rng.standard_normal(5).astype(np.float32)
            pending.append((t, answer[t]))
    assert late > 20 and plant.dropped > 5
    assert plant.discarded_commands == late


class LateStreams(plant_mod.PlantStreams):
    """The plant's streams, holding every LATE_EVERY-th answer back until after the step
    that needed it (so the plant discards it and the DM holds the previous command), and
    remembering each step's WFS frame number."""

    def __init__(self, *args, lag, **kw):
        super().__init__(*args, **kw)
        self.lag, self.t, self.held, self.frame_of_step = lag, -1, [], []

    def publish(self, t, wfs_nm, residual_nm, held_steps=(-1, -1)):
        self.t = t
        frame = super().publish(t, wfs_nm, residual_nm, held_steps)
        self.frame_of_step.append(0 if frame is None else frame)
        return frame

    def poll(self, now_s):
        out = []
        for step, command in super().poll(now_s):
            (self.held if step % LATE_EVERY == 3 else out).append((step, command))
        due = self.t + 1  # the step about to run
        released = [(s, c) for s, c in self.held if due > s + self.lag]
        self.held = [(s, c) for s, c in self.held if due <= s + self.lag]
        return out + released


def run_loop(loop, tmp_path, dm_ack):
    """Integrator loop with late commands: (POL − phase per valid frame, flags, plant stats,
    status)."""
    plant = plant_mod.Plant(loop=loop, n_across=N_ACROSS, rate_hz=RATE_HZ, lag=2.0,
                            noise_nm=0.0, duration_s=RUN_S, seed=5)
    streams = LateStreams(loop, plant.n_wfs, lag=plant.lag)
    config = LoopConfig(name=loop, n_wfs=plant.n_wfs, order=4, lag=2.0, command_clip=20000.0,
                        dm_ack=dm_ack, telemetry_slots=8192)
    try:
        stats, status, values, meta, _ = run_against_daemon(config, plant, streams, tmp_path)
    finally:
        remove_loop(loop)
    step_of = {f: t for t, f in enumerate(streams.frame_of_step) if f}
    steps = np.array([step_of[int(tag)] for tag in meta[:, 3]])
    error = values[:, :plant.n_wfs] - plant.phases_nm[steps]
    return np.abs(error).max(axis=1), meta[:, 5], stats, status


def test_late_commands_leave_pol_exact_with_the_ack(loop, tmp_path):
    invalid = int(_core.FRAME_INVALID)
    unacked = int(_core.FRAME_FLAGS["unacked"])
    err, flags, stats, status = run_loop(loop, tmp_path, dm_ack=True)
    assert stats["late_commands"] >= 0.5 * RUN_S * RATE_HZ / LATE_EVERY, stats
    valid = (flags & invalid) == 0
    assert valid.mean() > 0.99, f"{(~valid).sum()} invalid frames"
    assert status["dm_ack"] == 1 and status["unacked"] == int(np.sum((flags & unacked) != 0))
    assert status["unacked"] <= 0.01 * len(flags)
    # float32 sums of values of a few thousand nm
    assert err[valid].max() < 0.02, f"POL off by up to {err[valid].max():.3g} nm"

    err, flags, stats, status = run_loop(loop, tmp_path, dm_ack=False)
    valid = (flags & invalid) == 0
    assert status["dm_ack"] == 0 and status["unacked"] == 0
    # Without it, each late command leaves the POL of the frame that should have seen it
    # off by e(k) − e(k−1): tens of nm on this 2 µm frozen flow.
    bad = np.sum(err[valid] > 1.0)
    assert bad >= 0.5 * stats["late_commands"], (bad, stats)
