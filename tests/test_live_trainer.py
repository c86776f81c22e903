"""The live trainer (aopredict.rtc.trainer): block accumulation, checks and publication."""

import numpy as np
import pytest

from aopredict.filter import Filter
from aopredict.gram import normal_equations, row_range
from aopredict.rtc.trainer import LiveTrainer, contiguous_runs
from aopredict.solve import solve
from aopredict.training import fit_normal_equations
from aopredict.tuning import search_lambda

RATE = 1000.0


def oscillators(n_frames, m, seed=0, noise=0.1):
    """Damped AR(2) oscillators (vibration-like, §4) mixed over m values, plus white noise.

    Returns the measured telemetry and the noiseless signal, both (n_frames, m).
    """
    rng = np.random.default_rng(seed)
    r = 0.995
    theta = rng.uniform(0.1, 0.4, m)
    a1, a2 = 2 * r * np.cos(theta), -r * r
    e = rng.standard_normal((n_frames, m))
    x = np.zeros((n_frames, m))
    for t in range(2, n_frames):
        x[t] = a1 * x[t - 1] + a2 * x[t - 2] + e[t]
    mix, _ = np.linalg.qr(rng.standard_normal((m, m)))
    signal = x @ mix
    return signal + noise * signal.std() * rng.standard_normal(signal.shape), signal


def ar1(n_frames, m, a, seed=0):
    """Independent AR(1) values x(t+1) = a x(t) + e, unit innovations, (n_frames, m)."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal((n_frames, m))
    x = np.zeros((n_frames, m))
    for t in range(1, n_frames):
        x[t] = a * x[t - 1] + e[t]
    return x


def feed(trainer, frames, chunk=137):
    """Add frames in uneven chunks, as the shm glue does; all decisions."""
    out = []
    for k in range(0, len(frames), chunk):
        out += trainer.add(frames[k : k + chunk])
    return out


def neq_of(frames, m, order, lag):
    start, stop = row_range(len(frames), order, lag)
    return normal_equations(frames, m, order, lag, start, stop)


def assert_neq_close(a, b, rtol=1e-11):
    scale = np.abs(b.gram).max()
    assert a.n_rows == b.n_rows
    np.testing.assert_allclose(a.gram, b.gram, rtol=0, atol=rtol * scale)
    np.testing.assert_allclose(a.cross, b.cross, rtol=0, atol=rtol * scale)
    np.testing.assert_allclose(a.target_power, b.target_power, rtol=rtol)


def prediction_rms(filt, telemetry, truth):
    """RMS error of filt's lag-ahead prediction of the noiseless signal."""
    lag = int(filt.lag)
    pred = filt.predict(telemetry)[:-lag]
    return float(np.sqrt(np.nanmean((pred - truth[lag:]) ** 2)))


def test_publishes_within_a_few_blocks_and_beats_the_integrator_on_fresh_data():
    m, order, lag = 12, 6, 2.0
    w, truth = oscillators(8000, m)
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE, block_s=1.0)
    decisions = feed(trainer, w[:6000])
    assert [d.block for d in decisions] == list(range(6))
    assert all(d.filter is None and "collecting" in d.reason for d in decisions[:3])
    published = [d for d in decisions if d.published]
    assert published and published[0].block <= 4
    for d in published:
        assert d.residual_rms < d.current_rms and d.lam > 0 and d.noise_gain > 0
        assert d.filter is not None and d.solve_s > 0
    assert trainer.current is published[-1].filter

    fresh, fresh_truth = w[6000:], truth[6000:]
    baseline = prediction_rms(Filter.identity(m, order, lag), fresh, fresh_truth)
    trained = prediction_rms(trainer.current, fresh, fresh_truth)
    assert trained < baseline / 2, (trained, baseline)
    # The logged residual is the held-out error on the newest block, in the input units.
    d = published[-1]
    block = w[(d.block * 1000) - trainer.context : (d.block + 1) * 1000]
    pred = d.filter.predict(block)[order - 1 : -2]
    direct = np.sqrt(np.mean((pred - block[order - 1 + 2 :]) ** 2))
    assert d.residual_rms == pytest.approx(direct, rel=1e-9)


def test_first_solve_tunes_on_the_block_before_the_newest_and_refits_on_all_training_blocks():
    m, order, lag = 10, 4, 2.0
    w, _ = oscillators(4000, m, seed=8, noise=3.0)
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE)
    [d] = [d for d in feed(trainer, w) if d.filter is not None]  # block 3
    c = trainer.context
    fit_part, tune_part = neq_of(w[:2000], m, order, lag), neq_of(w[2000 - c : 3000], m, order, lag)
    lam = search_lambda(lambda x: np.sum(tune_part.residual_power(solve(fit_part, x, None))))[0]
    assert 1e-12 < lam < 100.0  # an interior choice: the held-out residual decides
    assert d.lam == pytest.approx(lam, rel=1e-6)
    expected = fit_normal_equations(neq_of(w[:3000], m, order, lag), lam)
    np.testing.assert_allclose(d.filter.matrix, expected.matrix, rtol=0, atol=1e-9)


@pytest.mark.parametrize("lag", [2.0, 1.5])
def test_block_normal_equations_sum_to_those_of_the_whole_sequence(lag):
    m, order, block = 5, 4, 200
    w = np.random.default_rng(1).standard_normal((7 * block, m)).cumsum(axis=0)
    trainer = LiveTrainer(m, order, lag, rate_hz=block, block_s=1.0, window_blocks=100,
                          min_train_blocks=2)
    feed(trainer, w, chunk=37)
    blocks = trainer.block_normal_equations()
    assert len(blocks) == 7
    total = blocks[0]
    for b in blocks[1:]:
        total = total + b
    whole = neq_of(w, m, order, lag)
    assert_neq_close(total, whole)
    # The training sum is everything but the newest block.
    assert_neq_close(trainer.training + blocks[-1], whole)


def test_sliding_window_sum_matches_a_direct_sum():
    m, order, lag, block, window = 4, 3, 1.0, 150, 3
    w = np.random.default_rng(2).standard_normal((11 * block, m))
    trainer = LiveTrainer(m, order, lag, rate_hz=block, block_s=1.0, window_blocks=window,
                          min_train_blocks=2)
    for k in range(11):  # checks the add/subtract/restart cycle after every block
        trainer.add(w[k * block : (k + 1) * block])
        held = trainer.block_normal_equations()
        assert len(held) == min(k + 1, window + 1)
        if k >= 1:
            first = max(0, k - window) * block - (trainer.context if k > window else 0)
            direct = neq_of(w[first : k * block], m, order, lag)
            assert_neq_close(trainer.training, direct)


def test_break_sequence_drops_only_the_rows_that_straddle_the_gap():
    m, order, lag = 3, 4, 2.0
    rng = np.random.default_rng(3)
    a, b = rng.standard_normal((350, m)), rng.standard_normal((450, m))
    trainer = LiveTrainer(m, order, lag, rate_hz=800, block_s=1.0, min_train_blocks=2)
    assert trainer.add(a) == []
    trainer.break_sequence()
    [decision] = trainer.add(b)
    assert "collecting" in decision.reason
    [got] = trainer.block_normal_equations()
    expected = neq_of(a, m, order, lag) + neq_of(b, m, order, lag)
    assert got.n_rows == (350 - trainer.context) + (450 - trainer.context)
    assert_neq_close(got, expected)
    # Without the break the same frames give the rows across the boundary too.
    joined = LiveTrainer(m, order, lag, rate_hz=800, block_s=1.0, min_train_blocks=2)
    joined.add(np.vstack([a, b]))
    assert joined.block_normal_equations()[0].n_rows == got.n_rows + trainer.context


def test_nan_frames_are_refused_without_changing_the_state():
    m, order, lag = 6, 3, 2.0
    w, _ = oscillators(3000, m, seed=4)
    clean = LiveTrainer(m, order, lag, rate_hz=RATE)
    dirty = LiveTrainer(m, order, lag, rate_hz=RATE)
    feed(clean, w)
    feed(dirty, w[:1500])
    bad = w[1500:1600].copy()
    bad[17, 2] = np.nan
    with pytest.raises(ValueError, match="frame 17 of 100 holds NaN"):
        dirty.add(bad)
    feed(dirty, w[1500:])
    for x, y in zip(clean.block_normal_equations(), dirty.block_normal_equations()):
        assert_neq_close(x, y, rtol=0)


def test_overflowing_block_is_refused_and_does_not_poison_later_solves():
    m, order, lag = 8, 4, 2.0
    w, _ = oscillators(9000, m, seed=5)
    w[3000:4000] *= 1e160  # finite, but squares overflow
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE, window_blocks=4)
    decisions = feed(trainer, w)
    bad = [d for d in decisions if "not finite" in d.reason]
    assert [d.block for d in bad] == [3, 4]  # the block and the next (its carried frames)
    assert not any(d.published for d in bad)
    later = [d for d in decisions if d.block >= 5 and d.filter is not None]
    assert later and all(np.isfinite(d.filter.matrix).all() for d in later)
    assert any(d.published for d in later)


def test_noise_gain_limit_refuses_and_keeps_the_filter_in_use():
    m, order, lag = 8, 4, 2.0
    w, _ = oscillators(6000, m, seed=6)
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE, noise_gain_max=1e-3)
    decisions = [d for d in feed(trainer, w) if d.filter is not None]
    assert decisions
    for d in decisions:
        assert not d.published
        assert "noise gain" in d.reason and d.noise_gain > 1e-3
    np.testing.assert_array_equal(trainer.current.matrix,
                                  Filter.identity(m, order, lag).matrix)


def test_candidate_not_better_than_the_optimal_filter_in_use_is_refused():
    """AR(1): x(t+1) = a x(t) + e. The exact one-step predictor a·x(t) is optimal, so a filter
    estimated from a few seconds can only lose to it on fresh data (by a wide margin: estimation
    error over m·order coefficients); the same trainer starting from the integrator publishes."""
    m, order, lag, a = 16, 2, 1.0, 0.6
    w = ar1(7000, m, a, seed=7)
    optimal = np.zeros((m, order * m))
    optimal[:, :m] = a * np.eye(m)
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE,
                          current=Filter(optimal, order, lag))
    decisions = [d for d in feed(trainer, w) if d.filter is not None]
    assert len(decisions) == 4
    for d in decisions:
        assert not d.published and "not better than the filter in use" in d.reason
        assert d.residual_rms > d.current_rms
    assert trainer.current.matrix[0, 0] == a

    control = LiveTrainer(m, order, lag, rate_hz=RATE)
    assert any(d.published for d in feed(control, w))


def test_constructor_checks():
    with pytest.raises(ValueError, match="longer than"):
        LiveTrainer(4, 12, 2.0, rate_hz=10, block_s=1.0)
    with pytest.raises(ValueError, match="min_train_blocks"):
        LiveTrainer(4, 2, 1.0, min_train_blocks=1)
    with pytest.raises(ValueError, match="trainer needs"):
        LiveTrainer(4, 2, 1.0, current=Filter.identity(5, 2, 1.0))
    with pytest.raises(ValueError, match="shape"):
        LiveTrainer(4, 2, 1.0).add(np.zeros((3, 5)))


def test_contiguous_runs_split_at_skipped_tags_and_non_finite_frames():
    v = np.arange(16, dtype=float).reshape(8, 2)
    v[5, 1] = np.inf
    tags = np.array([10, 11, 12, 14, 15, 16, 17, 18])
    runs = contiguous_runs(v, tags, last_tag=9)
    assert [(r[:, 0].tolist(), broken) for r, broken in runs] == [
        ([0.0, 2.0, 4.0], False), ([6.0, 8.0], True), ([12.0, 14.0], True)]
    first = contiguous_runs(v[:2], tags[:2], last_tag=7)
    assert [broken for _, broken in first] == [True]
    assert [broken for _, broken in contiguous_runs(v[:2], tags[:2], None)] == [False]
    assert contiguous_runs(v[:0], tags[:0], 3) == []


def _core_with_shm():
    try:
        from aopredict import _core
    except ImportError:
        return None
    return _core if hasattr(_core, "shm_inspect") and hasattr(_core.ShmReader, "read_range") \
        else None


@pytest.mark.skipif(_core_with_shm() is None, reason="compiled core without read_range/shm_inspect")
def test_run_live_reads_the_ring_and_publishes_through_the_filter_channel(tmp_path):
    import os
    import threading

    from aopredict.rtc.status import STATUS_FIELDS
    from aopredict.rtc.trainer import run_live

    core = _core_with_shm()
    loop = f"test_live_{os.getpid()}"
    n_wfs, n_act, order, lag = 8, 3, 4, 2.0
    w, _ = oscillators(6000, n_wfs, seed=9)
    w[4200, 3] = np.nan  # a bad frame: dropped, the sequence broken around it
    tags = np.arange(1, 6001)
    tags[3000:] += 5  # five WFS frames never answered
    try:
        status = core.ShmWriter(loop, "status", len(STATUS_FIELDS), 8, dtype="float64")
        values = dict.fromkeys(STATUS_FIELDS, 0.0)
        values.update(rate_hz=250.0, lag=lag, order=order)
        status.write(np.array([values[k] for k in STATUS_FIELDS]))
        tele = core.ShmWriter(loop, "telemetry", n_wfs + n_act, 8192)
        channel = core.FilterPublisher(loop, n_wfs, n_wfs, order)  # the daemon's channel
        del channel

        def write(first, last):
            for t in range(first, last):
                tele.write(np.concatenate([w[t], np.zeros(n_act)]).astype(np.float32),
                           tag=int(tags[t]))

        write(0, 3000)  # already in the ring when the trainer starts
        writer = threading.Thread(target=lambda: write(3000, 6000))
        lines = []
        stop = threading.Event()

        def log(line):
            lines.append(line)
            if sum(ln.startswith(("block ", "generation=")) for ln in lines) == 23:
                stop.set()  # 5999 finite frames, 250 per block: blocks 0..22

        writer.start()
        counts = run_live(loop, interval_s=1.0, save_dir=tmp_path, log=log, stop=stop,
                          duration_s=20.0, poll_s=0.005, backlog=True)
        writer.join()
        in_use = core.FilterConsumer(loop, n_wfs, n_wfs, order).poll()
        restart = []  # a restarted trainer judges against the published filter
        run_live(loop, log=restart.append, duration_s=0.2, poll_s=0.005)
    finally:
        for stream in ("status", "telemetry"):
            core.shm_unlink(loop, stream)
        core.filter_channel_unlink(loop)
    assert stop.is_set(), lines
    assert counts["blocks"] == 23 and counts["published"] >= 1
    assert counts["breaks"] == 2 and counts["lost_frames"] == 0
    published = [ln for ln in lines if ln.startswith("generation=")]
    assert len(published) == counts["published"]
    assert all("lambda=" in ln and "residual_nm=" in ln and "(in use " in ln
               and "noise_gain=" in ln for ln in published)
    files = sorted(tmp_path.glob("filter_*.fits"))
    assert len(files) == counts["published"]
    assert Filter.load(files[-1]).matrix.shape == (n_wfs, order * n_wfs)
    assert f"filter_{counts['generation']:06d}.fits" == files[-1].name
    # What the daemon's side of the channel now holds is the last published filter.
    assert in_use is not None and in_use[0] == counts["generation"]
    np.testing.assert_allclose(in_use[1], Filter.load(files[-1]).matrix, rtol=1e-6, atol=1e-6)
    assert f"filter in use: generation {counts['generation']}" in restart


@pytest.mark.skipif(_core_with_shm() is None, reason="compiled core without read_range/shm_inspect")
def test_main_reports_a_missing_loop_and_fails(capsys):
    import argparse

    from aopredict.rtc.trainer import add_arguments, main

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--loop", "no_such_loop_for_the_trainer", "--duration-s", "1",
                              "--window-s", "30", "--noise-gain-max", "5"])
    assert (args.window_s, args.noise_gain_max, args.interval_s, args.average) == (30, 5, 1.0, 3)
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "no_such_loop_for_the_trainer" in out and "no filter channel" in out
