"""The C++ real-time core through its bindings: parity with numpy, inputs, bad frames, POL."""
import types

import numpy as np
import pytest

from aopredict import _core
from aopredict.realtime import PolReconstructor, Predictor


def make_filter(m_out, m_in, order, lag=2, seed=0):
    rng = np.random.default_rng(seed)
    matrix = rng.standard_normal((m_out, order * m_in)) / np.sqrt(order * m_in)
    return types.SimpleNamespace(matrix=matrix, order=order, lag=lag, m_in=m_in, m_out=m_out)


def reference(matrix, order, frames):
    """F @ h(t) in float64, the newest frame until the history is full."""
    m_out = matrix.shape[0]
    out = np.empty((len(frames), m_out))
    for t in range(len(frames)):
        if t + 1 < order:
            out[t] = frames[t, :m_out]
        else:
            h = frames[t - order + 1 : t + 1][::-1].ravel()  # newest first
            out[t] = matrix.astype(np.float32).astype(np.float64) @ h
    return out


def rel(a, b):
    return np.linalg.norm(a - b) / np.linalg.norm(b)


@pytest.mark.parametrize("m_out,m_in,order", [(4, 4, 1), (6, 6, 5), (5, 8, 3), (30, 30, 12)])
def test_push_and_run_match_numpy(m_out, m_in, order):
    filt = make_filter(m_out, m_in, order)
    p = Predictor(filt)
    assert (p.m_out, p.m_in, p.order, p.lag) == (m_out, m_in, order, 2)
    frames = np.random.default_rng(1).standard_normal((200, m_in)).astype(np.float32)
    expect = reference(filt.matrix, order, frames.astype(np.float64))
    extra = m_in - m_out
    pushed = []
    for t, w in enumerate(frames):
        assert p.ready == (t >= order)
        out = p.push(w[:m_out], w[m_out:] if extra else None)
        assert out.dtype == np.float32 and out.shape == (m_out,)
        pushed.append(out)
    pushed = np.array(pushed)
    assert p.frames == 200 and p.ready and p.bad_frames == 0
    np.testing.assert_array_equal(pushed[: order - 1], frames[: order - 1, :m_out])
    assert rel(pushed[order - 1 :], expect[order - 1 :]) < 1e-5

    q = Predictor(filt)
    ran = q.run(frames[:, :m_out], frames[:, m_out:] if extra else None)
    assert ran.shape == (200, m_out) and ran.dtype == np.float32
    np.testing.assert_array_equal(ran, pushed)


def test_predict_prepare_split_and_reset():
    filt = make_filter(10, 10, 4)
    a, b = Predictor(filt), Predictor(filt)
    frames = np.random.default_rng(2).standard_normal((50, 10))  # float64: forcecast
    for w in frames:
        x = a.push(w)
        y = b.predict(w)
        b.prepare()
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.last_prediction, x)
    a.reset()
    assert a.frames == 0 and not a.ready
    np.testing.assert_array_equal(a.run(frames), Predictor(filt).run(frames))


def test_swap_filter():
    f1, f2 = make_filter(5, 5, 3, seed=1), make_filter(5, 5, 3, seed=2)
    p = Predictor(f1)
    frames = np.random.default_rng(3).standard_normal((20, 5)).astype(np.float32)
    p.run(frames[:10])
    p.swap_filter(f2.matrix)
    out = p.run(frames[10:])
    expect = reference(f2.matrix, 3, frames.astype(np.float64))[10:]
    assert rel(out, expect) < 1e-5
    np.testing.assert_allclose(p.matrix, f2.matrix.astype(np.float32))
    with pytest.raises(ValueError):
        p.swap_filter(np.zeros((5, 10)))


def test_inputs_required_and_refused():
    with_inputs = Predictor(make_filter(3, 5, 2))
    with pytest.raises(ValueError, match="extra inputs"):
        with_inputs.push(np.zeros(3))
    with pytest.raises(ValueError, match=r"expected shape \(2,\), got \(3,\)"):
        with_inputs.push(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="inputs"):
        with_inputs.run(np.zeros((4, 3)))
    with pytest.raises(ValueError, match=r"\(4, 2\)"):
        with_inputs.run(np.zeros((4, 3)), np.zeros((5, 2)))
    plain = Predictor(make_filter(3, 3, 2))
    with pytest.raises(ValueError, match="no extra inputs"):
        plain.push(np.zeros(3), np.zeros(1))
    assert with_inputs.frames == 0 and plain.frames == 0


def test_wrong_sizes_raise():
    p = Predictor(make_filter(4, 4, 3))
    with pytest.raises(ValueError, match=r"expected shape \(4,\), got \(5,\)"):
        p.push(np.zeros(5))
    with pytest.raises(ValueError):
        p.push(np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"telemetry: expected shape \(T, 4\)"):
        p.run(np.zeros((10, 3)))
    assert p.frames == 0
    with pytest.raises(ValueError, match="multiple of order"):
        _core.Predictor(np.zeros((4, 10), np.float32), 3)
    with pytest.raises(ValueError, match="m_in"):
        _core.Predictor(np.zeros((4, 6), np.float32), 3)  # m_in 2 < m_out 4
    with pytest.raises(ValueError):
        _core.Predictor(np.zeros((4, 8), np.float32), 0)
    bad = np.zeros((2, 4), np.float32)
    bad[1, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        _core.Predictor(bad, 2)


def test_bad_frames_never_output_nan():
    filt = make_filter(6, 6, 3)
    p = Predictor(filt)
    rng = np.random.default_rng(4)
    frames = rng.standard_normal((100, 6)).astype(np.float32)
    bad = [0, 10, 11, 50, 77]
    clean = frames.copy()
    for t in bad:
        clean[t] = clean[t - 1] if t else 0.0
    dirty = frames.copy()
    dirty[bad, 2] = [np.nan, np.inf, -np.inf, np.nan, np.nan]
    out = p.run(dirty)
    assert np.all(np.isfinite(out))
    assert p.bad_frames == len(bad) and p.frames == 100
    np.testing.assert_array_equal(out[0], 0.0)
    for t in bad[1:]:
        np.testing.assert_array_equal(out[t], out[t - 1])  # last prediction
    good = np.setdiff1d(np.arange(3, 100), bad)
    expect = reference(filt.matrix, 3, clean.astype(np.float64))
    assert rel(out[good], expect[good]) < 1e-5


def closed_loop(m, n_act, delay, im, T=300, seed=5):
    """Run a loop u = 0.7 CM w + noise; return POL frames from push and from run, and phi."""
    rng = np.random.default_rng(seed)
    i, f = int(np.floor(delay)), delay - np.floor(delay)
    cm = 0.3 * rng.standard_normal((n_act, m))
    pol = PolReconstructor(m, delay, im)
    IM = np.eye(m) if im is None else im.astype(np.float32).astype(np.float64)
    u = np.zeros((T + 1, n_act), np.float32)  # u[t + 1]: command computed at frame t
    phi = rng.standard_normal((T, m))
    s_all, w_all = np.empty((T, m), np.float32), np.empty((T, m), np.float32)
    for t in range(T):
        applied = (1 - f) * u[t - i + 1] * (t - i >= 0) + f * u[t - i] * (t - i - 1 >= 0)
        s = (phi[t] - IM @ applied).astype(np.float32)
        w = pol.push(s, u[t])
        u[t + 1] = 0.7 * cm @ w + 0.1 * rng.standard_normal(n_act)
        s_all[t], w_all[t] = s, w
    ran = PolReconstructor(m, delay, im).run(s_all, u[:T])
    return w_all, ran, phi


@pytest.mark.parametrize("delay", [1.0, 2.0, 1.5, 2.3])
@pytest.mark.parametrize("square", [True, False])
def test_pol_closed_loop_recovers_open_loop(delay, square):
    m, n_act = 12, (12 if square else 7)
    im = None if square else np.random.default_rng(6).standard_normal((m, n_act))
    w, ran, phi = closed_loop(m, n_act, delay, im)
    assert rel(w, phi) < 1e-5
    np.testing.assert_array_equal(ran, w)


def test_pol_properties_and_refusals():
    p = PolReconstructor(5, 2.5, np.ones((5, 3)))
    assert (p.m, p.n_act, p.delay) == (5, 3, 2.5)
    assert PolReconstructor(4, 1.0).n_act == 4
    with pytest.raises(ValueError, match="delay"):
        PolReconstructor(4, 0.5)
    with pytest.raises(ValueError, match="interaction_matrix"):
        PolReconstructor(4, 2.0, np.ones((3, 2)))
    with pytest.raises(ValueError, match=r"previous_command: expected shape \(3,\)"):
        p.push(np.zeros(5), np.zeros(5))
    with pytest.raises(ValueError, match="residual"):
        p.push(np.zeros(4), np.zeros(3))
    with pytest.raises(ValueError, match="previous_commands"):
        p.run(np.zeros((10, 5)), np.zeros((9, 3)))
    w = p.push(np.ones(5), np.full(3, np.nan))  # a NaN command is held at the last one (zero)
    np.testing.assert_array_equal(w, 1.0)
    p.reset()
