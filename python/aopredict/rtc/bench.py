"""Latency benchmark and soak of the real-time controller (``aopredict bench rtc``).

The C++ WFS emulator (``aopredict-wfs-emulator``) writes WFS frames into the loop's ``wfs``
stream and timestamps the moment the daemon's (``aopredict-rtc``) DM command for that frame is
visible in the ``dm`` stream: frame written → command visible, measured on one clock
(CLOCK_MONOTONIC) by one process. The daemon runs pinned to CPU 1 and the emulator to CPU 0
(when the machine has them), under a loop name of its own; every segment of that loop is
removed afterwards.

Figures (``--json``): ``p50_us``, ``p99_us``, ``p999_us`` (pooled over the repeats of the 1 kHz
run, daemon in spin-wait mode), ``max_rate_hz`` (closed loop: the next frame as soon as the
command is seen), ``missed_frames`` (1 kHz runs: commands not seen within the emulator's
timeout plus frames the daemon reports as missed) and ``frames`` (1 kHz frames pooled), plus
``detail`` (each repeat, min/median/max over repeats, the futex-wait run, the machine).
"""
from __future__ import annotations

import argparse
import ctypes
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from ..bench_report import machine, min_median_max
from .config import LoopConfig, daemon_command, installed_program
from .shm_tool import remove_loop
from .status import read_status

MISSED = 0xFFFFFFFF
#: Targets of issue 4 (1 kHz, 400 × 12, spin wait), for reports; never asserted by tests.
TARGETS = {"p50_us": 30.0, "p999_us": 250.0, "max_rate_hz": 3000.0}
QUICK_FRAMES = 3000
FULL_FRAMES = 20000
WARMUP_FRAMES = 500


class BenchError(RuntimeError):
    """The daemon or the emulator failed (the reason and the daemon's stderr in the message)."""


# --- helpers ---

def _pdeathsig() -> None:  # child side of Popen: die with the parent (Linux)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # pragma: no cover
        pass


def cpu_layout() -> tuple[int | None, int | None]:
    """(emulator CPU, daemon CPU): 0 and 1 when this process may use both, else unpinned."""
    try:
        allowed = os.sched_getaffinity(0)
    except AttributeError:  # pragma: no cover
        return None, None
    return (0, 1) if {0, 1} <= allowed else (None, None)


def percentiles(lat_us: np.ndarray) -> dict:
    if len(lat_us) == 0:
        return {"p50_us": float("nan"), "p99_us": float("nan"), "p999_us": float("nan"),
                "max_us": float("nan")}
    p50, p99, p999 = np.percentile(lat_us, [50, 99, 99.9])
    return {"p50_us": float(p50), "p99_us": float(p99), "p999_us": float(p999),
            "max_us": float(lat_us.max())}


def rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as fh:
            for ln in fh:
                if ln.startswith("VmRSS:"):
                    return int(ln.split()[1])
    except OSError:
        return None
    return None


def unique_loop(prefix: str = "bench") -> str:
    return f"{prefix}{os.getpid()}-{uuid.uuid4().hex[:8]}"


# --- daemon and emulator ---

class Daemon:
    """``aopredict-rtc`` in a subprocess (stderr to a temporary file); stop() sends SIGTERM."""

    def __init__(self, loop: str, n_wfs: int, order: int, wait: str = "spin",
                 cpu: int | None = None, settings: dict | None = None):
        self.loop = loop
        self.log = tempfile.TemporaryFile(mode="w+")
        config = LoopConfig(name=loop, n_wfs=n_wfs, order=order, command_clip=1e6, wait=wait,
                            cpu=-1 if cpu is None else cpu, **(settings or {}))
        cmd = daemon_command(config)  # no matrices: nothing is written
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=self.log,
                                     preexec_fn=_pdeathsig)
        self.returncode: int | None = None

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stderr(self) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()

    def check_alive(self) -> None:
        if self.proc.poll() is not None:
            raise BenchError(f"aopredict-rtc exited with {self.proc.returncode}:\n{self.stderr()}")

    def wait_running(self, timeout_s: float = 10.0) -> None:
        """Until the daemon publishes its status (it starts once the WFS stream exists)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.check_alive()
            st = read_status(self.loop)
            if st is not None and int(st["pid"]) == self.pid:
                return
            time.sleep(0.02)
        raise BenchError(f"aopredict-rtc did not start within {timeout_s} s:\n{self.stderr()}")

    def trained_for(self) -> tuple[float, float]:
        """``(lag, pol_delay)`` a filter must be published with for this daemon to take it
        (its status values)."""
        st = read_status(self.loop)
        if st is None or not st.get("pol_delay", 0) >= 1:
            raise BenchError(f"aopredict-rtc status has no lag/pol_delay: {st}")
        return float(st["lag"]), float(st["pol_delay"])

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.returncode = self.proc.returncode
        return self.returncode

    def close(self) -> None:
        self.stop()
        self.log.close()


def emulate(loop: str, n: int, frames: int, rate_hz: float, cpu: int | None = None,
            timeout_us: float | None = None, wait_s: float | None = None,
            isio: tuple[str, str] | None = None, wait: str = "spin") -> tuple[dict, np.ndarray]:
    """Run the emulator once; (its JSON line, latencies in ns as uint32, MISSED when missed).
    ``isio``: (WFS, DM) ImageStreamIO stream names to use instead of the loop's streams;
    ``wait``: how it awaits the loop's dm stream ("spin" or "futex")."""
    with tempfile.TemporaryDirectory(prefix="aopredict-bench-") as tmp:
        out = os.path.join(tmp, "lat.bin")
        cmd = [installed_program("aopredict-wfs-emulator"), "--loop", loop, "--n", str(n), "--frames",
               str(frames), "--rate-hz", f"{rate_hz:g}", "--out", out]
        if isio is not None:
            cmd += ["--isio-wfs", isio[0], "--isio-dm", isio[1]]
        cmd += ["--wait", wait]
        if cpu is not None:
            cmd += ["--cpu", str(cpu)]
        if timeout_us is not None:
            cmd += ["--timeout-us", f"{timeout_us:g}"]
        if wait_s is None:
            wait_s = 60.0 + (frames / rate_hz * 2 if rate_hz > 0 else frames * 0.005)
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=wait_s,
                           preexec_fn=_pdeathsig)
        if p.returncode != 0:
            raise BenchError(f"aopredict-wfs-emulator exited with {p.returncode}: {p.stderr.strip()}")
        line = json.loads(p.stdout.strip().splitlines()[-1])
        lat = np.fromfile(out, dtype=np.uint32)
    if len(lat) != frames:
        raise BenchError(f"emulator wrote {len(lat)} latencies, expected {frames}")
    return line, lat


def steal_ms() -> float:
    """CPU time the hypervisor took from this VM so far (all CPUs, /proc/stat), ms."""
    with open("/proc/stat") as f:
        fields = f.readline().split()
    return int(fields[8]) * 1000.0 / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else 0.0


def _answered_us(lat: np.ndarray) -> np.ndarray:
    return lat[lat != MISSED].astype(np.float64) * 1e-3


def _settle_status(loop: str, after_frames: int, timeout_s: float = 1.0) -> dict | None:
    """The status once it counts at least ``after_frames`` frames (it is published every 100 ms)."""
    deadline = time.monotonic() + timeout_s
    st = read_status(loop)
    while time.monotonic() < deadline:
        st = read_status(loop)
        if st is not None and st["frames"] >= after_frames:
            break
        time.sleep(0.05)
    time.sleep(0.15)  # one more status period, so that missed counts are current
    return read_status(loop) or st


def measure_rate(loop: str, n_wfs: int, frames: int, rate_hz: float, repeats: int,
                 emu_cpu: int | None) -> dict:
    """``repeats`` emulator runs at ``rate_hz`` against a running daemon."""
    runs, pooled = [], []
    for _ in range(repeats):
        before = _settle_status(loop, 0, 0.0)
        steal0 = steal_ms()
        line, lat = emulate(loop, n_wfs, frames, rate_hz, emu_cpu)
        stolen = steal_ms() - steal0
        after = _settle_status(loop, (before or {}).get("frames", 0) + frames - line["missed"])
        us = _answered_us(lat)
        pooled.append(us)
        daemon_missed = int((after or {}).get("missed_frames", 0) - (before or {}).get("missed_frames", 0))
        runs.append({**percentiles(us), "frames": frames, "emulator_missed": int(line["missed"]),
                     "daemon_missed": daemon_missed, "rate_hz": float(line["rate_hz"]),
                     "elapsed_s": float(line["elapsed_s"]), "steal_ms": stolen,
                     "over_150us": int(np.sum(us > 150.0))})
    us = np.concatenate(pooled)
    res = {"pooled": percentiles(us), "runs": runs,
           "frames": frames * repeats,
           "missed_frames": sum(r["emulator_missed"] + r["daemon_missed"] for r in runs)}
    if repeats > 0:
        res["over_repeats"] = {k: min_median_max([r[k] for r in runs])
                               for k in ("p50_us", "p99_us", "p999_us", "max_us")}
    res["_latencies_us"] = us
    return res


def _session(n_wfs: int, order: int, wait: str, cpus: tuple, work,
             settings: dict | None = None) -> tuple[dict, dict]:
    """Start a daemon on a fresh loop (``settings``: more LoopConfig keys), warm it up, run
    ``work(loop)``, stop it, clean up.

    Returns (work's result, daemon info: exit code, final status)."""
    emu_cpu, rtc_cpu = cpus
    loop = unique_loop()
    daemon = None
    try:
        daemon = Daemon(loop, n_wfs, order, wait=wait, cpu=rtc_cpu, settings=settings)
        # The emulator creates the WFS stream; the daemon starts on it.
        emulate(loop, n_wfs, WARMUP_FRAMES, 1000.0, emu_cpu)  # warm-up, not counted
        daemon.check_alive()
        result = work(loop, daemon)
        daemon.check_alive()
        code = daemon.stop()
        final = read_status(loop)
        info = {"exit_code": code, "status": final, "stderr_tail": daemon.stderr()[-2000:]}
        if code != 0:
            raise BenchError(f"aopredict-rtc exited with {code} after SIGTERM:\n{daemon.stderr()}")
        return result, info
    finally:
        if daemon is not None:
            daemon.close()
        remove_loop(loop)


def bench_rtc(n_wfs: int = 400, order: int = 12, frames: int = FULL_FRAMES,
              rate_hz: float = 1000.0, repeats: int = 3, wait: str = "spin",
              futex: bool = True, cpus: tuple | None = None, png: str | None = None,
              control_order: int | None = 1, settings: dict | None = None) -> dict:
    """Latency (``repeats`` × ``frames`` at ``rate_hz``) and maximum rate of the daemon.

    ``wait``: the daemon's wait mode for the headline figures; with ``futex`` the daemon is
    also measured in futex-wait mode at ``rate_hz`` (one run, reported in ``detail``).
    ``control_order``: a control run of the same daemon with that order (1: no partial sum
    to prepare) at ``rate_hz`` and at the maximum rate, in the same benchmark (None: skipped);
    it separates the harness and the machine from the cost of the order.
    ``cpus``: (emulator CPU, daemon CPU), default :func:`cpu_layout`. ``png``: write the
    latency histogram there. ``settings``: more :class:`LoopConfig` keys for the daemon (e.g.
    ``{"catch_up_frames": 0}``). Returns the JSON object of ``aopredict bench rtc --json``.
    """
    cpus = cpu_layout() if cpus is None else cpus
    t_start = time.monotonic()
    mach = machine()

    def main_work(loop, daemon):
        at_rate = measure_rate(loop, n_wfs, frames, rate_hz, repeats, cpus[0])
        line, lat = emulate(loop, n_wfs, frames, 0.0, cpus[0])
        top = {"rate_hz": float(line["rate_hz"]), "frames": frames, "missed": int(line["missed"]),
               **percentiles(_answered_us(lat))}
        return at_rate, top

    (at_rate, top), info = _session(n_wfs, order, wait, cpus, main_work, settings)
    lat_us = at_rate.pop("_latencies_us")
    futex_res = None
    futex_lat = None
    other = "futex" if wait == "spin" else "spin"
    if futex:
        def futex_work(loop, daemon):
            return measure_rate(loop, n_wfs, frames, rate_hz, 1, cpus[0])
        futex_res, futex_info = _session(n_wfs, order, other, cpus, futex_work)
        futex_lat = futex_res.pop("_latencies_us")
        futex_res["daemon_exit_code"] = futex_info["exit_code"]
    control = None
    if control_order and control_order != order:
        def control_work(loop, daemon):
            res = measure_rate(loop, n_wfs, frames, rate_hz, 1, cpus[0])
            res.pop("_latencies_us")
            line, lat = emulate(loop, n_wfs, frames, 0.0, cpus[0])
            res["max_rate_hz"] = float(line["rate_hz"])
            res["max_rate_missed"] = int(line["missed"])
            return res
        control, control_info = _session(n_wfs, control_order, wait, cpus, control_work)
        control["order"] = control_order
        control["daemon_exit_code"] = control_info["exit_code"]
    pooled = at_rate["pooled"]
    result = {
        "p50_us": pooled["p50_us"],
        "p99_us": pooled["p99_us"],
        "p999_us": pooled["p999_us"],
        "max_rate_hz": top["rate_hz"],
        "missed_frames": int(at_rate["missed_frames"]),
        "frames": int(at_rate["frames"]),
        "detail": {
            "config": {"n_wfs": n_wfs, "order": order, "frames_per_run": frames,
                       "rate_hz": rate_hz, "repeats": repeats, "wait": wait,
                       "warmup_frames": WARMUP_FRAMES, "emulator_cpu": cpus[0],
                       "daemon_cpu": cpus[1]},
            "method": ("aopredict-wfs-emulator writes a frame and spins on the dm stream until "
                       "the command answering it is visible; latency = frame written -> command "
                       "visible (CLOCK_MONOTONIC, one process). Percentiles over answered frames; "
                       "missed = not answered within 5 ms (emulator) + daemon's missed_frames."),
            "at_rate": at_rate,
            "max_rate": top,
            ("futex" if other == "futex" else "spin"): futex_res,
            "control": control,
            "daemon_exit_code": info["exit_code"],
            "daemon_status": info["status"],
            "machine": mach,
            "loadavg_at_end": list(os.getloadavg()),
            "wall_s": time.monotonic() - t_start,
        },
    }
    if png:
        histogram_png(lat_us, png, other_us=futex_lat, labels=(wait, other),
                      title=f"aopredict-rtc {n_wfs} × order {order} at {rate_hz:g} Hz")
        result["detail"]["png"] = str(png)
    return result


# --- histogram ---

def bench_isio(n_wfs: int = 400, order: int = 12, frames: int = FULL_FRAMES,
               rate_hz: float = 1000.0, repeats: int = 3, cpus: tuple | None = None) -> dict:
    """Frame written → command seen through aopredict's own streams and through ImageStreamIO
    streams, in the same run: two daemons in futex wait (an ISIO reader waits on its
    semaphore), repeats interleaved. ``p50_added_us``: ISIO p50 minus own p50 (pooled), and
    over the repeats' pairs."""
    cpus = cpu_layout() if cpus is None else cpus
    emu_cpu, rtc_cpu = cpus
    saved = os.environ.get("MILK_SHM_DIR")
    loops, daemons = {}, {}
    with tempfile.TemporaryDirectory(prefix="aopredict-isio-") as shm:
        os.environ["MILK_SHM_DIR"] = shm  # the daemons and the emulator inherit it
        try:
            for mode in ("own", "isio"):
                loop = loops[mode] = unique_loop()
                names = (f"{loop}_wfs", f"{loop}_dm") if mode == "isio" else None
                settings = {"wfs_isio": names[0], "dm_isio": names[1]} if names else None
                daemons[mode] = Daemon(loop, n_wfs, order, wait="futex", cpu=rtc_cpu,
                                       settings=settings)
                emulate(loop, n_wfs, WARMUP_FRAMES, 1000.0, emu_cpu, isio=names)  # warm-up
                daemons[mode].check_alive()
            runs = {"own": [], "isio": []}
            pooled = {"own": [], "isio": []}
            for _ in range(repeats):
                for mode in ("own", "isio"):
                    loop = loops[mode]
                    names = (f"{loop}_wfs", f"{loop}_dm") if mode == "isio" else None
                    line, lat = emulate(loop, n_wfs, frames, rate_hz, emu_cpu, isio=names,
                                        wait="futex")
                    us = _answered_us(lat)
                    pooled[mode].append(us)
                    runs[mode].append({**percentiles(us), "missed": int(line["missed"])})
            for d in daemons.values():
                d.check_alive()
        finally:
            for d in daemons.values():
                d.close()
            for loop in loops.values():
                remove_loop(loop)
            if saved is None:
                os.environ.pop("MILK_SHM_DIR", None)
            else:
                os.environ["MILK_SHM_DIR"] = saved
    out = {mode: {"pooled": percentiles(np.concatenate(pooled[mode])), "runs": runs[mode],
                  "missed_frames": sum(r["missed"] for r in runs[mode])} for mode in runs}
    added = [i["p50_us"] - o["p50_us"] for o, i in zip(runs["own"], runs["isio"])]
    return {"p50_added_us": out["isio"]["pooled"]["p50_us"] - out["own"]["pooled"]["p50_us"],
            "p50_added_over_repeats": min_median_max(added), "own": out["own"], "isio": out["isio"],
            "config": {"n_wfs": n_wfs, "order": order, "frames": frames, "rate_hz": rate_hz,
                       "repeats": repeats, "wait": "futex", "emulator_cpu": emu_cpu,
                       "daemon_cpu": rtc_cpu},
            "machine": machine(),
            "method": "aopredict-wfs-emulator writes a WFS frame and sleeps until the DM command: "
                      "own streams, in a futex wait on the dm stream; ISIO, on a claimed DM "
                      "semaphore (a cacao loop); the daemons wait on futex / their WFS semaphore."}


def bench_dense(n_wfs: int = 400, order: int = 12, frames: int = FULL_FRAMES,
                rate_hz: float = 1000.0, repeats: int = 3, cpus: tuple | None = None) -> dict:
    """The 1 kHz latency with the identity IM and CM (the zonal loop) and with dense ones
    (n_wfs × n_wfs, well conditioned: IM = I + 0.1 G/√n, CM = IM⁻¹), in the same run, spin
    wait. ``p50_added_us``: dense p50 minus identity p50 (pooled)."""
    from astropy.io import fits

    cpus = cpu_layout() if cpus is None else cpus
    rng = np.random.default_rng(5)
    im = np.eye(n_wfs) + 0.1 * rng.standard_normal((n_wfs, n_wfs)) / np.sqrt(n_wfs)
    out = {}
    with tempfile.TemporaryDirectory(prefix="aopredict-dense-") as tmp:
        fits.writeto(os.path.join(tmp, "im.fits"), im.astype(np.float32))
        fits.writeto(os.path.join(tmp, "cm.fits"), np.linalg.inv(im).astype(np.float32))
        dense = {"interaction": Path(tmp) / "im.fits", "control": Path(tmp) / "cm.fits"}
        for mode, settings in (("identity", None), ("dense", dense)):
            res, _ = _session(n_wfs, order, "spin", cpus,
                              lambda loop, daemon: measure_rate(loop, n_wfs, frames, rate_hz,
                                                                repeats, cpus[0]), settings)
            res.pop("_latencies_us")
            out[mode] = res
    return {"p50_added_us": out["dense"]["pooled"]["p50_us"] - out["identity"]["pooled"]["p50_us"],
            "identity": out["identity"], "dense": out["dense"],
            "config": {"n_wfs": n_wfs, "order": order, "frames": frames, "rate_hz": rate_hz,
                       "repeats": repeats, "wait": "spin", "emulator_cpu": cpus[0],
                       "daemon_cpu": cpus[1]},
            "machine": machine()}


def _fmt_dense(r: dict) -> str:
    c = r["config"]
    lines = [f"aopredict bench rtc --dense: {c['n_wfs']} × order {c['order']}, {c['repeats']} × "
             f"{c['frames']} frames at {c['rate_hz']:g} Hz, spin wait"]
    for mode in ("identity", "dense"):
        p = r[mode]["pooled"]
        lines.append(f"  IM and CM {mode:8s} p50 {p['p50_us']:.1f} µs, p99 {p['p99_us']:.1f} µs, "
                     f"p99.9 {p['p999_us']:.1f} µs, missed {r[mode]['missed_frames']}")
    lines.append(f"  added at p50 by dense IM and CM: {r['p50_added_us']:+.1f} µs")
    return "\n".join(lines)


def _fmt_isio(r: dict) -> str:
    c = r["config"]
    lines = [f"aopredict bench rtc --isio: {c['n_wfs']} × order {c['order']}, {c['repeats']} × "
             f"{c['frames']} frames at {c['rate_hz']:g} Hz, daemons in futex wait"]
    for mode, label in (("own", "aopredict streams"), ("isio", "ImageStreamIO streams")):
        p = r[mode]["pooled"]
        lines.append(f"  {label:22s} p50 {p['p50_us']:.1f} µs, p99 {p['p99_us']:.1f} µs, "
                     f"p99.9 {p['p999_us']:.1f} µs, missed {r[mode]['missed_frames']}")
    s = r["p50_added_over_repeats"]
    lines.append(f"  added at p50: {r['p50_added_us']:+.1f} µs (per repeat: min {s['min']:+.1f}, "
                 f"median {s['median']:+.1f}, max {s['max']:+.1f})")
    return "\n".join(lines)


def histogram_png(latencies_us, path, other_us=None, labels=("spin", "futex"),
                  title: str = "frame written → command visible") -> str:
    """Log-y histogram of the latencies (µs) with p50/p99/p99.9 lines; PNG at ``path``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    lat = np.asarray(latencies_us, dtype=float)
    sets = [(labels[0], lat, "C0")]
    if other_us is not None and len(other_us):
        sets.append((labels[1], np.asarray(other_us, dtype=float), "C1"))
    hi = max(float(s.max()) for _, s, _ in sets if len(s)) if any(len(s) for _, s, _ in sets) else 1.0
    lo = min(float(s.min()) for _, s, _ in sets if len(s)) if any(len(s) for _, s, _ in sets) else 0.1
    bins = np.logspace(np.log10(max(lo * 0.9, 0.1)), np.log10(hi * 1.1 + 1e-9), 120)
    fig, ax = plt.subplots(figsize=(8, 4.5), dpi=110)
    for name, s, color in sets:
        if not len(s):
            continue
        ax.hist(s, bins=bins, histtype="step", color=color, label=f"{name} ({len(s)} frames)")
        for q, ls in ((50, "-"), (99, "--"), (99.9, ":")):
            v = float(np.percentile(s, q))
            ax.axvline(v, color=color, ls=ls, lw=1, label=f"{name} p{q:g} = {v:.1f} µs")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("frame written → command visible (µs)")
    ax.set_ylabel("frames")
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return str(path)


# --- soak ---

def soak(duration_s: float = 600.0, n_wfs: int = 400, order: int = 12, rate_hz: float = 1000.0,
         swap_period_s: float = 1.0, rss_period_s: float = 10.0, wait: str = "spin",
         cpus: tuple | None = None, seed: int = 0) -> dict:
    """The daemon at ``rate_hz`` for ``duration_s`` with a filter published every second.

    The emulator runs ``duration_s × rate_hz`` frames; this process publishes a finite random
    small filter (n_wfs, order·n_wfs) through the daemon's filter channel every
    ``swap_period_s`` and samples the daemon's VmRSS every ``rss_period_s``.
    """
    from .. import _core

    cpus = cpu_layout() if cpus is None else cpus
    frames = int(round(duration_s * rate_hz))
    loop = unique_loop("soak")
    rng = np.random.default_rng(seed)
    # Two finite small filters, alternated (no generation per second on a 2-core machine).
    filters = [(rng.standard_normal((n_wfs, order * n_wfs)) * (0.1 / (order * n_wfs))).astype(np.float32)
               for _ in range(2)]
    daemon = emu = None
    out_dir = tempfile.mkdtemp(prefix="aopredict-soak-")
    out = os.path.join(out_dir, "lat.bin")
    rss, published, t0 = [], 0, time.monotonic()
    try:
        daemon = Daemon(loop, n_wfs, order, wait=wait, cpu=cpus[1])
        cmd = [installed_program("aopredict-wfs-emulator"), "--loop", loop, "--n", str(n_wfs), "--frames",
               str(frames), "--rate-hz", f"{rate_hz:g}", "--out", out]
        if cpus[0] is not None:
            cmd += ["--cpu", str(cpus[0])]
        emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=_pdeathsig)
        daemon.wait_running()
        pub = _core.FilterPublisher(loop, n_wfs, n_wfs, order, attach=True)
        lag, pol_delay = daemon.trained_for()
        t0 = time.monotonic()
        next_swap, next_rss = t0 + swap_period_s, t0 + rss_period_s
        rss.append((0.0, rss_kb(daemon.pid)))
        while emu.poll() is None:
            now = time.monotonic()
            if now >= next_swap:
                pub.publish(filters[published % 2], lag=lag, pol_delay=pol_delay)
                published += 1
                next_swap += swap_period_s
                if next_swap < now:  # fell behind (machine busy): no burst
                    next_swap = now + swap_period_s
            if now >= next_rss:
                rss.append((now - t0, rss_kb(daemon.pid)))
                next_rss += rss_period_s
            daemon.check_alive()
            time.sleep(min(0.05, max(0.0, min(next_swap, next_rss) - time.monotonic())))
        stdout, stderr = emu.communicate()
        if emu.returncode != 0:
            raise BenchError(f"aopredict-wfs-emulator exited with {emu.returncode}: {stderr.strip()}")
        line = json.loads(stdout.strip().splitlines()[-1])
        rss.append((time.monotonic() - t0, rss_kb(daemon.pid)))
        status = _settle_status(loop, frames - int(line["missed"]))
        code = daemon.stop()
        final = read_status(loop) or status
        if code != 0:
            raise BenchError(f"aopredict-rtc exited with {code} after SIGTERM:\n{daemon.stderr()}")
        lat = np.fromfile(out, dtype=np.uint32)
    finally:
        if emu is not None and emu.poll() is None:
            emu.terminate()
            emu.wait()
        if daemon is not None:
            daemon.close()
        remove_loop(loop)
        shutil.rmtree(out_dir, ignore_errors=True)
    missed = int(line["missed"]) + int(final.get("missed_frames", 0))
    kb = [k for _, k in rss if k is not None]
    growth_kb = kb[-1] - kb[0] if kb else 0
    return {
        "duration_s": duration_s, "rate_hz": rate_hz, "frames": frames,
        "emulator_missed": int(line["missed"]), "daemon_missed": int(final.get("missed_frames", 0)),
        "missed_frames": missed, "missed_pct": 100.0 * missed / max(frames, 1),
        "published": published, "swaps": int(final.get("swaps", 0)),
        "rejects": int(final.get("rejects", 0)), "generation": int(final.get("generation", 0)),
        "latency": percentiles(_answered_us(lat)),
        "rss_kb": {"first": kb[0] if kb else None, "last": kb[-1] if kb else None,
                   "max": max(kb) if kb else None, "growth": growth_kb,
                   "samples": [[round(t, 1), k] for t, k in rss]},
        "memory_flat": bool(kb) and growth_kb <= max(1024, 0.01 * kb[0]),
        "daemon_exit_code": code,
        "emulator_rate_hz": float(line["rate_hz"]),
        "machine": machine(),
    }


# --- command line ---

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``aopredict bench rtc`` (``--json``/``--quick`` only if not already there)."""
    have = set(getattr(parser, "_option_string_actions", {}))

    def add(flag, **kw):
        if flag not in have:
            parser.add_argument(flag, **kw)

    add("--json", action="store_true", help="print one JSON object")
    add("--quick", action="store_true",
        help=f"smoke test: {QUICK_FRAMES} frames, 1 repeat")
    add("--png", metavar="PATH", help="write the latency histogram (PNG) there")
    add("--soak-s", type=float, metavar="S",
        help="also run the soak: S seconds at 1 kHz with a filter swap every second")
    add("--n-wfs", type=int, default=400, help="WFS values per frame (400)")
    add("--order", type=int, default=12, help="filter order (12)")
    add("--frames", type=int, help=f"frames per 1 kHz run ({FULL_FRAMES}; --quick {QUICK_FRAMES})")
    add("--repeats", type=int, help="1 kHz runs (3; --quick 1)")
    add("--rate-hz", type=float, default=1000.0, help="frame rate of the latency runs (1000)")
    add("--no-futex", action="store_true", help="skip the futex-wait run")
    add("--no-control", action="store_true", help="skip the order-1 control run")
    add("--isio", action="store_true",
        help="compare aopredict's streams with ImageStreamIO streams (p50 added)")
    add("--dense", action="store_true",
        help="compare identity IM and CM with dense ones (p50 added)")


def _fmt(result: dict) -> str:
    d = result["detail"]
    lines = [f"aopredict bench rtc: {d['config']['n_wfs']} × order {d['config']['order']}, "
             f"{result['frames']} frames at {d['config']['rate_hz']:g} Hz ({d['config']['wait']} wait)",
             f"  frame written -> command visible: p50 {result['p50_us']:.1f} µs, "
             f"p99 {result['p99_us']:.1f} µs, p99.9 {result['p999_us']:.1f} µs, "
             f"missed {result['missed_frames']}",
             f"  maximum rate (closed loop): {result['max_rate_hz']:.0f} Hz"]
    fx = d.get("futex") or d.get("spin")
    if fx:
        p = fx["pooled"]
        lines.append(f"  other wait mode: p50 {p['p50_us']:.1f} µs, p99 {p['p99_us']:.1f} µs, "
                     f"p99.9 {p['p999_us']:.1f} µs, missed {fx['missed_frames']}")
    ct = d.get("control")
    if ct:
        p = ct["pooled"]
        lines.append(f"  control, order {ct['order']}: p50 {p['p50_us']:.1f} µs, p99 {p['p99_us']:.1f} µs, "
                     f"p99.9 {p['p999_us']:.1f} µs, missed {ct['missed_frames']}, "
                     f"maximum rate {ct['max_rate_hz']:.0f} Hz")
    if "soak" in result:
        s = result["soak"]
        lines.append(f"  soak {s['duration_s']:g} s: missed {s['missed_pct']:.3f} %, swaps "
                     f"{s['swaps']}, RSS {s['rss_kb']['first']} -> {s['rss_kb']['last']} kB")
    return "\n".join(lines)


def main(args) -> dict:
    """Run ``aopredict bench rtc`` (``args``: a parsed Namespace or a list of strings);
    prints the report (the JSON object alone with ``--json``) and returns the result dict."""
    if not isinstance(args, argparse.Namespace):
        parser = argparse.ArgumentParser(prog="aopredict bench rtc")
        add_arguments(parser)
        args = parser.parse_args(list(args))
    quick = bool(getattr(args, "quick", False))
    frames = getattr(args, "frames", None) or (QUICK_FRAMES if quick else FULL_FRAMES)
    repeats = getattr(args, "repeats", None) or (1 if quick else 3)
    # The comparisons: one benchmark each, instead of the latency run.
    for flag, run, fmt in (("dense", bench_dense, _fmt_dense), ("isio", bench_isio, _fmt_isio)):
        if getattr(args, flag, False):
            result = run(n_wfs=getattr(args, "n_wfs", 400), order=getattr(args, "order", 12),
                         frames=frames, rate_hz=getattr(args, "rate_hz", 1000.0), repeats=repeats)
            print(json.dumps(result, default=float) if getattr(args, "json", False) else fmt(result))
            return result
    result = bench_rtc(n_wfs=getattr(args, "n_wfs", 400), order=getattr(args, "order", 12),
                       frames=frames, rate_hz=getattr(args, "rate_hz", 1000.0), repeats=repeats,
                       futex=not getattr(args, "no_futex", False), png=getattr(args, "png", None),
                       control_order=None if getattr(args, "no_control", False) else 1)
    soak_s = getattr(args, "soak_s", None)
    if soak_s:
        result["soak"] = soak(duration_s=soak_s, n_wfs=getattr(args, "n_wfs", 400),
                              order=getattr(args, "order", 12))
    if getattr(args, "json", False):
        print(json.dumps(result, default=float))
    else:
        print(_fmt(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
