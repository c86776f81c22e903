"""Telemetry files as frames: FITS cubes, ``.npy`` arrays and ESO AO Telemetry (AOT) files.

A cube holds one frame per time step, in any shape: time is the first numpy axis by default
(the last FITS axis, ``NAXISn``, as cacao saves its buffers), and every other axis is
flattened in C order into the frame's values, optionally through a valid-value mask. Several
files are consecutive pieces of one sequence, joined in the order given.

An AOT file (Cunha et al. 2022; read with ``aotpy``) holds a loop's WFS measurements, its
commands and interaction matrix; :func:`aot_pol` rebuilds the pseudo-open-loop measurements
from them.
"""
from __future__ import annotations

import dataclasses
import os
import pathlib
import warnings

import numpy as np
from astropy.io import fits
from tqdm.auto import tqdm

from .errors import TelemetryFileError

__all__ = ["Telemetry", "aot_pol", "is_aot", "load", "read_cube", "read_mask"]

#: Suffixes read as FITS (AOT files are FITS too).
FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fz", ".fits.gz", ".fit.gz", ".fits.bz2")
#: The primary-header keyword that marks an AOT file.
AOT_KEYWORD = "AOT-VERS"


@dataclasses.dataclass
class Telemetry:
    """Frames read from files, with what the files said about them.

    Attributes
    ----------
    frames : ndarray (T, m)
        float64, oldest first: pseudo-open-loop measurements for an AOT file, the values as
        stored for a cube.
    rate_hz : float or None
        Frame rate, when a file states it (AOT ``framerate``).
    pol_delay : float or None
        The command-to-measurement delay [frames] POL was rebuilt with (AOT only).
    source : str
        How the frames were obtained, for reports.
    paths : list of str
    frames_per_file : list of int
        Frames each file gave, in order.
    """

    frames: np.ndarray
    rate_hz: float | None
    pol_delay: float | None
    source: str
    paths: list
    frames_per_file: list = dataclasses.field(default_factory=list)


def _fail(path, field, message):
    raise TelemetryFileError(f"{path}: {field}: {message}")


def _suffix(path) -> str:
    name = str(path).lower()
    for s in FITS_SUFFIXES + (".npy",):
        if name.endswith(s):
            return s
    return pathlib.Path(name).suffix


def is_aot(path) -> bool:
    """Whether ``path`` is a FITS file whose primary header carries ``AOT-VERS``."""
    if _suffix(path) not in FITS_SUFFIXES:
        return False
    try:
        return AOT_KEYWORD in fits.getheader(path, 0)
    except (OSError, ValueError, TypeError):
        return False


def _finite_frames(path, field, arr: np.ndarray) -> np.ndarray:
    """``arr`` (T, m) as float64, or TelemetryFileError naming the first bad frame."""
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        _fail(path, field, f"must be real numbers, got dtype {arr.dtype}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        _fail(path, field, f"frame {int(np.flatnonzero(bad)[0])} holds NaN or Inf "
                           f"({int(bad.sum())} such frames)")
    return arr


def read_mask(path) -> np.ndarray:
    """A valid-value map of one frame from a ``.npy`` or FITS file: booleans, or 0 and 1.

    Raises
    ------
    TelemetryFileError
        Unreadable, or values other than 0 and 1.
    """
    try:
        mask = np.load(path, allow_pickle=False) if _suffix(path) == ".npy" else fits.getdata(path)
    except (OSError, ValueError, TypeError) as exc:
        _fail(path, "mask", f"not readable ({exc})")
    mask = np.asarray(mask)
    if mask.dtype != bool:
        if not np.isin(mask, (0, 1)).all():
            _fail(path, "mask", "must hold only 0 and 1 (or booleans)")
        mask = mask.astype(bool)
    return mask


def read_positions(path, m: int) -> np.ndarray:
    """Element or actuator positions ``(m, 2)`` (x, y in pitch units) from a ``.npy`` or FITS
    file, for a local filter.

    Raises
    ------
    TelemetryFileError
        Unreadable, not numeric, not (m, 2), or NaN or Inf.
    """
    try:
        xy = np.load(path, allow_pickle=False) if _suffix(path) == ".npy" else fits.getdata(path)
    except (OSError, ValueError, TypeError) as exc:
        _fail(path, "positions", f"not readable ({exc})")
    xy = np.asarray(xy)
    if xy.dtype.kind not in "iuf" or xy.shape != (m, 2):
        _fail(path, "positions", f"need a numeric ({m}, 2) array of (x, y) in pitch units, one per "
                                 f"value of a frame; found {xy.dtype} {xy.shape}")
    if not np.isfinite(xy).all():
        _fail(path, "positions", "hold NaN or Inf")
    return xy.astype(np.float64)


def mask_positions(mask: np.ndarray) -> np.ndarray:
    """(x, y) in pixels of a 2-D mask's valid values, in the order :func:`read_cube` keeps
    them (row-major)."""
    if mask.ndim != 2:
        raise TelemetryFileError(f"positions from a mask need a 2-D mask, got {mask.ndim}-D")
    return np.argwhere(mask)[:, ::-1].astype(np.float64)


def read_cube(path, *, time_axis: int = 0, hdu=None, mask=None) -> np.ndarray:
    """Frames of one FITS or ``.npy`` cube, shape (T, m).

    Parameters
    ----------
    path : str or path-like
    time_axis : int
        The numpy axis that is time (negative counts from the end). Default 0: the first
        numpy axis, the last FITS axis.
    hdu : int or str, optional
        FITS extension holding the cube; default the first HDU with data.
    mask : array_like of bool, optional
        Shape of one frame: only the True values are kept (a valid-pixel or valid-slope map).

    Raises
    ------
    TelemetryFileError
        Unreadable file, no data, a wrong axis or mask, non-numeric data, NaN or Inf; the
        message names the file and the field.
    """
    suffix = _suffix(path)
    if suffix == ".npy":
        field = "array"
        try:
            data = np.load(path, mmap_mode="r", allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            _fail(path, field, f"not a readable .npy file ({exc})")
    elif suffix in FITS_SUFFIXES:
        try:
            with fits.open(path, memmap=False) as hdus, warnings.catch_warnings():
                warnings.simplefilter("error", fits.verify.VerifyWarning)
                if hdu is None:
                    found = [i for i, h in enumerate(hdus) if getattr(h, "data", None) is not None
                             and isinstance(h, (fits.PrimaryHDU, fits.ImageHDU, fits.CompImageHDU))]
                    if not found:
                        _fail(path, "data", "no HDU holds an image cube")
                    hdu = found[0]
                field = f"HDU {hdu}"
                try:
                    data = np.asarray(hdus[hdu].data)
                except (KeyError, IndexError):
                    _fail(path, f"HDU {hdu}", "no such HDU")
        except TelemetryFileError:
            raise
        except (OSError, ValueError, TypeError, fits.verify.VerifyError,
                fits.verify.VerifyWarning) as exc:
            _fail(path, "file", f"not a readable FITS file ({exc})")
        if data.dtype.names is not None:
            _fail(path, field, "is a table, not an image cube")
    else:
        _fail(path, "file", f"unknown format {suffix!r}: expected .npy or one of "
                            f"{', '.join(FITS_SUFFIXES)}")
    if data.ndim < 2:
        _fail(path, field, f"needs a time axis and at least one value axis, got shape "
                           f"{data.shape}")
    if not -data.ndim <= time_axis < data.ndim:
        _fail(path, field, f"time axis {time_axis} out of range for shape {data.shape}")
    data = np.moveaxis(data, time_axis, 0)
    if data.shape[0] < 1 or data[0].size < 1:
        _fail(path, field, f"is empty: shape {data.shape}")
    if mask is not None:
        mask = np.asarray(mask)
        if mask.dtype != bool or mask.shape != data.shape[1:]:
            _fail(path, "mask", f"must be booleans of the frame shape {data.shape[1:]}, got "
                                f"{mask.dtype} {mask.shape}")
        if not mask.any():
            _fail(path, "mask", "selects no value")
        frames = data[:, mask]
    else:
        frames = data.reshape(data.shape[0], -1)
    return _finite_frames(path, field, np.asarray(frames))


def _image(path, owner, name, value, ndim):
    if value is None or getattr(value, "data", None) is None:
        _fail(path, f"{owner}.{name}", "missing")
    data = np.asarray(value.data)
    if data.ndim != ndim:
        _fail(path, f"{owner}.{name}", f"expected {ndim} axes, got shape {data.shape}")
    if not np.issubdtype(data.dtype, np.number):
        _fail(path, f"{owner}.{name}", f"must be numbers, got dtype {data.dtype}")
    return data


def aot_pol(path, *, loop: int | None = None, delay: float | None = None,
            im_sign: float = 1.0, closed: bool | None = None):
    """Pseudo-open-loop measurements of one control loop of an AOT file.

    The AOT interaction matrix is the WFS response to each actuator, so a closed loop
    measures ``s(t) = w(t) + im_sign·IM·u_applied(t)`` and POL is ``w = s − im_sign·IM·u_applied``,
    ``u_applied(t)`` being the command ``delay`` frames before ``t`` (interpolated between
    frames; :class:`aopredict.PolReconstructor`), ``commands[t]`` the command computed from
    ``measurements[t]``. Measurements ``(t, d, s_v)`` and the IM ``(s_v, d, a_v)`` are
    flattened alike into ``d·s_v`` values. The first ``floor(delay) + 1`` frames are dropped:
    the commands applied during them were sent before the recording began. An open loop gives
    the measurements unchanged. Constant offsets (``ref_commands``, ``ref_measurements``) are
    kept: a constant is predicted exactly by any filter that passes the integrator's DC gain.

    Parameters
    ----------
    path : str or path-like
    loop : int, optional
        Index among the file's control loops; needed when it has several.
    delay : float, optional
        Command-to-measurement delay [frames, ≥ 1]; default the file's ``delay``. A closed
        loop whose file states none is refused: closed-loop data without a probe cannot
        verify a delay (:func:`aopredict.identify`'s estimate is given in the message).
    im_sign : float
        +1 for the AOT definition above; −1 for files whose IM follows the other sign
        (aopredict's own ``s = φ − IM·u``).
    closed : bool, optional
        Whether the loop was closed, when the file does not say (its ``closed`` is unset).

    Returns
    -------
    (frames (T', d·s_v), rate_hz or None, delay or None, frames dropped)
    """
    try:
        import aotpy
    except ImportError as exc:  # a dependency: only a broken install lacks it
        raise TelemetryFileError(f"{path}: reading AOT files needs aotpy ({exc})") from exc
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            system = aotpy.AOSystem.read_from_file(os.fspath(path))
    except Exception as exc:  # aotpy raises many kinds on a malformed file
        _fail(path, "file", f"not a readable AOT file ({type(exc).__name__}: {exc})")
    loops = [lp for lp in system.loops if isinstance(lp, aotpy.ControlLoop)]
    if not loops:
        _fail(path, "loops", "no control loop (WFS to corrector) in the file")
    if loop is None:
        if len(loops) > 1:
            _fail(path, "loops", f"{len(loops)} control loops: choose one with --loop "
                                 f"({', '.join(f'{i}: {lp.uid}' for i, lp in enumerate(loops))})")
        loop = 0
    if not 0 <= loop < len(loops):
        _fail(path, "loops", f"no control loop {loop}: the file has {len(loops)}")
    lp = loops[loop]
    name = f"loop {lp.uid!r}"
    s3 = _image(path, f"{name}.input_sensor", "measurements", lp.input_sensor.measurements, 3)
    n_frames, d, s_v = s3.shape
    s = _finite_frames(path, f"{name}.input_sensor.measurements", s3.reshape(n_frames, -1))
    rate = None if lp.framerate is None else float(lp.framerate)
    if rate is not None and not (np.isfinite(rate) and rate > 0):
        _fail(path, f"{name}.framerate", f"must be finite and > 0, got {rate}")
    state = lp.closed if lp.closed is not None else closed
    if state is None:
        _fail(path, f"{name}.closed", "the file does not say whether the loop was closed: give "
                                      "--loop-state closed or open")
    if not state:
        return s, rate, None, 0
    u = _image(path, name, "commands", lp.commands, 2)
    if u.shape[0] != n_frames:
        _fail(path, f"{name}.commands", f"{u.shape[0]} frames, measurements have {n_frames}")
    _same_frames(path, name, lp.input_sensor.measurements, lp.commands)
    u = _finite_frames(path, f"{name}.commands", u)
    im = _image(path, name, "interaction_matrix", lp.interaction_matrix, 3)
    if im.shape != (s_v, d, u.shape[1]):
        _fail(path, f"{name}.interaction_matrix",
              f"shape {im.shape}, expected (s_v, d, a_v) = {(s_v, d, u.shape[1])} for "
              f"measurements {s3.shape} and commands {u.shape}")
    im = np.ascontiguousarray(np.transpose(im, (1, 0, 2)).reshape(d * s_v, u.shape[1]))
    im = _finite_frames(path, f"{name}.interaction_matrix", im)
    if delay is None and lp.delay is not None:
        delay = float(lp.delay)
        if not (np.isfinite(delay) and delay >= 1):
            _fail(path, f"{name}.delay", f"{delay} frames: POL needs a delay of at least 1 frame "
                                         f"(give --delay to override)")
    if delay is None:
        from .identification import identify
        try:
            hint = (f"; aopredict.identify suggests {identify(s, -im_sign * u, interaction_matrix=im).delay_frames:.2f} "
                    f"frames, which closed-loop data without a probe cannot verify")
        except ValueError:
            hint = ""
        _fail(path, f"{name}.delay", f"not stated{hint}: give --delay FRAMES")
    drop = int(np.floor(delay)) + 1
    if n_frames <= drop:
        _fail(path, f"{name}.input_sensor.measurements", f"{n_frames} frames, fewer than the "
                                                         f"{drop} the delay needs before POL")
    from .realtime import PolReconstructor
    pol = PolReconstructor(d * s_v, float(delay), np.ascontiguousarray(-im_sign * im, np.float32))
    previous = np.zeros_like(u, dtype=np.float32)
    previous[1:] = u[:-1]
    frames = pol.run(np.ascontiguousarray(s, np.float32), previous).astype(np.float64)
    return frames[drop:], rate, float(delay), drop


def _same_frames(path, name, measurements, commands):
    """Refuse measurements and commands that state different frame numbers."""
    numbers = [list(getattr(getattr(img, "time", None), "frame_numbers", None) or [])
               for img in (measurements, commands)]
    if all(numbers) and numbers[0] != numbers[1]:
        _fail(path, f"{name}.commands.time", "frame numbers differ from the measurements': the "
                                             "rows are not the same frames")


def load(paths, *, time_axis: int = 0, hdu=None, mask=None, loop: int | None = None,
         delay: float | None = None, im_sign: float = 1.0, closed: bool | None = None,
         progress: bool = False) -> Telemetry:
    """Read telemetry files into one sequence of frames.

    Every file must be of the same kind (cubes, or AOT) and frame width; they are joined in
    the order given. See :func:`read_cube` and :func:`aot_pol` for the parameters.

    Raises
    ------
    TelemetryFileError
        As the readers, and on files of different widths, rates or kinds.
    """
    paths = [os.fspath(p) for p in ([paths] if isinstance(paths, (str, os.PathLike)) else paths)]
    if not paths:
        raise TelemetryFileError("no telemetry file given")
    parts, rates, delays, dropped = [], set(), set(), 0
    for path in paths:
        if not os.path.isfile(path):
            _fail(path, "file", "no such file")
    kinds = {is_aot(p) for p in paths}
    if len(kinds) > 1:
        raise TelemetryFileError("telemetry files mix AOT files and plain cubes: give one kind")
    aot = kinds.pop()
    if aot and (time_axis != 0 or hdu is not None or mask is not None):
        raise TelemetryFileError("time axis, HDU and mask apply to cubes, not to AOT files")
    for path in tqdm(paths, desc="reading telemetry", unit="file",
                     disable=None if progress else True, leave=False):
        if aot:
            frames, rate, used, drop = aot_pol(path, loop=loop, delay=delay, im_sign=im_sign,
                                               closed=closed)
            rates.add(rate)
            delays.add(used)
            dropped += drop
        else:
            frames = read_cube(path, time_axis=time_axis, hdu=hdu, mask=mask)
        if parts and frames.shape[1] != parts[0].shape[1]:
            _fail(path, "frames", f"{frames.shape[1]} values per frame, {paths[0]} has "
                                  f"{parts[0].shape[1]}")
        parts.append(frames)
    if len(rates) > 1:
        raise TelemetryFileError(f"telemetry files state different frame rates: {sorted(rates, key=str)}")
    frames = parts[0] if len(parts) == 1 else np.concatenate(parts)
    rate = rates.pop() if rates else None
    used = delays.pop() if len(delays) == 1 else None
    source = ("AOT " + ("open loop" if used is None and not dropped else
                        "pseudo-open loop" + ("" if used is None else f", delay {used:g} frames")
                        + f", {dropped} frames dropped (the first of each file)")
              if aot else "cube")
    return Telemetry(frames, rate, used, source, paths, [len(p) for p in parts])
