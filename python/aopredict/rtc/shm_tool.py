"""``aopredict shm ls | show NAME | rm NAME``: inspect and remove the loop's shared-memory segments.

Every segment of the real-time system is a POSIX shared-memory object
``aopredict.<loop>.<stream>`` (``/dev/shm`` on Linux): a frame stream
(``shm_stream.hpp``) or the filter channel ``aopredict.<loop>.filter``
(``filter_channel.hpp``). See docs/rtc.md.

The header of a segment is read with ``_core.shm_inspect(name)``. Until that
binding exists, a fallback here decodes the version-1 header layout itself and
validates it by opening the segment with ``_core.ShmReader`` /
``_core.FilterConsumer`` (the same checks the daemon makes).

Wiring into the command line (``cli.py``)::

    shm = sub.add_parser("shm", help="list, show and remove shared-memory segments")
    shm_tool.add_arguments(shm)
    shm.set_defaults(func=shm_tool.main)
"""
from __future__ import annotations

import argparse
import os
import re
import sys

import numpy as np

from .. import _core

__all__ = ["SHM_DIR", "PREFIX", "add_arguments", "main", "run", "inspect", "list_segments",
           "parse_name", "remove", "remove_loop", "pid_state"]

SHM_DIR = "/dev/shm"
PREFIX = "aopredict."
_PART = r"[A-Za-z0-9_-]{1,64}"
_NAME = re.compile(rf"^aopredict\.({_PART})\.({_PART})$")

ELEM_TYPES = {1: "float32", 2: "float64"}  # ShmHeader.elem_type (shm_stream.hpp)


class ShmToolError(Exception):
    """A bad segment name or an operation the tool refuses; the CLI prints it and exits 2."""


# --- names ---

def parse_name(name: str) -> tuple[str, str, str]:
    """``(segment name, loop, stream)`` of ``aopredict.<loop>.<stream>``.

    Accepts the bare name, ``/aopredict.…`` and ``/dev/shm/aopredict.…``;
    anything else raises ShmToolError: the tool never touches other segments.
    """
    full = name
    if full.startswith(SHM_DIR + "/"):
        full = full[len(SHM_DIR) + 1:]
    elif full.startswith("/"):
        full = full[1:]
    m = _NAME.match(full)
    if not m:
        raise ShmToolError(f"{name!r} is not an aopredict segment: expected "
                           "aopredict.<loop>.<stream> with loop and stream of [A-Za-z0-9_-]{1,64}")
    return full, m.group(1), m.group(2)


def _path(segment: str) -> str:
    return os.path.join(SHM_DIR, segment)


# --- writer processes ---

def pid_state(pid: int) -> str:
    """``"alive"``, ``"dead"`` (no such process, or a zombie) or ``"none"`` (pid <= 0)."""
    if pid is None or pid <= 0:
        return "none"
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return "dead"
    except PermissionError:  # exists, owned by another user
        return "alive"
    except OverflowError:
        return "dead"
    try:  # an exited but unreaped child still answers signal 0
        with open(f"/proc/{pid}/stat", "rb") as fh:
            stat = fh.read()
        if stat[stat.rindex(b")") + 2:][:1] == b"Z":
            return "dead"
    except (OSError, ValueError):
        pass
    return "alive"


# --- inspection ---

def inspect(name: str) -> dict:
    """Header fields of one segment (the ``_core.shm_inspect`` contract), never raising for a
    bad segment: ``valid`` False and ``error`` say why. Adds ``name``, ``loop``, ``stream``."""
    segment, loop, stream = parse_name(name)
    try:
        d = dict(_core.shm_inspect(segment))
    except (ValueError, OSError, RuntimeError) as exc:
        d = {"kind": "filter" if stream == "filter" else "stream", "valid": False, "error": str(exc)}
    d.setdefault("error", "")
    d["valid"] = bool(d.get("valid")) and not d["error"]
    if "loop" in d and d["loop"] != loop:  # a header's own loop name (the filter channel's)
        d["header_loop"] = d["loop"]
    if d.get("kind") == "filter" and "generation" not in d and "published" in d:
        d["generation"] = int(d["published"]) >> 1
    d.update(name=segment, loop=loop, stream=stream)
    return d


def list_segments(loop: str | None = None) -> list[dict]:
    """``inspect`` of every ``aopredict.*`` segment (of one loop if given), sorted by name.

    Files in /dev/shm that start with ``aopredict.`` but are not well-formed
    names are listed too, as invalid."""
    try:
        names = sorted(n for n in os.listdir(SHM_DIR) if n.startswith(PREFIX))
    except FileNotFoundError:
        return []
    out = []
    for n in names:
        try:
            d = inspect(n)
        except ShmToolError:
            d = {"name": n, "loop": None, "stream": None, "kind": "?", "valid": False,
                 "error": "not a name aopredict.<loop>.<stream>"}
        except FileNotFoundError:  # removed meanwhile
            continue
        if loop is None or d.get("loop") == loop:
            out.append(d)
    return out


def list_isio() -> list[dict]:
    """ImageStreamIO streams (``*.im.shm`` in ``_core.isio_shm_dir()``), sorted by name: each
    ``_core.isio_inspect`` of the file, with ``name``, ``kind`` "isio" and ``valid``."""
    directory = _core.isio_shm_dir()
    try:
        names = sorted(n for n in os.listdir(directory) if n.endswith(".im.shm"))
    except OSError:
        return []
    out = []
    for n in names:
        d = dict(_core.isio_inspect(os.path.join(directory, n)))
        layout = d.get("layout", {})
        d.update(name=n[:-len(".im.shm")], kind="isio", valid=not d["error"])
        if layout:
            d["dtype"] = layout["dtype"]
            d["isio_shape"] = tuple(layout["size"][:layout["naxis"]])
        if d.get("writer_pid", 0) <= 0:
            d.pop("writer_pid", None)
        out.append(d)
    return out


def format_isio(streams: list[dict]) -> str:
    """The ``ls`` table of ImageStreamIO streams."""
    rows = [["NAME", "TYPE", "SHAPE", "CNT0", "WRITER", "STATUS"]]
    for d in streams:
        shape = d.get("isio_shape")
        rows.append([d["name"], _dtype(d), "-" if shape is None else "x".join(map(str, shape)),
                     str(d.get("cnt0", "-")), _writer(d),
                     "ok" if d["valid"] else f"INVALID: {d['error']}"])
    return _table(rows)


# --- formatting ---

def _dtype(d: dict) -> str:
    if "dtype" in d:
        return str(d["dtype"])
    t = d.get("elem_type")
    return "-" if t is None else ELEM_TYPES.get(int(t), f"type {t}")


def _shape(d: dict) -> str:
    if d.get("kind") == "filter":
        if "m_out" in d:
            return f"{d['m_out']}x{d['m_in']}x{d['order']}"
        return "-"
    return f"({d['n']},)" if "n" in d else "-"


def _counter(d: dict) -> str:
    if d.get("kind") == "filter":
        return f"gen {d['generation']}" if "generation" in d else "-"
    return f"frame {d['frame_counter']}" if "frame_counter" in d else "-"


def _writer(d: dict) -> str:
    pid = d.get("writer_pid")
    if pid is None:
        return "-"
    return f"{pid} ({pid_state(int(pid))})"


def _table(rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = []
    for r in rows:
        cells = [c.ljust(w) for c, w in zip(r[:-1], widths[:-1])] + [r[-1]]
        lines.append("  ".join(cells).rstrip())
    return "\n".join(lines)


def format_list(segments: list[dict]) -> str:
    """The ``ls`` table: one row per segment, the reason in STATUS when invalid."""
    rows = [["NAME", "KIND", "TYPE", "SHAPE", "SLOTS", "COUNTER", "WRITER", "STATUS"]]
    for d in segments:
        slots = d.get("slots", 2 if d.get("kind") == "filter" and "m_out" in d else None)
        if isinstance(slots, (list, tuple)):  # per-slot details rather than a count
            slots = len(slots)
        rows.append([d["name"], str(d.get("kind", "?")), _dtype(d), _shape(d),
                     "-" if slots is None else str(slots), _counter(d), _writer(d),
                     "ok" if d["valid"] else f"INVALID: {d['error']}"])
    return _table(rows)


_HEADER_ORDER = ("kind", "valid", "error", "magic", "version", "header_size", "elem_type", "dtype",
                 "n", "slots", "m_out", "m_in", "order", "capacity", "writer_pid", "slot_stride",
                 "payload_offset", "total_size", "size", "mode", "uid", "frame_counter", "published",
                 "generation", "active_slot")


def _summary(a: np.ndarray, first: int) -> list[str]:
    a = np.asarray(a)
    flat = a.ravel()
    finite = np.isfinite(flat)
    lines = [f"  values   {flat.size} {a.dtype}, {int(finite.sum())} finite"]
    if finite.any():
        v = flat[finite].astype(np.float64)
        lines.append(f"  min {v.min():.6g}  max {v.max():.6g}  mean {v.mean():.6g}  "
                     f"rms {np.sqrt(np.mean(v * v)):.6g}")
    shown = np.array2string(flat[:first], precision=6, separator=", ", max_line_width=100)
    lines.append(f"  first {min(first, flat.size)}: {shown}" + (" ..." if flat.size > first else ""))
    return lines


def format_show(d: dict, first: int = 8) -> str:
    """Header fields, then the latest frame (stream) or the latest verified filter (channel)."""
    lines = [f"{d['name']}  (loop {d['loop']}, stream {d['stream']})"]
    keys = [k for k in _HEADER_ORDER if k in d] + sorted(
        k for k in d if k not in _HEADER_ORDER and k not in ("name", "loop", "stream"))
    for k in keys:
        v = d[k]
        if k == "magic" and isinstance(v, int):
            v = f"0x{v:016x} ({v.to_bytes(8, 'little').decode('latin-1')!r})"
        elif k == "writer_pid":
            v = _writer(d)
        elif k == "mode" and isinstance(v, int):
            v = f"0o{v & 0o7777:o}"
        elif k == "elem_type":
            v = f"{v} ({_dtype({'elem_type': v})})"
        lines.append(f"  {k:<15} {v}")
    if not d["valid"]:
        lines.append("(invalid segment: no frame shown)")
        return "\n".join(lines)
    try:
        if d["kind"] == "stream":
            lines += _show_stream(d, first)
        else:
            lines += _show_filter(d, first)
    except (ValueError, RuntimeError) as exc:
        lines.append(f"cannot read the latest frame: {exc}")
    return "\n".join(lines)


def frame_flags(flags) -> str:
    """Frame validity word as ``0x3 (replaced|gap)`` (names from ``_core.FRAME_FLAGS``)."""
    flags = int(flags)
    known = {str(k): int(v) for k, v in dict(_core.FRAME_FLAGS).items()}
    names = [k for k, bit in sorted(known.items(), key=lambda kv: kv[1]) if flags & bit]
    rest = flags & ~sum(known.values())
    if rest:
        names.append(f"0x{rest:x}")
    tail = ", not to be learned from" if flags & int(_core.FRAME_INVALID) else ""
    return f"0x{flags:x}" + (f" ({'|'.join(names)}{tail})" if names else "")


def _show_stream(d: dict, first: int) -> list[str]:
    got = _core.ShmReader(d["loop"], d["stream"]).read_latest_meta()
    if got is None:
        return ["latest frame: none written yet"]
    values, meta = got
    head = "latest frame: " + "  ".join(f"{k} {meta[k]}" for k in ("frame", "time_ns", "source_ns", "tag", "aux"))
    head += f"  flags {frame_flags(meta['flags'])}"
    return [head] + _summary(values, first)


_SLOT_KEYS = ("slot_info", "filter_slots", "slots")


def _slot_details(d: dict) -> list[dict]:
    """Per-slot ``generation``/``lag``/``pol_delay`` from the inspect dict, if it has them:
    a list of dicts under one of _SLOT_KEYS, or flat ``slot<k>_<field>`` keys; else []."""
    for key in _SLOT_KEYS:
        v = d.get(key)
        if isinstance(v, (list, tuple)) and v and all(isinstance(x, dict) for x in v):
            return [dict(x, slot=x.get("slot", k)) for k, x in enumerate(v)]
    flat = {}
    for key, v in d.items():
        m = re.fullmatch(r"slot(\d+)_(generation|lag|pol_delay)", str(key))
        if m:
            flat.setdefault(int(m.group(1)), {"slot": int(m.group(1))})[m.group(2)] = v
    return [flat[k] for k in sorted(flat)]


def _filter_slot_lines(d: dict) -> list[str]:
    """What each published generation was trained for (lag, pol_delay), where known."""
    lines = []
    active = d.get("active_slot")
    for s in _slot_details(d):
        if "lag" not in s and "pol_delay" not in s:
            continue
        gen = s.get("generation", "-")
        mark = " (active)" if active is not None and s.get("slot") == active else ""
        lines.append(f"slot {s.get('slot', '?')}{mark}: generation {gen}, lag {s.get('lag', '-')}, "
                     f"pol_delay {s.get('pol_delay', '-')}")
    if not lines and ("lag" in d or "pol_delay" in d):
        lines.append(f"active slot: generation {d.get('generation', '-')}, lag {d.get('lag', '-')}, "
                     f"pol_delay {d.get('pol_delay', '-')}")
    if not lines:
        lines.append("lag/pol_delay per slot: not reported by this core's shm_inspect")
    return lines


def _show_filter(d: dict, first: int) -> list[str]:
    lines = [f"filter: generation {d.get('generation', '-')}, m_out {d['m_out']}, m_in {d['m_in']}, "
             f"order {d['order']} (matrix {d['m_out']} x {int(d['order']) * int(d['m_in'])})"]
    header_loop = d.get("header_loop")
    lines.append(f"loop: {header_loop if header_loop is not None else d['loop']}"
                 + (f" (the segment is named for loop {d['loop']})" if header_loop is not None else ""))
    lines += _filter_slot_lines(d)
    c = _core.FilterConsumer(d["loop"], int(d["m_out"]), int(d["m_in"]), int(d["order"]))
    got = c.poll()  # a private consumer: the daemon's own is not affected
    if got is None:
        lines.append(f"latest filter: none verified ({c.last_status}"
                     + (f": {c.last_reject}" if c.last_reject else "") + ")")
    else:
        gen, matrix = got
        lines.append(f"latest filter: generation {gen}, verified (CRC, finite)")
        lines += _summary(matrix, first)
    return lines


# --- removal ---

def remove(name: str) -> bool:
    """Remove one aopredict segment; True if it existed. ShmToolError for other names."""
    segment, loop, stream = parse_name(name)
    return bool(_core.shm_unlink(loop, stream))


def remove_loop(loop: str) -> list[str]:
    """Remove every segment ``aopredict.<loop>.*``; the names removed."""
    if not re.fullmatch(_PART, loop or ""):
        raise ShmToolError(f"invalid loop name {loop!r}: expected [A-Za-z0-9_-]{{1,64}}")
    removed = []
    for n in sorted(os.listdir(SHM_DIR)):
        m = _NAME.match(n)
        if m and m.group(1) == loop and remove(n):
            removed.append(n)
    return removed


# --- command line ---

def _ls(args) -> int:
    segs = list_segments(args.loop)
    if not segs:
        print(f"no aopredict segments in {SHM_DIR}" + (f" for loop {args.loop}" if args.loop else ""))
    else:
        print(format_list(segs))
    if args.loop is None:
        streams = list_isio()
        if streams:
            print(f"\nImageStreamIO streams in {_core.isio_shm_dir()}:")
            print(format_isio(streams))
    return 0


def _show(args) -> int:
    segment, _, _ = parse_name(args.name)
    if not os.path.exists(_path(segment)):
        raise ShmToolError(f"no segment {segment} in {SHM_DIR}")
    d = inspect(segment)
    print(format_show(d, first=args.first))
    return 0 if d["valid"] else 1


def _rm(args) -> int:
    if (args.name is None) == (args.loop is None):
        raise ShmToolError("rm: give a segment NAME or --loop LOOP (one of them)")
    if args.loop is not None:
        removed = remove_loop(args.loop)
        for n in removed:
            print(f"removed {n}")
        if not removed:
            print(f"no segments of loop {args.loop}")
        return 0
    segment, _, _ = parse_name(args.name)
    if not os.path.exists(_path(segment)):
        raise ShmToolError(f"no segment {segment} in {SHM_DIR}")
    d = inspect(segment)
    pid = d.get("writer_pid")
    if d.get("valid") and pid and pid_state(int(pid)) == "alive":
        print(f"note: writer {pid} is alive; it keeps its mapping, new readers will not find the segment")
    remove(segment)
    print(f"removed {segment}")
    return 0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``ls``/``show``/``rm`` sub-commands to the ``shm`` parser."""
    sub = parser.add_subparsers(dest="shm_command", required=True, metavar="{ls,show,rm}")
    ls = sub.add_parser("ls", help="list aopredict segments (kind, shape, type, counters, writer) "
                                   "and ImageStreamIO streams (shape, type, cnt0, writer)")
    ls.add_argument("--loop", help="only this loop's segments (no ImageStreamIO streams)")
    ls.set_defaults(shm_func=_ls)
    show = sub.add_parser("show", help="print a segment's header and latest frame")
    show.add_argument("name", help="aopredict.<loop>.<stream>")
    show.add_argument("--first", type=int, default=8, help="values of the latest frame to print (8)")
    show.set_defaults(shm_func=_show)
    rm = sub.add_parser("rm", help="remove a segment, or every segment of a loop")
    rm.add_argument("name", nargs="?", help="aopredict.<loop>.<stream>")
    rm.add_argument("--loop", help="remove every aopredict.<LOOP>.* segment")
    rm.set_defaults(shm_func=_rm)


def main(args: argparse.Namespace) -> int:
    """Run the parsed ``shm`` sub-command: 0 on success, 1 when ``show`` finds the segment
    invalid, 2 on a refused name or operation (the reason on stderr)."""
    try:
        return args.shm_func(args)
    except ShmToolError as exc:
        print(f"aopredict shm: {exc}", file=sys.stderr)
        return 2


def run(argv=None) -> int:
    """``aopredict shm`` on its own: ``python -m aopredict.rtc.shm_tool ls``."""
    parser = argparse.ArgumentParser(prog="aopredict shm", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return main(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(run())
