"""The live trainer of local filters (aopredict.rtc.local_trainer) and the telemetry drain
thread of run_live (issue 11, part 1)."""
import threading
import time

import numpy as np
import pytest

import aopredict as ao
from aopredict.gram import row_range
from aopredict.rtc.local_trainer import LocalLiveTrainer, LocalSettings
from aopredict.rtc.trainer import LiveTrainer, _Drain, _rms
from aopredict.sim.atmosphere import FrozenFlowAtmosphere, Layer
from aopredict.sim.pupil import Pupil
from aopredict.stability import check

RATE = 1000.0


def frozen_flow(n_frames, n_across=8, noise_nm=30.0, seed=0):
    """One frozen-flow layer moving 0.3 pitch per frame over an annular pupil, plus white
    noise: (telemetry, positions in pitches)."""
    pupil = Pupil(n_across=n_across)
    layer = Layer(1.0, 0.3 * pupil.pitch_m * RATE, 0.5, 20.0)
    phase = FrozenFlowAtmosphere(pupil, [layer], r0_m=0.2, rate_hz=RATE,
                                 seed=seed).phases_nm(n_frames).astype(np.float64)
    rng = np.random.default_rng(seed + 1)
    return phase + noise_nm * rng.standard_normal(phase.shape), \
        pupil.grid_index[:, ::-1].astype(float)


def feed(trainer, frames, chunk=211):
    out = []
    for k in range(0, len(frames), chunk):
        out += trainer.add(frames[k : k + chunk])
    return out


def feed_judged(trainer, frames):
    """Feed one block at a time; each decision with the integrator's RMS on its check block
    (the newest block when it was made)."""
    out = []
    n = trainer.block_frames
    for k in range(0, len(frames), n):
        for d in trainer.add(frames[k : k + n]):
            check = trainer._blocks[-1].neq
            out.append((d, trainer._residual(check, trainer._identity_filter)))
    return out


def test_running_sums_are_the_patch_normal_equations_of_the_window():
    """After blocks, a break and a window that slides, the running sum holds exactly the
    training blocks' patch normal equations (each recomputed from its frames)."""
    w, xy = frozen_flow(9000, n_across=6)
    m, order, lag = w.shape[1], 3, 2.0
    trainer = LocalLiveTrainer(m, order, lag, positions=xy, rate_hz=RATE, window_blocks=6,
                               short_window_blocks=3, stability_delay_frames=0,
                               stability_gain=0)
    w = np.concatenate([w, w[::-1]])  # 18 blocks: the short sum rebuilt from kept blocks
    feed(trainer, w[:4500])
    trainer.break_sequence()
    feed(trainer, w[4500:])
    blocks = trainer.block_normal_equations()
    assert len(blocks) == 7  # 6 training blocks and the newest
    for total, held in ((trainer.training, blocks[:-1]), (trainer._short, blocks[-4:-1])):
        expected = None
        for b in held:
            expected = trainer._add(expected, b)
        assert total.n_rows == expected.n_rows
        for got, want in zip(total.parts, expected.parts):
            scale = np.abs(want.gram).max()
            np.testing.assert_allclose(got.gram, want.gram, rtol=0, atol=1e-10 * scale)
            np.testing.assert_allclose(got.cross, want.cross, rtol=0, atol=1e-10 * scale)
    # The short window's blocks keep their normal equations, older ones only their frames.
    assert [b.neq is not None for b in trainer._blocks] == [False] * 2 + [True] * 5


def test_refit_matches_the_offline_local_fit_on_the_same_rows():
    """Parity: the trainer's refit at a fixed λ and prior equals fit(neighbourhood=…) on the
    frames of the same training blocks (one unbroken run: block boundaries are exact)."""
    w, xy = frozen_flow(6000, n_across=8)
    m, order, lag = w.shape[1], 4, 2.0
    trainer = LocalLiveTrainer(m, order, lag, positions=xy, rate_hz=RATE,
                               short_window_blocks=0, stability_delay_frames=0,
                               stability_gain=0)
    feed(trainer, w[:6000], chunk=1000)
    n_train = trainer.training.n_rows  # blocks 0..4: frames 0..5000 less the context
    for prior in ("zero", "integrator"):
        settings = LocalSettings(np.full(len(trainer.systems), 1e-3), (prior,) *
                                 len(trainer.systems),
                                 tuple(np.zeros(len(s.outputs), bool) for s in trainer.systems))
        live = trainer._refit(trainer.training, settings)
        offline = ao.fit(w[:5000], order=order, lag=lag, regularization=1e-3, prior=prior,
                         neighbourhood=2.0, positions=xy)
        start, stop = row_range(5000, order, lag)
        assert n_train == stop - start == live.n_train
        np.testing.assert_allclose(live.coefficients, offline.coefficients, rtol=1e-6,
                                   atol=1e-9)


def test_publishes_local_filters_that_beat_the_integrator_and_are_stable():
    """Frozen flow, 100 elements: local filters are published within a few blocks; each beats
    the integrator on its held-out block, passes the stability check under ±0.5 frame and ±20%
    gain, and the last one beats the integrator on fresh data by more than 2×."""
    w, xy = frozen_flow(16000, n_across=12)
    m, order, lag = w.shape[1], 6, 2.0
    trainer = LocalLiveTrainer(m, order, lag, positions=xy, rate_hz=RATE, pol_delay=2.0,
                               retune_every=3)
    judged = feed_judged(trainer, w[:14000])
    published = [(d, base) for d, base in judged if d.published]
    assert published and published[0][0].block <= 4
    assert trainer.n_tunings >= 3  # retuned every third decision
    integrator = ao.Filter.identity(m, order, lag)
    for d, base in published:
        assert d.filter.is_local and d.filter.radius == 2.0
        assert d.residual_rms < base
        assert d.stability is not None and d.stability.stable
    last = trainer.current
    assert last.is_local and check(last, 2.0).stable
    fresh = w[14000:]
    rows = slice(order - 1, len(fresh) - 2)
    pred = last.predict(fresh)[rows]
    target = fresh[order + 1:]
    held = np.sqrt(np.mean((pred - target[: len(pred)]) ** 2))
    base = np.sqrt(np.mean((integrator.predict(fresh)[rows] - target[: len(pred)]) ** 2))
    assert held < base / 2, (held, base)


def test_residuals_of_filters_outside_the_local_structure_come_from_the_frames():
    """A dense filter's held-out residual (a filter found in the channel) is computed by a
    prediction pass over the block's frames; it equals the dense normal equations' value. The
    identity and a filter inside the neighbourhoods are taken into the local form exactly."""
    w, xy = frozen_flow(3000, n_across=6)
    m, order, lag = w.shape[1], 3, 2.0
    trainer = LocalLiveTrainer(m, order, lag, positions=xy, rate_hz=RATE)
    feed(trainer, w)
    block = trainer.block_normal_equations()[-1]
    rng = np.random.default_rng(0)
    dense = ao.Filter(0.1 * rng.standard_normal((m, order * m)), order, lag)
    dense_trainer = LiveTrainer(m, order, lag, rate_hz=RATE)
    feed(dense_trainer, w)
    expected = _rms(dense_trainer.block_normal_equations()[-1], dense.matrix)
    assert trainer._residual(block, dense) == pytest.approx(expected, rel=1e-9)
    assert not trainer._localised(dense).is_local
    identity = trainer._localised(ao.Filter.identity(m, order, lag))
    assert identity.is_local
    np.testing.assert_array_equal(identity.dense().matrix, ao.Filter.identity(m, order, lag).matrix)
    assert trainer._residual(block, identity) == pytest.approx(
        _rms(dense_trainer.block_normal_equations()[-1], identity.dense().matrix), rel=1e-9)
    trainer.set_current(ao.Filter.identity(m, order, lag))
    assert trainer.current.is_local


def test_never_publishes_a_filter_that_loses_to_the_integrator():
    """Random walks (the integrator is the best linear predictor): every published filter beat
    the integrator on its held-out block (by less than 2%: it is the best predictor there),
    and some candidates are refused."""
    rng = np.random.default_rng(4)
    _, xy = frozen_flow(10, n_across=6)
    m, order, lag = len(xy), 3, 2.0
    w = np.cumsum(rng.standard_normal((12000, m)), axis=0)
    trainer = LocalLiveTrainer(m, order, lag, positions=xy, rate_hz=RATE, pol_delay=2.0)
    judged = feed_judged(trainer, w)
    assert len(judged) == 12
    for d, base in judged:
        if d.published and d.filter.method != "identity":
            assert d.residual_rms < base, d.reason
            # The integrator is the best predictor of a random walk: a filter can beat it on
            # one held-out block by chance only, and by little.
            assert d.residual_rms > 0.98 * base
    assert any(d.filter is not None and not d.published for d, _ in judged)


def test_constructor_refusals():
    _, xy = frozen_flow(10, n_across=6)
    m = len(xy)
    with pytest.raises(ValueError, match="shape"):
        LocalLiveTrainer(m, 3, 2.0, positions=xy[:-1])
    with pytest.raises(ValueError, match="retune_every"):
        LocalLiveTrainer(m, 3, 2.0, positions=xy, retune_every=0)
    with pytest.raises(ValueError, match="radius"):
        LocalLiveTrainer(m, 3, 2.0, positions=xy, radius=-1.0)
    with pytest.raises(ValueError, match="NaN"):
        LocalLiveTrainer(m, 3, 2.0, positions=np.full_like(xy, np.nan))


class FakeRing:
    """A telemetry ring of `slots` frames that the test writes (meta: frame, time, source,
    tag, aux, flags); `fail` makes read_range raise."""

    def __init__(self, n=4, slots=64):
        self.n, self.slots = n, slots
        self.frame_counter = 0
        self.fail = False
        self._data = np.zeros((slots, n), np.float32)
        self._lock = threading.Lock()

    def write(self, count):
        with self._lock:
            for _ in range(count):
                self.frame_counter += 1
                self._data[self.frame_counter % self.slots] = self.frame_counter

    def read_range(self, first, last):
        if self.fail:
            raise OSError("segment gone")
        with self._lock:
            first = max(first, self.frame_counter - self.slots + 1)
            ids = np.arange(first, last + 1)
            frames = self._data[ids % self.slots].copy()
        meta = np.zeros((len(ids), 6))
        meta[:, 0] = ids
        return frames, meta


def drained(drain, ring, total_frames, timeout_s=10.0):
    """Wait until the drain has read every frame written; then everything it queued."""
    deadline = time.monotonic() + timeout_s
    while drain._cursor <= total_frames and time.monotonic() < deadline:
        time.sleep(0.002)
    return drain.take()


def test_drain_keeps_reading_while_the_consumer_is_busy():
    """The consumer takes nothing while 8 rings' worth of frames are written (a long solve):
    the drain thread still gets every frame, in order, handed over as one joined chunk."""
    ring = FakeRing(slots=64)
    drain = _Drain(ring, 1, 0.001, max_frames=10_000)
    drain.start()
    try:
        for _ in range(50):  # 500 frames, each batch read before the ring wraps
            ring.write(10)
            deadline = time.monotonic() + 10
            while drain._cursor <= ring.frame_counter and time.monotonic() < deadline:
                time.sleep(0.001)
        items = drained(drain, ring, 500)
    finally:
        drain.stop()
    assert len(items) == 1 and not isinstance(items[0], int), items
    np.testing.assert_array_equal(items[0][0][:, 0], np.arange(1, 501))
    np.testing.assert_array_equal(items[0][1][:, 0], np.arange(1, 501))


def test_drain_counts_frames_overwritten_in_the_ring():
    """The drain starts behind by more than the ring: the frames it can no longer read are
    one lost count, before the frames that follow."""
    ring = FakeRing(slots=64)
    ring.write(200)
    drain = _Drain(ring, 1, 0.001, max_frames=10_000)
    drain.start()
    try:
        items = drained(drain, ring, 200)
    finally:
        drain.stop()
    assert isinstance(items[0], int)
    frames = items[1][0][:, 0]
    assert items[0] + len(frames) == 200 and frames[0] == items[0] + 1
    np.testing.assert_array_equal(frames, np.arange(items[0] + 1, 201))


def test_drain_bounds_its_queue_and_counts_what_it_drops():
    """Beyond max_frames, the oldest frames are dropped (the oldest rows of a chunk too) and
    reported as lost frames, in order, so that the trainer breaks its sequence there."""
    ring = FakeRing(slots=1000)
    drain = _Drain(ring, 1, 0.001, max_frames=100)
    drain.start()
    try:
        for _ in range(30):
            ring.write(10)
            deadline = time.monotonic() + 10
            while drain._cursor <= ring.frame_counter and time.monotonic() < deadline:
                time.sleep(0.001)
        ring.write(150)  # one chunk larger than the bound: its oldest 50 rows go
        items = drained(drain, ring, 450)
    finally:
        drain.stop()
    assert isinstance(items[0], int) and items[0] == 350
    frames = np.concatenate([f for f, _ in items[1:]])
    np.testing.assert_array_equal(frames[:, 0], np.arange(351, 451))


def test_drain_hands_its_error_to_the_consumer():
    ring = FakeRing()
    ring.fail = True
    drain = _Drain(ring, 1, 0.001, max_frames=100)
    drain.start()
    ring.write(5)
    drain._thread.join(5)
    with pytest.raises(RuntimeError, match="segment gone"):
        drain.take()
    drain.stop()
