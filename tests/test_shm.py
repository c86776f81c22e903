"""Shared-memory frame stream through the bindings: round trip, bad headers refused."""

import os
import stat
import struct

import numpy as np
import pytest

from aopredict import _core



def loop():
    name = f"py{os.getpid()}"
    streams = ["wfs"]
    for s in streams:
        _core.shm_unlink(name, s)
    yield name
    for s in streams:
        _core.shm_unlink(name, s)


def path(loop, stream="wfs"):
    return f"/dev/shm/aopredict.{loop}.{stream}"


def test_round_trip(loop):
    w = _core.ShmWriter(loop, "wfs", 6, 4)
    r = _core.ShmReader(loop, "wfs")
    assert (r.n, r.slots, r.frame_counter, r.writer_pid) == (6, 4, 0, os.getpid())
    assert r.read_latest() == (0, None)
    for k in range(1, 11):
        w.write(np.arange(6, dtype=np.float32) * k)
        frame, data = r.read_latest()
        assert frame == k
        assert data.dtype == np.float32 and data.shape == (6,)
        np.testing.assert_array_equal(data, np.arange(6) * k)
    assert r.frame_counter == w.frame_counter == 10
    assert r.wait_next(9, 0.1) == 10
    assert r.wait_next(10, 0.01, mode="futex") is None
    with pytest.raises(ValueError, match="shape"):
        w.write(np.zeros(5, np.float32))
    assert stat.S_IMODE(os.stat(path(loop)).st_mode) == 0o600


def test_create_twice_and_unlink(loop):
    _core.ShmWriter(loop, "wfs", 2, 2)
    with pytest.raises(ValueError, match="cannot create"):
        _core.ShmWriter(loop, "wfs", 2, 2)
    assert _core.shm_unlink(loop, "wfs")
    assert not _core.shm_unlink(loop, "wfs")
    with pytest.raises(ValueError, match="cannot open"):
        _core.ShmReader(loop, "wfs")
    with pytest.raises(ValueError, match="invalid loop name"):
        _core.ShmReader("a/b", "wfs")


# Header offsets: magic u64 @0, version u32 @8, header_size @12, elem_type @16, n @20.
@pytest.mark.parametrize(
    "offset, value, message",
    [
        (0, struct.pack("<Q", 0xDEADBEEF), "bad magic"),
        (8, struct.pack("<I", 99), "version 99"),
        (12, struct.pack("<I", 64), "header size"),
        (16, struct.pack("<I", 7), "element type"),
        (20, struct.pack("<I", 0), "bad shape"),
        (20, struct.pack("<I", 1000), "stride"),
    ],
)
def test_corrupted_header_refused(loop, offset, value, message):
    w = _core.ShmWriter(loop, "wfs", 8, 2)
    _core.ShmReader(loop, "wfs")  # valid before
    with open(path(loop), "r+b") as f:
        f.seek(offset)
        f.write(value)
    with pytest.raises(ValueError, match=message):
        _core.ShmReader(loop, "wfs")
    del w


def test_wrong_expected_shape_refused(loop):
    _core.ShmWriter(loop, "wfs", 8, 2)
    with pytest.raises(ValueError, match="expected n = 9"):
        _core.ShmReader(loop, "wfs", n=9)


def test_truncated_segment_refused(loop):
    _core.ShmWriter(loop, "wfs", 8, 2)
    os.truncate(path(loop), 16)
    with pytest.raises(ValueError, match="too small"):
        _core.ShmReader(loop, "wfs")
