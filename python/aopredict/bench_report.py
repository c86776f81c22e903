"""The one place of the benchmarks' shared helpers: the machine, min/median/max over repeats,
and the sections of BENCHMARKS.md (each script replaces its own, below :data:`MARKER`)."""
from __future__ import annotations

import os
import platform
import re
import subprocess

import numpy as np

__all__ = ["MARKER", "commit", "machine", "machine_line", "min_median_max", "replace_section"]

#: BENCHMARKS.md: what bench_core.py writes is above this line; every other script's sections
#: are below it.
MARKER = "<!-- sections below are written by other benchmark scripts -->"


def machine() -> dict:
    """CPU model, cores, memory, OS, Python, numpy, BLAS and the load average now."""
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        from threadpoolctl import threadpool_info
        blas = ", ".join(f"{i['internal_api']} {i.get('version')} ({i.get('architecture')})"
                         for i in threadpool_info() if i["user_api"] == "blas")
    except ImportError:
        blas = "numpy " + np.__version__
    return {"cpu": cpu, "cores": os.cpu_count(),
            "mem_gib": os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30,
            "os": f"{platform.system()} {platform.release()}",
            "python": platform.python_version(), "numpy": np.__version__, "blas": blas,
            "openblas_coretype": os.environ.get("OPENBLAS_CORETYPE", "unset"),
            "loadavg_at_start": list(os.getloadavg())}


def machine_line(m: dict | None = None) -> str:
    """:func:`machine` in one sentence, for a report."""
    m = machine() if m is None else m
    line = f"{m['cpu']}, {m['cores']} cores"
    if "mem_gib" in m:
        line += (f", {m['mem_gib']:.0f} GiB; {m['os']}; Python {m['python']}, numpy {m['numpy']}; "
                 f"BLAS: {m['blas']}; OPENBLAS_CORETYPE={m['openblas_coretype']}")
    return line + f"; load average at start {m['loadavg_at_start'][0]:.2f}"


def min_median_max(values) -> dict:
    """``{"min", "median", "max"}`` of repeated measurements."""
    v = np.asarray(values, dtype=float)
    return {"min": float(v.min()), "median": float(np.median(v)), "max": float(v.max())}


def commit(cwd=None) -> str:
    """The short hash of HEAD ("unknown" outside a repository)."""
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                         cwd=cwd)
    return out.stdout.strip() or "unknown"


def replace_section(text: str, heading: str, body: str) -> str:
    """Replace the section starting with ``heading`` (to the next ``## `` or the end) below
    MARKER, or append it; the marker is added when missing."""
    if MARKER not in text:
        text = text.rstrip("\n") + "\n\n" + MARKER + "\n"
    head, tail = text.split(MARKER, 1)
    pattern = re.compile(rf"^{re.escape(heading)}\b.*?(?=^## |\Z)", re.S | re.M)
    block = body.rstrip("\n") + "\n\n"
    if pattern.search(tail):
        tail = pattern.sub(lambda _: block, tail, count=1)
    else:
        tail = tail.rstrip("\n") + "\n\n" + block
    return head + MARKER + tail.rstrip("\n") + "\n"
