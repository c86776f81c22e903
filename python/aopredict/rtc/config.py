"""Loop configuration (TOML) and the launch of the ``aopredict-rtc`` daemon.

A loop file looks like this (every key of ``[loop]`` but ``name``, ``n_wfs`` and
``command_clip`` is optional; matrix paths are relative to the file)::

    [loop]
    name = "demo"            # segments /dev/shm/aopredict.demo.*
    n_wfs = 100              # WFS values per frame
    n_act = 100              # DM actuators (default n_wfs)
    order = 12               # filter history, frames
    lag = 2.0                # prediction lag, frames
    pol_delay = 2.0          # command-to-WFS delay of the POL reconstruction, frames
    command_clip = 5000.0    # |command| limit per actuator, command units (nm here)
    wait = "futex"           # or "spin" (owns a core, lowest latency)
    cpu = 1                  # pin the real-time thread (-1: no pinning)
    priority = 0             # SCHED_FIFO priority (0: normal scheduling)

    [matrices]
    interaction = "im.fits"  # (n_wfs, n_act); default identity
    control = "cm.fits"      # (n_act, n_wfs); default identity
    filter = "filter.fits"   # aopredict Filter file; default identity (integrator)

The daemon reads neither TOML nor FITS: :func:`daemon_command` checks the
configuration, converts the matrices to float32 ``.npy`` files and returns the
command line.
"""
from __future__ import annotations

import dataclasses
import math
import os
import shutil
import sys
import tomllib
from pathlib import Path

import numpy as np

from ..filter import Filter

_LOOP_KEYS = {"name", "n_wfs", "n_act", "order", "lag", "pol_delay", "command_clip", "wait",
              "cpu", "priority", "telemetry_slots"}
_MATRIX_KEYS = {"interaction", "control", "filter"}


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """One loop's real-time settings (see the module docstring for the keys)."""

    name: str
    n_wfs: int
    command_clip: float
    n_act: int | None = None
    order: int = 12
    lag: float = 2.0
    pol_delay: float | None = None
    wait: str = "futex"
    cpu: int = -1
    priority: int = 0
    telemetry_slots: int = 8192
    interaction: Path | None = None
    control: Path | None = None
    filter: Path | None = None

    def __post_init__(self):
        if not self.name or not all(c.isalnum() or c in "_-" for c in self.name) or len(self.name) > 64:
            raise ValueError(f"loop.name must be 1-64 of [A-Za-z0-9_-], got {self.name!r}")
        for key in ("n_wfs", "order", "telemetry_slots"):
            if not isinstance(getattr(self, key), int) or getattr(self, key) < 1:
                raise ValueError(f"loop.{key} must be a positive integer, got {getattr(self, key)!r}")
        if self.n_act is not None and (not isinstance(self.n_act, int) or self.n_act < 1):
            raise ValueError(f"loop.n_act must be a positive integer, got {self.n_act!r}")
        if not (isinstance(self.command_clip, (int, float)) and math.isfinite(self.command_clip)
                and self.command_clip > 0):
            raise ValueError(f"loop.command_clip must be finite and > 0, got {self.command_clip!r}")
        if not (math.isfinite(self.lag) and self.lag > 0):
            raise ValueError(f"loop.lag must be > 0, got {self.lag!r}")
        if self.pol_delay is not None and not (math.isfinite(self.pol_delay) and self.pol_delay >= 1):
            raise ValueError(f"loop.pol_delay must be >= 1 frame, got {self.pol_delay!r}")
        if self.wait not in ("futex", "spin"):
            raise ValueError(f'loop.wait must be "futex" or "spin", got {self.wait!r}')

    @property
    def actuators(self) -> int:
        return self.n_act or self.n_wfs


def load_config(path) -> LoopConfig:
    """Read a loop TOML file; ValueError naming the key for anything wrong or unknown."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    unknown = set(doc) - {"loop", "matrices"}
    if unknown:
        raise ValueError(f"{path}: unknown table(s) {sorted(unknown)}")
    loop, matrices = dict(doc.get("loop", {})), dict(doc.get("matrices", {}))
    for table, keys, allowed in (("loop", loop, _LOOP_KEYS), ("matrices", matrices, _MATRIX_KEYS)):
        extra = set(keys) - allowed
        if extra:
            raise ValueError(f"{path}: unknown key(s) in [{table}]: {sorted(extra)}")
    for key in ("name", "n_wfs", "command_clip"):
        if key not in loop:
            raise ValueError(f"{path}: [loop] needs {key!r}")
    files = {k: (path.parent / v).resolve() for k, v in matrices.items()}
    for key, file in files.items():
        if not file.is_file():
            raise ValueError(f"{path}: [matrices] {key} = {str(file)!r} does not exist")
    return LoopConfig(**loop, **files)


def _fits_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    from astropy.io import fits

    try:
        data = fits.getdata(path)
    except Exception as err:  # astropy raises several types for a bad file
        raise ValueError(f"{what} {path}: cannot read FITS: {err}") from None
    data = np.asarray(data, dtype=np.float32)
    if data.shape != shape:
        raise ValueError(f"{what} {path}: shape {data.shape}, expected {shape}")
    if not np.all(np.isfinite(data)):
        raise ValueError(f"{what} {path}: contains NaN or Inf")
    return np.ascontiguousarray(data)


def _filter_matrix(config: LoopConfig) -> np.ndarray:
    filt = Filter.load(config.filter)
    if (filt.m_out, filt.m_in, filt.order) != (config.n_wfs, config.n_wfs, config.order):
        raise ValueError(
            f"filter {config.filter}: m_out={filt.m_out}, m_in={filt.m_in}, order={filt.order}; the loop "
            f"needs m_out = m_in = n_wfs = {config.n_wfs} and order = {config.order}")
    if abs(filt.lag - config.lag) > 1e-9:
        raise ValueError(f"filter {config.filter}: lag {filt.lag} differs from loop.lag {config.lag}")
    return np.ascontiguousarray(filt.matrix, dtype=np.float32)


def installed_program(name: str) -> str:
    """Path of a program installed with the package: next to ``sys.executable``, else on PATH."""
    here = Path(sys.executable).parent / name
    if here.is_file() and os.access(here, os.X_OK):
        return str(here)
    found = shutil.which(name)
    if found is None:
        raise FileNotFoundError(f"{name} is not installed next to {sys.executable} nor on PATH "
                                "(pip install the package)")
    return found


def rtc_binary() -> str:
    """Path of the installed ``aopredict-rtc``."""
    return installed_program("aopredict-rtc")


def daemon_command(config: LoopConfig, workdir, duration_s: float | None = None) -> list[str]:
    """Command line of ``aopredict-rtc`` for ``config``; matrices are written to ``workdir``."""
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    n, a = config.n_wfs, config.actuators
    argv = [rtc_binary(), "--loop", config.name, "--n-wfs", str(n), "--n-act", str(a),
            "--order", str(config.order), "--lag", repr(float(config.lag)),
            "--pol-delay", repr(float(config.pol_delay or config.lag)),
            "--clip", repr(float(config.command_clip)), "--wait", config.wait,
            "--cpu", str(config.cpu), "--priority", str(config.priority),
            "--telemetry-slots", str(config.telemetry_slots)]
    matrices = {
        "im": config.interaction and _fits_matrix(config.interaction, (n, a), "interaction matrix"),
        "cm": config.control and _fits_matrix(config.control, (a, n), "control matrix"),
        "filter": config.filter and _filter_matrix(config),
    }
    for flag, matrix in matrices.items():
        if matrix is not None:
            file = workdir / f"{config.name}.{flag}.npy"
            np.save(file, matrix)
            argv += [f"--{flag}", str(file)]
    if duration_s:
        argv += ["--duration-s", repr(float(duration_s))]
    return argv


def add_arguments(parser) -> None:
    parser.add_argument("--config", required=True, help="loop TOML file")
    parser.add_argument("--workdir", default=None,
                        help="where the converted matrices go (default: a per-user runtime dir)")
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    parser.add_argument("--dry-run", action="store_true", help="print the daemon command, do not start it")


def main(args) -> int:
    """``aopredict rtc --config loop.toml``: check the file, then become the daemon."""
    try:
        config = load_config(args.config)
        workdir = args.workdir or os.path.join(os.environ.get("XDG_RUNTIME_DIR", "/tmp"),
                                               f"aopredict-{os.getuid()}")
        argv = daemon_command(config, workdir, args.duration_s)
    except (ValueError, OSError) as err:
        print(f"aopredict rtc: {err}", file=sys.stderr)
        return 2
    if args.dry_run:
        print(" ".join(argv))
        return 0
    os.execv(argv[0], argv)  # signals go straight to the daemon
