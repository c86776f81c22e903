"""Tests of aopredict.filter, aopredict.telemetry and the filter file format."""

import re
import warnings

import numpy as np
import pytest
from astropy.io import fits

from aopredict.errors import FilterError
from aopredict.filter import FORMAT_VERSION, Filter, average, blend
from aopredict.telemetry import as_frames, join_inputs


def random_filter(rng, m_out=5, order=3, m_extra=2, **kwargs):
    m_in = m_out + m_extra
    return Filter(rng.standard_normal((m_out, order * m_in)), order,
                  kwargs.pop("lag", 2.0), **kwargs)


def reference_predict(F, order, W):
    """Explicit data-matrix reference: ŵ(t) = F · h(t), h(t) built row by row."""
    T = W.shape[0]
    out = np.full((T, F.shape[0]), np.nan)
    for t in range(order - 1, T):
        h = np.concatenate([W[t - j] for j in range(order)])  # newest first
        out[t] = F @ h
    return out


# --- prediction ---

@pytest.mark.parametrize("order", [1, 4])
@pytest.mark.parametrize("m_extra", [0, 3])
def test_identity_applies_last_measurement(order, m_extra):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((50, 6))
    inputs = rng.standard_normal((50, m_extra)) if m_extra else None
    f = Filter.identity(6, order, 2.0, m_extra=m_extra)
    assert (f.m_out, f.m_in, f.order) == (6, 6 + m_extra, order)
    p = f.predict(x, inputs)
    assert p.shape == x.shape
    assert np.isnan(p[:order - 1]).all()
    np.testing.assert_array_equal(p[order - 1:], x[order - 1:])
    np.testing.assert_array_equal(f.noise_gain, np.ones(6))


@pytest.mark.parametrize("m_extra", [0, 2])
def test_predict_matches_data_matrix_reference(m_extra):
    rng = np.random.default_rng(2)
    f = random_filter(rng, m_out=4, order=5, m_extra=m_extra)
    x = rng.standard_normal((40, 4))
    inputs = rng.standard_normal((40, m_extra)) if m_extra else None
    W = x if inputs is None else np.hstack([x, inputs])
    p = f.predict(x, inputs)
    ref = reference_predict(f.matrix, f.order, W)
    assert np.isnan(p[:4]).all() and not np.isnan(p[4:]).any()
    np.testing.assert_allclose(p, ref, rtol=1e-12, atol=1e-12)


def test_predict_short_sequence_is_all_nan():
    f = Filter.identity(3, 4, 1.0)
    assert np.isnan(f.predict(np.ones((3, 3)))).all()
    assert f.predict(np.ones((0, 3))).shape == (0, 3)


def test_blocks_and_noise_gain():
    rng = np.random.default_rng(3)
    f = random_filter(rng)
    b = f.blocks()
    assert b.shape == (f.m_out, f.order, f.m_in)
    np.testing.assert_array_equal(b[:, 1, :], f.matrix[:, f.m_in:2 * f.m_in])
    np.testing.assert_allclose(f.noise_gain, (f.matrix ** 2).sum(axis=1))
    # Monte Carlo: white noise of unit variance through F has variance ΣF².
    noise = rng.standard_normal((200_000, f.m_in))
    var = np.nanvar(f.predict(noise[:, :f.m_out], noise[:, f.m_out:]), axis=0)
    np.testing.assert_allclose(var, f.noise_gain, rtol=0.03)


# --- construction ---

def test_matrix_is_copied_and_read_only():
    m = np.eye(2, 4)
    f = Filter(m, 2, 1.0)
    m[0, 0] = 5.0
    assert f.matrix[0, 0] == 1.0
    with pytest.raises(ValueError):
        f.matrix[0, 0] = 3.0
    with pytest.raises(ValueError):
        f.blocks()[0, 0, 0] = 3.0
    assert "order=2" in repr(f) and "m_in=2" in repr(f)


@pytest.mark.parametrize("args, kwargs, match", [
    ((np.ones((2, 5)), 2, 1.0), {}, "not a multiple of order"),
    ((np.ones((3, 4)), 2, 1.0), {}, "m_in = 2 < m_out = 3"),
    ((np.ones(4), 1, 1.0), {}, "2-D"),
    ((np.ones((2, 4)), 0, 1.0), {}, "order must be >= 1"),
    ((np.ones((2, 4)), 2.5, 1.0), {}, "order must be an integer"),
    ((np.ones((2, 4)), 2, -1.0), {}, "lag must be finite and >= 0"),
    ((np.ones((2, 4)), 2, np.inf), {}, "lag must be finite"),
    ((np.ones((2, 4)), 2, 1.0), {"regularization": np.nan}, "regularization"),
    ((np.ones((2, 4)), 2, 1.0), {"rank": 0}, "rank must be >= 1"),
    ((np.ones((2, 4)), 2, 1.0), {"rank": 5}, "rank 5 exceeds"),
    ((np.ones((2, 4)), 2, 1.0), {"n_train": -1}, "n_train"),
    ((np.array([[1.0, np.nan]]), 1, 1.0), {}, "NaN or Inf .*column 1"),
    ((np.ones((1, 2)) * 1j, 1, 1.0), {}, "real"),
])
def test_invalid_filter_refused(args, kwargs, match):
    with pytest.raises(FilterError, match=match):
        Filter(*args, **kwargs)


# --- files ---

@pytest.mark.parametrize("rank", [None, 7])
def test_save_load_round_trip_is_exact(tmp_path, rank):
    rng = np.random.default_rng(4)
    # Awkward floats: astropy's default card format would round them.
    f = random_filter(rng, lag=1.2345678901234568e-05, rank=rank,
                      regularization=10 ** -2.5, n_train=59_988)
    path = tmp_path / "f.fits"
    f.save(path)
    g = Filter.load(path)
    assert g.matrix.tobytes() == f.matrix.tobytes()
    assert g.matrix.dtype == np.float64
    for attr in ("order", "lag", "m_in", "m_out", "regularization", "rank",
                 "n_train"):
        assert getattr(g, attr) == getattr(f, attr), attr
    header = fits.getheader(path)
    assert header["AOPFMT"] == FORMAT_VERSION
    assert header["AOPRANK"] == (-1 if rank is None else rank)
    assert "CHECKSUM" in header and "DATASUM" in header


def test_pol_delay_and_loop_round_trip(tmp_path):
    rng = np.random.default_rng(12)
    path = tmp_path / "f.fits"
    for pol_delay, loop in ((2.0000000000000004, "demo_loop-1"), (1.0, "L" * 64),
                            (3, "x"), (None, "only-loop"), (7.25, None)):
        f = random_filter(rng, pol_delay=pol_delay, loop=loop)
        assert (f.pol_delay, f.loop) == (None if pol_delay is None else float(pol_delay), loop)
        f.save(path, overwrite=True)
        g = Filter.load(path)
        assert (g.pol_delay, g.loop) == (f.pol_delay, f.loop)
        assert g.matrix.tobytes() == f.matrix.tobytes() and repr(g) == repr(f)
        header = fits.getheader(path)
        assert header.get("AOPPOLD") == f.pol_delay and header.get("AOPLOOP") == f.loop


def test_file_without_pol_delay_and_loop_loads_with_none(saved):
    f, path = saved  # saved with neither: the cards of the files written before them
    header = fits.getheader(path)
    assert sorted(k for k in header if k.startswith("AOP")) == sorted(
        ["AOPFMT", "AOPORDER", "AOPLAG", "AOPMIN", "AOPMOUT", "AOPREG", "AOPRANK", "AOPNTRN"])
    g = Filter.load(path)
    assert g.pol_delay is None and g.loop is None
    assert g.matrix.tobytes() == f.matrix.tobytes()


@pytest.mark.parametrize("kwargs, match", [
    ({"pol_delay": 0.5}, "pol_delay must be >= 1"),
    ({"pol_delay": 0.0}, "pol_delay must be >= 1"),
    ({"pol_delay": -2.0}, "pol_delay must be finite and >= 0"),
    ({"pol_delay": np.nan}, "pol_delay must be finite"),
    ({"pol_delay": np.inf}, "pol_delay must be finite"),
    ({"pol_delay": "2"}, "pol_delay must be a real number"),
    ({"pol_delay": True}, "pol_delay must be a real number"),
    ({"loop": ""}, "loop must be 1-64"),
    ({"loop": "L" * 65}, "loop must be 1-64"),
    ({"loop": "a b"}, "loop must be 1-64"),
    ({"loop": "a/b"}, "loop must be 1-64"),
    ({"loop": "caf\u00e9"}, "loop must be 1-64"),
    ({"loop": 3}, "loop must be 1-64"),
])
def test_bad_pol_delay_or_loop_refused(kwargs, match):
    with pytest.raises(FilterError, match=match):
        Filter(np.ones((2, 4)), 2, 1.0, **kwargs)


@pytest.mark.parametrize("key, value, match", [
    ("AOPPOLD", "two", "AOPPOLD to be float"),
    ("AOPPOLD", True, "AOPPOLD to be float"),
    ("AOPPOLD", 0.5, "pol_delay must be >= 1"),
    ("AOPLOOP", 5, "AOPLOOP to be str"),
    ("AOPLOOP", "a b", "loop must be 1-64"),
])
def test_load_refuses_bad_pol_delay_or_loop_card(saved, key, value, match):
    _, path = saved

    def edit(header, data):
        header[key] = value
        return header, data
    rewrite(path, edit)
    with pytest.raises(FilterError, match=match):
        Filter.load(path)


def test_save_does_not_overwrite_by_default(tmp_path):
    path = tmp_path / "f.fits"
    Filter.identity(2, 2, 1.0).save(path)
    with pytest.raises(OSError):
        Filter.identity(3, 2, 1.0).save(path)
    Filter.identity(3, 2, 1.0).save(path, overwrite=True)
    assert Filter.load(path).m_out == 3


def test_load_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        Filter.load(tmp_path / "none.fits")


@pytest.fixture
def saved(tmp_path):
    f = random_filter(np.random.default_rng(5), m_out=6, order=4, m_extra=1)
    path = tmp_path / "f.fits"
    f.save(path)
    return f, path


def rewrite(path, edit, checksum=True):
    """Edit a filter file's header or data and write it back with checksums."""
    with fits.open(path) as hdul:
        header, data = hdul[0].header.copy(), hdul[0].data.copy()
    header, data = edit(header, data)
    for key in ("CHECKSUM", "DATASUM"):
        header.remove(key, ignore_missing=True)
    fits.PrimaryHDU(data, header).writeto(path, overwrite=True,
                                          checksum=checksum)
    # The edited file itself passes astropy's checksum verification.
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fits.open(path, checksum=True).close()


@pytest.mark.parametrize("cut", [100, 2880, 2880 + 8, -1, -2880])
def test_load_refuses_truncated_file(saved, cut):
    _, path = saved
    raw = path.read_bytes()
    path.write_bytes(raw[:cut] if cut > 0 else raw[:len(raw) + cut])
    with pytest.raises(FilterError):
        Filter.load(path)


def test_load_refuses_flipped_data_byte(saved):
    _, path = saved
    raw = bytearray(path.read_bytes())
    raw[2880 + 17] ^= 0x01  # first data block
    path.write_bytes(bytes(raw))
    with pytest.raises(FilterError, match="[Cc]hecksum"):
        Filter.load(path)


def test_load_refuses_inconsistent_dims(saved):
    _, path = saved

    def edit(header, data):
        header["AOPMIN"] = 6  # data was written with m_in = 7
        return header, data
    rewrite(path, edit)
    with pytest.raises(FilterError, match=re.escape(
            "expected data shape (6, 24), found (6, 28)")):
        Filter.load(path)


def test_load_refuses_nan_matrix(saved):
    _, path = saved

    def edit(header, data):
        data[2, 3] = np.nan
        return header, data
    rewrite(path, edit)
    with pytest.raises(FilterError, match="NaN"):
        Filter.load(path)


@pytest.mark.parametrize("key, value, match", [
    ("AOPLAG", None, "expected a AOPLAG card"),
    ("AOPFMT", 2, "format version AOPFMT = 1, found 2"),
    ("AOPORDER", 2.0, "AOPORDER to be int"),
    ("AOPMIN", 5, r"m_in = 5 < m_out = 6"),
])
def test_load_refuses_bad_cards(saved, key, value, match):
    _, path = saved

    def edit(header, data):
        if value is None:
            del header[key]
        else:
            header[key] = value
        if key == "AOPMIN":  # keep the data shape consistent with the header
            data = data[:, :header["AOPORDER"] * value]
        return header, data
    rewrite(path, edit)
    with pytest.raises(FilterError, match=match):
        Filter.load(path)


def test_load_refuses_missing_checksum(saved):
    _, path = saved
    rewrite(path, lambda h, d: (h, d), checksum=False)
    with pytest.raises(FilterError, match="CHECKSUM"):
        Filter.load(path)


@pytest.mark.parametrize("content", [
    b"", b"hello, not a FITS file\n" * 200, bytes(range(256)) * 30])
def test_load_refuses_non_fits(tmp_path, content):
    path = tmp_path / "junk.fits"
    path.write_bytes(content)
    with pytest.raises(FilterError):
        Filter.load(path)


def test_load_any_damage_is_refused_or_harmless(saved):
    # Random single-bit flips and truncations: FilterError, or (for a flip in
    # the header padding after END, which FITS readers ignore) the very same
    # filter; never a different filter and never another exception.
    f, path = saved
    raw = path.read_bytes()
    rng = np.random.default_rng(6)
    refused = 0
    for pos in rng.choice(len(raw), 200, replace=False):
        damaged = bytearray(raw)
        damaged[pos] ^= 1 << int(rng.integers(8))
        path.write_bytes(bytes(damaged))
        try:
            g = Filter.load(path)
        except FilterError:
            refused += 1
            continue
        assert pos < 2880, "a damaged data block was accepted"
        assert g.matrix.tobytes() == f.matrix.tobytes() and repr(g) == repr(f)
    assert refused > 100
    for n in rng.choice(len(raw), 30, replace=False):
        path.write_bytes(raw[:n])
        with pytest.raises(FilterError):
            Filter.load(path)


# --- averaging and blending ---

def test_average_equal_weights():
    rng = np.random.default_rng(7)
    fs = [random_filter(rng, regularization=r, n_train=100, rank=3)
          for r in (0.1, 0.2, 0.6)]
    a = average(fs)
    np.testing.assert_allclose(a.matrix, np.mean([f.matrix for f in fs], axis=0),
                               rtol=1e-14, atol=1e-15)
    assert a.regularization == pytest.approx(0.3)
    assert (a.n_train, a.rank, a.order, a.lag) == (300, 3, 3, 2.0)


def test_average_weighted():
    rng = np.random.default_rng(8)
    fs = [random_filter(rng, n_train=10 * (k + 1), rank=k + 1) for k in range(3)]
    w = [1.0, 3.0, 0.0]
    a = average(fs, w)
    np.testing.assert_allclose(a.matrix, 0.25 * fs[0].matrix + 0.75 * fs[1].matrix,
                               rtol=1e-14, atol=1e-15)
    assert a.n_train == 30     # zero-weight filter 2 contributes nothing
    assert a.rank is None      # ranks 1 and 2 differ
    assert average([fs[0]], [2.0]).matrix.tobytes() == fs[0].matrix.tobytes()


def test_average_keeps_common_pol_delay_and_loop():
    rng = np.random.default_rng(13)
    a = random_filter(rng, pol_delay=2.0, loop="lo")
    b = random_filter(rng, pol_delay=2.0, loop="lo")
    c = random_filter(rng, pol_delay=3.0, loop="other")
    assert (average([a, b]).pol_delay, average([a, b]).loop) == (2.0, "lo")
    assert (blend(a, b, 0.5).pol_delay, blend(a, b, 0.5).loop) == (2.0, "lo")
    assert (average([a, c]).pol_delay, average([a, c]).loop) == (None, None)
    assert average([a, c], [1.0, 0.0]).loop == "lo"  # zero weight: c does not count


@pytest.mark.parametrize("other, match", [
    (dict(order=4), "filter 1 has order 4, filter 0 has order 3"),
    (dict(lag=1.5), "lag"),
    (dict(m_extra=1), "m_in"),
    (dict(m_out=4, m_extra=3), "m_out"),
])
def test_average_refuses_mismatched(other, match):
    rng = np.random.default_rng(9)
    with pytest.raises(ValueError, match=match):
        average([random_filter(rng), random_filter(rng, **other)])


@pytest.mark.parametrize("weights, match", [
    ([1.0], "expected 2 weights"),
    ([1.0, -1.0], ">= 0"),
    ([1.0, np.nan], "finite"),
    ([0.0, 0.0], "all zero"),
])
def test_average_refuses_bad_weights(weights, match):
    rng = np.random.default_rng(10)
    with pytest.raises(ValueError, match=match):
        average([random_filter(rng), random_filter(rng)], weights)
    with pytest.raises(ValueError):
        average([])


def test_blend():
    rng = np.random.default_rng(11)
    cur, new = random_filter(rng), random_filter(rng)
    b = blend(cur, new, 0.1)
    np.testing.assert_allclose(b.matrix, 0.9 * cur.matrix + 0.1 * new.matrix,
                               rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(blend(cur, new, 1.0).matrix, new.matrix)
    for g in (0.0, -0.1, 1.5, np.nan):
        with pytest.raises(ValueError, match="gain"):
            blend(cur, new, g)
    with pytest.raises(ValueError, match="order"):
        blend(cur, random_filter(rng, order=2), 0.5)


# --- telemetry validation ---

def test_nan_telemetry_names_frame():
    x = np.zeros((100, 4))
    x[17, 2] = np.nan
    x[40, 0] = np.inf
    with pytest.raises(ValueError, match="telemetry frame 17 holds NaN or Inf"):
        Filter.identity(4, 3, 1.0).predict(x)
    u = np.zeros((100, 2))
    u[5, 1] = -np.inf
    with pytest.raises(ValueError, match="inputs frame 5 holds NaN or Inf"):
        Filter.identity(4, 3, 1.0, m_extra=2).predict(np.zeros((100, 4)), u)


def test_wrong_shapes_name_expected_shape():
    f = Filter.identity(4, 3, 1.0, m_extra=2)
    with pytest.raises(ValueError, match=re.escape(
            "expected (T, 4) for telemetry, got (100, 3)")):
        f.predict(np.zeros((100, 3)), np.zeros((100, 2)))
    with pytest.raises(ValueError, match=re.escape("expected (T, 2) for inputs")):
        f.predict(np.zeros((100, 4)), np.zeros((100, 1)))
    with pytest.raises(ValueError, match="inputs of shape"):
        f.predict(np.zeros((100, 4)))
    with pytest.raises(ValueError, match="inputs has 99 frames, telemetry has 100"):
        join_inputs(np.zeros((100, 4)), np.zeros((99, 2)))
    with pytest.raises(ValueError, match=re.escape("reshape(-1, 1)")):
        as_frames(np.zeros(100), "telemetry")
    with pytest.raises(ValueError, match="got shape"):
        as_frames(np.zeros((2, 3, 4)), "telemetry")
    with pytest.raises(ValueError, match="numeric"):
        as_frames([["a", "b"]], "telemetry")


def test_join_inputs():
    x = np.arange(12.0).reshape(4, 3)
    assert as_frames(x, "telemetry") is x   # no copy when already float64
    W, m_out = join_inputs(x.astype(np.float32), [[1], [2], [3], [4]])
    assert m_out == 3 and W.shape == (4, 4) and W.dtype == np.float64
    assert W.flags.c_contiguous
    np.testing.assert_array_equal(W[:, :3], x)
    np.testing.assert_array_equal(W[:, 3], [1, 2, 3, 4])
    W, m_out = join_inputs(x[:, ::-1], None)
    assert W.flags.c_contiguous and m_out == 3
