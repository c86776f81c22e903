"""Short fuzzing runs (atheris): segment headers and filter files never crash the readers.

Each target of tests/fuzz_targets.py runs for RUNS inputs in a subprocess with a fixed
seed; a crash, an unexpected exception or a broken invariant is a nonzero exit and fails
the test with the fuzzer's output. benchmarks/bench_fuzz.py runs them longer.

The bugs the fuzzers found are pinned by the regression tests below (all fixed). KNOWN
(see fuzz_targets.py) would let reported, unfixed bugs pass; none is open, so it is empty.
The harness's own re-checksumming skips inputs declaring huge arrays whatever KNOWN says.
"""
import base64
import glob
import os
import pathlib
import signal
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest

import aopredict
from aopredict import _core

pytest.importorskip("atheris", reason="atheris not installed (pip install '.[test]')")

HERE = pathlib.Path(__file__).resolve().parent
RUNS = int(os.environ.get("AOPREDICT_FUZZ_RUNS", "2000"))
KNOWN = ""  # see the docstring


def run_target(target, runs, seed, work, known=KNOWN, timeout=600):
    """Run one target in a subprocess; (returncode, output). Removes its shm segments."""
    env = dict(os.environ, AOPREDICT_FUZZ_WORK=str(work / "work"), AOPREDICT_FUZZ_KNOWN=known)
    proc = subprocess.Popen(
        [sys.executable, str(HERE / "fuzz_targets.py"), target, f"-runs={runs}", f"-seed={seed}",
         "-timeout=20", f"-artifact_prefix={work}/"],
        cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    finally:
        for p in glob.glob(f"/dev/shm/aopredict.fz{proc.pid}.*"):
            os.unlink(p)
    return proc.returncode, out


@pytest.mark.parametrize("target", ["stream", "filter", "fits"])
def test_fuzz_short(target, tmp_path):
    rc, out = run_target(target, RUNS, seed=12345, work=tmp_path)
    tail = "\n".join(line for line in out.splitlines() if not line.startswith(("#", "INFO:")))[-6000:]
    assert rc == 0, f"fuzz target {target} failed (exit {rc}):\n{tail}"
    assert f"Done {RUNS} runs" in out, out[-2000:]
    assert not list(tmp_path.glob("crash-*"))


# --- bugs found by the fuzzers, not fixed yet ---

# The fuzzer's input, zlib + base64: SIMPLE = F, AOPLAG = NAN, valid checksums.
UNPARSABLE_CARD = (
    "eNrtlE9oHFUcgGslEIQKim3Ei7+WNpulXXdnt0loSvu6yWzskuxszE5qSMjhZfdtMmbnzfLm7dpFTYqXFvEiPfgPxUOhB6En"
    "8Q9CXtVSJI2wNGsEpcRKm3YhamxN04Kgb5Ks1jKr9uRlPnjMYZhvvt+8mUnFE329MYAD4EI3BCFt0azFTBu4Bd1xPQU2xzSD"
    "WQZc6YzrffFBV1+gba/0YcZwCTKYY+ClPIF/QYsOxlNQpy8sfbRgjhIGVrZmNkxCbcOidn2f4u5TwnDfrPnCdfoi9++LJvu6"
    "E3odn+I8PyvPSMZIc8gaOS4nlwcCzhZhDkXCnNH/7kv2q7H+On3BmsViGcI6IMuwSWwwKPBxAuOGzS1WuqevN/q0a58W1aRv"
    "o86pyOExGF43jvzDvIm4Vmde530p4lxBFuVlo0HzBb6eCC2c5IhJuKzbDeQoZ9j/py85oEPdee/ybaSSzIazTl9/zG3e0FOh"
    "kLMfujExblGrKKc1RzN4DzCSw9woEueDMQmm8o3EYy0qV/01X1Trce9rlT7OCjSNnajUERUYphP7IaA4GwzUosSlT9P7NTef"
    "Egqt+bBBDToGzHrehpbalhZJWh5t/70XdR2OdfWkBhIHwDdkRVScU9Qjcg3J5ZOng3BYHYD0OElP2AUTCvnMWmo4FG4LKOGA"
    "EtHDSkfrvo7W2qekRvWo1Mk+X1ukvT0SVkJ7fX/dLrj+JyhQg/83a0xTwcPDw8PD4/9GzD4wcuydXZPi5s+Hnun8YVJco5/e"
    "eLV5VVx+7rXyS6cqonKwa3Ol3IK+HfS9tfzZbbR8ZsfUh6MnxVn74uLCu41o5VLj7FxjXlyNdz/7YPOTaH5qZ1P5OkNL1Y7e"
    "NF5AHz8Sek9rMMW1menlR8fOiB8nz7ePvHJdXOrBnb+cbkCzwaGTDaxJLPsIeeGnL8XM+a7FN7d9Ls7hF5Wd311Al7W3s4nd"
    "w+hC6eb+0spjaH7a3PNV9bS4suS/U3m5KM6+HrhVFVdQdVvqkzduzKDVq48/fLS8IH7dtX3x4PEkur2vccfFzu1o5cQH7z/h"
    "P46qm46dO7R5GJWXvtG+L50SlabkR6XpZrSqb5l6aOkL9PtI+9yWr0vot7mprfMntm7y8PDw8PDw8PDwuIs/AJEfe9w="
)


def filter_file(tmp_path, card=None, value=None):
    path = tmp_path / "f.fits"
    aopredict.Filter(np.ones((2, 6)), 2, 1.5).save(path)
    raw = bytearray(path.read_bytes())
    if card:
        k = next(k for k in range(0, 2880, 80) if raw[k:k + 8] == card.ljust(8).encode())
        raw[k + 10:k + 30] = value.rjust(20).encode()
        path.write_bytes(bytes(raw))
    return path


def test_load_unparsable_card_is_filter_error(tmp_path):
    path = tmp_path / "f.fits"
    path.write_bytes(zlib.decompress(base64.b64decode(UNPARSABLE_CARD)))
    with pytest.raises(aopredict.FilterError):
        aopredict.Filter.load(path)


def test_load_second_simple_card_is_filter_error(tmp_path):
    path = filter_file(tmp_path)
    raw = bytearray(path.read_bytes())
    k = next(k for k in range(0, 2880, 80) if raw[k:k + 8] == b"AOPMOUT ")
    raw[k:k + 30] = b"SIMPLE  = " + b"''".rjust(20)
    path.write_bytes(bytes(raw))
    with pytest.raises(aopredict.FilterError):
        aopredict.Filter.load(path)


def test_load_huge_naxis1_is_filter_error(tmp_path):
    path = filter_file(tmp_path, "NAXIS1", "1000000000000")
    with pytest.raises(aopredict.FilterError):
        aopredict.Filter.load(path)


class TooLong(BaseException):  # not an Exception: Filter.load would turn that into FilterError
    pass


def load_within(path, seconds=5.0):
    """Filter.load(path), failing (not hanging) if it runs longer than ``seconds``."""
    def too_long(signum, frame):
        raise TooLong(f"Filter.load still running after {seconds} s")

    old = signal.signal(signal.SIGALRM, too_long)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        return aopredict.Filter.load(path)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def test_load_huge_naxis_returns_quickly(tmp_path):
    path = filter_file(tmp_path, "NAXIS", "1000000000")
    with pytest.raises(aopredict.FilterError):
        load_within(path)


def test_attach_after_crash_mid_publish(tmp_path):
    """Found by the filter target: a publisher re-attached after its predecessor died mid-publish
    (slot seqlock left odd) used to write that slot with an odd seq, so the consumer answered
    busy forever and every other generation was lost."""
    loop = f"fzodd{os.getpid()}"
    _core.filter_channel_unlink(loop)
    try:
        pub = _core.FilterPublisher(loop, 2, 3, 2)
        con = _core.FilterConsumer(loop, 2, 3, 2)
        pub.publish(np.ones((2, 6), np.float32), lag=2.0, pol_delay=2.0)  # generation 1 -> slot 1
        assert con.poll()[0] == 1
        path = f"/dev/shm/aopredict.{loop}.filter"
        with open(path, "r+b") as f:  # died while writing slot 0: its seq stays odd
            payload = struct.unpack_from("<Q", f.read(128), 48)[0]
            f.seek(payload)
            f.write(struct.pack("<Q", 1))
        del pub
        again = _core.FilterPublisher(loop, 2, 3, 2, attach=True)
        for k in (2, 3):
            gen = again.publish(np.full((2, 6), k, np.float32), lag=2.0, pol_delay=2.0)
            got = next((r for r in (con.poll() for _ in range(100)) if r is not None), None)
            assert got is not None and got[0] == gen, f"generation {gen}: {con.last_status}"
    finally:
        _core.filter_channel_unlink(loop)


def test_load_extension_with_huge_naxis_is_refused_at_once(tmp_path):
    """Found by the 10⁵-input run: astropy reads every HDU, so an appended extension
    declaring NAXIS = 10⁹ hung Filter.load; a filter file is exactly one HDU."""
    path = filter_file(tmp_path)
    ext = "".join(c.ljust(80) for c in ("XTENSION= 'IMAGE   '", "BITPIX  =                  -32",
                                        "NAXIS   =           1000000000", "END"))
    path.write_bytes(path.read_bytes() + ext.ljust(2880).encode())
    with pytest.raises(aopredict.FilterError, match="one HDU"):
        load_within(path)
    (tmp_path / "b").mkdir()
    valid = filter_file(tmp_path / "b")
    with open(valid, "ab") as f:
        f.write(b"\0" * 10)
    with pytest.raises(aopredict.FilterError, match="one HDU"):
        aopredict.Filter.load(valid)
