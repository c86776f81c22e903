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
    dm_stroke = 0.0          # |command| the DM can apply (its stroke; 0: none, command_clip
                             # only): POL uses what it applies; frames at it are "saturated"
    wait = "futex"           # or "spin" (owns a core, lowest latency)
    cpu = 1                  # pin the real-time thread (-1: no pinning)
    priority = 0             # SCHED_FIFO priority (0: normal scheduling)
    # group = "aoteam"       # segments 0660 with this group (name or gid); unset: 0600
    stall_timeout_ms = 200   # WFS silent this long, ms: safe state (history reset on resume)
    stall_action = "hold"    # the safe state: "hold" the last DM command, or "zero" it
    trainer_max_age_s = 0.0  # no new filter for this long, s: back to the identity (0: off)
    noise_gain_max = 50.0    # refuse a filter whose noise gain (sum of F^2 per output) is above
    dc_gain_max = 4.0        # refuse a filter whose DC gain is above this
    adopt_filter = false     # true: use a filter published before the daemon started
    frame_clock = "stream"   # count frames by WFS "stream" number, or by the plant's "tag"
                             # (sees frames the camera dropped)
    dm_ack = false           # true: the WFS frame's aux names the commands the DM held
                             # (docs/rtc.md, "DM acknowledgement"); POL uses them
    catch_up_frames = 1      # woken late: handle up to this many frames before the newest
                             # in order instead of skipping them (0: always the newest)
    watchdog_factor = 0.0    # > 0: WFS residual RMS over ~watchdog_frames above this times
    watchdog_frames = 50     # its level over 20x as many: back to the identity filter
    probe_rms = 0.0          # > 0: a white +-probe_rms pseudo-random probe on every command,
    probe_seed = 1           # recorded in telemetry, for aopredict.identify (delay and gain)
    n_extra = 0              # another sensor's values per reading (streams.extra; docs/rtc.md)
    extra_ratio = 1          # its readings per WFS frame averaged (1: the newest; slower: held)
    extra_stale_frames = 3   # frames without a reading after which it is stale: fallback filter

    [streams]                # optional: ImageStreamIO streams (docs/design.md)
    wfs = "isio:NAME"        # read WFS frames from <MILK_SHM_DIR>/NAME.im.shm (default:
                             # "aopredict", the loop's own aopredict.<loop>.wfs)
    dm = "isio:NAME"         # write DM commands to NAME.im.shm (default "aopredict")
    wfs_mask = "mask.fits"   # booleans of the WFS frame's shape: the n_wfs valid values
    isio_owners = []         # users (names or uids) besides this one whose files are accepted
    isio_groups = []         # groups (names or gids) whose files are accepted
    isio_world_writable = true  # accept files any user may write (the library makes them 0666)
    extra = "acc"            # another sensor: aopredict.<loop>.acc, read at each WFS frame

    [matrices]
    interaction = "im.fits"  # (n_wfs, n_act), or a number x: x times the identity (default 1)
    control = "cm.fits"      # (n_act, n_wfs), or a number x: x times the identity (default 1);
                             # (n_act, k) for a filter of k < n_wfs targets (docs/rtc.md)
    filter = "filter.fits"   # aopredict Filter file; default identity (integrator); with
                             # streams.extra its m_extra is n_extra (sensor fusion)
    fallback_filter = "f.fits"  # with streams.extra: the filter while it is stale (default identity)

The daemon reads neither TOML nor FITS: :func:`daemon_command` checks the
configuration, converts the matrices to float32 ``.npy`` files and returns the
command line, which gives every ``[loop]`` setting explicitly (the daemon's own
defaults never apply).

The ``.npy`` files go to a fresh private directory (``tempfile.mkdtemp``, mode 0700)
made for each command line: inside ``workdir`` when one is given (which must then be
owned by this user and writable by nobody else), else in the system temporary
directory. Nobody else can replace them between their writing and the daemon's
reading; they are left in place for the daemon, which reads them once at start.
"""
from __future__ import annotations

import dataclasses
import grp
import math
import os
import shutil
import stat
import sys
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from ..filter import Filter

_LOOP_KEYS = {"name", "n_wfs", "n_act", "order", "lag", "pol_delay", "command_clip", "wait",
              "cpu", "priority", "telemetry_slots", "group", "stall_timeout_ms", "stall_action",
              "trainer_max_age_s", "noise_gain_max", "dc_gain_max", "adopt_filter", "frame_clock",
              "dm_ack", "catch_up_frames", "dm_stroke", "watchdog_factor", "watchdog_frames",
              "probe_rms", "probe_seed", "n_extra", "extra_ratio", "extra_stale_frames"}
_MATRIX_KEYS = {"interaction", "control", "filter", "fallback_filter"}
#: The daemon's largest filter, n_wfs · (n_wfs + n_extra) · order values (kFilterMaxElems,
#: filter_channel.hpp).
FILTER_MAX_ELEMS = 1 << 26
_STREAM_KEYS = {"wfs", "dm", "wfs_mask", "isio_owners", "isio_groups", "isio_world_writable",
                "extra"}
#: The loop's own streams, which the extra stream may not be.
_OWN_STREAMS = {"wfs", "dm", "telemetry", "status", "filter"}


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
    group: str | int | None = None
    stall_timeout_ms: int = 200
    stall_action: str = "hold"
    trainer_max_age_s: float = 0.0
    noise_gain_max: float = 50.0
    dc_gain_max: float = 4.0
    adopt_filter: bool = False
    frame_clock: str = "stream"
    dm_ack: bool = False
    catch_up_frames: int = 1
    dm_stroke: float = 0.0
    watchdog_factor: float = 0.0
    watchdog_frames: int = 50
    probe_rms: float = 0.0
    probe_seed: int = 1
    interaction: Path | float | None = None
    control: Path | float | None = None
    filter: Path | None = None
    wfs_isio: str | None = None
    dm_isio: str | None = None
    wfs_mask: Path | None = None
    isio_owners: tuple = ()
    isio_groups: tuple = ()
    isio_world_writable: bool = True
    extra_stream: str | None = None
    n_extra: int = 0
    extra_ratio: int = 1
    extra_stale_frames: int = 3
    fallback_filter: Path | None = None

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
        if self.pol_delay is not None and not (math.isfinite(self.pol_delay)
                                               and 1 <= self.pol_delay <= 1000):
            raise ValueError(f"loop.pol_delay must be 1..1000 frames, got {self.pol_delay!r}")
        if self.wait not in ("futex", "spin"):
            raise ValueError(f'loop.wait must be "futex" or "spin", got {self.wait!r}')
        if self.n_wfs * self.n_wfs * self.order > FILTER_MAX_ELEMS:
            raise ValueError(f"loop.n_wfs² × loop.order = {self.n_wfs}² × {self.order} exceeds the "
                             f"daemon's filter limit of {FILTER_MAX_ELEMS} values")
        self._check_daemon_settings()
        self._check_streams()
        self._check_matrices()
        self._check_extra()

    def _check_extra(self) -> None:
        """Refuse a bad other-sensor setting, by key."""
        if not _is_int(self.n_extra) or self.n_extra < 0:
            raise ValueError(f"loop.n_extra must be an integer >= 0, got {self.n_extra!r}")
        if (self.n_extra > 0) != (self.extra_stream is not None):
            raise ValueError("streams.extra and loop.n_extra > 0 go together: the other "
                             "sensor's stream and its values per reading")
        if self.extra_stream is not None and not (
                isinstance(self.extra_stream, str) and 0 < len(self.extra_stream) <= 64
                and all(c.isalnum() or c in "_-" for c in self.extra_stream)
                and self.extra_stream not in _OWN_STREAMS):
            raise ValueError(f"streams.extra must name a stream of the loop's own (1-64 of "
                             f"[A-Za-z0-9_-], not one of {sorted(_OWN_STREAMS)}), got "
                             f"{self.extra_stream!r}")
        if not _is_int(self.extra_ratio) or not 1 <= self.extra_ratio <= 1024:
            raise ValueError(f"loop.extra_ratio must be an integer 1..1024, got {self.extra_ratio!r}")
        if not _is_int(self.extra_stale_frames) or not 1 <= self.extra_stale_frames <= 1000000:
            raise ValueError(f"loop.extra_stale_frames must be an integer >= 1, "
                             f"got {self.extra_stale_frames!r}")
        if self.extra_stream is None and (self.fallback_filter is not None or self.extra_ratio != 1
                                          or self.extra_stale_frames != 3):
            raise ValueError("matrices.fallback_filter, loop.extra_ratio and "
                             "loop.extra_stale_frames are for a loop with streams.extra")
        if self.n_wfs * (self.n_wfs + self.n_extra) * self.order > FILTER_MAX_ELEMS:
            raise ValueError(f"loop.n_wfs × (n_wfs + n_extra) × order exceeds the daemon's "
                             f"filter limit of {FILTER_MAX_ELEMS} values")

    def _check_matrices(self) -> None:
        """Refuse a scaled identity that cannot be one (zero, non-finite, non-square)."""
        for key in ("interaction", "control"):
            value = getattr(self, key)
            if value is None or isinstance(value, (str, Path)):
                continue
            if not (_is_real(value) and value != 0 and np.isfinite(np.float32(value))):
                raise ValueError(f"matrices.{key} must be a file or a finite, non-zero number "
                                 f"(a scaled identity), got {value!r}")
            if self.actuators != self.n_wfs:
                raise ValueError(f"matrices.{key} = {value!r} is a scaled identity, which needs "
                                 f"n_act = n_wfs ({self.actuators} and {self.n_wfs})")
        # Both scaled identities (1 when unset): CM·IM = control·interaction·I must be positive,
        # or the integrator and every filter near it push the residual up (positive feedback).
        scales = [1.0 if v is None else v for v in (self.interaction, self.control)]
        if not any(isinstance(v, (str, Path)) for v in scales) and scales[0] * scales[1] < 0:
            raise ValueError(f"matrices.interaction = {scales[0]!r} and matrices.control = "
                             f"{scales[1]!r} have opposite signs: CM·IM < 0 is positive feedback "
                             f"(cacao's modal loop takes -1 and -1)")

    def _check_streams(self) -> None:
        """Refuse a bad ImageStreamIO stream setting, by key."""
        for key in ("wfs_isio", "dm_isio"):
            name = getattr(self, key)
            if name is not None and not (isinstance(name, str) and 0 < len(name) < 80
                                         and "/" not in name and name.strip() == name):
                raise ValueError(f'streams.{key[:-5]} must be "isio:NAME" with NAME 1-79 '
                                 f"characters without '/', got {name!r}")
        if self.wfs_isio is not None and self.wfs_isio == self.dm_isio:
            raise ValueError("streams.wfs and streams.dm name the same stream: the loop would "
                             "read its own commands")
        if self.wfs_isio is not None and self.dm_ack:
            raise ValueError("loop.dm_ack needs aopredict's WFS stream: an ImageStreamIO frame "
                             "names no DM command")
        if self.wfs_mask is not None and self.wfs_isio is None:
            raise ValueError("streams.wfs_mask needs an ImageStreamIO WFS stream (wfs = \"isio:NAME\")")
        if not isinstance(self.isio_world_writable, bool):
            raise ValueError(f"streams.isio_world_writable must be true or false, "
                             f"got {self.isio_world_writable!r}")
        _user_ids(self.isio_owners)
        _group_ids(self.isio_groups)

    def _check_daemon_settings(self) -> None:
        """Refuse a bad group, stall, filter-acceptance or frame-clock setting, by key."""
        _group_id(self.group)  # ValueError for a group that does not exist
        if not _is_int(self.stall_timeout_ms) or self.stall_timeout_ms < 1:
            raise ValueError(f"loop.stall_timeout_ms must be an integer >= 1 (ms), "
                             f"got {self.stall_timeout_ms!r}")
        if self.stall_action not in ("hold", "zero"):
            raise ValueError(f'loop.stall_action must be "hold" or "zero", '
                             f"got {self.stall_action!r}")
        if not (_is_real(self.trainer_max_age_s) and self.trainer_max_age_s >= 0):
            raise ValueError(f"loop.trainer_max_age_s must be finite and >= 0 (s; 0: off), "
                             f"got {self.trainer_max_age_s!r}")
        for key in ("noise_gain_max", "dc_gain_max"):
            value = getattr(self, key)
            if not (_is_real(value) and value > 0):
                raise ValueError(f"loop.{key} must be finite and > 0, got {value!r}")
        for key in ("adopt_filter", "dm_ack"):
            if not isinstance(getattr(self, key), bool):
                raise ValueError(f"loop.{key} must be true or false, got {getattr(self, key)!r}")
        if not (_is_real(self.dm_stroke) and self.dm_stroke >= 0):
            raise ValueError(f"loop.dm_stroke must be finite and >= 0 (0: command_clip), "
                             f"got {self.dm_stroke!r}")
        if not (_is_real(self.probe_rms) and 0 <= self.probe_rms < self.command_clip
                and (self.dm_stroke == 0 or self.probe_rms < self.dm_stroke)):
            raise ValueError(f"loop.probe_rms must be finite, >= 0 (0: off) and below "
                             f"command_clip and dm_stroke, got {self.probe_rms!r}")
        if not _is_int(self.probe_seed) or not 0 <= self.probe_seed < 2**63:
            raise ValueError(f"loop.probe_seed must be an integer 0..2^63-1, "
                             f"got {self.probe_seed!r}")
        if not (_is_real(self.watchdog_factor)
                and (self.watchdog_factor == 0 or self.watchdog_factor > 1)):
            raise ValueError(f"loop.watchdog_factor must be 0 (off) or a finite number > 1, "
                             f"got {self.watchdog_factor!r}")
        if not _is_int(self.watchdog_frames) or not 2 <= self.watchdog_frames <= 100000:
            raise ValueError(f"loop.watchdog_frames must be an integer 2..100000, "
                             f"got {self.watchdog_frames!r}")
        if not _is_int(self.catch_up_frames) or not 0 <= self.catch_up_frames <= 64:
            raise ValueError(f"loop.catch_up_frames must be an integer 0..64, "
                             f"got {self.catch_up_frames!r}")
        if self.frame_clock not in ("stream", "tag"):
            raise ValueError(f'loop.frame_clock must be "stream" or "tag", '
                             f"got {self.frame_clock!r}")

    @property
    def actuators(self) -> int:
        return self.n_act or self.n_wfs

    @property
    def gid(self) -> int | None:
        """Numeric id of ``group`` (None when no group is set)."""
        return _group_id(self.group)


def _group_id(group: str | int | None) -> int | None:
    """The gid of a group name or gid (None for None).

    Raises
    ------
    ValueError
        If ``group`` is neither the name nor the gid of a group known to the system.
    """
    if group is None:
        return None
    if isinstance(group, str):
        try:
            return grp.getgrnam(group).gr_gid
        except KeyError:
            raise ValueError(f"loop.group: no group named {group!r}") from None
    if not _is_int(group) or group < 0:
        raise ValueError(f"loop.group must be a group name or a gid >= 0, got {group!r}")
    try:
        return grp.getgrgid(group).gr_gid
    except KeyError:
        raise ValueError(f"loop.group: no group with gid {group}") from None


def _user_ids(users) -> list[int]:
    """uids of user names or uids; ValueError naming an unknown one."""
    import pwd

    out = []
    for user in users:
        if isinstance(user, str):
            try:
                out.append(pwd.getpwnam(user).pw_uid)
            except KeyError:
                raise ValueError(f"streams.isio_owners: no user named {user!r}") from None
        elif _is_int(user) and user >= 0:
            out.append(user)
        else:
            raise ValueError(f"streams.isio_owners: a user name or uid >= 0, got {user!r}")
    return out


def _group_ids(groups) -> list[int]:
    out = []
    for group in groups:
        try:
            out.append(_group_id(group))
        except ValueError as err:
            raise ValueError(f"streams.isio_groups: {err}") from None
    return out


def _stream_setting(value, key: str) -> str | None:
    """The ISIO name of a [streams] wfs/dm value; None for aopredict's own stream."""
    if value == "aopredict":
        return None
    if isinstance(value, str) and value.startswith("isio:"):
        return value[5:]
    raise ValueError(f'streams.{key} must be "aopredict" or "isio:NAME", got {value!r}')


def _mask_indices(path: Path, n_wfs: int) -> tuple[np.ndarray, tuple]:
    """(indices of the True values in C order, the mask's shape) of a mask file."""
    from ..telemetry_files import read_mask

    try:
        mask = read_mask(path)
    except ValueError as err:
        raise ValueError(f"streams.wfs_mask {err}") from None
    index = np.flatnonzero(mask.ravel())
    if len(index) != n_wfs:
        raise ValueError(f"streams.wfs_mask {path}: {len(index)} valid values, loop.n_wfs is {n_wfs}")
    if mask.size > 2**24:
        raise ValueError(f"streams.wfs_mask {path}: more than 2^24 values")
    return index, mask.shape


def add_group_argument(parser) -> None:
    """``--group``: the loop's shm group, for the processes beside the daemon (plant, trainer)."""
    parser.add_argument("--group", default=None,
                        help="group (name or gid) of the loop's segments, as [loop] group in the "
                             "daemon's TOML: segments 0660 with that group instead of 0600")


def apply_group(group: str | int | None) -> None:
    """Make this process create and accept the loop's segments as the daemon does: mode 0660
    with ``group`` (a name, a gid, or its decimal string), or 0600 when None (docs/rtc.md,
    "Permission model"). Raises ValueError for an unknown group."""
    from .. import _core

    if isinstance(group, str) and group.isdigit():
        group = int(group)
    gid = _group_id(group)
    _core.set_shm_group(-1 if gid is None else gid)


def _is_int(value) -> bool:
    """An int that is not a bool (TOML's true/false are bools)."""
    return isinstance(value, int) and not isinstance(value, bool)


def _is_real(value) -> bool:
    """A finite int or float that is not a bool."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def load_config(path) -> LoopConfig:
    """Read a loop TOML file; ValueError naming the key for anything wrong or unknown."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ValueError(f"{path}: not valid TOML: {err}") from None
    unknown = set(doc) - {"loop", "matrices", "streams"}
    if unknown:
        raise ValueError(f"{path}: unknown table(s) {sorted(unknown)}")
    loop, matrices = dict(doc.get("loop", {})), dict(doc.get("matrices", {}))
    streams = dict(doc.get("streams", {}))
    for table, keys, allowed in (("loop", loop, _LOOP_KEYS), ("matrices", matrices, _MATRIX_KEYS),
                                 ("streams", streams, _STREAM_KEYS)):
        extra = set(keys) - allowed
        if extra:
            raise ValueError(f"{path}: unknown key(s) in [{table}]: {sorted(extra)}")
    for key in ("name", "n_wfs", "command_clip"):
        if key not in loop:
            raise ValueError(f"{path}: [loop] needs {key!r}")
    numbers = {k for k, v in matrices.items() if k in ("interaction", "control")
               and isinstance(v, (int, float)) and not isinstance(v, bool)}
    files = {k: v if k in numbers else (path.parent / str(v)).resolve()
             for k, v in matrices.items()}
    for key, file in files.items():
        if isinstance(file, Path) and not file.is_file():
            raise ValueError(f"{path}: [matrices] {key} = {str(file)!r} does not exist")
    extra = {"wfs_isio": _stream_setting(streams.get("wfs", "aopredict"), "wfs"),
             "dm_isio": _stream_setting(streams.get("dm", "aopredict"), "dm")}
    if "wfs_mask" in streams:
        mask = (path.parent / streams["wfs_mask"]).resolve()
        if not mask.is_file():
            raise ValueError(f"{path}: [streams] wfs_mask = {str(mask)!r} does not exist")
        extra["wfs_mask"] = mask
    for key in ("isio_owners", "isio_groups"):
        if key in streams:
            if not isinstance(streams[key], list):
                raise ValueError(f"{path}: [streams] {key} must be a list")
            extra[key] = tuple(streams[key])
    if "isio_world_writable" in streams:
        extra["isio_world_writable"] = streams["isio_world_writable"]
    if "extra" in streams:
        extra["extra_stream"] = streams["extra"]
    return LoopConfig(**loop, **files, **extra)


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


def _daemon_filter(config: LoopConfig, path, n_extra: int) -> Filter:
    """A filter file (the filter, or with n_extra 0 the fallback filter) checked against
    the loop: (n_target, order·(n_wfs + n_extra)), n_target being n_wfs or a filter of
    targets' m_out (at most n_wfs)."""
    filt = Filter.load(path)
    if filt.m_extra != n_extra:
        raise ValueError(f"filter {path} takes {filt.m_extra} other sensors' values per frame; "
                         f"the loop gives it {n_extra} (loop.n_extra, streams.extra)")
    predicted_ok = filt.m_out == config.n_wfs or filt.targets  # targets: m_out ≤ m_telemetry
    if (filt.m_telemetry, filt.order) != (config.n_wfs, config.order) or not predicted_ok:
        raise ValueError(
            f"filter {path}: m_out={filt.m_out}, m_in={filt.m_in}, order={filt.order}; the loop "
            f"needs m_out = n_wfs = {config.n_wfs} (m_out ≤ n_wfs for a filter of targets), "
            f"m_in = n_wfs + n_extra = {config.n_wfs + n_extra} and order = {config.order}")
    if abs(filt.lag - config.lag) > 1e-9:
        raise ValueError(f"filter {path}: lag {filt.lag} differs from loop.lag {config.lag}")
    # A filter file records what it was trained for when it knows (older files do not).
    pol_delay = config.lag if config.pol_delay is None else config.pol_delay
    if filt.pol_delay is not None and abs(filt.pol_delay - pol_delay) > 1e-9:
        raise ValueError(f"filter {path}: trained on POL of pol_delay {filt.pol_delay}, the "
                         f"loop's pol_delay is {pol_delay}")
    if filt.loop is not None and filt.loop != config.name:
        raise ValueError(f"filter {path}: trained for loop {filt.loop!r}, not {config.name!r}")
    return filt


def _daemon_matrix(filt: Filter | None) -> np.ndarray | None:
    """The matrix the daemon reads, float32: a local filter (Filter.is_local) is sent as its
    dense equivalent, within the daemon's filter size limit."""
    return None if filt is None else np.ascontiguousarray(filt.dense().matrix, dtype=np.float32)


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


def _checked_workdir(workdir) -> Path:
    """``workdir``, created (mode 0700) if missing, once it is known to be private.

    Raises
    ------
    ValueError
        If it is owned by another uid than the effective one, or is writable by group or
        others (anyone could then swap the files in it before the daemon reads them).
    """
    workdir = Path(workdir)
    workdir.mkdir(mode=0o700, parents=True, exist_ok=True)
    info = workdir.stat()
    if info.st_uid != os.geteuid():
        raise ValueError(f"workdir {str(workdir)!r} is owned by uid {info.st_uid}, not by "
                         f"this user (uid {os.geteuid()})")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ValueError(f"workdir {str(workdir)!r} is writable by group or others "
                         f"(mode {stat.S_IMODE(info.st_mode):04o}); use a private one")
    return workdir


def daemon_command(config: LoopConfig, workdir=None, duration_s: float | None = None) -> list[str]:
    """Command line of ``aopredict-rtc`` for ``config``.

    Parameters
    ----------
    config : LoopConfig
        The loop.
    workdir : str or os.PathLike, optional
        Where the private directory of the converted matrices is made (see the module
        docstring): created if missing, and refused unless owned by the effective uid and
        not writable by group or others, matrices or not. Default: the system temporary
        directory. The private directory is only made when there is a matrix to write.
    duration_s : float, optional
        Stop the daemon after this long, s.

    Returns
    -------
    list of str
        ``argv`` of the daemon, every setting given explicitly (``--group -1`` when
        ``config.group`` is not set: segments 0600).

    Raises
    ------
    ValueError
        For a matrix or filter that does not fit the loop, or a bad ``workdir``.
    """
    if workdir is not None:
        workdir = _checked_workdir(workdir)
    n, a = config.n_wfs, config.actuators
    argv = [rtc_binary(), "--loop", config.name, "--n-wfs", str(n), "--n-act", str(a),
            "--order", str(config.order), "--lag", repr(float(config.lag)),
            "--pol-delay", repr(float(config.pol_delay or config.lag)),
            "--clip", repr(float(config.command_clip)), "--wait", config.wait,
            "--cpu", str(config.cpu), "--priority", str(config.priority),
            "--telemetry-slots", str(config.telemetry_slots),
            "--stall-timeout-ms", str(config.stall_timeout_ms),
            "--stall-action", config.stall_action,
            "--trainer-max-age-s", repr(float(config.trainer_max_age_s)),
            "--noise-gain-max", repr(float(config.noise_gain_max)),
            "--dc-gain-max", repr(float(config.dc_gain_max)),
            "--adopt-filter", "1" if config.adopt_filter else "0",
            "--frame-clock", config.frame_clock,
            "--dm-ack", "1" if config.dm_ack else "0",
            "--catch-up-frames", str(config.catch_up_frames),
            "--dm-stroke", repr(float(config.dm_stroke)),
            "--watchdog-factor", repr(float(config.watchdog_factor)),
            "--watchdog-frames", str(config.watchdog_frames),
            "--probe-rms", repr(float(config.probe_rms)),
            "--probe-seed", str(config.probe_seed),
            "--group", str(-1 if config.gid is None else config.gid)]
    for flag, value in (("im-scale", config.interaction), ("cm-scale", config.control)):
        if value is not None and not isinstance(value, (str, Path)):
            argv += [f"--{flag}", repr(float(value))]
    file = {key: value if isinstance(value, (str, Path)) else None
            for key, value in (("im", config.interaction), ("cm", config.control))}
    filt = None if config.filter is None else _daemon_filter(config, config.filter, config.n_extra)
    k = n if filt is None else filt.m_out  # fewer: a filter of targets
    if k != n and file["cm"] is None:
        raise ValueError(f"filter {config.filter} predicts {k} target values: give the control "
                         f"matrix (n_act, {k}) as a file, matrices.control")
    fallback = (None if config.fallback_filter is None
                else _daemon_filter(config, config.fallback_filter, 0))
    if fallback is not None and fallback.m_out != k:
        raise ValueError(f"matrices.fallback_filter predicts {fallback.m_out} values, the "
                         f"filter {k}")
    if fallback is not None and filt is not None and fallback.targets != filt.targets:
        raise ValueError("matrices.fallback_filter and matrices.filter must predict the same "
                         "thing: both the WFS values, or both the same targets")
    argv += ["--n-target", str(k)]
    if config.extra_stream is not None:
        argv += ["--extra-stream", config.extra_stream, "--n-extra", str(config.n_extra),
                 "--extra-ratio", str(config.extra_ratio),
                 "--extra-stale-frames", str(config.extra_stale_frames)]
    matrices = {
        "im": file["im"] and _fits_matrix(file["im"], (n, a), "interaction matrix"),
        "cm": file["cm"] and _fits_matrix(file["cm"], (a, k), "control matrix"),
        "filter": _daemon_matrix(filt),
        "fallback-filter": _daemon_matrix(fallback),
    }
    if config.wfs_isio is not None:
        argv += ["--wfs-isio", config.wfs_isio]
    if config.dm_isio is not None:
        argv += ["--dm-isio", config.dm_isio]
    if config.wfs_isio is not None or config.dm_isio is not None:
        argv += ["--isio-owners", ",".join(map(str, _user_ids(config.isio_owners))),
                 "--isio-groups", ",".join(map(str, _group_ids(config.isio_groups))),
                 "--isio-world-writable", "1" if config.isio_world_writable else "0"]
    if config.wfs_mask is not None:
        index, shape = _mask_indices(config.wfs_mask, n)
        matrices["wfs-index"] = index.astype(np.float32).reshape(1, -1)  # exact below 2^24
        argv += ["--wfs-frame-size", str(int(np.prod(shape))),
                 "--wfs-shape", ",".join(map(str, shape))]
    matrices = {flag: matrix for flag, matrix in matrices.items() if matrix is not None}
    if matrices:
        directory = Path(tempfile.mkdtemp(prefix="aopredict-", dir=workdir))  # 0700, new
        for flag, matrix in matrices.items():
            file = directory / f"{config.name}.{flag}.npy"
            np.save(file, matrix)
            argv += [f"--{flag}", str(file)]
    if duration_s:
        argv += ["--duration-s", repr(float(duration_s))]
    return argv


def add_arguments(parser) -> None:
    parser.add_argument("--config", required=True, help="loop TOML file")
    parser.add_argument("--workdir", default=None,
                        help="where the private directory of the converted matrices is made "
                             "(default: the system temporary directory); must be yours and "
                             "not writable by others")
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    parser.add_argument("--dry-run", action="store_true", help="print the daemon command, do not start it")


def main(args) -> int:
    """``aopredict rtc --config loop.toml``: check the file, then become the daemon."""
    try:
        config = load_config(args.config)
        argv = daemon_command(config, args.workdir, args.duration_s)
    except (ValueError, OSError) as err:
        print(f"aopredict rtc: {err}", file=sys.stderr)
        return 2
    if args.dry_run:
        print(" ".join(argv))
        return 0
    os.execv(argv[0], argv)  # signals go straight to the daemon
