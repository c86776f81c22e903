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

__all__ = ["Telemetry", "aot_pol", "is_aot", "load", "read_cube"]

#: Suffixes read as FITS (AOT files are FITS too).
FITS_SUFFIXES = (".fits", ".fit", ".fts", ".fits.gz", ".fit.gz")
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
    """

    frames: np.ndarray
    rate_hz: float | None
    pol_delay: float | None
    source: str
    paths: list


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
            im_sign: float = 1.0):
    """Pseudo-open-loop measurements of one control loop of an AOT file.

    The AOT interaction matrix is the WFS response to each actuator, so a closed loop
    measures ``s(t) = w(t) + im_sign·IM·u_applied(t)`` and POL is ``w = s − im_sign·IM·u_applied``,
    ``u_applied(t)`` being the command ``delay`` frames before ``t`` (interpolated between
    frames; :class:`aopredict.PolReconstructor`). Measurements ``(t, d, s_v)`` and the IM
    ``(s_v, d, a_v)`` are flattened alike into ``d·s_v`` values. An open loop
    (``closed = False``) gives the measurements unchanged.

    Parameters
    ----------
    path : str or path-like
    loop : int, optional
        Index among the file's control loops; needed when it has several.
    delay : float, optional
        Command-to-measurement delay [frames, ≥ 1]; default the file's ``delay``. When the
        file states none it is identified from the data (:func:`aopredict.identify`), with a
        ``UserWarning``: without a probe that estimate is not verified.
    im_sign : float
        +1 for the AOT definition above; −1 for files whose IM follows the other sign
        (aopredict's own ``s = φ − IM·u``).

    Returns
    -------
    (frames (T, d·s_v), rate_hz or None, delay or None)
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
    s = _image(path, f"{name}.input_sensor", "measurements", lp.input_sensor.measurements, 3)
    n_frames = s.shape[0]
    s = _finite_frames(path, f"{name}.input_sensor.measurements", s.reshape(n_frames, -1))
    rate = None if lp.framerate is None else float(lp.framerate)
    if rate is not None and not (np.isfinite(rate) and rate > 0):
        _fail(path, f"{name}.framerate", f"must be finite and > 0, got {rate}")
    if not lp.closed:
        return s, rate, None
    u = _image(path, name, "commands", lp.commands, 2)
    if u.shape[0] != n_frames:
        _fail(path, f"{name}.commands", f"{u.shape[0]} frames, measurements have {n_frames}")
    u = _finite_frames(path, f"{name}.commands", u)
    im = _image(path, name, "interaction_matrix", lp.interaction_matrix, 3)
    d_sv = s.shape[1]
    if im.shape[2] != u.shape[1] or im.shape[0] * im.shape[1] != d_sv:
        _fail(path, f"{name}.interaction_matrix", f"shape {im.shape} does not map "
                                                  f"{u.shape[1]} commands to {d_sv} measurements")
    im = np.ascontiguousarray(np.transpose(im, (1, 0, 2)).reshape(d_sv, u.shape[1]))
    im = _finite_frames(path, f"{name}.interaction_matrix", im)
    if delay is None and lp.delay is not None:
        delay = float(lp.delay)
        if not (np.isfinite(delay) and delay >= 1):
            _fail(path, f"{name}.delay", f"must be ≥ 1 frame for POL, got {delay}")
    if delay is None:
        from .identification import identify
        found = identify(s, -im_sign * u, interaction_matrix=im)  # s = w − IM·(−im_sign·u)
        delay = max(1.0, float(found.delay_frames))
        warnings.warn(f"{path}: {name} states no delay; using {delay:.2f} frames identified "
                      f"from the data without a probe, which is not verified: give --delay "
                      f"if you know it", UserWarning, stacklevel=2)
    from .realtime import PolReconstructor
    pol = PolReconstructor(d_sv, float(delay), np.ascontiguousarray(-im_sign * im, np.float32))
    previous = np.zeros_like(u, dtype=np.float32)
    previous[1:] = u[:-1]
    frames = pol.run(np.ascontiguousarray(s, np.float32), previous).astype(np.float64)
    return frames, rate, float(delay)


def load(paths, *, time_axis: int = 0, hdu=None, mask=None, loop: int | None = None,
         delay: float | None = None, im_sign: float = 1.0, progress: bool = True) -> Telemetry:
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
    parts, rates, delays = [], set(), set()
    kinds = {is_aot(p) for p in paths}
    if len(kinds) > 1:
        raise TelemetryFileError("telemetry files mix AOT files and plain cubes: give one kind")
    aot = kinds.pop()
    for path in tqdm(paths, desc="reading telemetry", unit="file", disable=not progress,
                     leave=False):
        if not os.path.isfile(path):
            _fail(path, "file", "no such file")
        if aot:
            frames, rate, used = aot_pol(path, loop=loop, delay=delay, im_sign=im_sign)
            rates.add(rate)
            delays.add(used)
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
    source = ("AOT pseudo-open loop" + ("" if used is None else f", delay {used:g} frames")
              if aot else "cube")
    return Telemetry(frames, rate, used, source, paths)
