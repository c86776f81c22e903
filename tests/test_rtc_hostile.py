"""The aopredict-rtc daemon against hostile shared memory (issue 8).

Each test runs the real daemon binary (``daemon_command`` + ``subprocess``) on a unique loop,
with a WFS writer thread in this process at about 1 kHz. What the daemon is exposed to:

* a header rewritten after open, field by field, by ANOTHER process (a Python child that
  ``mmap``s ``/dev/shm/aopredict.<loop>.<stream>`` read-write) while the daemon runs;
* foreign segments: a WFS stream made 0666, and (as root) a ``dm`` or ``filter`` segment
  planted by uid 65534 before the daemon starts;
* a second daemon on the same loop;
* a stale filter channel (trained for another lag), then one removed and re-created;
* a WFS stall (safe state "zero") and the resume.

Each check states what a broken daemon would do to fail it.
"""
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from aopredict import _core
from aopredict.rtc.config import LoopConfig, daemon_command
from aopredict.rtc.status import STATUS_FIELDS

N, ORDER, CLIP = 8, 2, 50.0
FLAGS = _core.FRAME_FLAGS
STREAM_MAGIC = 0x4D48535044455250  # "PREDPSHM"
FILTER_MAGIC = 0x544C465044455250  # "PREDPFLT"
HOSTILE = (0, 65536, 2**32 - 1)

# Layout fields: (offset, bytes) in the 128-byte stream header / 192-byte filter header.
STREAM_FIELDS = {"magic": (0, 8), "version": (8, 4), "header_size": (12, 4), "elem_type": (16, 4),
                 "n": (20, 4), "slots": (24, 4), "slot_stride": (32, 8), "payload_offset": (40, 8),
                 "total_size": (48, 8)}
FILTER_FIELDS = {"magic": (0, 8), "version": (8, 4), "header_size": (12, 4), "elem_type": (16, 4),
                 "m_out": (20, 4), "m_in": (24, 4), "order": (28, 4), "capacity": (32, 4),
                 "slot_stride": (40, 8), "payload_offset": (48, 8), "total_size": (56, 8)}
# The status counter and the stderr event name (cpp/src/rtc.cpp, HelperState::events) of each.
COUNTER = {"wfs": "wfs_errors", "dm": "dm_errors", "telemetry": "telemetry_errors",
           "filter": "channel_errors"}
EVENT = {"wfs": "WFS stream errors", "dm": "DM stream errors",
         "telemetry": "telemetry stream errors", "filter": "filter channel errors"}
# Hostile values per (stream, field): by default one, rotating over HOSTILE field by field (so
# that every value meets every stream), which keeps the file near a minute: the daemon
# re-opens a WFS stream only after 1 s without frames and re-checks a refused filter channel
# once a second, and publishes status every 100 ms. AOPREDICT_HOSTILE_ALL_VALUES=1: all three
# values for every (stream, field) (~2.5x the runtime).
ALL_VALUES = os.environ.get("AOPREDICT_HOSTILE_ALL_VALUES") == "1"


# --------------------------------------------------------------------------- helpers

class Wfs(threading.Thread):
    """Writes WFS frames at about 1 kHz (tag = frame index); `paused` holds it back."""

    def __init__(self, loop, value=None, seed=0):
        super().__init__(daemon=True)
        self.writer = _core.ShmWriter(loop, "wfs", N, 64, attach=True)
        rng = np.random.default_rng(seed)
        # Random frames of ~CLIP: the integrator drives the commands into the clip.
        self.frames = (rng.standard_normal((1024, N)) * CLIP).astype(np.float32) \
            if value is None else np.full((1024, N), value, np.float32)
        self.stop, self.paused = threading.Event(), threading.Event()
        self.k = 0

    def run(self):
        while not self.stop.is_set():
            if not self.paused.is_set():
                self.writer.write(self.frames[self.k % len(self.frames)], tag=self.k)
                self.k += 1
            time.sleep(0.001)

    def close(self):
        self.stop.set()
        self.join(5)


class Daemon:
    """aopredict-rtc on `loop`, stderr to a file (readable while it runs)."""

    def __init__(self, loop, tmp_path, name="rtc", **kw):
        self.loop = loop
        self.log_path = tmp_path / f"{name}.log"
        self._log = open(self.log_path, "w")
        config = LoopConfig(name=loop, n_wfs=N, order=ORDER, command_clip=CLIP, **kw)
        self.proc = subprocess.Popen(daemon_command(config, tmp_path), stderr=self._log,
                                     stdout=subprocess.DEVNULL)

    @property
    def pid(self):
        return self.proc.pid

    def stderr(self):
        return self.log_path.read_text()

    def alive(self):
        return self.proc.poll() is None

    def stop(self, timeout_s=10.0):
        """SIGTERM; the exit code (the daemon is killed if it does not stop)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
                self._log.close()
                raise AssertionError(f"daemon ignored SIGTERM:\n{self.stderr()}")
        self._log.close()
        return self.proc.returncode


def wait_for(predicate, timeout_s=5.0, what="condition"):
    end = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.01)


def status_frame(loop):
    """(status dict, time_ns it was written) from a fresh reader; None if unreadable.

    A fresh reader each time: a reader that saw a corrupt header stays latched corrupt."""
    try:
        got = _core.ShmReader(loop, "status").read_latest_meta()
    except (ValueError, RuntimeError):
        return None
    if got is None:
        return None
    values, meta = got
    return dict(zip(STATUS_FIELDS, (float(v) for v in values))), int(meta["time_ns"])


def now_ns():
    return time.monotonic_ns()


def status_after(loop, t_ns, timeout_s=3.0):
    """The first status the daemon wrote after monotonic time t_ns (it writes every 100 ms)."""
    def fresh():
        got = status_frame(loop)
        return got[0] if got is not None and got[1] > t_ns else None
    return wait_for(fresh, timeout_s, "a status frame")


def status_now(loop):
    return status_after(loop, now_ns())


def until(loop, predicate, timeout_s, what, after_ns=None):
    """The first status written after `after_ns` (default: each attempt's start) for which
    predicate(status) holds."""
    def attempt():
        s = status_after(loop, now_ns() if after_ns is None else after_ns)
        return s if predicate(s) else None
    return wait_for(attempt, timeout_s, what)


def latest(loop):
    """The latest status (whenever written); None if none is readable."""
    got = status_frame(loop)
    return got and got[0]


def running(loop, frames=20, timeout_s=5.0):
    """Until the daemon's status counts `frames` frames; that status."""
    return wait_for(lambda: (s := latest(loop)) and s["frames"] >= frames and s, timeout_s,
                    f"the daemon to handle {frames} frames")


def frames_grow(loop, by=20, timeout_s=5.0):
    """Status 'frames' grows by `by` (the daemon keeps running its loop); the last status."""
    start = status_now(loop)["frames"]
    return until(loop, lambda s: s["frames"] >= start + by, timeout_s,
                 f"status frames to grow past {start + by}")


def check_commands(loop):
    """Every command in the telemetry ring and the dm ring is finite and within the clip; each
    ring is readable in full (every slot holds the frame its number says: writes through a
    hostile layout would land in other slots, and the ring would read short); and each dm
    frame equals the command of the telemetry frame answering the same WFS frame."""
    tel = _core.ShmReader(loop, "telemetry")
    t_frames, t_meta = tel.read_range(1, tel.frame_counter)
    dm = _core.ShmReader(loop, "dm")
    d_frames, d_meta = dm.read_range(1, dm.frame_counter)
    for name, reader, cmd, meta in (("telemetry", tel, t_frames[:, N:], t_meta),
                                    ("dm", dm, d_frames, d_meta)):
        held = min(int(meta[-1, 0]) if len(meta) else 0, reader.slots)
        assert len(cmd) > 0 and len(cmd) >= held - 2, f"{name} ring reads short: {len(cmd)} of {held}"
        assert np.all(np.isfinite(cmd)), f"non-finite command in {name}"
        assert np.abs(cmd).max() <= CLIP, f"{name} command {np.abs(cmd).max()} beyond the clip {CLIP}"
    by_tag = {int(tag): row for tag, row in zip(t_meta[:, 3], t_frames[:, N:])}
    matched = 0
    for tag, row in zip(d_meta[:, 3], d_frames):
        if int(tag) in by_tag:
            np.testing.assert_array_equal(row, by_tag[int(tag)])
            matched += 1
    assert matched > 0
    return t_meta, d_meta


class Hostile:
    """Another process that rewrites header words of a segment through its own read-write
    mmap of /dev/shm/<segment>; returns the value it replaced."""

    SCRIPT = r"""
import mmap, os, struct, sys
for line in sys.stdin:
    path, offset, size, value = line.split()
    fd = os.open(path, os.O_RDWR)
    try:
        m = mmap.mmap(fd, 0, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
    finally:
        os.close(fd)
    fmt = "<Q" if size == "8" else "<I"
    old = struct.unpack_from(fmt, m, int(offset))[0]
    struct.pack_into(fmt, m, int(offset), int(value))
    m.close()
    print(old, flush=True)
"""

    def __init__(self):
        self.proc = subprocess.Popen([sys.executable, "-I", "-c", self.SCRIPT], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)

    def poke(self, path, offset, size, value):
        """Write `value` (size 4 or 8 bytes, little-endian) at `offset`; the old value."""
        self.proc.stdin.write(f"{path} {offset} {size} {value}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, "the hostile writer process died"
        return int(line)

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(5)


@pytest.fixture(scope="module")
def hostile():
    h = Hostile()
    yield h
    h.close()


def header_cases():
    cases = [(s, f) for s in ("wfs", "dm", "telemetry", "status") for f in STREAM_FIELDS]
    return cases + [("filter", f) for f in FILTER_FIELDS]


def values_for(stream, field):
    if ALL_VALUES:
        return HOSTILE
    fields = list(FILTER_FIELDS if stream == "filter" else STREAM_FIELDS)
    return (HOSTILE[fields.index(field) % len(HOSTILE)],)


def original(loop, stream, field):
    if field == "magic":
        return FILTER_MAGIC if stream == "filter" else STREAM_MAGIC
    return _core.shm_inspect(f"aopredict.{loop}.{stream}")[field]


def _integrator(gain):
    """gain * [I, 0, ...]: a valid filter (noise and DC gain = gain)."""
    f = np.zeros((N, ORDER * N), np.float32)
    f[:, :N] = gain * np.eye(N, dtype=np.float32)
    return f


# --------------------------------------------------------------------------- A1: headers

@pytest.mark.parametrize("stream,field", header_cases(), ids=[f"{s}-{f}" for s, f in header_cases()])
def test_header_rewritten_by_another_process(loop, tmp_path, hostile, stream, field):
    """While the daemon runs, another process rewrites one layout field of one of its
    segments with a hostile value (0, 65536 or 2**32-1; all three with
    AOPREDICT_HOSTILE_ALL_VALUES=1), then restores it.

    Checks, and what a broken daemon would do:
    * it stays alive and stops with rc 0 on SIGTERM (a daemon that re-read the layout from
      shared memory would index out of its mapping and crash, or hang);
    * it counts each rewrite in status (that stream's counter grows after each value; a
      daemon that never re-checks the header counts nothing);
    * wfs: no frame is handled while the header is hostile, across a re-open attempt (a
      re-open that accepted the hostile header would resume on a garbage layout);
    * filter: the refusal is logged with its reason; after the restore the channel is
      re-opened and a filter published on it is adopted (a daemon that gave up on it fails);
    * it recovers once the header is restored (status frames grow again: the loop ran on
      through the rewrite of an output stream, and resumes after the one of the input);
    * every command in the dm and telemetry rings is finite, within the clip, in the slot of
      its frame number and equal between the two (writes through a hostile layout would
      land in other slots);
    * its stderr names the event (a silent daemon fails; and the status stream's own).
    """
    wfs = Wfs(loop)
    wfs.start()
    daemon = Daemon(loop, tmp_path)
    try:
        running(loop)
        path = f"/dev/shm/aopredict.{loop}.{stream}"
        offset, size = (FILTER_FIELDS if stream == "filter" else STREAM_FIELDS)[field]
        want = original(loop, stream, field)
        case = {"status": _status_case, "wfs": _wfs_case, "filter": _filter_case}.get(stream, _sink_case)
        for value in values_for(stream, field):
            assert value != want
            case(loop, hostile, path, offset, size, value, want, daemon, COUNTER.get(stream))
            assert daemon.alive(), daemon.stderr()
        assert original(loop, stream, field) == want  # restored
        if stream == "filter":
            pub = _core.FilterPublisher(loop, N, N, ORDER, attach=True)
            gen = pub.publish(_integrator(0.5), lag=2.0, pol_delay=2.0)
            until(loop, lambda s: s["generation"] == gen, 5.0, "the re-opened channel's filter to be adopted")
        check_commands(loop)
        if stream in EVENT:
            assert status_now(loop)[COUNTER[stream]] >= len(values_for(stream, field))
            wait_for(lambda: EVENT[stream] in daemon.stderr(), 3.0, f"'{EVENT[stream]}' on stderr")
    finally:
        wfs.close()
        code = daemon.stop()
    assert code == 0, daemon.stderr()
    assert "stopped after" in daemon.stderr()


def _sink_case(loop, hostile, path, offset, size, value, want, daemon, counter):
    """dm / telemetry: the daemon's own output streams. Every write after the rewrite is
    counted; once restored, the count stops growing."""
    before = latest(loop)  # written after the previous value's restore
    assert hostile.poke(path, offset, size, value) == want
    s = until(loop, lambda s: s[counter] > before[counter], 3.0,
              f"{counter} to count the rewrite to {value}", after_ns=now_ns())
    assert s["frames"] > before["frames"]  # the loop itself goes on
    assert hostile.poke(path, offset, size, want) == value
    # Two status frames written after the restore (+5 ms for a frame in flight), ~100 ms
    # apart: the counter must stand still between them while frames go on.
    first, t_first = _status_soon(loop)
    second = status_after(loop, t_first)
    assert second[counter] == first[counter], f"{counter} still growing after the restore"
    assert second["frames"] > first["frames"]


def _status_soon(loop):
    """The first status frame written >= 5 ms from now, and its time."""
    t = now_ns() + 5_000_000
    return wait_for(lambda: (got := status_frame(loop)) and got[1] > t and got, 3.0, "a status frame")


def _wfs_case(loop, hostile, path, offset, size, value, want, daemon, counter):
    """wfs: the daemon's input. Frames stop (none is handled through a hostile header), the
    error is counted, the re-open attempt after 1 s without frames refuses the header, and
    once restored the daemon re-opens the stream and goes on."""
    before = latest(loop)  # written after the previous value's restore
    assert hostile.poke(path, offset, size, value) == want
    t_bad = now_ns()
    s = until(loop, lambda s: s["wfs_errors"] > before["wfs_errors"], 3.0,
              f"wfs_errors to count the rewrite to {value}", after_ns=t_bad)
    stuck = s["frames"]
    time.sleep(max(0.0, 1.3 - (now_ns() - t_bad) * 1e-9))  # across the re-open attempt
    s = status_now(loop)
    assert s["frames"] <= stuck + 1, f"frames handled through a hostile wfs header ({value})"
    assert hostile.poke(path, offset, size, want) == value
    until(loop, lambda s: s["frames"] > stuck + 20, 4.0, "the daemon to re-open the restored wfs stream")


def _filter_case(loop, hostile, path, offset, size, value, want, daemon, counter):
    """filter: the helper sees the rewrite at its next poll, refuses the channel with the
    reason, and re-opens it (channel_reopens) once restored."""
    before = latest(loop)  # written after the previous value's restore
    refusals = daemon.stderr().count("filter channel refused")
    assert hostile.poke(path, offset, size, value) == want
    until(loop, lambda s: s["channel_errors"] > before["channel_errors"], 3.0,
          f"channel_errors to count the rewrite to {value}", after_ns=now_ns())
    wait_for(lambda: daemon.stderr().count("filter channel refused") > refusals, 2.0,
             "the refusal on stderr")
    assert status_now(loop)["frames"] > before["frames"]  # the loop does not need the channel
    assert hostile.poke(path, offset, size, want) == value
    until(loop, lambda s: s["channel_reopens"] > before["channel_reopens"], 3.0,
          "the restored channel to be re-opened")


def _status_case(loop, hostile, path, offset, size, value, want, daemon, counter):
    """status: the daemon is its writer. A reader refuses the hostile header; once restored
    the daemon's status (written with its private layout all along) is readable and
    current again."""
    before = latest(loop)
    assert hostile.poke(path, offset, size, value) == want
    time.sleep(0.11)  # over a status period: the daemon writes through the hostile header
    assert status_frame(loop) is None, "a reader accepted a hostile status header"
    assert daemon.alive(), daemon.stderr()
    assert hostile.poke(path, offset, size, want) == value
    s = status_now(loop)
    assert s["pid"] == daemon.pid and s["frames"] > before["frames"] + 50, (before, s)


def test_status_header_rewrite_is_logged(loop, tmp_path, hostile):
    """A rewritten status header leaves a trace on stderr (a line naming the status stream)
    and in status_errors, as every other stream's does (it was once silent)."""
    wfs = Wfs(loop)
    wfs.start()
    daemon = Daemon(loop, tmp_path)
    try:
        frames_grow(loop, by=20)
        path = f"/dev/shm/aopredict.{loop}.status"
        old = hostile.poke(path, 20, 4, 65536)  # n
        time.sleep(0.4)  # a few status periods written through the hostile header
        hostile.poke(path, 20, 4, old)
        assert status_now(loop)["status_errors"] > 0
    finally:
        wfs.close()
        assert daemon.stop() == 0
    prefix = f"aopredict-rtc[{loop}]: "  # the loop name itself holds "status"
    lines = [ln for ln in daemon.stderr().replace(prefix, "").splitlines() if "status" in ln]
    assert lines, daemon.stderr()


# --------------------------------------------------------------------------- A2: foreign segments

def test_world_writable_wfs_stream_is_refused(loop, tmp_path):
    """A WFS stream made 0666 (anyone could feed the loop): the daemon refuses it, says why,
    and never commands (a daemon that ignored the mode would create dm and answer the frames).
    Then the mode goes back to 0600 and the same daemon starts on it (the check discriminates)."""
    wfs = Wfs(loop)
    path = f"/dev/shm/aopredict.{loop}.wfs"
    os.chmod(path, 0o666)
    wfs.start()
    daemon = Daemon(loop, tmp_path)
    try:
        wait_for(lambda: "mode 0666" in daemon.stderr(), 5.0, "the mode refusal on stderr")
        time.sleep(0.5)
        assert daemon.alive(), daemon.stderr()
        err = daemon.stderr()
        assert "grants more than the configured 0600" in err, err
        assert not os.path.exists(f"/dev/shm/aopredict.{loop}.dm"), "it opened its dm stream"
        assert status_frame(loop) is None
        os.chmod(path, 0o600)
        frames_grow(loop, by=20)
    finally:
        wfs.close()
        code = daemon.stop()
    assert code == 0


def _as_nobody(make):
    """Run make() in a forked child as uid/gid 65534; wait for it."""
    pid = os.fork()
    if pid == 0:  # child: drop privileges, plant the segment, leave
        code = 1
        try:
            os.setgroups([])
            os.setgid(65534)
            os.setuid(65534)
            make()
            code = 0
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0, "the uid-65534 child failed"


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to plant a segment as uid 65534")
def test_foreign_dm_segment_is_refused(loop, tmp_path):
    """uid 65534 pre-creates aopredict.<loop>.dm: the daemon must not write commands into a
    segment someone else controls. It cannot start, says why, and keeps waiting (a daemon
    that attached would write frames into it: its frame counter would move)."""
    _as_nobody(lambda: _core.ShmWriter(loop, "dm", N, 64))
    dm_path = f"/dev/shm/aopredict.{loop}.dm"
    assert os.stat(dm_path).st_uid == 65534
    wfs = Wfs(loop)
    wfs.start()
    daemon = Daemon(loop, tmp_path)
    try:
        wait_for(lambda: "owned by uid 65534" in daemon.stderr(), 5.0, "the refusal on stderr")
        time.sleep(0.5)
        assert daemon.alive(), daemon.stderr()
        assert _core.shm_inspect(f"aopredict.{loop}.dm")["frame_counter"] == 0
        assert os.stat(dm_path).st_uid == 65534
        assert status_frame(loop) is None  # it did not start
    finally:
        wfs.close()
        code = daemon.stop()
    assert code == 0
    line = next(ln for ln in daemon.stderr().splitlines() if "owned by uid 65534" in ln)
    assert f"aopredict.{loop}.dm" in line, line


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to plant a segment as uid 65534")
def test_foreign_filter_channel_is_refused(loop, tmp_path):
    """uid 65534 pre-creates aopredict.<loop>.filter and publishes a valid filter: the daemon
    refuses the channel (channel_errors, stderr names the owner) and runs on its own filter.
    It runs with adopt_filter on, so a daemon that accepted the planted channel would adopt
    the planted filter (generation 1) at once."""
    def plant():
        _core.FilterPublisher(loop, N, N, ORDER).publish(_integrator(0.25), lag=2.0, pol_delay=2.0)
    _as_nobody(plant)
    assert os.stat(f"/dev/shm/aopredict.{loop}.filter").st_uid == 65534
    wfs = Wfs(loop)
    wfs.start()
    daemon = Daemon(loop, tmp_path, adopt_filter=True)
    try:
        frames_grow(loop, by=50)
        time.sleep(1.2)  # past a channel re-check
        s = status_now(loop)
        assert s["channel_errors"] >= 1 and s["generation"] == 0 and s["accepted"] == 0, s
        check_commands(loop)
    finally:
        wfs.close()
        code = daemon.stop()
    assert code == 0
    err = daemon.stderr()
    assert "filter channel refused" in err and "owned by uid 65534" in err, err


# --------------------------------------------------------------------------- A3: two daemons

def test_second_daemon_on_a_loop_is_refused(loop, tmp_path):
    """The second daemon exits with code 3 naming the first one's pid; the first keeps its
    loop (a broken writer lock would let two daemons interleave commands on one DM)."""
    wfs = Wfs(loop)
    wfs.start()
    first = Daemon(loop, tmp_path)
    try:
        frames_grow(loop, by=20)
        second = Daemon(loop, tmp_path, name="second")
        try:
            second.proc.wait(10)
        finally:
            code2 = second.stop()
        err = second.stderr()
        assert code2 == 3, err
        assert "another writer holds it" in err and f"pid {first.pid}" in err, err
        assert first.alive()
        s = frames_grow(loop, by=50)
        assert s["pid"] == first.pid
        assert _core.ShmReader(loop, "dm").writer_pid == first.pid
        check_commands(loop)
    finally:
        wfs.close()
        code = first.stop()
    assert code == 0


# --------------------------------------------------------------------------- A4: stale channel

def test_stale_filter_channel_and_recreated_channel(loop, tmp_path):
    """A channel left from another configuration (filter trained for lag 3): not adopted at
    start, a new lag-3 filter is rejected (stderr says lag), a lag-2 one accepted; then the
    channel is removed and re-created and the daemon follows the new one. A daemon that
    adopted the stale filter, skipped the lag check, or kept the unlinked segment fails."""
    pub = _core.FilterPublisher(loop, N, N, ORDER)
    assert pub.publish(_integrator(0.9), lag=3.0, pol_delay=2.0) == 1
    wfs = Wfs(loop)
    wfs.start()
    daemon = Daemon(loop, tmp_path)  # lag 2, adopt_filter off
    try:
        frames_grow(loop, by=20)
        time.sleep(0.3)
        s = status_now(loop)
        assert s["generation"] == 0 and s["accepted"] == 0 and s["rejects"] == 0, s
        pub.publish(_integrator(0.8), lag=3.0, pol_delay=2.0)
        until(loop, lambda s: s["rejects"] >= 1, 3.0, "the rejection")
        assert status_now(loop)["generation"] == 0
        wait_for(lambda: "trained for lag 3" in daemon.stderr(), 2.0, "the lag on stderr")
        good = pub.publish(_integrator(0.7), lag=2.0, pol_delay=2.0)
        until(loop, lambda s: s["generation"] == good, 3.0, "the lag-2 filter to be adopted")
        reopens = status_now(loop)["channel_reopens"]
        del pub  # detaches
        assert _core.filter_channel_unlink(loop)
        fresh = _core.FilterPublisher(loop, N, N, ORDER)
        gen = fresh.publish(_integrator(0.6), lag=2.0, pol_delay=2.0)
        assert gen == 1 != good
        s = until(loop, lambda s: s["generation"] == gen, 5.0, "the re-created channel's filter")
        assert s["channel_reopens"] >= reopens + 1
        wait_for(lambda: _core.ShmReader(loop, "telemetry").read_latest_meta()[1]["aux"] == gen, 2.0,
                 "telemetry of the new generation")
        check_commands(loop)
    finally:
        wfs.close()
        code = daemon.stop()
    assert code == 0
    assert "filter channel (re-)opened" in daemon.stderr()


def test_stale_filter_stays_unadopted_after_a_header_glitch(loop, tmp_path, hostile):
    """A header rewritten and restored is the same segment: its stale filter, skipped at start,
    stays skipped (it was once adopted on the re-open)."""
    pub = _core.FilterPublisher(loop, N, N, ORDER)
    pub.publish(_integrator(0.9), lag=2.0, pol_delay=2.0)  # valid, but from before the daemon
    wfs = Wfs(loop)
    wfs.start()
    daemon = Daemon(loop, tmp_path)
    try:
        frames_grow(loop, by=20)
        assert status_now(loop)["generation"] == 0
        path = f"/dev/shm/aopredict.{loop}.filter"
        old = hostile.poke(path, 28, 4, 65536)  # order
        until(loop, lambda s: s["channel_errors"] >= 1, 3.0, "the refusal")
        hostile.poke(path, 28, 4, old)
        until(loop, lambda s: s["channel_reopens"] >= 1, 3.0, "the re-open")
        time.sleep(0.3)
        s = status_now(loop)
    finally:
        wfs.close()
        assert daemon.stop() == 0
    assert s["generation"] == 0, "the stale filter was adopted after the glitch"


# --------------------------------------------------------------------------- A5: stall

def test_wfs_stall_zero_safe_state_and_resume(loop, tmp_path):
    """The WFS falls silent for > stall_timeout_ms (50 ms, stall_action zero): stalled = 1,
    stalls = 1, the last DM frame is all zeros with the reset flag; on resume stalled = 0 and
    the first telemetry frame after it has the reset flag. A daemon without the safe state
    would hold the saturated last command (all = CLIP) and flag nothing."""
    wfs = Wfs(loop, value=1.0)  # the integrator saturates: commands = CLIP before the stall
    wfs.start()
    daemon = Daemon(loop, tmp_path, stall_timeout_ms=50, stall_action="zero")
    try:
        frames_grow(loop, by=200)
        dm = _core.ShmReader(loop, "dm")
        assert np.all(dm.read_latest()[1] == CLIP)
        wfs.paused.set()
        t_pause = now_ns()
        s = until(loop, lambda s: s["stalled"] == 1, 2.0, "stalled = 1", after_ns=t_pause)
        assert s["stalls"] == 1, s
        time.sleep(0.2)  # stays stalled, no second stall
        s = status_now(loop)
        assert s["stalled"] == 1 and s["stalls"] == 1, s
        values, meta = dm.read_latest_meta()
        assert np.all(values == 0), values
        assert meta["flags"] & FLAGS["reset"]
        assert meta["time_ns"] > t_pause
        stall_ns, stall_frame = int(meta["time_ns"]), int(meta["frame"])
        assert dm.frame_counter == stall_frame  # nothing after the zero command while silent
        t_resume = now_ns()
        wfs.paused.clear()
        # The first DM frame after the resume (read at once: the dm ring holds 64 frames).
        wait_for(lambda: dm.frame_counter > stall_frame, 2.0, "a DM frame after the resume")
        _, dmeta = dm.read_range(stall_frame + 1, stall_frame + 1)
        assert len(dmeta) == 1 and dmeta[0, 5] & FLAGS["reset"], dmeta
        s = until(loop, lambda s: s["stalled"] == 0, 3.0, "stalled = 0", after_ns=t_resume)
        assert s["stalls"] == 1 and s["resets"] >= 1, s
        tel = _core.ShmReader(loop, "telemetry")
        _, tmeta = tel.read_range(1, tel.frame_counter)
        after = np.flatnonzero(tmeta[:, 1] > stall_ns)
        assert len(after) > 0
        assert tmeta[after[0], 5] & FLAGS["reset"], \
            f"first telemetry frame after the resume has flags {tmeta[after[0], 5]}"
        assert not np.any(tmeta[after[1:20], 5] & FLAGS["reset"])  # one reset, not every frame
    finally:
        wfs.close()
        code = daemon.stop()
    assert code == 0
    err = daemon.stderr()
    assert "safe state (zero the command)" in err and "WFS resumed" in err, err
