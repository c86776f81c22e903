"""Local filters trained on Dask (issue 11, §3): ELT-sized telemetry, bounded memory per process.

The telemetry is cut into chunks of frames (:data:`CHUNK_FRAMES`). For every patch of outputs
(:mod:`aopredict.neighbourhood`) and chunk, a task sums the lagged products of the patch's halo
over the chunk's frames (:func:`aopredict.gram.lagged_products`) and adds them to the patch's
running sum; the sums are its core products, and a last task per patch assembles the normal
equations with the few frames at the ends of each row range (:func:`aopredict.gram.assemble`),
then tunes and solves the patch (:func:`aopredict.local_fit.solve_patch`). Chunks go in order,
so a process holds a chunk or two of frames, the patches' running sums (a few hundred kB
each) and one patch's systems. Every task is a pure function of its inputs, so Dask
recomputes the work of a worker that dies.

The telemetry may be a numpy array, a ``dask.array`` (FITS files on shared disk, zarr, ...) or
an ``.npy`` file on a shared disk (:class:`NpyFrames`, read a chunk's rows at a time);
the client a ``distributed.Client``, a scheduler address, or ``"local"`` for a LocalCluster.
"""
from __future__ import annotations

import contextlib

import numpy as np

from .gram import EdgeFrames, assemble, core_range, edge_windows, lagged_products, max_delay

#: Frames per chunk of telemetry (one task per chunk and patch).
CHUNK_FRAMES = 8192


@contextlib.contextmanager
def connect(client):
    """A ``distributed.Client`` for ``client``: itself, a new one on a scheduler address, or on
    a new LocalCluster for ``"local"`` (closed on exit when made here)."""
    from distributed import Client, LocalCluster

    if isinstance(client, Client):
        yield client
        return
    if client == "local":
        with LocalCluster(processes=True, threads_per_worker=1, dashboard_address=None) as cluster, \
                Client(cluster) as made:
            yield made
        return
    if isinstance(client, str):
        with Client(client) as made:
            yield made
        return
    raise TypeError(f"client must be a distributed.Client, a scheduler address or 'local', "
                    f"got {type(client).__name__}")


def _pieces(bounds, order: int, lag: float, chunk_frames: int):
    """``[(part, a, b)]``: the frames ``[a, b)`` of each part's core range, in chunks."""
    out = []
    for part, (start, stop) in enumerate(zip(bounds[:-1], bounds[1:])):
        c0, c1 = core_range(order, lag, start, stop)
        for a in range(c0, c1, chunk_frames):
            out.append((part, a, min(a + chunk_frames, c1)))
    return out


def _finite(frames: np.ndarray, first: int) -> np.ndarray:
    if not np.isfinite(frames).all():
        row = int(np.argwhere(~np.isfinite(frames))[0, 0])
        raise ValueError(f"telemetry holds NaN or Inf (first at frame {first + row})")
    return frames


def _halo_products(chunk: np.ndarray, first: int, halo: np.ndarray, d_max: int) -> np.ndarray:
    """The lagged products of the halo's inputs over a chunk of frames from ``first`` (its
    first d_max frames are the history of the rest)."""
    return lagged_products(_finite(chunk[:, halo], first), d_max, d_max, len(chunk))


def _solve(system, order, lag, bounds, regularization, prior, edges, *cores):
    from .local_fit import solve_patch

    frames = EdgeFrames([(lo, _finite(x[:, system.halo], lo)) for lo, x in edges])
    n, h = len(system.outputs), len(system.halo)
    # A row range too short for a core (no chunk) is all edge corrections.
    cores = [np.zeros((max_delay(order, lag) + 1, h, h)) if core is None else core
             for core in cores]
    neqs = [assemble(core, frames, n, order, lag, a, b)
            for core, a, b in zip(cores, bounds[:-1], bounds[1:])]
    return solve_patch(system, neqs[0], neqs[1] if len(neqs) > 1 else None, order,
                       regularization, prior)


def _total(*parts):
    return np.sum(parts, axis=0) if len(parts) > 1 else parts[0]


def solve_patches(telemetry, systems, *, order: int, lag: float, bounds, regularization,
                  prior: str, client, chunk_frames: int | None = None, progress=None):
    """:class:`~aopredict.local_fit.PatchSolution` of every patch system, computed on Dask.

    ``telemetry`` (T, m) numpy or dask array; ``bounds`` the row bounds of
    :func:`~aopredict.local_fit.training_bounds`; ``chunk_frames`` default
    :data:`CHUNK_FRAMES`. ``progress``, if given, is called with the number of patches
    finished."""
    import dask.array as da
    from distributed import as_completed

    chunk_frames = CHUNK_FRAMES if chunk_frames is None else int(chunk_frames)
    if isinstance(telemetry, NpyFrames):
        def load(c, a, b, priority=0):
            return c.submit(read_rows, telemetry.path, telemetry.offset, telemetry.dtype.str,
                            telemetry.shape[1], a, b, pure=True, priority=priority)
    else:
        tel = telemetry if isinstance(telemetry, da.Array) else da.from_array(
            telemetry, chunks=(chunk_frames, telemetry.shape[1]))

        def load(c, a, b, priority=0):
            return c.compute(tel[a:b], priority=priority)
    d_max = max_delay(order, lag)
    pieces = _pieces(bounds, order, lag, chunk_frames)
    n_frames = len(telemetry)
    windows = sorted({(lo, min(hi, n_frames)) for a, b in zip(bounds[:-1], bounds[1:])
                      for lo, hi in edge_windows(order, lag, a, b)})
    with connect(client) as c:
        # Chunk by chunk (earlier first): each chunk's products for every patch are added to
        # the patch's running sum of its row range, so a chunk's frames are freed once its
        # patches have read them, and a patch's partial sums do not pile up.
        edge_futures = [load(c, lo, hi) for lo, hi in windows]
        edges = [(lo, f) for (lo, _), f in zip(windows, edge_futures)]
        sums = [[None] * (len(bounds) - 1) for _ in systems]
        for rank, (part, a, b) in enumerate(pieces):
            chunk = load(c, a - d_max, b, priority=-rank)
            for index, system in enumerate(systems):
                term = c.submit(_halo_products, chunk, a - d_max, system.halo, d_max,
                                pure=True, priority=-rank)
                previous = sums[index][part]
                sums[index][part] = term if previous is None else c.submit(
                    _total, previous, term, pure=True, priority=-rank)
            del chunk
        results = {}
        for index, system in enumerate(systems):
            results[c.submit(_solve, system, order, lag, tuple(bounds), regularization, prior,
                             edges, *sums[index], pure=True, priority=-len(pieces))] = index
        del sums
        solutions = [None] * len(systems)
        done = 0
        for future in as_completed(results):
            solutions[results[future]] = future.result()
            future.release()
            done += 1
            if progress is not None:
                progress(done)
        for f in edge_futures:
            f.release()
    return solutions


class NpyFrames:
    """Frames ``(T, m)`` in a ``.npy`` file on a disk every worker sees, read a range of rows
    at a time with plain file reads (no memory map: a process's memory holds only the rows it
    asked for). ``frames[a:b]`` reads rows a … b − 1; :func:`solve_patches` gives each chunk
    task its own read."""

    def __init__(self, path):
        self.path = str(path)
        with open(self.path, "rb") as f:
            version = np.lib.format.read_magic(f)
            read_header = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                           else np.lib.format.read_array_header_2_0)
            shape, fortran, dtype = read_header(f)
            self.offset = f.tell()
        if len(shape) != 2 or fortran or dtype.kind != "f" or dtype.hasobject:
            raise ValueError(f"{path}: expected float frames (T, m) in C order, got "
                             f"{dtype} {shape}{' (Fortran order)' if fortran else ''}")
        self.shape, self.dtype, self.ndim = tuple(shape), dtype, 2

    def __len__(self):
        return self.shape[0]

    def __getitem__(self, key):
        if not isinstance(key, slice) or key.step not in (None, 1):
            raise TypeError("NpyFrames takes a slice of rows")
        a, b, _ = key.indices(self.shape[0])
        return read_rows(self.path, self.offset, self.dtype.str, self.shape[1], a, max(a, b))


def read_rows(path: str, offset: int, dtype: str, m: int, a: int, b: int) -> np.ndarray:
    """Rows [a, b) of an ``.npy`` file of ``m`` columns whose data start at ``offset``."""
    dt = np.dtype(dtype)
    with open(path, "rb") as f:
        f.seek(offset + a * m * dt.itemsize)
        out = np.fromfile(f, dtype=dt, count=(b - a) * m)
    if out.size != (b - a) * m:
        raise ValueError(f"{path}: rows [{a}, {b}) are past the end of the file")
    return out.reshape(b - a, m)


def npy_array(path, chunk_frames: int = CHUNK_FRAMES):
    """A ``dask.array`` over a ``.npy`` file of frames, read a chunk at a time (plain reads)
    by whichever process computes it; the graph holds only the path. For training,
    :class:`NpyFrames` reads exactly each chunk's rows instead."""
    import dask
    import dask.array as da

    frames = NpyFrames(path)
    n, m = frames.shape
    blocks = [da.from_delayed(dask.delayed(read_rows, pure=True)(
        frames.path, frames.offset, frames.dtype.str, m, a, min(a + chunk_frames, n)),
        (min(a + chunk_frames, n) - a, m), dtype=frames.dtype)
        for a in range(0, n, chunk_frames)]
    return da.concatenate(blocks, axis=0)
