"""Two-slot filter channel through the bindings: round trip, corruption and bad dims refused."""

import os
import stat
import struct
import zlib

import numpy as np
import pytest

from aopredict import _core

M_OUT, M_IN, ORDER = 3, 5, 2
N = M_OUT * M_IN * ORDER
HEADER = 192  # sizeof(FilterHeader): fixed fields, the loop name, the published word
SLOT_HDR = 64
STRIDE = SLOT_HDR + (N * 4 + 63) // 64 * 64



def loop(request):
    name = f"pyf{os.getpid()}_{request.node.name[5:20]}".replace("[", "_").replace("]", "")
    _core.filter_channel_unlink(name)
    yield name
    _core.filter_channel_unlink(name)


def path(loop):
    return f"/dev/shm/aopredict.{loop}.filter"


def filt(scale):
    return (np.arange(N, dtype=np.float32) * scale).reshape(M_OUT, M_IN * ORDER)


def test_round_trip(loop):
    pub = _core.FilterPublisher(loop, M_OUT, M_IN, ORDER)
    con = _core.FilterConsumer(loop, M_OUT, M_IN, ORDER)
    assert stat.S_IMODE(os.stat(path(loop)).st_mode) == 0o600
    assert con.poll() is None and con.last_status == "no_update"
    for k in range(1, 6):
        assert pub.publish(filt(k), lag=2.0, pol_delay=2.0) == k
        gen, m = con.poll()
        assert gen == k and m.dtype == np.float32 and m.shape == (M_OUT, M_IN * ORDER)
        np.testing.assert_array_equal(m, filt(k))
        assert con.poll() is None
    pub.publish(filt(7), lag=2.0, pol_delay=2.0)
    pub.publish(filt(8), lag=2.0, pol_delay=2.0)
    gen, m = con.poll()
    assert gen == 7
    np.testing.assert_array_equal(m, filt(8))
    assert (con.rejects, con.accepted, con.generation) == (0, 6, 7)
    # One publisher at a time, even in one process; once it is gone the
    # trainer re-attaches and generations continue.
    with pytest.raises(ValueError, match="another writer holds it"):
        _core.FilterPublisher(loop, M_OUT, M_IN, ORDER, attach=True)
    del pub
    again = _core.FilterPublisher(loop, M_OUT, M_IN, ORDER, attach=True)
    assert again.generation == 7 and again.publish(filt(1), lag=2.0, pol_delay=2.0) == 8
    assert con.poll()[0] == 8
    with pytest.raises(ValueError, match="shape"):
        again.publish(np.zeros((M_OUT, M_IN), np.float32), lag=2.0, pol_delay=2.0)
    with pytest.raises(ValueError, match="lag"):
        again.publish(filt(1), lag=0.0, pol_delay=2.0)
    with pytest.raises(ValueError, match="pol_delay"):
        again.publish(filt(1), lag=2.0, pol_delay=float("nan"))


def test_crc_matches_zlib():
    data = filt(1.5).tobytes()
    assert _core.crc32(data) == zlib.crc32(data)
    assert _core.crc32(b"123456789") == 0xCBF43926


def test_stored_crc_and_slot(loop):
    pub = _core.FilterPublisher(loop, M_OUT, M_IN, ORDER)
    pub.publish(filt(2), lag=2.5, pol_delay=1.75)  # generation 1 goes to slot 1 (slot 0 is the initially "active" one)
    raw = open(path(loop), "rb").read()
    slot = HEADER + STRIDE
    gen = int.from_bytes(raw[slot + 8 : slot + 16], "little")
    count = int.from_bytes(raw[slot + 16 : slot + 20], "little")
    crc = int.from_bytes(raw[slot + 20 : slot + 24], "little")
    payload = raw[slot + SLOT_HDR : slot + SLOT_HDR + N * 4]
    assert (gen, count, crc) == (1, N, zlib.crc32(payload))
    lag, pol_delay = struct.unpack_from("<dd", raw, slot + 24)
    assert (lag, pol_delay) == (2.5, 1.75)
    assert raw[64:128].rstrip(b"\0").decode() == loop  # the header names the loop
    np.testing.assert_array_equal(np.frombuffer(payload, np.float32).reshape(M_OUT, -1), filt(2))


def test_corruption_refused(loop):
    pub = _core.FilterPublisher(loop, M_OUT, M_IN, ORDER)
    con = _core.FilterConsumer(loop, M_OUT, M_IN, ORDER)
    pub.publish(filt(1), lag=2.0, pol_delay=2.0)
    with open(path(loop), "r+b") as f:  # flip one payload byte of slot 1
        f.seek(HEADER + STRIDE + SLOT_HDR + 9)
        b = f.read(1)
        f.seek(HEADER + STRIDE + SLOT_HDR + 9)
        f.write(bytes([b[0] ^ 0x10]))
    assert con.poll() is None
    assert con.last_status == "rejected" and con.last_reject == "CRC mismatch" and con.rejects == 1
    assert con.poll() is None and con.rejects == 1  # that generation is skipped, not re-counted
    bad = filt(1)
    bad[1, 2] = np.nan
    pub.publish(bad, lag=2.0, pol_delay=2.0)
    assert con.poll() is None and con.last_reject == "non-finite value" and con.rejects == 2
    assert pub.publish(filt(3), lag=2.0, pol_delay=2.0) == 3
    gen, m = con.poll()
    assert gen == 3
    np.testing.assert_array_equal(m, filt(3))


def test_bad_dims_and_headers(loop):
    with pytest.raises(ValueError, match="cannot open"):
        _core.FilterConsumer(loop, M_OUT, M_IN, ORDER)
    _core.FilterPublisher(loop, M_OUT, M_IN, ORDER)
    with pytest.raises(ValueError, match="cannot create"):
        _core.FilterPublisher(loop, M_OUT, M_IN, ORDER)
    with pytest.raises(ValueError, match="bad shape"):
        _core.FilterConsumer(loop, M_OUT, M_IN, ORDER + 1)
    with pytest.raises(ValueError, match="bad dims"):
        _core.FilterConsumer(loop, M_OUT, M_OUT - 1, ORDER)
    with open(path(loop), "r+b") as f:
        f.seek(0)
        f.write(b"\0")
    with pytest.raises(ValueError, match="bad magic"):
        _core.FilterConsumer(loop, M_OUT, M_IN, ORDER)


def test_cleanup(loop):
    _core.FilterPublisher(loop, 1, 1, 1)
    assert os.path.exists(path(loop))
    assert _core.filter_channel_unlink(loop)
    assert not os.path.exists(path(loop))
    assert not _core.filter_channel_unlink(loop)
    with pytest.raises(ValueError, match="invalid loop name"):
        _core.filter_channel_unlink("a.b")
