"""ImageStreamIO streams: the layout against files written by the real library, reading,
writing by the library's convention, semaphores, and hostile or re-created files."""
import ctypes
import json
import mmap
import os
import pathlib
import shutil
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from aopredict import _core

DATA = pathlib.Path(__file__).parent / "data" / "isio"
LAYOUT = json.loads((DATA / "layout.json").read_text())
F = _core.isio_layout()["fields"]
# What make_golden.c wrote: (shape, ImageStreamIO datatype, updates, nsem, nkw).
GOLDEN = {"aopg_wfs": ((8, 6), 9, 2, 10, 4), "aopg_dm": ((50,), 9, 1, 10, 0),
          "aopg_f64": ((12,), 10, 3, 3, 1), "aopg_cam": ((4, 5), 4, 1, 10, 2)}
MATH_DATA = 2


def golden_values(name):
    shape, dtype, updates, _, _ = GOLDEN[name]
    v = 0.5 * np.arange(int(np.prod(shape))) - 3.0 + (updates - 1)
    return (2 * v).astype(np.int16).astype(np.float32) if dtype == 4 else v.astype(np.float32)


@pytest.fixture
def golden(tmp_path):
    """A private copy of a golden file (reading claims a semaphore: it writes)."""
    def copy(name):
        dst = tmp_path / f"{name}.im.shm"
        shutil.copyfile(DATA / f"{name}.im.shm", dst)
        return dst
    return copy


def test_field_offsets_are_the_real_librarys():
    lay = _core.isio_layout()
    assert lay["version"] == LAYOUT["version"] == "2.00"
    for field, (offset, _) in LAYOUT["IMAGE_METADATA"].items():
        assert F[field] == offset, field
    for key in ("IMAGE_METADATA", "IMAGE_KEYWORD", "sem_t", "STREAM_PROC_TRACE"):
        assert lay[key] == LAYOUT["sizeof"][key], key


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_golden_sections_and_data(golden, name):
    info = _core.isio_inspect(str(DATA / f"{name}.im.shm"))
    assert info["error"] == ""
    want = LAYOUT["streams"][name]
    got = info["layout"]["offsets"]
    for key in ("data", "kw", "semfile", "semlog", "semReadPID", "semWritePID", "semctrl",
                "semstatus", "streamproctrace", "memsize"):
        assert got[key] == want[key], key
    shape, dtype, updates, nsem, nkw = GOLDEN[name]
    lay = info["layout"]
    assert lay["name"] == name and lay["naxis"] == len(shape) and lay["datatype"] == dtype
    assert lay["size"][:len(shape)] == shape and lay["nsem"] == nsem and lay["nkw"] == nkw
    assert info["cnt0"] == updates
    s = _core.IsioStream.open(str(golden(name)))
    np.testing.assert_array_equal(s.read(), golden_values(name))
    assert s.cnt0 == updates


def _volatile(lay):
    """Byte ranges a stream's creation or writer stamps differently each run."""
    ranges = [(F[k], F[k] + 16) for k in ("creationtime", "lastaccesstime", "atime", "writetime")]
    ranges += [(F["creatorPID"], F["creatorPID"] + 4), (F["inode"], F["inode"] + 8)]
    o = lay["offsets"]
    ranges.append((o["semWritePID"], o["semWritePID"] + 4 * lay["nsem"]))  # the writer's pid
    return ranges


@pytest.mark.parametrize("name", ["aopg_wfs", "aopg_dm", "aopg_f64"])
def test_created_stream_matches_the_library_field_by_field(tmp_path, name):
    shape, dtype, updates, nsem, nkw = GOLDEN[name]
    path = tmp_path / f"{name}.im.shm"
    s = _core.IsioStream.create(str(path), list(shape), dtype, nsem=nsem, nkw=nkw,
                                imagetype=MATH_DATA)
    n = int(np.prod(shape))
    for u in range(updates):
        s.write((0.5 * np.arange(n) - 3.0 + u).astype(np.float32))
    s.close()
    ours = bytearray(path.read_bytes())
    theirs = bytearray((DATA / f"{name}.im.shm").read_bytes())
    assert len(ours) == len(theirs)
    lay = _core.isio_inspect(str(path))["layout"]
    # What make_golden.c wrote besides the library: keywords, and a reader on semaphore 1.
    o = lay["offsets"]
    kw_bytes = 128 * min(nkw, 3)
    ours[o["kw"]:o["kw"] + kw_bytes] = theirs[o["kw"]:o["kw"] + kw_bytes]
    ours[o["semReadPID"] + 4:o["semReadPID"] + 8] = struct.pack("<i", 12345)
    for a, b in _volatile(lay):
        ours[a:b] = theirs[a:b] = bytes(b - a)
    for field, (offset, size) in LAYOUT["IMAGE_METADATA"].items():
        assert ours[offset:offset + size] == theirs[offset:offset + size], field
    for section in ("data", "kw", "semfile", "semlog", "semReadPID", "semWritePID", "semctrl",
                    "semstatus", "streamproctrace"):
        start = o[section]
        stop = min(v for v in list(o.values()) + [len(ours)] if v > start) if section != "kw" \
            else o["semfile"]
        assert ours[start:stop] == theirs[start:stop], section
    # The writer's pid is in semWritePID (ours: this process; theirs: make_golden's).
    wp = o["semWritePID"]
    assert struct.unpack_from("<i", path.read_bytes(), wp)[0] == os.getpid()


def _sem_value(path, lay, index):
    raw = pathlib.Path(path).read_bytes()
    return struct.unpack_from("<Q", raw, lay["offsets"]["semfile"] + 32 * index)[0] & 0xFFFFFFFF


def test_reader_claims_a_semaphore_and_wakes_on_a_write(tmp_path):
    path = str(tmp_path / "wfs.im.shm")
    w = _core.IsioStream.create(path, [16], 9, nsem=4)
    r = _core.IsioStream.open(path)
    k = r.claim_semaphore()
    assert k == 0 and r.claim_semaphore() == 0
    raw = pathlib.Path(path).read_bytes()
    lay = r.layout
    assert struct.unpack_from("<i", raw, lay["offsets"]["semReadPID"])[0] == os.getpid()
    assert r.wait(0.01) == "timeout"
    w.write(np.arange(16, dtype=np.float32))
    assert r.wait(1.0) == "ok"
    np.testing.assert_array_equal(r.read(), np.arange(16))
    assert r.cnt0 == 1
    # The writer stops posting at the library's maximum, 10.
    for _ in range(15):
        w.write(np.zeros(16, np.float32))
    assert [_sem_value(path, lay, i) for i in range(4)] == [10, 10, 10, 10]
    # Closing the reader gives its semaphore back.
    r.close()
    raw = pathlib.Path(path).read_bytes()
    assert struct.unpack_from("<i", raw, lay["offsets"]["semReadPID"])[0] == 0


def test_a_dead_readers_semaphore_is_taken_over(golden):
    path = golden("aopg_wfs")  # semReadPID[1] = 12345, -1 elsewhere
    lay = _core.isio_inspect(str(path))["layout"]
    with open(path, "r+b") as f:
        for i in range(10):
            f.seek(lay["offsets"]["semReadPID"] + 4 * i)
            f.write(struct.pack("<i", 1 if i != 7 else 999999))  # pid 1 lives; 999999 does not
    r = _core.IsioStream.open(str(path))
    assert r.claim_semaphore() == 7


def _poke(path, offset, fmt, value):
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(struct.pack(fmt, value))


@pytest.mark.parametrize("field, fmt, value, reason", [
    ("version", "<5s", b"1.00\0", "version '1.00'"),
    ("naxis", "<B", 0, "naxis 0"),
    ("size", "<I", 9, "nelement 48 disagrees"),
    ("nelement", "<Q", 47, "nelement 47 disagrees"),
    ("datatype", "<B", 99, "unknown datatype 99"),
    ("datatype", "<B", 10, "imdatamemsize 192 is not 48 x 8"),
    ("imdatamemsize", "<Q", 200, "imdatamemsize 200"),
    ("location", "<b", 0, "GPU memory"),
    ("shared", "<B", 0, "not a shared-memory stream"),
    ("sem", "<H", 11, "the header describes"),
    ("NBkw", "<H", 65535, "the header describes"),
    ("CBsize", "<I", 3, "the header describes"),
])
def test_bad_headers_are_refused_with_the_reason(golden, field, fmt, value, reason):
    path = golden("aopg_wfs")
    _poke(path, F[field], fmt, value)
    assert reason in _core.isio_inspect(str(path))["error"]
    with pytest.raises(ValueError, match=reason):
        _core.IsioStream.open(str(path))


@pytest.mark.parametrize("change", ["truncated", "extended", "tiny"])
def test_a_file_of_the_wrong_size_is_refused(golden, change):
    path = golden("aopg_wfs")
    size = path.stat().st_size
    os.truncate(path, {"truncated": size - 8, "extended": size + 8, "tiny": 100}[change])
    with pytest.raises(ValueError, match="bytes"):
        _core.IsioStream.open(str(path))


def test_wrong_datatype_for_the_role_is_refused(golden):
    with pytest.raises(ValueError, match="int16"):
        _core.IsioStream.open(str(golden("aopg_cam")), role="writer")
    np.testing.assert_array_equal(_core.IsioStream.open(str(golden("aopg_cam"))).read(),
                                  golden_values("aopg_cam"))


@pytest.mark.parametrize("field, fmt, value", [("size", "<I", 9), ("datatype", "<B", 10),
                                               ("version", "<5s", b"9.99\0"),
                                               ("sem", "<H", 200)])
def test_a_header_rewritten_after_open_is_refused_for_good(golden, field, fmt, value):
    path = golden("aopg_wfs")
    r = _core.IsioStream.open(str(path))
    w = _core.IsioStream.open(str(path), role="writer")
    original = path.read_bytes()[F[field]:F[field] + struct.calcsize(fmt)]
    _poke(path, F[field], fmt, value)
    for call in (r.read, lambda: w.write(np.zeros(48, np.float32))):
        with pytest.raises(ValueError, match="corrupt"):
            call()
    _poke(path, F[field], f"<{len(original)}s", original)  # put back: still refused (latched)
    with pytest.raises(ValueError, match="corrupt"):
        r.read()
    assert not r.intact()


def test_a_file_truncated_under_the_reader_does_not_crash(golden):
    path = golden("aopg_wfs")
    r = _core.IsioStream.open(str(path))
    os.truncate(path, 0)
    with pytest.raises(ValueError, match="corrupt"):
        r.read()


def test_a_torn_frame_is_reported_busy(golden):
    path = golden("aopg_dm")
    r = _core.IsioStream.open(str(path))
    _poke(path, F["write"], "<B", 1)  # a writer is mid-frame
    with pytest.raises(ValueError, match="busy"):
        r.read()
    _poke(path, F["write"], "<B", 0)
    np.testing.assert_array_equal(r.read(), golden_values("aopg_dm"))


def test_recreation_is_detected(tmp_path):
    path = str(tmp_path / "dm.im.shm")
    s = _core.IsioStream.create(path, [8], 9)
    r = _core.IsioStream.open(path)
    assert not r.replaced()
    s.close()
    os.unlink(path)
    _core.IsioStream.create(path, [8], 9)
    assert r.replaced()


def test_world_writable_files_are_refused_when_configured(tmp_path):
    path = str(tmp_path / "w.im.shm")
    _core.IsioStream.create(path, [8], 9, mode=0o666)
    assert os.stat(path).st_mode & 0o777 == 0o666
    _core.IsioStream.open(path)  # the library's own mode: accepted by default
    with pytest.raises(ValueError, match="lets any user write"):
        _core.IsioStream.open(path, world_writable=False)


@pytest.mark.skipif(os.geteuid() != 0, reason="changing a file's owner needs root")
def test_owner_policy(tmp_path):
    path = str(tmp_path / "o.im.shm")
    _core.IsioStream.create(path, [8], 9)
    os.chown(path, 12345, 23456)
    with pytest.raises(ValueError, match="owned by uid 12345"):
        _core.IsioStream.open(path)
    _core.IsioStream.open(path, owners=[12345])
    _core.IsioStream.open(path, groups=[23456])


def test_stream_directory_follows_milk_shm_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    assert _core.isio_shm_dir() == str(tmp_path)
    assert _core.isio_stream_path("wfs") == f"{tmp_path}/wfs.im.shm"
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path / "missing"))
    assert _core.isio_shm_dir() in ("/milk/shm", "/tmp")
    with pytest.raises(ValueError, match="longer than"):
        _core.isio_stream_path("x" * 80)


# --- semaphores: hostile bytes, and the library's own sem_* on the other side ---

def _sem_offset(stream, index=0):
    return stream.layout["offsets"]["semfile"] + 32 * index


@pytest.mark.parametrize("private", [129, 135, 136, 137, 143, -1])
def test_garbage_semaphores_neither_hang_nor_abort(tmp_path, private):
    """glibc's sem_* choose the futex operation from the semaphore's bytes: garbage there made
    sem_post wait forever or abort, and sem_clockwait sleep for hours. Ours stay bounded."""
    code = f"""
import struct, time, numpy as np
from aopredict import _core
path = {str(tmp_path / 's.im.shm')!r}
w = _core.IsioStream.create(path, [4], 9, nsem=2)
r = _core.IsioStream.open(path)
assert r.claim_semaphore() == 0
with open(path, 'r+b') as f:
    for i in range(2):
        f.seek(w.layout['offsets']['semfile'] + 32 * i)
        f.write(struct.pack('<QiI', 5 << 32, {private}, 0))  # 5 waiters, value 0, bad flag
    f.seek(w.layout['offsets']['semlog'])
    f.write(struct.pack('<QiI', 7 << 32, {private}, 0))
t0 = time.monotonic()
assert r.wait(0.2) == 'timeout'
waited = time.monotonic() - t0
w.write(np.ones(4, np.float32))
assert r.wait(0.2) == 'ok'
print(waited, time.monotonic() - t0)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=20)
    assert out.returncode == 0, out.stderr
    waited, total = map(float, out.stdout.split())
    assert 0.19 < waited < 1.0 and total < 2.0


def _libc_sem(path, offset):
    """(mmap, address) of the semaphore at `offset` of the file, for libc's sem_* calls."""
    f = open(path, "r+b")
    mm = mmap.mmap(f.fileno(), 0)
    f.close()
    return mm, ctypes.addressof(ctypes.c_char.from_buffer(mm, offset))


def test_semaphores_interoperate_with_glibc(tmp_path):
    """A glibc sem_timedwait (the library's readers) is woken by our post, and our wait by a
    glibc sem_post (the library's writers)."""
    libc = ctypes.CDLL(None, use_errno=True)
    path = str(tmp_path / "s.im.shm")
    w = _core.IsioStream.create(path, [4], 9, nsem=2)
    mm, addr = _libc_sem(path, _sem_offset(w, 1))
    result = {}

    class Timespec(ctypes.Structure):
        _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]

    def glibc_wait():
        deadline = time.time() + 5
        ts = Timespec(int(deadline), int((deadline % 1) * 1e9))
        t0 = time.monotonic()
        result["rc"] = libc.sem_timedwait(ctypes.c_void_p(addr), ctypes.byref(ts))
        result["s"] = time.monotonic() - t0

    th = threading.Thread(target=glibc_wait)
    th.start()
    time.sleep(0.2)  # the waiter is registered
    w.write(np.ones(4, np.float32))
    th.join(10)
    assert result["rc"] == 0 and result["s"] < 1.0
    r = _core.IsioStream.open(path)
    assert r.claim_semaphore() == 0
    mm0, addr0 = _libc_sem(path, _sem_offset(w, 0))
    libc.sem_trywait(ctypes.c_void_p(addr0))  # the post of the write above, taken
    threading.Timer(0.2, lambda: libc.sem_post(ctypes.c_void_p(addr0))).start()
    t0 = time.monotonic()
    assert r.wait(5.0) == "ok" and time.monotonic() - t0 < 1.0
    del addr, addr0
    mm.close()
    mm0.close()


def test_a_wrong_shape_is_refused_before_mapping(golden):
    path = str(golden("aopg_wfs"))  # 8 x 6: numpy shape (6, 8)
    with pytest.raises(ValueError, match="48 values per frame, the loop has 47"):
        _core.IsioStream.open(path, n=47)
    with pytest.raises(ValueError, match=r"frame shape 6 x 8 \(numpy order\), the mask's is 8 x 6"):
        _core.IsioStream.open(path, n=48, shape=[8, 6])
    assert _core.IsioStream.open(path, n=48, shape=[6, 8]).read().shape == (48,)


def test_a_second_writer_is_refused(golden):
    path = str(golden("aopg_dm"))
    w = _core.IsioStream.open(path, role="writer")
    with pytest.raises(ValueError, match="another aopredict writer holds it"):
        _core.IsioStream.open(path, role="writer")
    w.close()
    _core.IsioStream.open(path, role="writer")


def test_a_stolen_semaphore_is_claimed_again(golden):
    path = golden("aopg_dm")
    r = _core.IsioStream.open(str(path))
    k = r.claim_semaphore()
    off = r.layout["offsets"]["semReadPID"]
    _poke(path, off + 4 * k, "<i", 1)  # pid 1 (alive) took it
    assert r.ensure_claim() not in (-1, k)
    raw = path.read_bytes()
    assert struct.unpack_from("<i", raw, off + 4 * r.semaphore)[0] == os.getpid()


def test_a_version_with_trailing_bytes_is_refused(golden):
    path = golden("aopg_dm")
    _poke(path, F["version"] + 5, "<B", ord("X"))
    with pytest.raises(ValueError, match="version"):
        _core.IsioStream.open(str(path))
