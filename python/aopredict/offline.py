"""``aopredict fit`` and ``aopredict evaluate``: train and score filters on telemetry files.

Neither touches a running loop: they read files (FITS cubes, ``.npy``, AOT) and write a filter
file, or ``evaluate.json`` and ``evaluate.png``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

from . import telemetry_files
from .errors import FilterError, TelemetryFileError
from .evaluation import evaluate
from .filter import Filter
from .training import fit

__all__ = ["add_fit_arguments", "add_evaluate_arguments", "fit_main", "evaluate_main"]

#: Default fraction of the frames ``evaluate --order/--lag`` holds out (the most recent).
HOLDOUT_FRACTION = 0.25
#: Fewest predictions ``evaluate`` scores.
MIN_SCORED = 100
#: A filter's POL delay and the one the telemetry was rebuilt with may differ by this many
#: frames before ``evaluate`` warns.
DELAY_TOLERANCE_FRAMES = 0.2


def _files_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("telemetry", nargs="+", metavar="TELEMETRY",
                   help="FITS cubes, .npy arrays or AOT files, consecutive pieces of one "
                        "sequence (POL for cubes; AOT: rebuilt from measurements and commands)")
    p.add_argument("--inputs", nargs="+", metavar="FILE",
                   help="other sensors' cubes, one per telemetry file (sensor fusion, §3.5)")
    p.add_argument("--targets", nargs="+", metavar="FILE",
                   help="what to predict instead of the telemetry, one cube per telemetry "
                        "file: a quantity recorded only for training, such as a truth sensor "
                        "in a science direction (§2.5, §7.1)")
    p.add_argument("--time-axis", type=int, default=0,
                   help="numpy axis of time in cubes (default 0: the last FITS axis)")
    p.add_argument("--hdu", default=None,
                   help="FITS extension of the cube (default: the first with data)")
    p.add_argument("--mask", default=None,
                   help="FITS or .npy boolean map of one frame: the valid values")
    p.add_argument("--loop", type=int, default=None, help="AOT: control loop index")
    p.add_argument("--delay", type=float, default=None,
                   help="AOT: command-to-WFS delay [frames] for POL (default: the file's)")
    p.add_argument("--loop-state", choices=("closed", "open"), default=None,
                   help="AOT: whether the loop was closed, for files that do not say")
    p.add_argument("--im-sign", type=float, choices=(1.0, -1.0), default=1.0,
                   help="AOT: +1 when the IM is the WFS response to a command (the standard), "
                        "-1 for s = phi - IM u")
    p.add_argument("--rate-hz", type=float, default=None,
                   help="frame rate (default: the file's, when it states one)")


def _fit_arguments(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--order", type=int, required=required, help="frames in the history")
    p.add_argument("--lag", type=float, required=required,
                   help="frames ahead to predict (fractional allowed)")
    p.add_argument("--regularization", default="auto",
                   help='"auto" (default) or Tikhonov lambda relative to mean diag(DtD)')
    p.add_argument("--prior", default="auto", choices=("auto", "zero", "integrator",
                                                       "frozen-flow", "telemetry"),
                   help="what the Tikhonov penalty pulls toward; frozen-flow needs "
                        "--positions (or --mask) without --neighbourhood; telemetry (the "
                        "telemetry's own filter) needs --targets")
    p.add_argument("--rank", type=int, default=None, help="truncated SVD rank")
    p.add_argument("--solver", default="gram", choices=("gram", "svd"))
    p.add_argument("--neighbourhood", type=float, default=None, metavar="R",
                   help="train a local filter (§5.2): each value from the values within R "
                        "pitches (2 is the documented default)")
    p.add_argument("--positions", default=None, metavar="FILE",
                   help="with --neighbourhood or --prior frozen-flow: (m, 2) .npy or FITS "
                        "array of (x, y) in pitch units, one per value; default with --mask: "
                        "its valid pixels")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="with --neighbourhood: train on Dask, on the scheduler at ADDRESS "
                        "(tcp://host:port) or on a new LocalCluster ('local')")


def add_fit_arguments(p: argparse.ArgumentParser) -> None:
    _files_arguments(p)
    _fit_arguments(p, required=True)
    p.add_argument("-o", "--output", required=True, help="filter FITS file to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output")
    p.set_defaults(func=fit_main)


def add_evaluate_arguments(p: argparse.ArgumentParser) -> None:
    _files_arguments(p)
    p.add_argument("--filter", default=None,
                   help="a trained filter file: scored on every frame")
    _fit_arguments(p, required=False)
    p.add_argument("--holdout", type=float, default=HOLDOUT_FRACTION,
                   help="with --order/--lag: train on the oldest frames and score on this "
                        f"most recent fraction (default {HOLDOUT_FRACTION})")
    p.add_argument("--out", default=".", help="directory for evaluate.json and evaluate.png")
    p.set_defaults(func=evaluate_main)


def _read(args):
    """(frames, inputs or None, targets or None, Telemetry) from the command line's files."""
    hdu = args.hdu
    if hdu is not None and hdu.lstrip("-").isdigit():
        hdu = int(hdu)
    closed = None if args.loop_state is None else args.loop_state == "closed"
    mask = None if args.mask is None else telemetry_files.read_mask(args.mask)
    tel = telemetry_files.load(args.telemetry, time_axis=args.time_axis, hdu=hdu,
                               mask=mask, loop=args.loop, delay=args.delay,
                               im_sign=args.im_sign, closed=closed, progress=True)
    if len(tel.frames) < tel.frames.shape[1]:
        raise TelemetryFileError(
            f"{args.telemetry[0]}: {len(tel.frames)} frames of {tel.frames.shape[1]} values: "
            f"fewer frames than values per frame; is time the first axis? (--time-axis)")
    inputs = _frame_files(args.inputs, "--inputs", args, tel)
    targets = _frame_files(getattr(args, "targets", None), "--targets", args, tel)
    if args.rate_hz is not None:
        tel.rate_hz = args.rate_hz
    return tel.frames, inputs, targets, tel


def _frame_files(paths, option: str, args, tel):
    """Cubes given with ``option``, one per telemetry file and frame for frame with it,
    joined; None without any."""
    if not paths:
        return None
    if len(paths) != len(args.telemetry):
        raise TelemetryFileError(f"{option}: {len(paths)} files for "
                                 f"{len(args.telemetry)} telemetry files")
    if telemetry_files.is_aot(args.telemetry[0]):
        raise TelemetryFileError(f"{option}: the frames an AOT file keeps after its delay "
                                 "cannot be matched to a cube")
    pieces = [telemetry_files.load(p, time_axis=args.time_axis).frames for p in paths]
    for path, tpath, piece, n_tel in zip(paths, args.telemetry, pieces, tel.frames_per_file):
        if len(piece) != n_tel:
            raise TelemetryFileError(f"{path}: {len(piece)} frames, its telemetry file "
                                     f"{tpath} has {n_tel}")
    return np.concatenate(pieces) if len(pieces) > 1 else pieces[0]


def _regularization(value):
    if value == "auto":
        return value
    try:
        return float(value)
    except ValueError:
        raise ValueError(f'--regularization must be "auto" or a number, got {value!r}') from None


def _positions(args, m: int):
    """Positions for a local filter or the frozen-flow prior, else None."""
    flow = getattr(args, "prior", None) == "frozen-flow"
    if args.neighbourhood is None:
        if args.scheduler is not None:
            raise ValueError("--scheduler is for a local filter: give --neighbourhood R")
        if getattr(args, "prior", None) == "auto" and args.positions is not None:
            flow = True  # auto then tries the frozen-flow prior too
        if not flow:
            if args.positions is not None:
                raise ValueError("--positions is for a local filter (give --neighbourhood R) "
                                 "or the frozen-flow prior (--prior frozen-flow or auto)")
            return None
    if args.positions is not None:
        return telemetry_files.read_positions(args.positions, m)
    if args.mask is not None:
        return telemetry_files.mask_positions(telemetry_files.read_mask(args.mask))
    raise ValueError(f"{'--neighbourhood' if args.neighbourhood is not None else '--prior frozen-flow'}"
                     f" needs --positions FILE (or --mask, whose valid pixels are the "
                     f"positions)")


def _train(frames, inputs, args, targets=None) -> Filter:
    t0 = time.perf_counter()
    positions = _positions(args, frames.shape[1])
    print(f"fitting order {args.order}, lag {args.lag:g} on {len(frames)} frames of "
          f"{frames.shape[1]} values{'' if inputs is None else f' + {inputs.shape[1]} inputs'}"
          f"{'' if targets is None else f', predicting {targets.shape[1]} target values'}",
          file=sys.stderr, flush=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", UserWarning)
        filt = fit(frames, order=args.order, lag=args.lag, inputs=inputs,
                   regularization=_regularization(args.regularization), prior=args.prior,
                   rank=args.rank, solver=args.solver, progress=True,
                   neighbourhood=args.neighbourhood, positions=positions,
                   client=args.scheduler, targets=targets)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    print(f"fit took {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    return filt


def _describe(filt: Filter) -> str:
    parts = [f"method {filt.method or 'unrecorded'}", f"order {filt.order}", f"lag {filt.lag:g}"]
    if filt.method not in ("identity", "least-squares", "truncated-svd"):
        parts.append(f"lambda {filt.regularization:.3g}")
    if filt.rank is not None:
        parts.append(f"rank {filt.rank}")
    if filt.input_weight is not None:
        parts.append(f"input weight {filt.input_weight:.3g}")
    if filt.targets:
        parts.append(f"predicts {filt.m_out} target values from {filt.m_telemetry} telemetry "
                     f"values")
    if filt.is_local:
        parts.append(f"local, R {filt.radius:g}, {filt.neighbours[1].size / filt.m_out:.1f} "
                     f"inputs per output")
    if filt.n_train:
        parts.append(f"{filt.n_train} training rows")
    if filt.pol_delay is not None:
        parts.append(f"POL delay {filt.pol_delay:g} frames")
    return ", ".join(parts)


def _with_delay(filt: Filter, delay) -> Filter:
    if delay is None:
        return filt
    return Filter(filt.matrix, filt.order, filt.lag, regularization=filt.regularization,
                  rank=filt.rank, n_train=filt.n_train, method=filt.method,
                  input_weight=filt.input_weight, pol_delay=delay, radius=filt.radius,
                  loop=filt.loop, m_telemetry=filt.m_telemetry, targets=filt.targets)


def fit_main(args) -> int:
    try:
        if os.path.exists(args.output) and not args.overwrite:
            raise ValueError(f"{args.output} exists: give --overwrite to replace it")
        frames, inputs, targets, tel = _read(args)
        print(f"telemetry: {len(frames)} frames of {frames.shape[1]} values ({tel.source})",
              file=sys.stderr)
        filt = _with_delay(_train(frames, inputs, args, targets), tel.pol_delay)
        filt.save(args.output, overwrite=args.overwrite)
    except (TelemetryFileError, FilterError, ValueError, OSError) as exc:
        print(f"aopredict fit: {exc}", file=sys.stderr)
        return 2
    print(f"{args.output}: {_describe(filt)}")
    return 0


def evaluate_main(args) -> int:
    try:
        if (args.filter is None) == (args.order is None or args.lag is None):
            raise ValueError("give either --filter FILE or both --order and --lag")
        if args.filter is not None:
            filt = Filter.load(args.filter)  # before the files: a bad filter costs no read
        frames, inputs, targets, tel = _read(args)
        print(f"telemetry: {len(frames)} frames of {frames.shape[1]} values ({tel.source})",
              file=sys.stderr)
        if args.filter is not None:
            if filt.m_extra and inputs is None:
                raise ValueError(f"{args.filter} takes {filt.m_extra} other sensors' values per "
                                 f"frame: give them with --inputs")
            if (filt.pol_delay is not None and tel.pol_delay is not None
                    and abs(filt.pol_delay - tel.pol_delay) > DELAY_TOLERANCE_FRAMES):
                print(f"warning: {args.filter} was trained for a POL delay of "
                      f"{filt.pol_delay:g} frames, the telemetry was rebuilt with "
                      f"{tel.pol_delay:g}", file=sys.stderr)
            if filt.targets and targets is None:
                raise ValueError(f"{args.filter} predicts {filt.m_out} target values: give "
                                 f"them with --targets")
            test, test_inputs, test_targets = frames, inputs, targets
            how = f"filter {args.filter}, every frame"
        else:
            if not 0 < args.holdout < 1:
                raise ValueError(f"--holdout must be in (0, 1), got {args.holdout}")
            split = len(frames) - int(round(args.holdout * len(frames)))
            need = args.order + int(np.ceil(args.lag)) + MIN_SCORED
            if len(frames) - split < need:
                raise ValueError(f"--holdout {args.holdout} keeps {len(frames) - split} frames to "
                                 f"score; order {args.order} and lag {args.lag:g} need at least "
                                 f"{need}")
            filt = _train(frames[:split], None if inputs is None else inputs[:split], args,
                          None if targets is None else targets[:split])
            test = frames[split:]
            test_inputs = None if inputs is None else inputs[split:]
            test_targets = None if targets is None else targets[split:]
            how = f"trained on frames [0, {split}), scored on [{split}, {len(frames)})"
        result = evaluate(test, filt, inputs=test_inputs, rate_hz=tel.rate_hz,
                          targets=test_targets)
        paths = result.save(args.out, extra={"source": tel.source, "pol_delay": tel.pol_delay,
                                             "files": tel.paths})
    except (TelemetryFileError, FilterError, ValueError, OSError) as exc:
        print(f"aopredict evaluate: {exc}", file=sys.stderr)
        return 2
    print(f"{how}: {_describe(filt)}")
    print(f"integrator RMS {result.integrator_rms:.5g}, predictive RMS "
          f"{result.predictive_rms:.5g}, gain {result.gain:.3g}x over {result.n_frames} frames")
    print(f"wrote {', '.join(paths)}")
    return 0
