"""``aopredict plant``: a simulated AO bench that drives the daemon through the shm streams.

The plant plays the part of the hardware (docs/rtc.md): at ``rate_hz`` it writes a WFS frame
``s(t)`` on the ``wfs`` stream, reads the daemon's commands from ``dm``, applies each command
``lag`` frames after the WFS frame it answers, and publishes the true residual ``r(t)`` (which
only a simulation knows) on ``truth``.

Conventions (DESIGN.md, zonal §5 case: interaction and control matrices are the identity, all
values in nm of optical path):

- ``r(t) = φ(t) − u_applied(t)``, ``s(t) = r(t) + n(t)`` with white noise ``n`` of
  ``noise_nm`` RMS; each command is limited to ``±stroke_nm`` when the DM has a stroke;
- ``u_applied(t) = (1−f)·e(t−i) + f·e(t−i−1)``, ``i = floor(lag)``, ``f = lag − i``,
  where ``e(k)`` is the command the daemon computed at step k (its answer to the WFS frame of step
  k), or, when that answer has not arrived by the time it is due, the previous ``e(k−1)``
  (the DM holds its last command; counted in ``late_commands``). ``e(k) = 0`` for ``k < 0``.
- a fraction ``drop_fraction`` of the steps, drawn at random, are frame drops: the WFS camera
  lost the frame, so ``s(t)`` is not written on ``wfs`` (``r(t)`` still is on ``truth``), the
  daemon never answers step t, and the DM holds ``e(t−1)`` in its place (counted in
  ``dropped``, not in ``late_commands``). The ``wfs`` tag stays the step index t, so that a
  gap in the tags shows each drop (the daemon's ``frame_clock = "tag"``).
- each ``wfs`` frame carries the DM acknowledgement in its ``aux`` (:func:`ack_word`): which
  commands the DM held for ``e(t−i)`` and ``e(t−i−1)``, named by their ``dm`` tags (the WFS
  frame numbers they answer; 0 before the first command). A daemon with ``dm_ack = true``
  reconstructs POL from them, so a command that came late and was never applied does not
  corrupt its POL (docs/rtc.md, "DM acknowledgement").

Three layers, so that the logic is testable without a clock or shared memory:

- :class:`Plant` — the physics: atmosphere, noise, DM delay, ``step(t)`` and statistics;
- :class:`PlantStreams` — the shm glue: ``wfs``/``truth`` writers, the ``dm`` reader that
  polls, survives a missing or restarted daemon, and maps WFS frame numbers to steps;
- :class:`Pacer` — absolute deadlines ``t0 + t / rate_hz``, sleeping (no busy spin); a stall
  of the plant slips the schedule rather than bursting frames.

:func:`run` ties them together; :func:`add_arguments` / :func:`main` are the command line.
"""
from __future__ import annotations

import argparse
import collections
import os
import sys
import threading
import time

import numpy as np

from ..sim.atmosphere import Layer, rms_nm
from ..sim.evolving import Boiling, LayerOnset, WindChange
from ..sim.paper_phase import paper_phase_nm
from ..sim.pupil import Pupil
from .config import add_group_argument, apply_group
from .signals import stop_on_signals

#: Slots of the plant's streams (docs/rtc.md).
WFS_SLOTS = 64
#: Frames without a new dm command after which the dm segment is checked at once (replaced?).
SILENT_POLLS = 3
#: A second of frames at 1 kHz: a reader polling every 0.25 s (the demo) sees every step.
TRUTH_SLOTS = 1024
#: Frames of WFS noise drawn at a time.
NOISE_BLOCK_FRAMES = 256
#: WFS frames whose step the plant remembers (answers to older ones are ignored): far more
#: than the 64 slots of ``dm``, so that any answer the daemon can still hold maps to its step.
STEP_MAP_FRAMES = 4096


def ack_word(newer_tag: int, older_tag: int) -> int:
    """The DM acknowledgement of one WFS frame (its ``aux``), as the daemon reads it
    (``ack_word`` in cpp/include/aopredict/rtc.hpp): the low 32 bits of the ``dm`` tag of the
    command held for ``u(t−i)``, and in the high 32 bits that of ``u(t−i−1)``; 0 names the
    DM's zero (no command yet)."""
    return (int(newer_tag) & 0xFFFFFFFF) | ((int(older_tag) & 0xFFFFFFFF) << 32)


class Plant:
    """The simulated bench: frozen-flow atmosphere, WFS noise and a DM with a loop delay.

    Parameters
    ----------
    loop : str
        Loop name (the shm segments are ``aopredict.<loop>.<stream>``); only used by the glue.
    n_across : int
        Pupil elements across the 8 m diameter; 12 gives 100 elements (the paper's 24: 404).
    rate_hz : float
        Frame rate in Hz.
    lag : float
        Loop delay in frames (≥ 1): the command answering the WFS frame of step k is applied
        at step ``k + lag`` (fractional lags interpolate, as in DESIGN.md).
    noise_nm : float
        RMS of the white WFS noise per element and frame, in nm (§5.1: 1.51 nm).
    input_rms_nm : float
        Piston-removed RMS of the open-loop phase over the whole sequence, in nm (§5: 2 µm);
        the same scaling rule as :mod:`aopredict.paper.wavefront`. ``None`` keeps the
        atmosphere's own amplitude (set by ``r0_m``).
    r0_m : float
        Fried parameter at 0.5 µm of the paper's profile (table 1) before the scaling.
    seed : int
        Seeds the atmosphere (``seed``), the noise (``[seed, 1]``) and the frame drops
        (``[seed, 2]``): each has its own generator, so the atmosphere and the noise of a
        step do not depend on ``drop_fraction``.
    duration_s : float
        Length of the precomputed, continuous frozen-flow sequence in s; the plant runs
        ``round(duration_s · rate_hz)`` steps.
    phases_nm : ndarray (n_frames, n_wfs), optional
        An open-loop phase to play instead of the atmosphere (tests); used as given.
    drop_fraction : float
        Probability, in [0, 1), that a step's WFS frame is lost (independently per step).
    stroke_nm : float, optional
        The DM's stroke: each actuator applies at most ±``stroke_nm`` of its command (it
        saturates); None: no limit.
    wind_change, boiling, onsets : optional
        Changing turbulence (:mod:`aopredict.sim.evolving`): with any of them the atmosphere
        is an :class:`~aopredict.sim.evolving.EvolvingAtmosphere` instead of exact frozen flow.

    Attributes
    ----------
    phases_nm : ndarray (n_frames, n_wfs) float32
        φ(t), nm.
    frames : int
        Steps done.
    late_commands : int
        Steps at which the command due had not arrived (the previous one was held), not
        counting the answers to dropped frames (which never come).
    dropped : int
        Steps whose WFS frame was dropped.
    discarded_commands : int
        Commands that arrived after they were due, or answer no step of this run.
    overruns : int
        Frames started more than half a period after their deadline, each of which slipped
        the schedule (set by :func:`run`; :class:`Pacer`).
    applied_nm : ndarray (n_wfs,) float32
        ``u_applied`` of the last step, nm.
    held_steps : tuple of int
        The steps whose answers the DM held for ``e(t−i)`` and ``e(t−i−1)`` at the last step
        (−1: none, the DM's zero): the DM acknowledgement, in steps.
    atmosphere_s : float
        Seconds spent generating the atmosphere.
    """

    def __init__(self, loop: str = "plant", n_across: int = 12, rate_hz: float = 1000.0,
                 lag: float = 2.0, noise_nm: float = 1.51, input_rms_nm: float | None = 2000.0,
                 r0_m: float = 0.2, seed: int = 1, duration_s: float = 60.0,
                 phases_nm: np.ndarray | None = None, drop_fraction: float = 0.0,
                 stroke_nm: float | None = None, wind_change: WindChange | None = None,
                 boiling: Boiling | None = None, onsets=()):
        if not (np.isfinite(lag) and lag >= 1):
            raise ValueError(f"lag must be ≥ 1 frame, got {lag}")
        if isinstance(drop_fraction, bool) or not (
                isinstance(drop_fraction, (int, float, np.floating, np.integer))
                and 0 <= drop_fraction < 1):
            raise ValueError(f"drop_fraction must be a number in [0, 1), got {drop_fraction!r}")
        self.drop_fraction = float(drop_fraction)
        if stroke_nm is not None and not (np.isfinite(stroke_nm) and stroke_nm > 0):
            raise ValueError(f"stroke_nm must be finite and > 0 (or None), got {stroke_nm!r}")
        self.stroke_nm = None if stroke_nm is None else float(stroke_nm)
        if not (rate_hz > 0 and noise_nm >= 0):
            raise ValueError(f"need rate_hz > 0 and noise_nm >= 0, got {rate_hz}, {noise_nm}")
        self.loop, self.rate_hz, self.lag = loop, float(rate_hz), float(lag)
        self.noise_nm, self.seed = float(noise_nm), int(seed)
        self.input_rms_nm, self.r0_m = input_rms_nm, float(r0_m)
        t0 = time.perf_counter()
        if phases_nm is None:
            self.pupil = Pupil(n_across=n_across)
            self.phases_nm = paper_phase_nm(self.pupil, duration_s, rate_hz, r0_m, seed,
                                            input_rms_nm, wind_change, boiling, onsets)
        else:
            self.pupil = None
            self.phases_nm = np.ascontiguousarray(phases_nm, dtype=np.float32)
            if self.phases_nm.ndim != 2 or len(self.phases_nm) < 1:
                raise ValueError(f"phases_nm must be (n_frames, n_wfs), got {phases_nm.shape}")
        self.atmosphere_s = time.perf_counter() - t0
        self.n_frames, self.n_wfs = self.phases_nm.shape
        self._i = int(np.floor(self.lag))
        self._f = np.float32(self.lag - self._i)
        self._rng = np.random.default_rng([self.seed, 1])
        self._drop_rng = np.random.default_rng([self.seed, 2])
        self._dropped_steps: set[int] = set()  # dropped steps whose e(k) is not fixed yet
        # e(k) ring: e(t−i) and e(t−i−1) are needed at step t.
        self._depth = self._i + 2
        self._effective = np.zeros((self._depth, self.n_wfs), dtype=np.float32)
        self._effective_step = np.full(self._depth, -1, dtype=np.int64)  # whose answer e(k) is
        self.held_steps = (-1, -1)
        self._arrived: dict[int, np.ndarray] = {}
        self._resolved = -1  # highest k whose e(k) is fixed
        self._recent = np.zeros((max(1, int(round(self.rate_hz))), self.n_wfs),
                                dtype=np.float32)  # the last second of r(t)
        self._noise_block = np.zeros((0, self.n_wfs), dtype=np.float32)
        self._noise_next = 0
        self.applied_nm = np.zeros(self.n_wfs, dtype=np.float32)
        self.frames = self.late_commands = self.discarded_commands = self.overruns = 0
        self.dropped = 0

    # -- commands ------------------------------------------------------------------------
    def deliver(self, step: int, command_nm: np.ndarray) -> bool:
        """Hand the plant the command computed at ``step`` (the answer to its WFS frame).

        Returns False (and counts it in ``discarded_commands``) if it is too late — its step's
        slot in the DM delay line has already been decided — or answers a future step.
        A second answer to the same step replaces the first while it is still pending.
        """
        if step <= self._resolved or step >= self.frames:
            self.discarded_commands += 1
            return False
        command = np.asarray(command_nm, dtype=np.float32).reshape(self.n_wfs)
        self._arrived[step] = command.copy()
        return True

    def _resolve(self, k: int) -> None:
        """Fix e(k): the command answering step k if it arrived, else hold e(k−1)."""
        previous = self._effective[(k - 1) % self._depth]
        answer = k
        command = self._arrived.pop(k, None)
        was_dropped = k in self._dropped_steps
        self._dropped_steps.discard(k)
        if command is None:
            command = previous
            answer = self._effective_step[(k - 1) % self._depth] if k > 0 else -1
            if not was_dropped:  # no frame, no answer: not the daemon's lateness
                self.late_commands += 1
        self._effective[k % self._depth] = command
        self._effective_step[k % self._depth] = answer
        self._resolved = k
        for stale in [s for s in self._arrived if s < k]:  # empty unless misuse
            del self._arrived[stale]

    def _effective_at(self, k: int) -> np.ndarray:
        return self._effective[k % self._depth] if k >= 0 else self._zeros()

    def _stroke(self, command: np.ndarray) -> np.ndarray:
        """What the DM applies of ``command``: limited to its stroke."""
        if self.stroke_nm is None:
            return command
        return np.clip(command, -self.stroke_nm, self.stroke_nm)

    def _held_step(self, k: int) -> int:
        return int(self._effective_step[k % self._depth]) if k >= 0 else -1

    def _zeros(self) -> np.ndarray:
        return np.zeros(self.n_wfs, dtype=np.float32)

    # -- physics -------------------------------------------------------------------------
    def step(self, t: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Advance to step ``t`` (0, 1, 2, … in order): apply the due command, measure.

        Returns
        -------
        residual_nm : ndarray (n_wfs,) float32
            The true residual ``r(t) = φ(t) − u_applied(t)``, nm.
        wfs_nm : ndarray (n_wfs,) float32 or None
            The measurement ``s(t) = r(t) + n(t)``, nm; None when this step's frame is
            dropped (its noise is drawn all the same, so later steps see the same noise).
        """
        if t != self.frames:
            raise ValueError(f"steps must come in order: expected {self.frames}, got {t}")
        if t >= self.n_frames:
            raise IndexError(f"step {t} is past the sequence ({self.n_frames} frames)")
        k = t - self._i
        if k >= 0:
            self._resolve(k)
        applied = self._stroke(self._effective_at(k))
        if self._f:
            applied = (1 - self._f) * applied + self._f * self._stroke(self._effective_at(k - 1))
        self.applied_nm = np.array(applied, dtype=np.float32)
        self.held_steps = (self._held_step(k), self._held_step(k - 1))
        residual = self.phases_nm[t] - self.applied_nm
        wfs = residual + self._next_noise()
        self._recent[t % len(self._recent)] = residual
        self.frames = t + 1
        if self._drop_rng.random() < self.drop_fraction:  # drawn every step, drops or not
            self.dropped += 1
            self._dropped_steps.add(t)
            return residual, None
        return residual, wfs

    def _next_noise(self) -> np.ndarray:
        """This step's WFS noise (nm, float32), drawn in blocks of frames to keep steps short
        (the sequence does not depend on the block size)."""
        if self._noise_next == len(self._noise_block):
            self._noise_block = self.noise((NOISE_BLOCK_FRAMES, self.n_wfs))
            self._noise_next = 0
        self._noise_next += 1
        return self._noise_block[self._noise_next - 1]

    def noise(self, shape) -> np.ndarray:
        """The next values (nm, float32, ``shape``) of this plant's white-noise sequence."""
        values = self._rng.standard_normal(shape, dtype=np.float32)
        values *= np.float32(self.noise_nm)
        return values

    # -- statistics ----------------------------------------------------------------------
    @property
    def residual_rms_nm(self) -> float:
        """Residual WFE over the last second (≤ ``rate_hz`` frames), nm: RMS over frames and
        elements, piston removed (each frame's mean). NaN before the first step."""
        n = min(self.frames, len(self._recent))
        if n == 0:
            return float("nan")
        return rms_nm(self._recent[:n], remove_piston=True)

    def stats(self) -> dict:
        """Counters and the last-second residual, as a dict of plain numbers."""
        return {"frames": self.frames, "late_commands": self.late_commands,
                "discarded_commands": self.discarded_commands, "overruns": self.overruns,
                "dropped": self.dropped, "residual_rms_nm": self.residual_rms_nm}


class Pacer:
    """Absolute deadlines ``t0 + t / rate_hz`` on a monotonic clock, met by sleeping; a stall
    slips the schedule instead of bursting.

    Small overshoots of the sleep do not accumulate (each deadline is absolute). A frame
    that starts more than half a period late moves every later deadline by its lateness: a
    camera cannot deliver frames faster than its rate, so after a stall of the plant the
    next frame comes a full period later, not at once, and the daemon keeps a whole period
    for each answer (a burst would make its commands late through no fault of its own).
    The atmosphere is indexed by step, so a slip changes no value, only wall time.

    Parameters
    ----------
    rate_hz : float
        Frame rate in Hz.
    clock, sleep : callables
        ``time.perf_counter`` (CLOCK_MONOTONIC) and ``time.sleep``; injectable for tests.

    Attributes
    ----------
    slipped_s : float
        Total slip of the schedule, s.
    """

    def __init__(self, rate_hz: float, clock=time.perf_counter, sleep=time.sleep):
        self.period_s = 1.0 / float(rate_hz)
        self.clock, self.sleep = clock, sleep
        self.t0 = clock()
        self.slipped_s = 0.0

    def deadline_s(self, t: int) -> float:
        """Clock time at which step ``t`` is due, s."""
        return self.t0 + t * self.period_s

    def wait(self, t: int) -> float:
        """Sleep until step ``t`` is due; returns how late it starts, s (≥ 0)."""
        deadline = self.deadline_s(t)
        now = self.clock()
        if now < deadline:
            self.sleep(deadline - now)
            now = self.clock()
        late = max(0.0, now - deadline)
        if late > 0.5 * self.period_s:
            self.t0 += late
            self.slipped_s += late
        return late


def _core_module():
    from .. import _core
    return _core


class PlantStreams:
    """The plant's end of the shm streams (docs/rtc.md).

    Creates or re-attaches ``wfs`` and ``truth`` (float32, ``n_wfs``, 64 slots, tag = step),
    remembers which step each ``wfs`` frame number carries (the daemon's answers name the
    frame number; with dropped frames the two no longer differ by a constant), and follows
    ``dm``: opened when it appears, re-opened when its writer changes, its
    segment is replaced, or reading fails; absent or silent, the plant just sees no commands.

    Parameters
    ----------
    loop : str
        Loop name.
    n_wfs : int
        Values per WFS frame (= DM actuators, zonal).
    check_interval_s : float
        How often the ``dm`` segment is re-checked (opened if missing, writer pid, inode);
        also after :data:`SILENT_POLLS` polls in a row without a new command (a daemon that
        re-created its ``dm`` leaves the old mapping silent: found within a few frames).
    core : module, optional
        Provides ``ShmWriter``/``ShmReader`` (default ``aopredict._core``).
    log : callable, optional
        Receives one-line messages (dm opened/lost).

    Attributes
    ----------
    dm_opens : int
        Times the ``dm`` stream was (re-)opened.
    dm_pid : int
        Writer pid of the open ``dm`` stream (0 when none).
    """

    def __init__(self, loop: str, n_wfs: int, check_interval_s: float = 0.1, core=None,
                 log=None):
        self.core = core if core is not None else _core_module()
        self.loop, self.n_wfs = loop, int(n_wfs)
        self.check_interval_s = float(check_interval_s)
        self.log = log or (lambda message: None)
        self.wfs = self.core.ShmWriter(loop, "wfs", self.n_wfs, WFS_SLOTS, attach=True)
        self.truth = self.core.ShmWriter(loop, "truth", self.n_wfs, TRUTH_SLOTS, attach=True)
        self._steps: dict[int, int] = {}  # wfs frame number -> step, the last STEP_MAP_FRAMES
        self._frame_of: dict[int, int] = {}  # the reverse: step -> wfs frame number
        self._frames: collections.deque[int] = collections.deque()  # their keys, oldest first
        self._dm = None
        self._dm_inode = None
        self._dm_last = 0  # last dm frame number read
        self._next_check = 0.0
        self._silent = 0  # polls in a row without a new command
        self._dm_error = ""
        self.dm_opens = 0
        self.dm_pid = 0

    @property
    def dm_path(self) -> str:
        return f"/dev/shm/aopredict.{self.loop}.dm"

    def publish(self, t: int, wfs_nm: np.ndarray | None, residual_nm: np.ndarray,
                held_steps: tuple[int, int] = (-1, -1)) -> int | None:
        """Write step ``t``'s measurement (unless dropped: ``wfs_nm`` None) and true residual.

        ``held_steps`` (:attr:`Plant.held_steps`) become the frame's DM acknowledgement
        (:func:`ack_word` of the WFS frame numbers of those steps; a step of no known frame
        gives 0, which the daemon treats as unknown after its first frames).

        Returns
        -------
        int or None
            The wfs frame number of the measurement, None when it was dropped.
        """
        frame = None
        if wfs_nm is not None:
            newer, older = (self._frame_of.get(step, 0) for step in held_steps)
            self.wfs.write(wfs_nm, tag=t, aux=ack_word(newer, older))
            frame = int(self.wfs.frame_counter)
            self._steps[frame] = t
            self._frame_of[t] = frame
            self._frames.append(frame)
            if len(self._frames) > STEP_MAP_FRAMES:
                del self._frame_of[self._steps.pop(self._frames.popleft())]
        self.truth.write(residual_nm, tag=t)
        return frame

    def step_of(self, wfs_frame: int) -> int | None:
        """The step whose WFS frame number is ``wfs_frame``: None if it is not of this run
        or older than the last :data:`STEP_MAP_FRAMES` frames written."""
        return self._steps.get(wfs_frame)

    def poll(self, now_s: float) -> list[tuple[int, np.ndarray]]:
        """New ``dm`` commands as (step answered, command) pairs, oldest first.

        Commands that answer no WFS frame of this run (a previous run's, or tag 0) are
        dropped here. ``now_s`` (monotonic, s) paces the segment checks.
        """
        # Until the daemon's dm stream is open, look for it every frame: commands held
        # at zero while the daemon assumes they were applied corrupt its POL telemetry.
        if self._dm is None or now_s >= self._next_check or self._silent >= SILENT_POLLS:
            self._next_check = now_s + self.check_interval_s
            self._silent = 0
            self._check_dm()
        if self._dm is None:
            return []
        try:
            counter = int(self._dm.frame_counter)
            if counter < self._dm_last:  # counter went back: a new segment in place
                self._dm_last = max(0, counter - int(self._dm.slots))
            if counter == self._dm_last:
                self._silent += 1
                return []
            frames, meta = self._dm.read_range(self._dm_last + 1, counter)
        except Exception as error:  # noqa: BLE001 - any failure: drop it, re-open later
            self._drop_dm(f"dm read failed: {error}")
            return []
        self._dm_last = counter
        self._silent = 0
        out = []
        for values, tag in zip(frames, meta[:, 3]):
            step = self.step_of(int(tag))
            if step is not None:
                out.append((step, values))
        return out

    def _check_dm(self) -> None:
        """Open ``dm`` if closed; re-open if its writer pid or its segment changed."""
        inode = self._segment_id()
        if inode is None:
            if self._dm is not None:
                self._drop_dm("dm segment removed")
            return
        if self._dm is not None and inode == self._dm_inode:
            try:
                if int(self._dm.writer_pid) == self.dm_pid:
                    return
            except Exception:  # noqa: BLE001
                pass
            self.log(f"dm writer changed ({self.dm_pid} -> {self._dm.writer_pid}), re-opening")
        self._open_dm(inode)

    def _segment_id(self) -> int | None:
        """Inode of the ``dm`` segment (None if absent): a new one means a new segment."""
        try:
            return os.stat(self.dm_path).st_ino
        except OSError:
            return None

    def _open_dm(self, inode: int) -> None:
        try:
            reader = self.core.ShmReader(self.loop, "dm", self.n_wfs)
        except ValueError as error:
            if str(error) != self._dm_error:
                self._dm_error = str(error)
                self.log(f"dm not usable: {error}")
            self._dm = None
            return
        replaced = self._dm is None or inode != self._dm_inode
        self._dm, self._dm_inode, self.dm_pid = reader, inode, int(reader.writer_pid)
        self._dm_error = ""
        self.dm_opens += 1
        counter = int(reader.frame_counter)
        if replaced or counter < self._dm_last:
            # Read what the ring still holds: answers to our frames are kept by step_of.
            self._dm_last = max(0, counter - int(reader.slots))
        self.log(f"dm opened (writer pid {self.dm_pid}, frame {counter})")

    def _drop_dm(self, why: str) -> None:
        if why != self._dm_error:  # say it once, not every check
            self._dm_error = why
            self.log(why)
        self._dm, self._dm_inode, self.dm_pid = None, None, 0

    def unlink(self) -> None:
        """Remove this plant's own segments (``wfs``, ``truth``)."""
        for stream in ("wfs", "truth"):
            self.core.shm_unlink(self.loop, stream)


def run(plant: Plant, streams: PlantStreams | None = None, stop: threading.Event | None = None,
        quiet: bool = False, unlink: bool = False, out=None) -> dict:
    """Drive ``plant`` in real time through the shm streams until its sequence ends or
    ``stop`` is set; returns :meth:`Plant.stats` plus ``dm_opens``, ``elapsed_s`` and
    ``slipped_s`` (how far stalls of the plant moved its schedule, :class:`Pacer`).

    Each frame: wait for the deadline, take the new ``dm`` commands, step, write ``wfs``
    (unless the frame is dropped) and ``truth``. A status line per second unless ``quiet``.
    Segments are left in place (the orchestrator removes them) unless ``unlink``.
    """
    stop = stop or threading.Event()
    def log(message: str) -> None:
        if not quiet:
            print(message, file=out or sys.stdout, flush=True)

    streams = streams or PlantStreams(plant.loop, plant.n_wfs, log=log)
    period = 1.0 / plant.rate_hz
    per_second = max(1, int(round(plant.rate_hz)))
    pacer = Pacer(plant.rate_hz)
    started = pacer.t0
    work_s = 0.0
    try:
        for t in range(plant.frames, plant.n_frames):
            if stop.is_set():
                break
            late_s = pacer.wait(t)
            if late_s > 0.5 * period:  # the schedule slipped (Pacer)
                plant.overruns += 1
            start = time.perf_counter()
            for step, command in streams.poll(start):
                plant.deliver(step, command)
            residual, wfs = plant.step(t)
            streams.publish(t, wfs, residual, plant.held_steps)
            work_s += time.perf_counter() - start
            if not quiet and (t + 1) % per_second == 0:
                log(status_line(plant, streams, work_s / per_second, pacer.slipped_s))
                work_s = 0.0
    finally:
        if unlink:
            streams.unlink()
    result = plant.stats()
    result.update(dm_opens=streams.dm_opens, elapsed_s=time.perf_counter() - started,
                  slipped_s=pacer.slipped_s)
    return result


def status_line(plant: Plant, streams: PlantStreams, work_s: float,
                slipped_s: float = 0.0) -> str:
    """One line: time, counters, schedule slip, residual of the last second, dm state, work
    per frame."""
    s = plant.stats()
    dm = f"dm pid {streams.dm_pid}" if streams.dm_pid else "dm absent"
    return (f"t={plant.frames / plant.rate_hz:7.1f} s  frames {s['frames']}  "
            f"late {s['late_commands']}  dropped {s['dropped']}  overruns {s['overruns']} "
            f"(slipped {slipped_s * 1e3:.0f} ms)  "
            f"residual {s['residual_rms_nm']:8.2f} nm  {dm}  work {work_s * 1e6:5.0f} µs/frame")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``aopredict plant``."""
    parser.add_argument("--loop", required=True, help="loop name (shm aopredict.<loop>.*)")
    parser.add_argument("--duration-s", type=float, default=60.0,
                        help="run length in s; the atmosphere is precomputed for all of it")
    parser.add_argument("--rate-hz", type=float, default=1000.0, help="frame rate")
    parser.add_argument("--lag", type=float, default=2.0, help="DM delay in frames (≥ 1)")
    parser.add_argument("--noise-nm", type=float, default=1.51, help="WFS noise RMS, nm")
    parser.add_argument("--n-across", type=int, default=12,
                        help="pupil elements across (12: 100 elements, 24: 404)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--input-rms-nm", type=float, default=2000.0,
                        help="open-loop WFE (piston removed), nm")
    parser.add_argument("--r0-m", type=float, default=0.2, help="Fried parameter at 0.5 µm")
    parser.add_argument("--drop-fraction", type=float, default=0.0,
                        help="fraction of WFS frames the camera loses, in [0, 1) (default 0)")
    parser.add_argument("--stroke-nm", type=float, default=None,
                        help="the DM's stroke: it applies at most ± this per actuator (default: "
                             "no limit)")
    add_turbulence_arguments(parser)
    parser.add_argument("--phases-npy", default=None, metavar="PATH",
                        help="play this open-loop phase instead of the atmosphere: a .npy "
                             "array (n_frames, n_wfs) in nm, used as given (the run is its "
                             "length; --duration-s and the atmosphere options are ignored)")
    parser.add_argument("--quiet", action="store_true", help="no status lines")
    parser.add_argument("--unlink", action="store_true",
                        help="remove the plant's wfs and truth segments at exit")
    add_group_argument(parser)


def _numbers(text: str, n_min: int, n_max: int, what: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if not n_min <= len(values) <= n_max:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return values


def _checked(make, text: str):
    try:
        return make()
    except (ValueError, TypeError) as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def _wind_change(text: str) -> WindChange:
    start, duration, rotation_deg, factor = _numbers(
        text, 4, 4, "START_S,DURATION_S,ROTATION_DEG,SPEED_FACTOR")
    return _checked(lambda: WindChange(start, duration, np.radians(rotation_deg), factor), text)


def _boiling(text: str) -> Boiling:
    fraction, tau = _numbers(text, 2, 2, "FRACTION,TAU_S")
    return _checked(lambda: Boiling(fraction, tau), text)


def _onset(text: str) -> LayerOnset:
    v = _numbers(text, 4, 5, "START_S,CN2_FRACTION,SPEED_MPS,DIRECTION_DEG[,RAMP_S]")
    return _checked(lambda: LayerOnset(Layer(v[1], v[2], float(np.radians(v[3])), 30.0), v[0],
                                       v[4] if len(v) == 5 else 0.0), text)


def add_turbulence_arguments(parser: argparse.ArgumentParser) -> None:
    """The changing-turbulence options (:mod:`aopredict.sim.evolving`), shared with
    ``aopredict demo``."""
    parser.add_argument("--wind-change", type=_wind_change, default=None,
                        metavar="START_S,DURATION_S,ROTATION_DEG,SPEED_FACTOR",
                        help="every layer's wind turns by ROTATION_DEG and its speed is "
                             "multiplied by SPEED_FACTOR, linearly from START_S over DURATION_S")
    parser.add_argument("--boiling", type=_boiling, default=None, metavar="FRACTION,TAU_S",
                        help="a FRACTION of each layer's power renewed with time constant TAU_S")
    parser.add_argument("--layer-onset", type=_onset, action="append", default=[],
                        metavar="START_S,CN2_FRACTION,SPEED_MPS,DIRECTION_DEG[,RAMP_S]",
                        help="a layer (outer scale 30 m) appearing at START_S, ramped over "
                             "RAMP_S (default 0); CN2_FRACTION relative to the table 1 profile; "
                             "repeatable")


def main(args: argparse.Namespace) -> int:
    """``aopredict plant``: build the plant, run it until done or SIGINT/SIGTERM."""
    apply_group(args.group)
    phases = None
    if args.phases_npy is not None:
        phases = np.load(args.phases_npy, allow_pickle=False)
        if phases.ndim != 2 or not np.all(np.isfinite(phases)):
            print(f"aopredict plant: {args.phases_npy}: expected a finite (n_frames, n_wfs) "
                  f"array, got shape {phases.shape}", file=sys.stderr)
            return 2
    with stop_on_signals() as stop:
        plant = Plant(loop=args.loop, n_across=args.n_across, rate_hz=args.rate_hz,
                      lag=args.lag, noise_nm=args.noise_nm, input_rms_nm=args.input_rms_nm,
                      r0_m=args.r0_m, seed=args.seed, duration_s=args.duration_s,
                      drop_fraction=args.drop_fraction, stroke_nm=args.stroke_nm,
                      wind_change=args.wind_change, boiling=args.boiling,
                      onsets=args.layer_onset, phases_nm=phases)
        if not args.quiet:
            print(f"plant {args.loop}: {plant.n_wfs} elements, {plant.n_frames} frames at "
                  f"{plant.rate_hz:g} Hz, lag {plant.lag:g}, drop fraction "
                  f"{plant.drop_fraction:g}, atmosphere in "
                  f"{plant.atmosphere_s:.1f} s", flush=True)
        result = run(plant, stop=stop, quiet=args.quiet, unlink=args.unlink)
    # The final counters, even when quiet (late commands and overruns explain a bad run).
    print(" ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                   for k, v in result.items()), flush=True)
    return 0


if __name__ == "__main__":
    _parser = argparse.ArgumentParser(prog="aopredict plant", description=__doc__)
    add_arguments(_parser)
    sys.exit(main(_parser.parse_args()))
