"""The live trainer (aopredict.rtc.trainer): block accumulation, checks and publication."""

import numpy as np
import pytest

from aopredict.filter import Filter
from aopredict.gram import normal_equations, row_range
from aopredict.rtc.trainer import (DC_GAIN_MAX, FRAME_FLAGS, FRAME_INVALID, META_FLAGS,
                                   META_TAG, NOISE_GAIN_MAX, LiveTrainer, RunSplitter,
                                   contiguous_runs, dc_gain, feed_telemetry)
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
    best = None
    for prior in ("zero", "integrator"):  # each prior's λ, then the better of the two
        lam, seen = search_lambda(lambda x: np.sum(tune_part.residual_power(
            solve(fit_part, x, None, prior=prior))))
        score = min(seen.values())
        if best is None or score < best[0]:
            best = (score, lam, prior)
    _, lam, prior = best
    assert 1e-12 < lam < 100.0  # an interior choice: the held-out residual decides
    assert d.lam == pytest.approx(lam, rel=1e-6)
    expected = solve(neq_of(w[:3000], m, order, lag), lam, None, prior=prior)
    np.testing.assert_allclose(d.filter.matrix, expected, rtol=0, atol=1e-9)
    assert d.filter.method == ("tikhonov-integrator" if prior == "integrator" else "tikhonov")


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
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE, replace_margin=0.0,
                          current=Filter(optimal, order, lag))
    decisions = [d for d in feed(trainer, w) if d.filter is not None]
    assert len(decisions) == 4
    for d in decisions:
        assert not d.published and "not better than the filter in use" in d.reason
        assert d.residual_rms > d.current_rms
    assert trainer.current.matrix[0, 0] == a
    # With a margin, a candidate that loses to the filter in use by less replaces it, and
    # one that loses by more does not: at 0.4% here, both happen.
    margin = LiveTrainer(m, order, lag, rate_hz=RATE, replace_margin=0.004,
                         current=Filter(optimal, order, lag))
    judged = [d for d in feed(margin, w) if d.filter is not None]
    assert len(judged) == 4
    for d in judged:
        assert d.published == (d.residual_rms <= 1.004 * d.current_rms), d.reason
    assert any(d.published and d.residual_rms > d.current_rms for d in judged)
    assert any(not d.published for d in judged)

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
        values.update(rate_hz=250.0, lag=lag, order=order, pol_delay=1.5)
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
        # Published as trained for lag 2 on POL of delay 1.5: a daemon configured so takes it,
        # one with another lag or POL delay refuses it.
        takes = core.FilterConsumer(loop, n_wfs, n_wfs, order, lag=lag, pol_delay=1.5)
        other_lag = core.FilterConsumer(loop, n_wfs, n_wfs, order, lag=1.0, pol_delay=1.5)
        other_delay = core.FilterConsumer(loop, n_wfs, n_wfs, order, lag=lag, pol_delay=2.0)
        taken, refused = takes.poll(), [other_lag.poll(), other_delay.poll()]
        reasons = [other_lag.last_reject, other_delay.last_reject]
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
    saved = Filter.load(files[-1])
    assert saved.matrix.shape == (n_wfs, order * n_wfs)
    assert (saved.lag, saved.pol_delay, saved.loop) == (lag, 1.5, loop)
    assert taken is not None and taken[0] == counts["generation"]
    assert refused == [None, None] and "lag" in reasons[0] and "pol_delay" in reasons[1]
    assert counts["pol_delay"] == 1.5 and counts["invalid_frames"] == 0
    assert f"filter_{counts['generation']:06d}.fits" == files[-1].name
    # What the daemon's side of the channel now holds is the last published filter.
    assert in_use is not None and in_use[0] == counts["generation"]
    np.testing.assert_allclose(in_use[1], Filter.load(files[-1]).matrix, rtol=1e-6, atol=1e-6)
    assert f"filter on the channel: generation {counts['generation']}" in restart


@pytest.mark.skipif(_core_with_shm() is None, reason="compiled core without read_range/shm_inspect")
def test_main_reports_a_missing_loop_and_fails(capsys):
    import argparse

    from aopredict.rtc.trainer import add_arguments, main

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--loop", "no_such_loop_for_the_trainer", "--duration-s", "1",
                              "--window-s", "30", "--noise-gain-max", "5"])
    assert (args.window_s, args.noise_gain_max, args.interval_s, args.average) == (30, 5, 1.0, 3)
    assert args.dc_gain_max == DC_GAIN_MAX == 4.0
    assert parser.parse_args(["--loop", "x", "--dc-gain-max", "2.5"]).dc_gain_max == 2.5
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "no_such_loop_for_the_trainer" in out and "no filter channel" in out


# --- telemetry flags: frames not to be learned from ---

REPLACED, GAP, SWAP, CLIPPED, RESET, STALE, UNACKED, SATURATED = (
    FRAME_FLAGS[k] for k in ("replaced", "gap", "swap", "clipped", "reset", "stale", "unacked",
                             "saturated"))


def test_frame_flag_constants_match_the_core():
    assert FRAME_INVALID == REPLACED | GAP | RESET | STALE | UNACKED | SATURATED == 243
    assert (SWAP, CLIPPED) == (4, 8) and META_FLAGS == 5 and META_TAG == 3
    from aopredict import _core
    assert dict(_core.FRAME_FLAGS) == FRAME_FLAGS and _core.FRAME_INVALID == FRAME_INVALID


def test_run_splitter_skips_each_invalid_frame_and_the_frames_after_it():
    v = np.arange(24, dtype=float).reshape(12, 2)
    tags = np.arange(100, 112)
    flags = np.zeros(12, dtype=np.uint64)
    flags[2] = GAP
    flags[6], flags[7] = REPLACED, RESET | CLIPPED  # overlapping: the stretch starts again
    flags[11] = SWAP | CLIPPED  # valid
    expected = [([0.0, 2.0], False), ([10.0], True), ([20.0, 22.0], True)]
    whole = RunSplitter(skip_after=2, last_tag=99)
    assert [(r[:, 0].tolist(), b) for r, b in whole.split(v, tags, flags)] == expected
    assert (whole.invalid_frames, whole.skipped_frames, whole.pending) == (3, 3 + 4, 0)
    # The same split over two reads: the stretch being skipped carries over.
    parts = RunSplitter(skip_after=2, last_tag=99)
    got = parts.split(v[:7], tags[:7], flags[:7]) + parts.split(v[7:], tags[7:], flags[7:])
    assert [(r[:, 0].tolist(), b) for r, b in got] == expected
    assert (parts.invalid_frames, parts.skipped_frames) == (3, 7)
    # Frames dropped at the end of one read break the first run of the next.
    tail = RunSplitter(skip_after=0)
    assert [b for _, b in tail.split(v[:3], tags[:3], flags[:3])] == [False]
    assert [b for _, b in tail.split(v[3:5], tags[3:5])] == [True]
    nan = v.copy()
    nan[4, 0] = np.nan
    late = RunSplitter()
    assert [b for _, b in late.split(nan[:5], tags[:5])] == [False]
    assert [b for _, b in late.split(nan[5:], tags[5:])] == [True]
    assert late.nonfinite_frames == 1
    lost = RunSplitter()
    lost.split(v[:3], tags[:3])
    lost.frames_lost()
    assert [b for _, b in lost.split(v[3:], tags[3:])] == [True]
    # Without flags (or skip_after 0) the old behaviour: only the flagged frame goes.
    assert [r[:, 0].tolist() for r, _ in contiguous_runs(v, tags, 99, flags)] == [
        [0.0, 2.0], [6.0, 8.0, 10.0], [16.0, 18.0, 20.0, 22.0]]
    assert len(contiguous_runs(v, tags, 99)) == 1


def sinusoids(n_frames, m, seed=0):
    """Undamped sinusoids (an exact AR(2) process), mixed over m values by an orthogonal Q.

    Returns the frames (n_frames, m) and the exact lag-2, order-2 predictor (m, 2m):
    x(t+2) = (a²-1)·x(t) - a·x(t-1) with a = 2cos θ, for every sinusoid of frequency θ.
    """
    rng = np.random.default_rng(seed)
    theta = np.linspace(0.25, 1.1, m) + rng.uniform(0, 0.05, m)
    phase = rng.uniform(0, 2 * np.pi, m)
    x = np.cos(np.arange(n_frames)[:, None] * theta + phase)
    q, _ = np.linalg.qr(rng.standard_normal((m, m)))
    a = 2 * np.cos(theta)
    exact = np.hstack([q.T @ np.diag(a * a - 1) @ q, q.T @ np.diag(-a) @ q])
    return x @ q, exact


def clean_segments(tags, skipped):
    """Maximal runs of rows neither skipped nor after a tag jump: [start, stop) pairs."""
    segments, start = [], None
    for i in range(len(tags) + 1):
        end = i == len(tags) or skipped[i] or (i > 0 and tags[i] != tags[i - 1] + 1)
        if end and start is not None:
            segments.append((start, i))
            start = None
        if i < len(tags) and not skipped[i] and start is None:
            start = i
    return segments


def test_flagged_frames_and_their_lagged_products_are_never_learned_from():
    """Telemetry of an exact AR process with garbage (1e6) POL on flagged frames: the trainer's
    normal equations are those of the clean training pairs only, bit for bit up to round-off,
    and the filter solved from them is the exact predictor."""
    m, order, lag, block = 4, 2, 2.0, 200
    skip_after = order + 2  # order + ceil(lag)
    n_signal = 2400
    y, exact = sinusoids(n_signal + 40, m)
    # Rows as the daemon writes them: tag = WFS frame number, one stale (repeated old) frame
    # inserted after row 300, three WFS frames never answered before row 900.
    tags = list(range(1, 301)) + [295] + list(range(301, 898)) + list(range(901, 901 + n_signal))
    tags = np.array(tags[: n_signal + 1])
    flags = np.zeros(len(tags), dtype=np.uint64)
    for row, flag in ((0, REPLACED), (50, GAP), (52, RESET), (300, STALE), (500, SWAP),
                      (501, CLIPPED), (684, REPLACED), (1000, REPLACED | CLIPPED),
                      (1003, GAP | SWAP), (1100, RESET)):
        flags[row] = flag
    invalid = (flags & np.uint64(FRAME_INVALID)) != 0
    skipped = np.zeros(len(tags), dtype=bool)
    for row in np.flatnonzero(invalid):
        skipped[row : row + skip_after + 1] = True
    # As many rows as make exactly 10 blocks of fed frames (so every block is complete).
    n_rows = 10 * block + int(skipped.sum())
    tags, flags = tags[:n_rows], flags[:n_rows]
    invalid, skipped = invalid[:n_rows], skipped[:n_rows]
    assert not skipped[-50:].any() and int(invalid.sum()) == 8
    values = y[tags - 1].copy()
    values[invalid] = 1e6  # fabricated POL: garbage
    values[300] = 1e6  # and the stale frame's value is not the signal's at its tag either

    trainer = LiveTrainer(m, order, lag, rate_hz=block, block_s=1.0, window_blocks=100,
                          min_train_blocks=2)
    splitter = RunSplitter(skip_after=order + int(np.ceil(lag)))
    decisions = []
    for k in range(0, n_rows, 137):  # uneven reads, as run_live gets them
        decisions += feed_telemetry(trainer, splitter, values[k : k + 137], tags[k : k + 137],
                                    flags[k : k + 137])
    assert [d.block for d in decisions] == list(range(10))
    assert splitter.invalid_frames == 8
    assert splitter.skipped_frames == int(skipped.sum()) == 8 * (skip_after + 1) - 2 - 3

    blocks = trainer.block_normal_equations()
    total = blocks[0]
    for b in blocks[1:]:
        total = total + b
    segments = clean_segments(tags, skipped)
    expected = None
    for a, b in segments:
        if b - a > trainer.context:
            neq = neq_of(values[a:b], m, order, lag)
            expected = neq if expected is None else expected + neq
    assert total.n_rows == expected.n_rows == sum(max(0, b - a - trainer.context)
                                                  for a, b in segments)
    assert_neq_close(total, expected, rtol=1e-12)
    assert np.abs(total.gram).max() < 1e4  # no 1e6 value got in (1e12 in the products)
    np.testing.assert_allclose(fit_normal_equations(total, 1e-13).matrix, exact, atol=1e-6)
    # The same rows without the flags: the garbage is learned from.
    blind = LiveTrainer(m, order, lag, rate_hz=block, block_s=1.0, window_blocks=100,
                        min_train_blocks=2)
    feed_telemetry(blind, RunSplitter(), values, tags)
    assert max(np.abs(b.gram).max() for b in blind.block_normal_equations()) > 1e11


# --- DC gain ---

def _core_dc_gain(f):
    """The daemon's DC gain of f (2, 6) through a filter channel: the largest limit it refuses."""
    import itertools
    import os

    from aopredict import _core as core
    loop = f"dcg{os.getpid()}"
    core.filter_channel_unlink(loop)
    try:
        pub = core.FilterPublisher(loop, 2, 3, 2)
        lo, hi = 0.0, 100.0
        for _ in itertools.repeat(None, 40):  # bisect on the consumer's dc_gain_max
            mid = 0.5 * (lo + hi)
            con = core.FilterConsumer(loop, 2, 3, 2, dc_gain_max=mid, adopt=False)
            pub.publish(f.astype(np.float32), lag=2.0, pol_delay=2.0)
            if con.poll() is None:
                lo = mid
            else:
                hi = mid
        return hi
    finally:
        core.filter_channel_unlink(loop)

def test_dc_gain_is_the_spectral_norm_of_the_sum_of_the_history_blocks():
    f = np.array([[1.0, -2.0, 0.5, 3.0, 1.0, -0.5],
                  [0.0, 1.0, 1.0, 0.0, -4.0, 0.25]])  # m_out 2, m_in 3, order 2
    blocks_sum = f[:, :3] + f[:, 3:]  # [[4, -1, 0], [0, -3, 1.25]]
    sigma = np.linalg.svd(blocks_sum, compute_uv=False)[0]
    assert dc_gain(f, 3, 2) == pytest.approx(sigma, rel=1e-12)
    # A static wavefront along the top right-singular vector comes out sigma times larger.
    v = np.linalg.svd(blocks_sum)[2][0]
    assert np.linalg.norm(blocks_sum @ v) == pytest.approx(dc_gain(f, 3, 2))
    # The daemon's power iteration agrees.
    consumer_side = _core_dc_gain(f)
    assert consumer_side == pytest.approx(sigma, rel=1e-6)
    assert dc_gain(Filter.identity(5, 3, 2.0).matrix, 5, 3) == 1.0
    with pytest.raises(ValueError):
        dc_gain(f, 2, 2)
    # The trainer's limits are the daemon's defaults (LoopConfig: noise_gain_max, dc_gain_max).
    from aopredict.rtc.config import LoopConfig
    fields = LoopConfig.__dataclass_fields__
    assert (NOISE_GAIN_MAX, DC_GAIN_MAX) == (fields["noise_gain_max"].default,
                                            fields["dc_gain_max"].default)


def test_dc_gain_limit_refuses_and_keeps_the_filter_in_use():
    m, order, lag, a = 16, 2, 1.0, 0.6
    w = ar1(7000, m, a, seed=7)
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE, dc_gain_max=0.3)
    decisions = [d for d in feed(trainer, w) if d.filter is not None]
    assert len(decisions) == 4
    for d in decisions:
        assert not d.published and d.reason.startswith("refused: DC gain"), d.reason
        assert d.dc_gain > 0.3 and d.noise_gain <= NOISE_GAIN_MAX
        assert d.dc_gain == dc_gain(d.filter.matrix.astype(np.float32), m, order)
    np.testing.assert_array_equal(trainer.current.matrix, Filter.identity(m, order, lag).matrix)
    control = LiveTrainer(m, order, lag, rate_hz=RATE)  # the default limit, 4
    published = [d for d in feed(control, w) if d.published]
    assert published and all(d.dc_gain <= DC_GAIN_MAX for d in published)
    with pytest.raises(ValueError, match="dc_gain_max"):
        LiveTrainer(m, order, lag, dc_gain_max=0.0)


def test_filters_made_record_the_loop_and_pol_delay():
    m, order, lag = 6, 3, 2.0
    w, _ = oscillators(5000, m, seed=4)
    trainer = LiveTrainer(m, order, lag, rate_hz=RATE, pol_delay=1.5, loop="L1")
    assert (trainer.current.pol_delay, trainer.current.loop) == (1.5, "L1")
    made = [d.filter for d in feed(trainer, w) if d.filter is not None]
    assert made and all((f.pol_delay, f.loop, f.lag) == (1.5, "L1", lag) for f in made)


# --- through shared memory ---

@pytest.fixture
def fake_daemon():
    """A loop's status, telemetry and filter channel, as the daemon makes them (no daemon)."""
    import os

    core = _core_with_shm()
    if core is None:
        pytest.skip("compiled core without read_range/shm_inspect")
    from aopredict.rtc.status import STATUS_FIELDS

    loop = f"test_flags_{os.getpid()}"
    made = {}

    def make(n_wfs, n_act, order, status_values, fields=STATUS_FIELDS, slots=8192):
        made.clear()  # a second call replaces the loop's segments
        for stream in ("status", "telemetry"):
            core.shm_unlink(loop, stream)
        core.filter_channel_unlink(loop)
        made["status"] = core.ShmWriter(loop, "status", len(fields), 8, dtype="float64")
        values = dict.fromkeys(fields, 0.0)
        values.update({k: v for k, v in status_values.items() if k in values})
        made["status"].write(np.array([values[k] for k in fields]))
        made["telemetry"] = core.ShmWriter(loop, "telemetry", n_wfs + n_act, slots)
        core.FilterPublisher(loop, n_wfs, n_wfs, order)  # the daemon's channel (stays)
        return made["telemetry"]

    yield core, loop, make
    made.clear()
    for stream in ("status", "telemetry"):
        core.shm_unlink(loop, stream)
    core.filter_channel_unlink(loop)


def test_run_live_skips_flagged_telemetry_and_publishes_for_the_daemons_lag_and_pol_delay(
        fake_daemon, tmp_path):
    from aopredict.rtc.trainer import run_live

    core, loop, make = fake_daemon
    n_wfs, n_act, order, lag, pol_delay, block = 8, 2, 4, 2.0, 1.5, 250
    w, _ = oscillators(6400, n_wfs, seed=9)
    flags = np.zeros(len(w), dtype=np.uint64)
    rows = [100, 103, 1500, 2999, 4100]  # 103: inside the stretch skipped after 100
    for row, flag in zip(rows, (REPLACED, GAP, RESET, STALE, REPLACED)):
        flags[row] = flag
        w[row] = 1e6
    flags[2000], flags[2001] = SWAP, CLIPPED  # valid frames: learned from
    skip_after = order + 2
    skipped = np.zeros(len(w), dtype=bool)
    for row in rows:
        skipped[row : row + skip_after + 1] = True
    n_blocks = (len(w) - int(skipped.sum())) // block
    tele = make(n_wfs, n_act, order, dict(rate_hz=float(block), lag=lag, order=order,
                                          pol_delay=pol_delay))
    for t in range(len(w)):
        tele.write(np.concatenate([w[t], np.zeros(n_act)]).astype(np.float32), tag=t + 1,
                   flags=int(flags[t]))

    def run(**kwargs):
        lines = []

        def log(line):
            lines.append(line)
            if sum(ln.startswith(("block ", "generation=")) for ln in lines) == n_blocks:
                stop.set()

        import threading
        stop = threading.Event()
        counts = run_live(loop, log=log, stop=stop, duration_s=30.0, poll_s=0.002,
                          backlog=True, **kwargs)
        assert stop.is_set(), lines
        return counts, lines

    # These oscillators' filters diverge with a 0.5-frame delay error where the integrator
    # does not: the stability check (test_stability.py) would refuse them all.
    counts, lines = run(save_dir=tmp_path, stability_delay_frames=0.0, stability_gain=0.0)
    assert counts["blocks"] == n_blocks and counts["published"] >= 1
    assert counts["invalid_frames"] == len(rows)
    assert counts["skipped_frames"] == int(skipped.sum()) == len(rows) * (skip_after + 1) - 4
    assert counts["pol_delay"] == pol_delay and counts["lost_frames"] == 0
    assert any("pol_delay=1.5" in ln for ln in lines[:1])
    reported = [ln for ln in lines if "flagged invalid" in ln]
    assert reported and reported[-1].endswith(f"{counts['skipped_frames']} in all]")
    published = [ln for ln in lines if ln.startswith("generation=")]
    assert all("dc_gain=" in ln for ln in published)
    # The daemon's side: a consumer with the daemon's lag and POL delay takes the filter, one
    # configured for another lag or POL delay refuses it.
    gen = counts["generation"]
    takes = core.FilterConsumer(loop, n_wfs, n_wfs, order, lag=lag, pol_delay=pol_delay,
                                noise_gain_max=NOISE_GAIN_MAX, dc_gain_max=DC_GAIN_MAX)
    got = takes.poll()
    assert got is not None and got[0] == gen
    for other in (dict(lag=1.0, pol_delay=pol_delay), dict(lag=3.0, pol_delay=pol_delay),
                  dict(lag=lag, pol_delay=2.5)):
        consumer = core.FilterConsumer(loop, n_wfs, n_wfs, order, **other)
        assert consumer.poll() is None and consumer.rejects == 1, other
        assert ("lag" if other["lag"] != lag else "pol_delay") in consumer.last_reject
    saved = Filter.load(tmp_path / f"filter_{gen:06d}.fits")
    assert (saved.lag, saved.pol_delay, saved.loop) == (lag, pol_delay, loop)
    np.testing.assert_allclose(got[1], saved.matrix, rtol=1e-6, atol=1e-6)
    assert np.abs(saved.matrix).max() < 10  # nothing of the 1e6 frames in it

    # The same telemetry with a DC-gain limit no candidate meets: refused, with the reason.
    counts, lines = run(dc_gain_max=1e-3)
    assert counts["published"] == 0 and counts["refused"] >= 1
    assert sum("refused: DC gain" in ln for ln in lines) == counts["refused"]
    assert counts["generation"] == gen


def test_run_live_refuses_to_start_without_the_daemons_pol_delay(fake_daemon, capsys):
    import argparse

    from aopredict.rtc.status import STATUS_FIELDS
    from aopredict.rtc.trainer import add_arguments, main, run_live

    core, loop, make = fake_daemon
    old_fields = tuple(f for f in STATUS_FIELDS if f != "pol_delay")[:17]  # an older daemon
    assert "pol_delay" not in old_fields
    make(4, 1, 2, dict(rate_hz=100.0, lag=2.0, order=2), fields=old_fields)
    with pytest.raises(RuntimeError, match="no pol_delay.*refusing to start"):
        run_live(loop, duration_s=0.1)
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert main(parser.parse_args(["--loop", loop, "--duration-s", "0.1"])) == 1
    assert "no pol_delay" in capsys.readouterr().out


def test_run_live_refuses_a_pol_delay_below_one_and_another_lag_than_the_daemons(fake_daemon):
    from aopredict.rtc.trainer import run_live

    core, loop, make = fake_daemon
    make(4, 1, 2, dict(rate_hz=100.0, lag=2.0, order=2, pol_delay=0.0))
    with pytest.raises(RuntimeError, match=r"no pol_delay \(it reads 0\)"):
        run_live(loop, duration_s=0.1)
    make(4, 1, 2, dict(rate_hz=100.0, lag=2.0, order=2, pol_delay=2.0))
    with pytest.raises(RuntimeError, match="differs from the daemon's lag"):
        run_live(loop, lag=1.0, duration_s=0.1)
    lines = []
    counts = run_live(loop, lag=2.0, duration_s=0.05, log=lines.append)
    assert counts["pol_delay"] == 2.0 and "pol_delay=2" in lines[0]


# --- following the daemon: revert and heartbeat ---

def test_trainer_follows_the_generation_the_daemon_applies(monkeypatch):
    """Telemetry aux 0 while the trainer believes its generation 5 is in use (the daemon reverted
    to the identity after trainer_max_age_s, or never adopted it): candidates are judged against
    the integrator again. A 0 right after publishing (before the swap) is not taken for one."""
    from aopredict.rtc import trainer as tr

    m, order, lag = 3, 2, 2.0
    t = LiveTrainer(m, order, lag)
    published = Filter(np.full((m, m * order), 0.1), order, lag)
    identity = Filter.identity(m, order, lag)
    t.set_current(published)
    now = [100.0]
    monkeypatch.setattr(tr.time, "monotonic", lambda: now[0])
    in_use = {"filter": published, "generation": 5, "since": now[0], "seen": False}
    counts, lines = {}, []
    tr._follow_daemon(0, in_use, identity, t, counts, lines.append)  # not swapped in yet
    assert in_use["generation"] == 5 and t.current is published and not lines
    tr._follow_daemon(5, in_use, identity, t, counts, lines.append)
    assert in_use["seen"]
    tr._follow_daemon(0, in_use, identity, t, counts, lines.append)  # reverted
    assert t.current is identity and in_use["generation"] == 0 and counts["reverts_seen"] == 1
    assert "judging against the integrator" in lines[0]
    # A frame made before the publication and read late (a backlog) says nothing of it,
    # however late it is read.
    t.set_current(published)
    in_use.update(filter=published, generation=7, since=now[0], seen=False)
    now[0] += 10.0
    tr._follow_daemon(0, in_use, identity, t, counts, lines.append, frame_s=in_use["since"] - 1)
    assert t.current is published and counts["reverts_seen"] == 1
    tr._follow_daemon(0, in_use, identity, t, counts, lines.append, frame_s=in_use["since"] + 3)
    assert t.current is identity and counts["reverts_seen"] == 2
    # A published filter the daemon never applies (it refused it): after 2 s, the same.
    t.set_current(published)
    in_use.update(filter=published, generation=6, since=now[0], seen=False)
    now[0] += 2.5
    tr._follow_daemon(0, in_use, identity, t, counts, lines.append)
    assert t.current is identity and counts["reverts_seen"] == 3


def test_heartbeat_republishes_the_filter_in_use():
    """With the daemon's trainer_max_age_s set, the trainer publishes the filter in use again, so
    that a trainer with nothing better to publish is not taken for a dead one."""
    from aopredict.rtc import trainer as tr

    class Publisher:
        generation = 7

        def publish(self, matrix, lag, pol_delay):
            self.got = (np.array(matrix), lag, pol_delay)
            self.generation += 1
            return self.generation

    m, order, lag = 3, 2, 2.0
    t = LiveTrainer(m, order, lag)
    f = Filter(np.full((m, m * order), 0.1), order, lag)
    in_use = {"filter": f, "generation": 7, "since": 0.0, "seen": True}
    counts = {"pol_delay": 1.5}
    pub = Publisher()
    rep = tr._Reporter(t, pub, counts, in_use, RunSplitter(), None, print)
    rep.republish()
    np.testing.assert_array_equal(pub.got[0], tr.published_matrix(f.matrix))
    assert pub.got[1:] == (lag, 1.5)
    assert in_use["generation"] == 8 and not in_use["seen"] and counts["republished"] == 1


def test_latest_only_decides_the_newest_block_of_a_backlog():
    """A trainer that fell behind (run_live's setting) solves once for the blocks one add()
    completes, on the newest; the others still join the training sum."""
    w, _ = oscillators(6000, 4, seed=3)
    eager = LiveTrainer(4, 3, 1.0, rate_hz=500.0, block_s=1.0, stability_delay_frames=0.0,
                        stability_gain=0.0)
    lazy = LiveTrainer(4, 3, 1.0, rate_hz=500.0, block_s=1.0, stability_delay_frames=0.0,
                       stability_gain=0.0)
    lazy.latest_only = True
    eager.add(w[:2500])
    lazy.add(w[:2500])
    decisions = lazy.add(w[2500:5000])  # five blocks at once
    assert len(decisions) == 5
    assert all("no solve" in d.reason for d in decisions[:-1])
    assert decisions[-1].lam is not None
    eager.add(w[2500:5000])
    np.testing.assert_allclose(lazy.training.gram, eager.training.gram)


def _switching(n_before, n_after, m, seed=0):
    """Oscillators whose frequencies change at frame n_before (a wind change, in miniature)."""
    first, _ = oscillators(n_before, m, seed=seed)
    second, _ = oscillators(n_after, m, seed=seed + 50)
    return np.concatenate([first, second])


def _window_trainer(short):
    return LiveTrainer(4, 4, 1.0, rate_hz=500.0, block_s=1.0, window_blocks=30,
                       short_window_blocks=short, stability_delay_frames=0.0,
                       stability_gain=0.0)


def test_short_window_tracks_a_change_that_the_full_window_averages_away():
    """After the dynamics change, the recent blocks alone predict the newest block better
    than the full window that still holds the old ones: the trainer picks them."""
    w = _switching(30 * 500, 10 * 500, 4)
    tracking = feed(_window_trainer(5), w)
    fixed = feed(_window_trainer(0), w)
    late = [d for d in tracking[-3:]]
    assert all(d.window_blocks == 5 for d in late), [d.window_blocks for d in late]
    assert all(d.window_blocks == 30 for d in fixed[-3:])
    ours = np.mean([d.residual_rms for d in late])
    theirs = np.mean([d.residual_rms for d in fixed[-3:]])
    assert ours < 0.8 * theirs, (ours, theirs)


def test_full_window_is_kept_on_stationary_telemetry():
    w, _ = oscillators(40 * 500, 4, seed=3)
    late = feed(_window_trainer(5), w)[-10:]
    assert sum(d.window_blocks == 30 for d in late) >= 5, [d.window_blocks for d in late]


def test_short_window_must_be_shorter_than_the_window():
    with pytest.raises(ValueError, match="short_window_blocks"):
        LiveTrainer(4, 4, 1.0, window_blocks=10, short_window_blocks=10)
    assert LiveTrainer(4, 4, 1.0, window_blocks=4).short_window_blocks == 0  # default off


def test_short_window_sum_is_the_sum_of_its_blocks():
    """Through blocks leaving the full window, rebuilds and a sequence break, the short
    window's running sum stays the sum of the newest short_window_blocks training blocks."""
    trainer = LiveTrainer(3, 3, 1.0, rate_hz=200.0, block_s=1.0, window_blocks=8,
                          short_window_blocks=3, stability_delay_frames=0.0, stability_gain=0.0)
    w = ar1(200 * 23, 3, 0.9, seed=2)
    for k, start in enumerate(range(0, len(w), 200)):
        trainer.add(w[start:start + 200])
        if k == 11:
            trainer.break_sequence()
        blocks = trainer.block_normal_equations()[:-1]  # training blocks, oldest first
        if k >= 2:
            expected = blocks[-3:]
            total = expected[0]
            for neq in expected[1:]:
                total = total + neq
            assert_neq_close(trainer._short, total, rtol=1e-9)
