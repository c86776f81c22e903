"""``aopredict demo``: the whole predictive loop, as separate processes, for about 90 s.

The plant (frozen-flow atmosphere, WFS noise, 2-frame DM lag) drives the daemon at
1 kHz; the daemon starts on the identity filter (the unity-gain integrator on POL
telemetry); the live trainer publishes filters as soon as they beat the one in use.
The demo watches the plant's true residual and the daemon's status, prints one
status line, and writes ``demo.png`` and ``demo.json``.

``--full`` runs the paper's §5 pupil (404 elements) with the live trainer on local filters
(R = 2 pitches, :mod:`aopredict.rtc.local_trainer`); ``demo.json`` records ``elements`` and
``filter_interval_s``, the median time between the filter generations the daemon applied.

With changing turbulence (``--wind-change``, ``--boiling``, ``--layer-onset``), the demo
generates the open-loop phase itself and gives it to the plant, so that it can also run the
integrator offline on the same phase (:func:`integrator_reference`): the summary then compares
the live predictive loop with the integrator window by window (issue 9, point 6).
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from .._core import ShmReader
from ..robustness.wind import compare
from ..sim.loop import AOLoop
from ..sim.pupil import Pupil
from .config import LoopConfig, daemon_command
from .shm_tool import remove_loop
from .status import STATUS_FIELDS, read_status

#: Seconds after the start that are left out of the integrator level (loop settling).
SETTLE_S = 2.0
#: The predictive level is measured over this many final seconds.
FINAL_S = 20.0
#: ``demo --full``: the local filters' radius, pitches (the documented default).
FULL_RADIUS = 2.0


def _python(*args: str) -> list[str]:
    return [sys.executable, "-m", "aopredict.cli", *args]


def _niced(increment: int):
    """preexec_fn: change the child's nice value when permitted (lower needs root)."""
    def apply():
        try:
            os.nice(increment)
        except OSError:
            pass
    return apply


def _stop(procs: dict[str, subprocess.Popen], timeout_s: float = 5.0) -> dict[str, int]:
    """SIGTERM every process, then SIGKILL what is left; exit codes."""
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    codes = {}
    for name, p in procs.items():
        try:
            codes[name] = p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            codes[name] = p.wait()
    return codes


def _open(loop: str, stream: str, timeout_s: float) -> ShmReader:
    end = time.monotonic() + timeout_s
    while True:
        try:
            return ShmReader(loop, stream)
        except ValueError:
            if time.monotonic() > end:
                raise
            time.sleep(0.05)


class _Watch:
    """Reads truth, telemetry and status as they come (never blocks the daemon)."""

    def __init__(self, loop: str, n_wfs: int):
        self.n_wfs = n_wfs
        self.truth = _open(loop, "truth", 60.0)
        self.telemetry = _open(loop, "telemetry", 30.0)
        _open(loop, "status", 30.0)  # the daemon is up
        self.t_ns: list[np.ndarray] = []
        self.steps: list[np.ndarray] = []
        self.rms_nm: list[np.ndarray] = []
        self.first_filter_ns: int | None = None
        # (time_ns, generation) of each new filter generation the daemon applied.
        self.generations: list[tuple[int, int]] = []
        self._last_aux = 0  # the generation of the last telemetry frame read
        self._truth_next = self._tele_next = 1
        self.loop = loop
        self.last_status = dict.fromkeys(STATUS_FIELDS, 0.0)

    def poll(self) -> None:
        frames, meta = self.truth.read_range(self._truth_next, self.truth.frame_counter)
        if len(frames):
            self._truth_next = int(meta[-1, 0]) + 1
            self.t_ns.append(meta[:, 1].astype(np.int64))
            self.steps.append(meta[:, 3].astype(np.int64))  # the plant's step index
            self.rms_nm.append(np.sqrt(np.var(frames.astype(np.float64), axis=1)))
        frames, meta = self.telemetry.read_range(self._tele_next, self.telemetry.frame_counter)
        if len(meta):
            self._tele_next = int(meta[-1, 0]) + 1
            if self.first_filter_ns is None and np.any(meta[:, 4] > 0):
                self.first_filter_ns = int(meta[np.argmax(meta[:, 4] > 0), 1])
            self.generations += new_generations(meta[:, 1], meta[:, 4], self._last_aux)
            self._last_aux = int(meta[-1, 4])
        self.last_status = read_status(self.loop) or self.last_status

    def series(self) -> tuple[np.ndarray, np.ndarray]:
        if not self.t_ns:
            return np.zeros(0), np.zeros(0)
        return np.concatenate(self.t_ns), np.concatenate(self.rms_nm)


def new_generations(time_ns, generation, last: int) -> list[tuple[int, int]]:
    """``(time_ns, generation)`` of each telemetry frame whose filter generation (``aux``)
    differs from the frame before (``last`` before the first) and is not 0 (the identity)."""
    generation = np.asarray(generation, dtype=np.int64)
    changed = np.flatnonzero(np.diff(generation, prepend=np.int64(last)) != 0)
    return [(int(time_ns[i]), int(generation[i])) for i in changed if generation[i] > 0]


def filter_interval_s(generations) -> float | None:
    """Median seconds between consecutive new filter generations (None below two)."""
    if len(generations) < 2:
        return None
    return float(np.median(np.diff([t for t, _ in generations]))) * 1e-9


def integrator_reference(phase_nm: np.ndarray, lag: float, noise_nm: float,
                         seed: int = 0) -> np.ndarray:
    """Per-frame true residual (nm, piston removed, as the demo measures the live loop) of
    the unity-gain integrator on POL, ``u(t) = φ(t) + n(t)``, closed on ``phase_nm``: with
    exact POL its commands do not depend on its past, so this is the live loop's integrator
    up to the noise realisation."""
    loop = AOLoop(lag=lag, noise_nm=noise_nm, seed=seed)
    phase = np.asarray(phase_nm, dtype=np.float32)
    residual = phase - loop.applied(phase + loop.noise(phase.shape))
    return np.sqrt(np.var(residual.astype(np.float64), axis=1))


def _level(t_s: np.ndarray, rms: np.ndarray, lo: float, hi: float) -> float:
    sel = (t_s >= lo) & (t_s < hi)
    return float(np.sqrt(np.mean(rms[sel] ** 2))) if np.any(sel) else float("nan")


def _plot(path: Path, t_s, rms, first_s, levels, reference=None) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    n = len(t_s) // 100 * 100
    ax.plot(t_s[:n].reshape(-1, 100).mean(1), np.sqrt((rms[:n].reshape(-1, 100) ** 2).mean(1)),
            lw=1, label="true residual (0.1 s RMS)")
    if reference is not None:  # the integrator closed offline on the same phase
        ref_t, ref = reference  # at the wall time each step was seen live (the plant slips)
        k = len(ref) // 100 * 100
        ax.plot(ref_t[:k].reshape(-1, 100).mean(1),
                np.sqrt((ref[:k].reshape(-1, 100) ** 2).mean(1)), lw=0.8, color="C1",
                alpha=0.7, label="integrator on the same phase (offline)")
    if first_s is not None:
        ax.axvline(first_s, color="k", ls=":", label=f"first trained filter ({first_s:.1f} s)")
    ax.axhline(levels[0], color="C1", ls="--", label=f"integrator {levels[0]:.1f} nm")
    ax.axhline(levels[1], color="C2", ls="--", label=f"predictive {levels[1]:.1f} nm")
    ax.set_yscale("log")
    ax.set_xlabel("time since the first WFS frame (s)")
    ax.set_ylabel("residual wavefront error (nm RMS)")
    ax.set_title("aopredict demo: plant + aopredict-rtc + live trainer, 1 kHz")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run(loop: str = "demo", duration_s: float = 90.0, n_across: int = 12, out_dir=".",
        quiet: bool = False, wind_change=None, boiling=None, onsets=(),
        neighbourhood: float | None = None, trainer_args=()) -> dict:
    """Run the demo; returns the summary written to ``demo.json`` (``wind_change``,
    ``boiling``, ``onsets``: changing turbulence, :mod:`aopredict.sim.evolving`;
    ``neighbourhood``: the live trainer trains local filters of that radius, as
    ``demo --full`` does at the §5 size; ``trainer_args``: more ``train --live`` options,
    for experiments)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C stops everything even when the demo inherited SIGINT ignored (a background
        # job of a non-interactive shell): the children stop on it, and so must the demo.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    pupil = Pupil(n_across=n_across)
    n_wfs = pupil.n_elements
    changing = wind_change is not None or boiling is not None or bool(onsets)
    plant_args = ["--duration-s", str(duration_s + 30)]
    reference = None
    if changing:
        from ..sim.paper_phase import paper_phase_nm
        if not quiet:
            print("generating the changing atmosphere ...", flush=True)
        phase = paper_phase_nm(pupil, duration_s + 30, 1000.0, wind_change=wind_change,
                               boiling=boiling, onsets=onsets)
        np.save(out_dir / "demo_phase.npy", phase)
        plant_args = ["--phases-npy", str(out_dir / "demo_phase.npy")]
        reference = integrator_reference(phase, 2.0, 1.51, seed=11)
        del phase
    # SCHED_FIFO for the daemon where permitted (it warns otherwise): on two shared cores
    # the trainer's solves must never delay a frame. The plant's tag is its step index, so
    # with frame_clock "tag" the daemon sees any frame the plant's camera dropped.
    config = LoopConfig(name=loop, n_wfs=n_wfs, command_clip=20000.0, order=12, lag=2.0,
                        priority=50, frame_clock="tag", dm_ack=True)
    remove_loop(loop)
    logs = {name: open(out_dir / f"demo_{name}.log", "w") for name in ("plant", "rtc", "trainer")}
    procs: dict[str, subprocess.Popen] = {}
    watch, t0_ns = None, None
    try:
        procs["plant"] = subprocess.Popen(
            _python("plant", "--loop", loop, "--n-across", str(n_across), *plant_args,
                    "--quiet"),
            stdout=logs["plant"], stderr=subprocess.STDOUT, preexec_fn=_niced(-10))
        procs["rtc"] = subprocess.Popen(daemon_command(config),
                                        stdout=logs["rtc"], stderr=subprocess.STDOUT)
        watch = _Watch(loop, n_wfs)  # the daemon's segments exist from here on
        # The trainer joins once the loop has settled (its first second is a transient).
        while watch.last_status["frames"] < 1000 * SETTLE_S:
            time.sleep(0.1)
            watch.poll()
        # One BLAS thread, low priority: training is background work.
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        local = []
        if neighbourhood is not None:
            np.save(out_dir / "demo_positions.npy", pupil.grid_index[:, ::-1].astype(float))
            local = ["--neighbourhood", str(neighbourhood),
                     "--positions", str(out_dir / "demo_positions.npy")]
        procs["trainer"] = subprocess.Popen(
            _python("train", "--live", "--loop", loop, *local, *trainer_args),
            stdout=logs["trainer"],
            stderr=subprocess.STDOUT, env=env, preexec_fn=_niced(10))
        while True:
            time.sleep(0.25)
            for name, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"the {name} exited early (code {p.returncode}); "
                                       f"see {out_dir / f'demo_{name}.log'}")
            watch.poll()
            t, rms = watch.series()
            if t0_ns is None and len(t):
                t0_ns = int(t[0])
            if t0_ns is None:
                continue
            elapsed = (time.monotonic_ns() - t0_ns) * 1e-9
            s = watch.last_status
            if not quiet:
                recent = rms[-200:]
                print(f"\r t={elapsed:5.1f} s  residual {np.sqrt(np.mean(recent ** 2)):7.1f} nm  "
                      f"filter gen {int(s['generation']):3d}  latency p50 "
                      f"{s['p50_us']:5.1f} us p99 {s['p99_us']:6.1f} us  "
                      f"frames {int(s['frames']):6d}", end="", flush=True)
            if elapsed >= duration_s:
                break
    except KeyboardInterrupt:
        if not quiet:
            print("\ninterrupted: stopping plant, daemon and trainer")
    finally:
        codes = _stop(procs)
        for f in logs.values():
            f.close()
        remove_loop(loop)
        (out_dir / "demo_phase.npy").unlink(missing_ok=True)  # the plant has it in memory
        (out_dir / "demo_positions.npy").unlink(missing_ok=True)
    if not quiet:
        print()
    if watch is None or t0_ns is None:
        raise RuntimeError("stopped before the first WFS frame")
    t, rms = watch.series()
    steps = np.concatenate(watch.steps) if watch.steps else np.zeros(0, np.int64)
    t_s = (t - t0_ns) * 1e-9
    first_s = None if watch.first_filter_ns is None else (watch.first_filter_ns - t0_ns) * 1e-9
    end_s = float(t_s[-1])
    integrator = _level(t_s, rms, SETTLE_S, first_s if first_s is not None else end_s)
    predictive = (_level(t_s, rms, max(first_s, end_s - FINAL_S), end_s + 1)
                  if first_s is not None else float("nan"))
    final = (t_s >= max(first_s, end_s - FINAL_S)) if first_s is not None else t_s < 0
    s = watch.last_status
    summary = {
        "first_filter_s": first_s,
        "integrator_residual_nm": integrator,
        "predictive_residual_nm": predictive,
        "gain": integrator / predictive if first_s is not None else None,
        "frames": int(s["frames"]),
        "missed_frames": int(s["missed_frames"]),
        "caught_up_frames": int(s["caught_up"]),
        "unacked_frames": int(s["unacked"]),
        # Every truth frame of the predictive window: how many are spikes (above twice
        # its level), and the worst one.
        "truth_frames": int(np.sum(final)),
        "spike_frames": int(np.sum(rms[final] > 2 * predictive)) if np.any(final) else None,
        "worst_frame_nm": float(rms[final].max()) if np.any(final) else None,
        "filter_generation": int(s["generation"]),
        "latency_p50_us": float(s["p50_us"]),
        "latency_p99_us": float(s["p99_us"]),
        "n_wfs": n_wfs,
        "elements": n_wfs,
        # Median seconds between the filter generations the daemon applied, and how many.
        "filter_interval_s": filter_interval_s(watch.generations),
        "filters_applied": len(watch.generations),
        "neighbourhood": neighbourhood,
        "duration_s": end_s,
        "exit_codes": codes,
    }
    if reference is not None and first_s is not None:
        first_step = int(steps[np.searchsorted(t, watch.first_filter_ns)]) if np.any(
            t >= watch.first_filter_ns) else len(reference)
        summary["against_integrator"] = compare(steps, rms, reference, 1000.0, first_step)
        summary["changes"] = {
            "wind_change": None if wind_change is None else vars(wind_change),
            "boiling": None if boiling is None else vars(boiling),
            "onsets": [{"start_s": o.start_s, "ramp_s": o.ramp_s, **vars(o.layer)}
                       for o in onsets]}
    (out_dir / "demo.json").write_text(json.dumps(summary, indent=2))
    shown = None
    if reference is not None and len(steps) > 1:
        order = np.argsort(steps)
        seen = np.arange(int(steps.max()) + 1)
        shown = (np.interp(seen, steps[order], t_s[order]), reference[seen])
    _plot(out_dir / "demo.png", t_s, rms, first_s, (integrator, predictive), shown)
    return summary


def add_arguments(parser) -> None:
    parser.add_argument("--loop", default="demo", help="loop name (segments aopredict.<loop>.*)")
    parser.add_argument("--duration-s", type=float, default=90.0, help="run time (90 s)")
    parser.add_argument("--n-across", type=int, default=None,
                        help="WFS elements across the pupil (12: 100 elements; 24 with --full)")
    parser.add_argument("--full", action="store_true",
                        help="the paper's full §5 size: 24 across (404 elements), the live "
                             "trainer on local filters (R = 2 pitches)")
    parser.add_argument("--out", default=".", help="where demo.png and demo.json go")
    parser.add_argument("--quiet", action="store_true", help="no live status line")
    from .plant import add_turbulence_arguments
    # Changing turbulence: the summary then compares the live loop with the integrator.
    add_turbulence_arguments(parser)

def main(args) -> int:
    n_across = args.n_across if args.n_across is not None else (24 if args.full else 12)
    summary = run(args.loop, args.duration_s, n_across, args.out, args.quiet,
                  args.wind_change, args.boiling, args.layer_onset,
                  neighbourhood=FULL_RADIUS if args.full else None)
    print(json.dumps({k: summary[k] for k in ("elements", "first_filter_s",
                                              "integrator_residual_nm",
                                              "predictive_residual_nm", "gain", "frames",
                                              "missed_frames", "spike_frames",
                                              "worst_frame_nm", "filter_interval_s")},
                     indent=2))
    if "against_integrator" in summary:
        cmp = summary["against_integrator"]
        print(json.dumps({k: cmp[k] for k in ("min_gain", "gain", "worse_than_integrator_s")}))
    print(f"wrote {Path(args.out) / 'demo.png'} and {Path(args.out) / 'demo.json'}")
    return 0
