"""`aopredict shm show`: a stream's frame flags, a filter channel's loop and per-slot lag/pol_delay.

(The rest of `shm show` is tested in test_shm_tool.py.)"""
import argparse
import os

import numpy as np
import pytest

from aopredict import _core
from aopredict.rtc import shm_tool


@pytest.fixture
def loop():
    name = f"showflags{os.getpid()}"
    shm_tool.remove_loop(name)
    yield name
    shm_tool.remove_loop(name)


def show(capsys, name):
    parser = argparse.ArgumentParser()
    shm_tool.add_arguments(parser)
    rc = shm_tool.main(parser.parse_args(["show", name]))
    return rc, capsys.readouterr().out


def test_frame_flags_are_named():
    f = _core.FRAME_FLAGS
    assert shm_tool.frame_flags(0) == "0x0"
    assert shm_tool.frame_flags(f["swap"] | f["clipped"]) == "0xc (swap|clipped)"
    assert shm_tool.frame_flags(f["replaced"] | f["gap"]) == \
        "0x3 (replaced|gap, not to be learned from)"
    assert shm_tool.frame_flags(f["stale"] | 512) == "0x220 (stale|0x200, not to be learned from)"
    assert shm_tool.frame_flags(f["fallback"]) == "0x100 (fallback)"  # POL still valid


def test_show_stream_prints_the_latest_frames_flags(loop, capsys):
    w = _core.ShmWriter(loop, "telemetry", 4, 8)
    w.write(np.zeros(4, np.float32), tag=7, flags=_core.FRAME_FLAGS["reset"])
    rc, out = show(capsys, f"aopredict.{loop}.telemetry")
    assert rc == 0
    assert "tag 7" in out and "flags 0x10 (reset, not to be learned from)" in out


def test_show_filter_prints_the_loop(loop, capsys):
    pub = _core.FilterPublisher(loop, 2, 3, 2)
    pub.publish(np.full((2, 6), 0.1, np.float32), lag=2.0, pol_delay=1.5)
    rc, out = show(capsys, f"aopredict.{loop}.filter")
    assert rc == 0
    assert f"loop: {loop}" in out
    assert "latest filter: generation 1, verified" in out
    # Per-slot lag/pol_delay where this core's shm_inspect reports them, else a note.
    assert ("lag 2.0, pol_delay 1.5" in out
            or "lag/pol_delay per slot: not reported" in out), out


def test_filter_slot_lines_from_an_inspect_dict():
    """The forms of per-slot details shm_show understands (a list, flat keys, the active slot)."""
    listed = {"active_slot": 1, "generation": 4,
              "slots": [{"generation": 3, "lag": 2.0, "pol_delay": 1.5},
                        {"generation": 4, "lag": 2.0, "pol_delay": 2.0}]}
    assert shm_tool._filter_slot_lines(listed) == [
        "slot 0: generation 3, lag 2.0, pol_delay 1.5",
        "slot 1 (active): generation 4, lag 2.0, pol_delay 2.0"]
    flat = {"active_slot": 0, "slot0_generation": 6, "slot0_lag": 1.0, "slot0_pol_delay": 1.0}
    assert shm_tool._filter_slot_lines(flat) == [
        "slot 0 (active): generation 6, lag 1.0, pol_delay 1.0"]
    assert shm_tool._filter_slot_lines({"generation": 2, "lag": 3.0, "pol_delay": 2.5}) == [
        "active slot: generation 2, lag 3.0, pol_delay 2.5"]
    assert shm_tool._filter_slot_lines({"generation": 2}) == [
        "lag/pol_delay per slot: not reported by this core's shm_inspect"]
    # A list of slots counts as their number in the `ls` table.
    table = shm_tool.format_list([dict(listed, name="aopredict.x.filter", kind="filter",
                                       valid=True, m_out=1, m_in=1, order=1)])
    assert table.splitlines()[1].split()[4] == "2"
