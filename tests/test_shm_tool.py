"""`aopredict shm ls | show | rm`: segments listed with shape and writer, invalid ones with the reason."""
import argparse
import os
import struct

import numpy as np
import pytest

from aopredict import _core

from aopredict.rtc import shm_tool



def loop(request):
    name = f"tool{os.getpid()}_{request.node.name[5:25]}".replace("[", "_").replace("]", "")
    shm_tool.remove_loop(name)
    yield name
    shm_tool.remove_loop(name)


def run(capsys, *argv):
    parser = argparse.ArgumentParser()
    shm_tool.add_arguments(parser)
    rc = shm_tool.main(parser.parse_args(list(argv)))
    out = capsys.readouterr()
    return rc, out.out, out.err


def row(out, name):
    rows = [line for line in out.splitlines() if line.split() and line.split()[0] == name]
    assert len(rows) == 1, out
    return rows[0]


def test_ls_lists_streams_and_filter(loop, capsys):
    w = _core.ShmWriter(loop, "wfs", 6, 4)
    for _ in range(3):
        w.write(np.ones(6, np.float32))
    pub = _core.FilterPublisher(loop, 3, 5, 2)
    pub.publish(np.zeros((3, 10), np.float32), lag=2.0, pol_delay=2.0)
    pub.publish(np.zeros((3, 10), np.float32), lag=2.0, pol_delay=2.0)
    rc, out, _ = run(capsys, "ls")
    assert rc == 0
    header = out.splitlines()[0].split()
    assert header == ["NAME", "KIND", "TYPE", "SHAPE", "SLOTS", "COUNTER", "WRITER", "STATUS"]
    r = row(out, f"aopredict.{loop}.wfs")
    assert r.split() == [f"aopredict.{loop}.wfs", "stream", "float32", "(6,)", "4", "frame", "3",
                         str(os.getpid()), "(alive)", "ok"]
    r = row(out, f"aopredict.{loop}.filter")
    assert r.split() == [f"aopredict.{loop}.filter", "filter", "float32", "3x5x2", "2", "gen", "2",
                         str(os.getpid()), "(alive)", "ok"]
    # Columns are aligned: every row starts its KIND cell at the same offset.
    col = out.splitlines()[0].index("KIND")
    assert all(line[col - 2:col] == "  " and line[col] != " " for line in out.splitlines()[1:]
               if f".{loop}." in line)
    rc, out, _ = run(capsys, "ls", "--loop", loop)
    assert rc == 0 and len(out.splitlines()) == 3
    segs = shm_tool.list_segments(loop)
    assert [(d["stream"], d["valid"]) for d in segs] == [("filter", True), ("wfs", True)]


def test_dead_writer_shown_dead(loop, capsys):
    pid = os.fork()
    if pid == 0:  # child: create a stream, write a frame, exit without removing it
        try:
            w = _core.ShmWriter(loop, "wfs", 4, 2)
            w.write(np.arange(4, dtype=np.float32))
        finally:
            os._exit(0)
    _, status = os.waitpid(pid, 0)
    assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
    assert shm_tool.pid_state(pid) == "dead"
    rc, out, _ = run(capsys, "ls")
    assert rc == 0
    assert f"{pid} (dead)" in row(out, f"aopredict.{loop}.wfs")
    assert shm_tool.pid_state(os.getpid()) == "alive"
    assert shm_tool.pid_state(1) == "alive"  # init, another process (PermissionError when not root)
    assert shm_tool.pid_state(0) == "none"


def test_show_stream_prints_values(loop, capsys):
    w = _core.ShmWriter(loop, "wfs", 10, 4)
    rc, out, _ = run(capsys, "show", f"aopredict.{loop}.wfs")
    assert rc == 0 and "none written yet" in out
    w.write(np.arange(10, dtype=np.float32) * 0.5)
    w.write(np.arange(10, dtype=np.float32) * 1.5)
    rc, out, _ = run(capsys, "show", f"/dev/shm/aopredict.{loop}.wfs", "--first", "4")
    assert rc == 0
    assert "frame_counter   2" in out and "n               10" in out
    assert "frame 2" in out
    assert "min 0  max 13.5  mean 6.75" in out
    assert "first 4: [0. , 1.5, 3. , 4.5] ..." in out


def test_show_filter_prints_generation(loop, capsys):
    pub = _core.FilterPublisher(loop, 2, 3, 2)
    for k in range(1, 4):
        pub.publish(np.full((2, 6), k, np.float32), lag=2.0, pol_delay=2.0)
    rc, out, _ = run(capsys, "show", f"aopredict.{loop}.filter")
    assert rc == 0
    assert "filter: generation 3, m_out 2, m_in 3, order 2" in out
    assert "latest filter: generation 3, verified" in out
    assert "min 3  max 3" in out


def test_rm_removes(loop, capsys):
    _core.ShmWriter(loop, "wfs", 2, 2)
    _core.ShmWriter(loop, "dm", 2, 2)
    _core.FilterPublisher(loop, 1, 1, 1)
    rc, out, _ = run(capsys, "rm", f"aopredict.{loop}.dm")
    assert rc == 0 and f"removed aopredict.{loop}.dm" in out
    assert not os.path.exists(f"/dev/shm/aopredict.{loop}.dm")
    rc, _, err = run(capsys, "rm", f"aopredict.{loop}.dm")
    assert rc == 2 and "no segment" in err
    assert shm_tool.remove_loop(loop) == [f"aopredict.{loop}.filter", f"aopredict.{loop}.wfs"]
    assert shm_tool.list_segments(loop) == []
    _core.ShmWriter(loop, "wfs", 2, 2)
    rc, out, _ = run(capsys, "rm", "--loop", loop)
    assert rc == 0 and f"removed aopredict.{loop}.wfs" in out


@pytest.mark.parametrize("name", ["foo.bar", "aopredict.onlyone", "aopredict.a.b.c", "/dev/shm/sem.x",
                                  "aopredict.a/../b.c", "../aopredict.a.b", "aopredict..wfs"])
def test_rm_refuses_other_names(capsys, tmp_path, name):
    rc, _, err = run(capsys, "rm", name)
    assert rc == 2 and "not an aopredict segment" in err
    with pytest.raises(shm_tool.ShmToolError):
        shm_tool.remove(name)


def test_rm_refuses_bad_loop(capsys):
    rc, _, err = run(capsys, "rm", "--loop", "a.b")
    assert rc == 2 and "invalid loop name" in err


def test_corrupted_segments_listed_invalid(loop, capsys):
    _core.ShmWriter(loop, "wfs", 8, 2)
    _core.ShmWriter(loop, "dm", 8, 2)
    _core.FilterPublisher(loop, 2, 2, 1)
    with open(f"/dev/shm/aopredict.{loop}.wfs", "r+b") as f:
        f.write(struct.pack("<Q", 0xDEADBEEF))
    with open(f"/dev/shm/aopredict.{loop}.dm", "r+b") as f:
        f.seek(8)
        f.write(struct.pack("<I", 99))
    os.truncate(f"/dev/shm/aopredict.{loop}.filter", 100)
    with open(f"/dev/shm/aopredict.{loop}.junk", "wb") as f:
        f.write(b"x")
    rc, out, _ = run(capsys, "ls")
    assert rc == 0
    assert "INVALID" in row(out, f"aopredict.{loop}.wfs") and "magic" in row(out, f"aopredict.{loop}.wfs")
    assert "INVALID" in row(out, f"aopredict.{loop}.dm") and "99" in row(out, f"aopredict.{loop}.dm")
    assert "INVALID" in row(out, f"aopredict.{loop}.filter")
    assert "small" in row(out, f"aopredict.{loop}.filter")
    assert "INVALID" in row(out, f"aopredict.{loop}.junk")
    rc, out, _ = run(capsys, "show", f"aopredict.{loop}.wfs")
    assert rc == 1 and "valid           False" in out and "no frame shown" in out
    assert len(shm_tool.remove_loop(loop)) == 4


def test_float64_stream(loop, capsys):
    try:
        w = _core.ShmWriter(loop, "status", 18, 8, dtype="float64")
    except TypeError:
        pytest.skip("this core has float32 streams only")
    w.write(np.arange(18, dtype=np.float64) / 3)
    rc, out, _ = run(capsys, "ls", "--loop", loop)
    assert rc == 0
    assert row(out, f"aopredict.{loop}.status").split()[1:5] == ["stream", "float64", "(18,)", "8"]
    rc, out, _ = run(capsys, "show", f"aopredict.{loop}.status")
    assert rc == 0 and "values   18 float64, 18 finite" in out and "0.333333" in out


def test_inspect_reads_snapshots_and_never_blocks(loop):
    """shm_inspect copies the header with pread (no mapping to fault on, no double fetch): a
    filter channel shows its loop and what the published filter was trained for; a FIFO planted
    under a segment name is reported, not waited on."""
    pub = _core.FilterPublisher(loop, 2, 2, 1)
    pub.publish(np.eye(2, dtype=np.float32), lag=2.5, pol_delay=1.5)
    info = _core.shm_inspect(f"aopredict.{loop}.filter")
    assert info["valid"] and info["loop"] == loop and (info["lag"], info["pol_delay"]) == (2.5, 1.5)
    fifo = f"/dev/shm/aopredict.{loop}.fifo"
    os.mkfifo(fifo, 0o600)
    try:
        info = _core.shm_inspect(f"aopredict.{loop}.fifo")  # would block for ever without O_NONBLOCK
        assert not info["valid"] and "regular" in info["error"]
    finally:
        os.unlink(fifo)


def test_ls_lists_isio_streams(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("MILK_SHM_DIR", str(tmp_path))
    w = _core.IsioStream.create("cam", [8, 6], 9)
    for _ in range(4):
        w.write(np.zeros(48, np.float32))
    _core.IsioStream.create("dm", [50], 10)
    (tmp_path / "broken.im.shm").write_bytes(b"2.00" + bytes(500))
    rc, out, _ = run(capsys, "ls")
    assert rc == 0
    part = out[out.index("ImageStreamIO streams in"):]
    assert part.splitlines()[1].split() == ["NAME", "TYPE", "SHAPE", "CNT0", "WRITER", "STATUS"]
    assert row(part, "cam").split() == ["cam", "float32", "8x6", "4", str(os.getpid()), "(alive)", "ok"]
    assert row(part, "dm").split() == ["dm", "float64", "50", "0", "-", "ok"]
    assert "INVALID: naxis 0" in row(part, "broken")
    rc, out, _ = run(capsys, "ls", "--loop", "nosuchloop")
    assert "ImageStreamIO" not in out
