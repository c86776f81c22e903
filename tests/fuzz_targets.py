"""Atheris fuzz targets: shared-memory segment headers and filter FITS files.

Usage::

    python tests/fuzz_targets.py TARGET [libFuzzer options] [CORPUS_DIR | CRASH_FILE ...]

TARGET is one of

Each input is a valid seed with a few edits chosen by the fuzzer's bytes (field values,
bytes, truncation, growth; 1 in 16 is the raw bytes instead), because the compiled core is
not instrumented and libFuzzer could not find its way past the magic on its own.

``stream``
    The fuzzed segment becomes ``aopredict.fz<pid>.fz`` (a file in
    /dev/shm, mode 0600); ``_core.shm_inspect`` must return a dict and
    ``_core.ShmReader`` must open it or raise ValueError. When it opens, every
    read (``read_latest``, ``read_latest_meta``, ``read_range``, ``wait_next``)
    must return; and a writer that re-attaches (``attach=True``) and writes a
    frame must have that frame read back.
``filter``
    The same for the filter channel ``aopredict.fz<pid>.filter``:
    ``_core.FilterConsumer`` opens or raises ValueError, ``poll`` returns None or
    a verified filter, and a filter published by a re-attached
    ``FilterPublisher`` is polled back unchanged.
``fits``
    A valid filter file with header cards, keywords or bytes edited: ``Filter.load``
    must return a Filter or raise ``aopredict.FilterError``. Three inputs in four are
    parsed leniently and rewritten with fresh checksums first, so that the header and
    data checks after the checksum are reached.

Any other exception, a failed invariant or a crash ends the run with a nonzero
exit and a ``crash-*`` file (replay it: ``python tests/fuzz_targets.py TARGET
crash-…``). Without a corpus directory, an empty one is made in a temporary directory
(or in $AOPREDICT_FUZZ_WORK). Coverage feedback comes from the Python code only.
"""
from __future__ import annotations

import io
import os
import re
import struct
import sys
import tempfile
import warnings

import atheris

with atheris.instrument_imports(include=["aopredict"]):
    import numpy as np

    import aopredict
    from aopredict import FilterError, _core

LOOP = f"fz{os.getpid()}"
SHM = "/dev/shm"
STREAM = f"aopredict.{LOOP}.fz"
FILTER = f"aopredict.{LOOP}.filter"
MAX_ELEMS = 1 << 20
_FILTER_HEAD = 192  # sizeof(FilterHeader); dims taken from a fuzzed header, above this are not allocated here


# Already-reported bugs to let pass, so that a run looks for others (AOPREDICT_FUZZ_KNOWN=a,b):
#   fits:<Exception>  Filter.load raising this exception class (fits:MemoryError: a header that
#                     declares a huge data array; fits:VerifyError: an unparsable card value;
#                     fits:AttributeError: a second SIMPLE card, astropy's _BaseHDU has no size)
#   fits-naxis-hang   inputs whose NAXIS card is > 999 are skipped: Filter.load loops for minutes
#                     (astropy builds a list of NAXIS axes before any check)
#   filter-odd-seq    a FilterPublisher re-attached to a channel whose inactive slot's seqlock was
#                     left odd (publisher died mid-write) published filters the consumer never took
#                     (fixed in filter_channel.cpp since; kept for older builds)
KNOWN = set(filter(None, os.environ.get("AOPREDICT_FUZZ_KNOWN", "").split(",")))


class FuzzFailure(AssertionError):
    """A broken invariant: the target misbehaved on a valid-looking input."""


def write_segment(name: str, data: bytes) -> str:
    path = os.path.join(SHM, name)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)
    return path


@atheris.instrument_func
def check_inspect(name: str) -> None:
    if not hasattr(_core, "shm_inspect"):
        return
    try:
        d = _core.shm_inspect(name)
    except ValueError:
        return
    if not isinstance(d, dict) or "valid" not in d or "error" not in d:
        raise FuzzFailure(f"shm_inspect returned {d!r}")
    if d["valid"] and d["error"]:
        raise FuzzFailure(f"shm_inspect: valid with an error: {d!r}")


# --- structured mutation of a valid seed ---

U32 = [0, 1, 2, 3, 7, 63, 64, 65, 127, 128, 129, 4095, 4096, 1 << 16, (1 << 16) + 1, 1 << 24, (1 << 24) + 1,
       1 << 26, (1 << 26) + 1, 0x7FFFFFFF, 0x80000000, 0xFFFFFFFE, 0xFFFFFFFF]
U64 = U32 + [1 << 32, (1 << 32) + 64, 1 << 40, (1 << 62), 1 << 63, (1 << 64) - 64, (1 << 64) - 1]


def mutate(data: bytes, seeds: list[bytes], header: int = 128) -> bytes:
    """A seed with a few edits chosen by the fuzzer's bytes (or the raw bytes, rarely).

    The compiled core is not instrumented, so coverage cannot steer libFuzzer's own
    mutations into the C++ checks; editing valid segments field by field gets past the
    first checks every time."""
    fdp = atheris.FuzzedDataProvider(data)
    if fdp.ConsumeIntInRange(0, 15) == 0:
        return fdp.ConsumeBytes(fdp.remaining_bytes())
    buf = bytearray(seeds[fdp.ConsumeIntInRange(0, len(seeds) - 1)])
    for _ in range(fdp.ConsumeIntInRange(1, 6)):
        op = fdp.ConsumeIntInRange(0, 7)
        limit = header if fdp.ConsumeBool() else len(buf)
        if op <= 2 and limit >= 4:  # a u32 field: interesting value, or old value +- small
            off = fdp.ConsumeIntInRange(0, limit // 4 - 1) * 4
            old = struct.unpack_from("<I", buf, off)[0] if off + 4 <= len(buf) else 0
            v = fdp.PickValueInList(U32) if fdp.ConsumeBool() else (old + fdp.ConsumeIntInRange(-3, 3)) % (1 << 32)
            if off + 4 <= len(buf):
                struct.pack_into("<I", buf, off, v)
        elif op <= 4 and limit >= 8:  # a u64 field
            off = fdp.ConsumeIntInRange(0, limit // 8 - 1) * 8
            if off + 8 <= len(buf):
                old = struct.unpack_from("<Q", buf, off)[0]
                v = fdp.PickValueInList(U64 + [len(buf), len(buf) - 64, len(buf) + 64]) if fdp.ConsumeBool() \
                    else (old + fdp.ConsumeIntInRange(-130, 130)) % (1 << 64)
                struct.pack_into("<Q", buf, off, v % (1 << 64))
        elif op == 5 and buf:  # a random byte
            buf[fdp.ConsumeIntInRange(0, len(buf) - 1)] = fdp.ConsumeIntInRange(0, 255)
        elif op == 6:  # truncate
            del buf[fdp.ConsumeIntInRange(0, len(buf)):]
        else:  # grow
            buf += fdp.ConsumeBytes(fdp.ConsumeIntInRange(0, 512)) or bytes(fdp.ConsumeIntInRange(0, 512))
    return bytes(buf)


SEEDS: list[bytes] = []


# --- stream segment ---

@atheris.instrument_func
def stream_one(data: bytes) -> None:
    data = mutate(data, SEEDS)
    path = write_segment(STREAM, data)
    try:
        check_inspect(STREAM)
        try:
            r = _core.ShmReader(LOOP, "fz")
        except ValueError:
            return
        n, slots = r.n, r.slots
        if not (0 < n <= 1 << 24 and 0 < slots <= 1 << 16):
            raise FuzzFailure(f"ShmReader opened a stream of n={n}, slots={slots}")
        try:
            frame, values = r.read_latest()
        except RuntimeError as exc:  # a slot that stays odd or lapped: "busy"
            if "busy" not in str(exc):
                raise
        else:
            if values is not None and values.shape != (n,):
                raise FuzzFailure(f"read_latest: shape {values.shape}, n = {n}")
        if hasattr(r, "read_latest_meta"):
            try:
                r.read_latest_meta()
            except RuntimeError as exc:
                if "busy" not in str(exc):
                    raise
        counter = r.frame_counter
        if hasattr(r, "read_range") and counter:
            frames, meta = r.read_range(max(1, counter - 3), counter)
            if frames.shape[1:] != (n,) or meta.shape != (frames.shape[0], 6):
                raise FuzzFailure(f"read_range: shapes {frames.shape}, {meta.shape}")
        r.wait_next(counter, 0.0)
        try:
            dtype = getattr(r, "dtype", "float32")
            w = _core.ShmWriter(LOOP, "fz", n, slots, dtype=dtype, attach=True)
        except (ValueError, TypeError):  # writer alive, or a core without attach
            return
        frame = (np.arange(n) % 251).astype(dtype)
        w.write(frame)
        r2 = _core.ShmReader(LOOP, "fz")
        got = r2.read_latest()
        if got[1] is None or not np.array_equal(got[1], frame) or got[0] != w.frame_counter:
            raise FuzzFailure(f"attached writer wrote frame {w.frame_counter}, read back {got[0]}")
    finally:
        os.unlink(path)


def stream_seeds() -> list[bytes]:
    seeds = []
    for n, slots, dtype, frames in ((4, 2, "float32", 3), (3, 4, "float64", 1), (1, 1, "float32", 0)):
        _core.shm_unlink(LOOP, "fz")
        try:
            w = _core.ShmWriter(LOOP, "fz", n, slots, dtype=dtype)
        except TypeError:
            w = _core.ShmWriter(LOOP, "fz", n, slots)
        for k in range(frames):
            w.write(np.full(n, k + 0.5))
        raw = open(os.path.join(SHM, STREAM), "rb").read()
        del w
        _core.shm_unlink(LOOP, "fz")
        seeds.append(raw)
    return seeds


# --- filter channel ---

def filter_dims(data: bytes, pick: int) -> tuple[int, int, int]:
    """Dims to open with: the header's own when small (mostly), else small ones."""
    if len(data) >= 32 and pick % 4:
        m_out, m_in, order = struct.unpack_from("<III", data, 20)
        if 0 < m_out <= 4096 and 0 < m_in <= 4096 and 0 < order <= 4096 and m_out * m_in * order <= MAX_ELEMS:
            return m_out, m_in, order
    return 1 + (pick >> 2) % 3, 1 + (pick >> 4) % 4, 1 + (pick >> 6) % 3


@atheris.instrument_func
def filter_one(data: bytes) -> None:
    pick = data[-1] if data else 0
    data = mutate(data, SEEDS)
    m_out, m_in, order = filter_dims(data, pick)
    path = write_segment(FILTER, data)
    try:
        check_inspect(FILTER)
        try:
            c = _core.FilterConsumer(LOOP, m_out, m_in, order)
        except ValueError:
            return
        for _ in range(3):
            got = c.poll()
            if got is not None:
                gen, matrix = got
                if matrix.shape != (m_out, m_in * order) or not np.isfinite(matrix).all():
                    raise FuzzFailure(f"poll returned a bad filter: shape {matrix.shape}")
        if c.last_status not in ("ok", "no_update", "busy", "rejected"):
            raise FuzzFailure(f"poll status {c.last_status!r}")
        try:
            p = _core.FilterPublisher(LOOP, m_out, m_in, order, attach=True)
        except ValueError:
            return
        raw = open(path, "rb").read(_FILTER_HEAD)
        active, stride = struct.unpack_from("<Q", raw, 128)[0] & 1, struct.unpack_from("<Q", raw, 40)[0]
        seq_at = struct.unpack_from("<Q", raw, 48)[0] + (1 - active) * stride
        with open(path, "rb") as fh:
            fh.seek(seq_at)
            odd = int.from_bytes(fh.read(8).ljust(8, b"\0"), "little") & 1
        want = (np.arange(m_out * m_in * order, dtype=np.float32) % 17 - 8).reshape(m_out, m_in * order)
        gen = p.publish(want, lag=2.0, pol_delay=2.0)
        fresh = _core.FilterConsumer(LOOP, m_out, m_in, order)
        got = fresh.poll()
        if got is None and odd and "filter-odd-seq" in KNOWN:
            return
        if got is None or got[0] != gen or not np.array_equal(got[1], want):
            raise FuzzFailure(f"published generation {gen}, polled {None if got is None else got[0]} "
                              f"({fresh.last_status}: {fresh.last_reject})")
    finally:
        os.unlink(path)


def filter_seeds() -> list[bytes]:
    seeds = []
    for m_out, m_in, order, pubs in ((2, 3, 2, 2), (1, 1, 1, 0), (3, 5, 1, 1)):
        _core.filter_channel_unlink(LOOP)
        p = _core.FilterPublisher(LOOP, m_out, m_in, order)
        for k in range(pubs):
            p.publish(np.full((m_out, m_in * order), k + 1.0, np.float32), lag=2.0, pol_delay=2.0)
        raw = open(os.path.join(SHM, FILTER), "rb").read()
        del p
        _core.filter_channel_unlink(LOOP)
        seeds.append(raw)
    return seeds


# --- filter FITS files ---

FITS_PATH = None


_NAXIS = re.compile(rb"^NAXIS(\d*) *= *([-+]?[0-9.]+(?:[EeDd][-+]?\d+)?)")


def declared(data: bytes) -> tuple[int, int]:
    """(largest NAXIS, product of the largest NAXISn) over every such card, conservatively."""
    naxis, axes = 0, {}
    for k in range(0, min(len(data), 2880 * 4), 80):
        m = _NAXIS.match(data[k:k + 80])
        if m:
            try:
                v = int(max(min(float(m.group(2).replace(b"D", b"E").replace(b"d", b"e")), 1e30), -1.0))
            except (ValueError, OverflowError):
                continue
            if m.group(1):
                axes[m.group(1)] = max(axes.get(m.group(1), 0), v)
            else:
                naxis = max(naxis, v)
        if data[k:k + 8] == b"END     ":
            break
    size = 1
    for v in axes.values():
        size *= max(v, 1)
    return naxis, size


def rechecksum(data: bytes) -> bytes | None:
    """The bytes parsed leniently and written again with fresh CHECKSUM/DATASUM, or None."""
    from astropy.io import fits

    naxis, size = declared(data)
    if naxis > 999 or size > 1 << 24:  # astropy would loop or allocate for long; not the target
        return None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # Only the first HDU is read and rewritten: astropy can spin for minutes reading
            # "HDUs" out of the rest of a mangled file (ignore_missing_end too). The raw inputs
            # cover multi-HDU files.
            with fits.open(io.BytesIO(data), mode="readonly", memmap=False, lazy_load_hdus=True,
                           checksum=False) as hdul:
                out = io.BytesIO()
                fits.HDUList([hdul[0]]).writeto(out, checksum=True, output_verify="ignore")
                return out.getvalue()
    except Exception:  # noqa: BLE001 - not the code under test; the raw bytes are tried instead
        return None


FITS_KEYS = ["SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "NAXIS3", "EXTEND", "BSCALE", "BZERO",
             "AOPFMT", "AOPORDER", "AOPLAG", "AOPMIN", "AOPMOUT", "AOPREG", "AOPRANK", "AOPNTRN",
             "AOPPOLD", "AOPLOOP", "AOPMETH", "AOPINW", "CHECKSUM", "DATASUM", "XTENSION", "END", "COMMENT",
             "HISTORY", ""]
FITS_VALUES = ["T", "F", "0", "1", "-1", "2", "3", "-64", "-32", "8", "16", "64", "1.5", "-1.5", "1E400",
               "-1E400", "NAN", "INF", "1D0", "2.0", "'abc'", "''", "'1'", "99999999999999999999",
               "-99999999999999999999", "1.0E-300", "(1, 2)", "(1.0, 2.0)", "", "1 2", "'", "2147483648",
               "9223372036854775808", "1000000000"]


def fits_mutate(data: bytes, seeds: list[bytes]) -> tuple[bytes, bool]:
    """(a seed with a few card or byte edits chosen by the fuzzer, whether to re-checksum)."""
    fdp = atheris.FuzzedDataProvider(data)
    if fdp.ConsumeIntInRange(0, 15) == 0:
        return fdp.ConsumeBytes(fdp.remaining_bytes()), False
    buf = bytearray(seeds[fdp.ConsumeIntInRange(0, len(seeds) - 1)])
    end = next((k for k in range(0, len(buf), 80) if buf[k:k + 8] == b"END     "), 2880)
    cards = end // 80 + 1
    for _ in range(fdp.ConsumeIntInRange(1, 4)):
        op = fdp.ConsumeIntInRange(0, 7)
        c = fdp.ConsumeIntInRange(0, cards - 1) * 80
        if op <= 2:  # a card's value
            v = fdp.PickValueInList(FITS_VALUES) if op < 2 else fdp.ConsumeBytes(20).decode("latin-1")
            buf[c + 10:c + 30] = v.rjust(20)[:20].encode("latin-1")
        elif op == 3:  # a card's keyword
            buf[c:c + 8] = fdp.PickValueInList(FITS_KEYS).ljust(8).encode()
        elif op == 4:  # a blank card instead
            buf[c:c + 80] = b" " * 80
        elif op == 5 and len(buf) > 2880:  # a data byte
            buf[fdp.ConsumeIntInRange(2880, len(buf) - 1)] = fdp.ConsumeIntInRange(0, 255)
        elif op == 6:  # truncate
            del buf[fdp.ConsumeIntInRange(0, len(buf)):]
        elif buf:  # any byte
            buf[fdp.ConsumeIntInRange(0, len(buf) - 1)] = fdp.ConsumeIntInRange(0, 255)
    return bytes(buf), fdp.ConsumeIntInRange(0, 3) > 0


@atheris.instrument_func
def fits_one(data: bytes) -> None:
    body, fix = fits_mutate(data, SEEDS)
    if fix:  # fresh checksums, so that the checks after the checksum are reached
        body = rechecksum(body) or body
    naxis, size = declared(body)
    if "fits-naxis-hang" in KNOWN and naxis > 999:
        return
    if "fits:MemoryError" in KNOWN and size > 1 << 23:  # the same bug, when the allocation succeeds:
        return  # Filter.load allocates and checksums all the data the header declares (GBs), slowly
    with open(FITS_PATH, "wb") as fh:
        fh.write(body)
    try:
        f = aopredict.Filter.load(FITS_PATH)
    except FilterError:
        return
    except Exception as exc:  # noqa: BLE001
        if f"fits:{type(exc).__name__}" in KNOWN:
            return
        raise
    if not isinstance(f, aopredict.Filter):
        raise FuzzFailure(f"Filter.load returned {type(f).__name__}")
    if f.matrix.shape != (f.m_out, f.order * f.m_in) or not np.isfinite(f.matrix).all():
        raise FuzzFailure(f"Filter.load returned an inconsistent {f!r}")


def fits_seeds() -> list[bytes]:
    rng = np.random.default_rng(0)
    seeds = []
    for m_out, m_in, order, rank, pol_delay, loop in ((2, 3, 2, None, None, None),
                                                      (1, 1, 1, 1, 2.5, "fz"),
                                                      (3, 4, 3, 5, 1.0, "L" * 64)):
        f = aopredict.Filter(rng.standard_normal((m_out, order * m_in)), order, 1.5,
                             regularization=1e-3, rank=rank, n_train=100,
                             pol_delay=pol_delay, loop=loop)
        f.save(FITS_PATH, overwrite=True)
        seeds.append(open(FITS_PATH, "rb").read())
    return seeds


TARGETS = {"stream": (stream_one, stream_seeds), "filter": (filter_one, filter_seeds),
           "fits": (fits_one, fits_seeds)}


def main(argv: list[str]) -> None:
    global FITS_PATH
    if len(argv) < 2 or argv[1] not in TARGETS:
        sys.exit(f"usage: {argv[0]} {{{','.join(TARGETS)}}} [libFuzzer options] [corpus dir | crash file]")
    name = argv[1]
    one, seeds = TARGETS[name]
    # atheris.Fuzz() ends the process with exit(): no cleanup runs here afterwards, so the
    # caller may name the work dir (and remove it); otherwise a temporary one is left.
    work = os.environ.get("AOPREDICT_FUZZ_WORK") or tempfile.mkdtemp(prefix=f"aopredict-fuzz-{name}-")
    os.makedirs(work, exist_ok=True)
    FITS_PATH = os.path.join(work, "filter.fits")
    args = [argv[0]] + argv[2:]
    SEEDS[:] = seeds()
    if not any(not a.startswith("-") for a in args[1:]):  # no corpus or crash file given
        corpus = os.path.join(work, "corpus")
        os.makedirs(corpus, exist_ok=True)
        args.append(corpus)
    if not any(a.startswith("-max_len=") for a in args):
        args.insert(1, "-max_len=512")  # edits, not segments: 512 bytes drive plenty
    if not any(a.startswith("-len_control=") for a in args):
        args.insert(1, "-len_control=0")
    np.seterr(all="ignore")

    @atheris.instrument_func
    def test_one(data: bytes) -> None:
        one(data)

    print(f"fuzz target {name}: loop {LOOP}, work dir {work}", flush=True)
    atheris.Setup(args, test_one)
    atheris.Fuzz()  # exits the process: 0 when -runs are done, nonzero on a failure


if __name__ == "__main__":
    main(sys.argv)
