"""Live trainer: `aopredict train --live --loop NAME` (docs/rtc.md, issue 4).

The trainer reads the daemon's telemetry ring without ever blocking it, accumulates the normal
equations of the EOF least-squares problem one block (default 1 s) at a time, and after each
block solves, checks and maybe publishes a new filter through the filter channel.

Two layers:

* :class:`LiveTrainer` is pure numpy, without shared memory: feed it consecutive
  pseudo-open-loop (POL) frames with :meth:`LiveTrainer.add`, tell it about lost frames with
  :meth:`LiveTrainer.break_sequence`; it returns one :class:`Decision` per completed block.
* :func:`run_live` is the shared-memory glue over ``aopredict._core``; :func:`add_arguments`
  and :func:`main` are its command line.

Each completed block (blocks ``b_0 … b_n``, newest ``b_n``):

1. ``b_n`` is the held-out check set: no filter judged on it has seen it.
2. The prior (Tikhonov toward zero or toward the integrator, :mod:`aopredict.solve`) and λ
   (relative to the mean diagonal of ``DᵀD``) are chosen by
   :func:`aopredict.tuning.search_lambda` on the residual over ``b_{n-1}`` of filters fit on
   the training blocks before it (the ``regularization="auto"`` of :func:`aopredict.fit`).
3. The filter is refit with them on all training blocks (``b_{n-W} … b_{n-1}``, W =
   ``window_blocks``), and the last ``average`` such filters are averaged (§3.3).
4. The average is published only if its coefficients are finite, its noise gain ΣF² (§2.4) is
   at most ``noise_gain_max`` on every output, its DC gain ``||Σ_j F_j||_2`` is at most
   ``dc_gain_max`` (the daemon's two checks, computed the same way on the float32 matrix that
   is published), and its residual on ``b_n`` is lower than that of the integrator (the
   identity) and at most ``1 + replace_margin`` times that of the filter in use
   (:data:`REPLACE_MARGIN`): no filter that loses to the integrator on held-out data is ever
   published.
5. Last, the closed loop with the candidate must stay stable for delay errors up to
   ``stability_delay_frames`` and optical-gain errors up to ``stability_gain``
   (:func:`aopredict.stability.check`; default ±0.5 frame, ±20%). If it does not, the
   least-regularised filter that does, toward zero and toward the integrator
   (:meth:`LiveTrainer._stabilise`: the λ that worked last time, else a bisection in log λ),
   the better of the two on the newest block, is published if it passes the other checks;
   otherwise nothing is.
   Residuals come from the block's normal equations (:meth:`NormalEquations.residual_power`):
   exact, without a prediction pass over the frames.

Telemetry frames the daemon flags as not to be learned from (``FRAME_INVALID``: a fabricated
POL for a bad WFS frame, the first frame after missed frames, a history reset, a frame number
that went back) are never fed: such a frame and the ``order + ceil(lag)`` frames after it are
skipped and the sequence is broken there (:class:`RunSplitter`), so that no training row
(history window and target) holds one.

Normal equations are additive over training rows, so the window is a running sum: each new
training block is added and the one leaving the window subtracted (recomputed from its stored
frames, bit for bit the same). A second sum restarted every W blocks replaces the running one
once it covers the window, so round-off never builds up over more than W additions.

Memory: the window's frames (float64: 48 MB for m=100 and 60 s at 1 kHz, 194 MB for m=404)
and about six ``q×q`` matrices, q = order·m (the two sums, the two newest blocks, the solver's
copies: 70 MB for q=1200, 1.1 GB for q=4848).
"""
from __future__ import annotations

import argparse
import collections
import math
import os
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..filter import Filter, average as average_filters
from ..gram import NormalEquations, normal_equations, row_range
from ..solve import PRIORS, solve, tikhonov_priors
from ..stability import DELAY_ERROR_FRAMES, GAIN_ERROR, Stability, least_regularised_stable
from ..stability import check as check_stability
from ..training import _method_name, _tuning_outputs
from ..tuning import LOG_LAMBDA_START, search_lambda
from .config import add_group_argument, apply_group
from .identifier import WINDOW_S as IDENTIFY_WINDOW_S, LiveIdentifier
from .signals import stop_on_signals
from .status import read_status

#: Default largest noise gain ΣF² of any output row (§2.4): white measurement noise of variance
#: σ² comes out of the filter with variance ``noise_gain·σ²``. The integrator (identity) has 1.
#: The held-out check is the quality test; this limit only stops filters that extrapolate
#: wildly (under-regularised, or on bad data). Measured: the demo's 100-element frozen-flow
#: filters have 3–15 while they already beat the integrator 5–8× (10 held the first one back
#: for a minute), so the default is 50 (√50 ≈ 7× the noise RMS).
NOISE_GAIN_MAX = 50.0
#: Default largest DC gain ``||Σ_j F_j||_2`` (the spectral norm of Σ_j F_j, F_j the
#: m_out×m_in block of the j-th history frame): the largest RMS amplification of a constant
#: (static) input. The integrator has 1. The daemon refuses filters above its ``dc_gain_max`` (default 4):
#: the trainer's limit must be at most the daemon's.
DC_GAIN_MAX = 4.0
#: Default training window: the most recent seconds of telemetry summed for a solve.
WINDOW_S = 60.0
#: Seconds of the short training window tried beside the full one (0: none). When the
#: turbulence changes (a wind that turns, a layer that appears), the full window mixes the
#: old and the new, and the recent blocks alone predict better: the window is chosen per
#: block on the tuning block, as λ and the prior are (issue 9, point 6).
SHORT_WINDOW_S = 10.0
#: Default margin by which a candidate may lose to the filter in use on the newest block and
#: still replace it (relative RMS): the newest filter has seen the most recent turbulence, and
#: from one 1-s block to the next two filters of the same settings differ by several percent
#: at 404 elements (measured: 4–9%, either way), so a strict comparison keeps an old filter
#: by chance. Against the integrator the comparison stays strict.
REPLACE_MARGIN = 0.05
#: Default number of training blocks before the first solve (λ tuning needs at least 2).
MIN_TRAIN_BLOCKS = 3
#: Default number of recent block filters averaged (§3.3).
AVERAGE = 3
#: Bisection steps in log λ, per prior, for a filter that passes the stability check when the
#: tuned candidate does not (:meth:`LiveTrainer._stabilise`).
STABILITY_BISECTIONS = 6
#: Every this many blocks, a stabilised filter √10 less regularised than the last is tried
#: first (one solve and one check more); in between the last λ is reused.
STABILITY_LOWER_EVERY = 10
#: Telemetry meta columns (``ShmReader.read_range``).
META_FRAME, META_TIME_NS, META_SOURCE_NS, META_TAG, META_AUX, META_FLAGS = range(6)
try:  # the daemon's frame-validity bits (docs/rtc.md)
    from .._core import FRAME_FLAGS, FRAME_INVALID
except ImportError:  # a core without them: the same values
    FRAME_FLAGS = {"replaced": 1, "gap": 2, "swap": 4, "clipped": 8, "reset": 16, "stale": 32,
                   "unacked": 64, "saturated": 128}
    FRAME_INVALID = 1 | 2 | 16 | 32 | 64 | 128
FRAME_FLAGS = {str(k): int(v) for k, v in dict(FRAME_FLAGS).items()}
#: Flags of frames not to be learned from (replaced | gap | reset | stale | unacked | saturated).
FRAME_INVALID = int(FRAME_INVALID)


@dataclass(frozen=True)
class Decision:
    """What the trainer did with one completed block.

    Attributes
    ----------
    block : int
        Index of the block (0 for the first one received).
    published : bool
        True if ``filter`` passed every check and is now the filter in use.
    reason : str
        Why it was (not) published, for the log.
    lam : float or None
        Relative Tikhonov λ chosen on this block's tuning set (None before a solve).
    residual_rms : float or None
        Per-element RMS prediction error of the candidate on the held-out newest block, in the
        telemetry's units (nm): ``sqrt(Σ residual / (n_rows·m))``.
    current_rms : float or None
        The same for the filter in use before this decision.
    noise_gain : float or None
        Largest ΣF² over the candidate's output rows.
    dc_gain : float or None
        The candidate's DC gain ``||Σ_j F_j||_2`` (:func:`dc_gain`).
    filter : Filter or None
        The candidate (the average of the last ``average`` block filters), if one was solved.
    solve_s : float
        Wall time of tuning, refit and checks, in seconds (0 before a solve).
    window_blocks : int or None
        Training blocks the candidate's newest block filter was fit on (the full window or
        the short one, whichever predicted the tuning block better).
    stability : Stability or None
        The closed-loop stability check of ``filter`` (:mod:`aopredict.stability`), when the
        other checks passed and it was run.
    """

    block: int
    published: bool
    reason: str
    lam: float | None = None
    residual_rms: float | None = None
    current_rms: float | None = None
    noise_gain: float | None = None
    dc_gain: float | None = None
    filter: Filter | None = None
    solve_s: float = 0.0
    stability: Stability | None = None
    window_blocks: int | None = None


@dataclass
class _Block:
    """One completed block: its runs of consecutive frames and (while recent) their sum."""

    runs: list
    neq: NormalEquations | None


class LiveTrainer:
    """Accumulates POL telemetry block by block and proposes checked filters.

    Parameters
    ----------
    m : int
        Values per telemetry frame (the filter's m_out = m_in).
    order : int
        Frames in the filter's history.
    lag : float
        Prediction lag in frames (≥ 0; fractional lags interpolate the target).
    rate_hz : float
        Frame rate in Hz; with ``block_s`` it sets the frames per block.
    block_s : float
        Block length in seconds: one decision per block.
    window_blocks : int, optional
        Training blocks summed for a solve (the newest block is held out on top of them);
        default ``round(60 s / block_s)``.
    short_window_blocks : int, optional
        A shorter window of the most recent training blocks, tried beside the full one when
        more blocks than that are held; the one whose fit predicts the tuning block better is
        kept (:data:`SHORT_WINDOW_S`). Default ``round(10 s / block_s)``; 0: none.
    average : int
        Recent block filters averaged into a candidate (§3.3).
    noise_gain_max : float
        Largest ΣF² allowed on any output (see :data:`NOISE_GAIN_MAX`).
    dc_gain_max : float
        Largest DC gain ``||Σ_j F_j||_2`` allowed (see :data:`DC_GAIN_MAX`).
    min_train_blocks : int
        Training blocks needed before the first solve (≥ 2: λ is tuned on the newest of them).
    current : Filter, optional
        The filter in use; default :meth:`Filter.identity`, the unity-gain integrator.
    pol_delay : float, optional
        POL delay [frames] of the telemetry (the daemon's): recorded on every filter made.
    loop : str, optional
        Loop name, recorded on every filter made.
    stability_delay_frames, stability_gain : float
        Delay error [frames] and relative optical-gain error, each in [0, 1), under which a
        filter must keep the closed loop stable to be published (:mod:`aopredict.stability`;
        default ±0.5 frame and ±20%). A candidate that fails is replaced by the better of the
        least-regularised stable filters toward zero and toward the integrator
        (:meth:`_stabilise`), if it passes the other checks.
    replace_margin : float
        A candidate replaces the filter in use when its residual on the newest block is at
        most ``1 + replace_margin`` times the filter in use's (:data:`REPLACE_MARGIN`), and
        strictly below the integrator's.

    Notes
    -----
    Block boundaries are exact: the last ``order - 1 + ceil(lag)`` frames of each block are
    carried into the next, so every training row (full history and known target) is counted
    once, and the sum of the blocks' normal equations is that of the whole sequence. A
    :meth:`break_sequence` drops the carried frames: only rows whose history or target would
    straddle the gap are lost.

    Frames holding NaN or Inf are refused by :meth:`add` (``ValueError``, nothing consumed):
    the caller drops them and calls :meth:`break_sequence`, as :func:`run_live` does. A block
    whose normal equations overflow (absurdly large values) is discarded with a refusal.
    """

    def __init__(self, m: int, order: int, lag: float, *, rate_hz: float = 1000.0,
                 block_s: float = 1.0, window_blocks: int | None = None,
                 short_window_blocks: int | None = None, average: int = AVERAGE,
                 noise_gain_max: float = NOISE_GAIN_MAX, dc_gain_max: float = DC_GAIN_MAX,
                 min_train_blocks: int = MIN_TRAIN_BLOCKS,
                 current: Filter | None = None, pol_delay: float | None = None,
                 loop: str | None = None,
                 stability_delay_frames: float = DELAY_ERROR_FRAMES,
                 stability_gain: float = GAIN_ERROR, replace_margin: float = REPLACE_MARGIN):
        self.m, self.order, self.lag = int(m), int(order), float(lag)
        if self.m < 1 or self.order < 1 or not (self.lag >= 0 and math.isfinite(self.lag)):
            raise ValueError(f"need m ≥ 1, order ≥ 1 and a finite lag ≥ 0, got "
                             f"m={m}, order={order}, lag={lag}")
        #: Frames per block.
        self.block_frames = int(round(rate_hz * block_s))
        #: Frames carried across a block boundary (history plus target reach).
        self.context = self.order - 1 + math.ceil(self.lag)
        if self.block_frames <= self.context:
            raise ValueError(f"a block of {self.block_frames} frames (rate_hz·block_s) must be "
                             f"longer than order - 1 + ceil(lag) = {self.context}")
        if window_blocks is None:
            window_blocks = max(min_train_blocks, int(round(WINDOW_S / block_s)))
        if not 2 <= min_train_blocks <= window_blocks:
            raise ValueError(f"need 2 ≤ min_train_blocks ≤ window_blocks, got "
                             f"{min_train_blocks} and {window_blocks}")
        if average < 1:
            raise ValueError(f"average must be ≥ 1, got {average}")
        if not noise_gain_max > 0:
            raise ValueError(f"noise_gain_max must be > 0, got {noise_gain_max}")
        if not dc_gain_max > 0:
            raise ValueError(f"dc_gain_max must be > 0, got {dc_gain_max}")
        self.window_blocks, self.min_train_blocks = int(window_blocks), int(min_train_blocks)
        if short_window_blocks is None:  # the default, where it fits the window
            short_window_blocks = int(round(SHORT_WINDOW_S / block_s))
            if not self.min_train_blocks <= short_window_blocks < self.window_blocks:
                short_window_blocks = 0
        if short_window_blocks != 0 and not (
                self.min_train_blocks <= short_window_blocks < self.window_blocks):
            raise ValueError(f"short_window_blocks must be 0 or in [min_train_blocks, "
                             f"window_blocks) = [{self.min_train_blocks}, {self.window_blocks})"
                             f", got {short_window_blocks}")
        self.short_window_blocks = int(short_window_blocks)
        self.noise_gain_max, self.dc_gain_max = float(noise_gain_max), float(dc_gain_max)
        if not (math.isfinite(replace_margin) and 0 <= replace_margin < 1):
            raise ValueError(f"replace_margin must be in [0, 1), got {replace_margin}")
        #: A candidate within this relative RMS of the filter in use may replace it.
        self.replace_margin = float(replace_margin)
        if not 0 <= stability_delay_frames < 1 or not 0 <= stability_gain < 1:
            raise ValueError(f"need stability_delay_frames and stability_gain in [0, 1), got "
                             f"{stability_delay_frames} and {stability_gain}")
        #: Model errors every published filter must be stable under (0 and 0: no check).
        self.stability_delay_frames = float(stability_delay_frames)
        self.stability_gain = float(stability_gain)
        #: Recorded on every filter made (the Filter constructor checks them).
        self.pol_delay, self.loop = pol_delay, loop
        self._current = self._make(Filter.identity(self.m, self.order, self.lag).matrix)
        if current is not None:
            self.set_current(current)
        self._outputs = _tuning_outputs(self.m)
        self._identity = Filter.identity(self.m, self.order, self.lag).matrix
        self._identity_filter = self._make(self._identity, method="identity")
        # Each (window, prior)'s λ search starts at its choice on the last block.
        self._log_lam = {(w, p): LOG_LAMBDA_START for w in ("full", "short") for p in PRIORS}
        # The prior and λ of the last stabilised filter published (None: none yet).
        self._stable: tuple[str, float] | None = None
        self._explored = 0  # n_blocks when both priors were last searched
        self._lowered = 0  # n_blocks when a λ √10 below the remembered one was last tried
        # The current block: a buffer for the run being received, and the closed runs.
        self._buf = np.empty((self.context + self.block_frames, self.m))
        self._fill = 0  # frames in _buf (carried frames included)
        self._new = 0  # frames of the current block received so far
        self._runs: list[np.ndarray] = []
        self._blocks: collections.deque[_Block] = collections.deque()
        self._filters: collections.deque[Filter] = collections.deque(maxlen=int(average))
        self._sum: NormalEquations | None = None  # the training blocks (all but the newest)
        self._fresh: NormalEquations | None = None  # restarted sum, replaces _sum when full
        self._fresh_blocks = 0
        self._short: NormalEquations | None = None  # the newest short_window_blocks of _sum
        self._short_blocks = 0
        self._short_added = 0  # additions since the short sum was last rebuilt from frames
        # Blocks (newest first) whose normal equations are kept: the check and tuning blocks.
        # A local trainer keeps the short window's too (its blocks are small, and the frames
        # would be summed again when they leave it).
        self._kept_blocks = 2
        self._window = "full"  # the window of the last candidate ("full" or "short")
        #: Decide only the newest of the blocks one :meth:`add` completes (a trainer that fell
        #: behind catches up instead of solving every block it missed; :func:`run_live`).
        self.latest_only = False
        #: Blocks completed, sequence breaks seen.
        self.n_blocks = 0
        self.n_breaks = 0

    def _make(self, matrix, **attrs) -> Filter:
        """A filter of this trainer's order, lag, pol_delay and loop."""
        return Filter(matrix, self.order, self.lag, pol_delay=self.pol_delay, loop=self.loop,
                      **attrs)

    # --- the normal equations (a local trainer holds them per patch: local_trainer.py) ---

    def _normal(self, runs):
        """Normal equations of every complete row of ``runs``; None if there is none."""
        return _sum_runs(runs, self.m, self.order, self.lag)

    def _block_neq(self, block: _Block):
        """A held block's normal equations: kept, or summed again from its frames (the same
        numbers as were added)."""
        return block.neq if block.neq is not None else self._normal(block.runs)

    def _add(self, total, neq, sign: float = 1.0):
        """``total + sign·neq``, in place where ``total`` exists."""
        return _accumulate(total, neq, sign)

    def _is_finite(self, neq) -> bool:
        return _finite(neq)

    def _residual(self, check, filt: Filter) -> float:
        """Per-element RMS prediction error of ``filt`` over the rows of ``check``."""
        return _rms(check, filt.matrix)

    # --- state ---

    @property
    def current(self) -> Filter:
        """The filter in use, against which candidates are judged."""
        return self._current

    def set_current(self, filt: Filter) -> None:
        """Declare the filter in use (e.g. the one the daemon already applies)."""
        if (filt.m_out, filt.m_in, filt.order) != (self.m, self.m, self.order):
            raise ValueError(f"filter in use has m_out={filt.m_out}, m_in={filt.m_in}, "
                             f"order={filt.order}; the trainer needs {self.m}, {self.m}, "
                             f"{self.order}")
        self._current = filt

    @property
    def training(self) -> NormalEquations | None:
        """Sum of the training blocks' normal equations (all held blocks but the newest)."""
        return self._sum

    def block_normal_equations(self) -> list[NormalEquations]:
        """Normal equations of every held block, oldest first (recomputed; for tests)."""
        return [self._normal(b.runs) for b in self._blocks]

    # --- input ---

    def add(self, frames) -> list[Decision]:
        """Append consecutive POL frames; one :class:`Decision` per block they complete.

        Parameters
        ----------
        frames : array_like (k, m)
            Frames in time order, the first following the last one added (unless
            :meth:`break_sequence` was called in between), in the telemetry's units (nm).

        Raises
        ------
        ValueError
            On a wrong shape or a NaN/Inf value (nothing is consumed then).
        """
        w = np.asarray(frames, dtype=np.float64)
        if w.ndim != 2 or w.shape[1] != self.m:
            raise ValueError(f"expected frames of shape (k, {self.m}), got {w.shape}")
        bad = ~np.isfinite(w).all(axis=1)
        if bad.any():
            raise ValueError(f"frame {int(np.argmax(bad))} of {len(w)} holds NaN or Inf; drop "
                             f"it and call break_sequence()")
        decisions = []
        pos = 0
        while pos < len(w):
            take = min(len(w) - pos, self.block_frames - self._new)
            self._buf[self._fill : self._fill + take] = w[pos : pos + take]
            self._fill += take
            self._new += take
            pos += take
            if self._new == self.block_frames:
                # Behind (another block completes in this call): no solve for this one.
                behind = self.latest_only and len(w) - pos >= self.block_frames
                decisions.append(self._close_block(decide=not behind))
        return decisions

    def break_sequence(self) -> None:
        """Frames were lost: the next frame does not follow the last one added.

        The run received so far is closed (its complete rows still count in the current block)
        and nothing is carried over the gap.
        """
        self._close_run()
        self.n_breaks += 1

    def _close_run(self) -> None:
        if self._fill > self.context:  # only then does the run hold a complete row
            self._runs.append(self._buf[: self._fill].copy())
        self._fill = 0

    # --- blocks ---

    def _close_block(self, decide: bool = True) -> Decision:
        run = self._buf[: self._fill]
        keep = min(self._fill, self.context)
        if self._fill > self.context:
            self._runs.append(run.copy())
        self._buf[:keep] = run[self._fill - keep :].copy()
        self._fill, self._new = keep, 0
        runs, self._runs = self._runs, []
        index = self.n_blocks
        self.n_blocks += 1
        neq = self._normal(runs)
        if neq is None:
            return Decision(index, False, f"block {index}: no complete training row "
                                          f"(frames lost); block skipped")
        if not self._is_finite(neq):
            return Decision(index, False, f"block {index}: normal equations not finite "
                                          f"(telemetry values too large); block discarded")
        self._push(_Block(runs, neq))
        if not decide:
            return Decision(index, False, f"block {index}: a newer block is complete; "
                                          f"no solve for this one (latest_only)")
        return self._decide(index)

    def _push(self, block: _Block) -> None:
        """Make ``block`` the newest; the previous newest joins the training sum."""
        if self._blocks:
            previous = self._blocks[-1]
            self._sum = self._add(self._sum, previous.neq)
            self._fresh = self._add(self._fresh, previous.neq)
            self._fresh_blocks += 1
            if len(self._blocks) >= self._kept_blocks:  # older ones: their frames suffice
                self._blocks[-self._kept_blocks].neq = None
        self._blocks.append(block)
        if len(self._blocks) > self.window_blocks + 1:
            self._sum = self._add(self._sum, self._block_neq(self._blocks.popleft()), -1.0)
        if self._fresh_blocks == len(self._blocks) - 1:  # covers the whole training window
            self._sum, self._fresh, self._fresh_blocks = self._fresh, None, 0
        if self.short_window_blocks and len(self._blocks) >= 2:
            self._push_short()

    def _push_short(self) -> None:
        """Keep ``_short`` the sum of the newest ``short_window_blocks`` training blocks: add
        the newest, subtract the one leaving (recomputed from its frames), and rebuild it from
        the frames every ``short_window_blocks`` additions so round-off does not build up."""
        k = self.short_window_blocks
        training = list(self._blocks)[:-1]
        self._short_added += 1
        if self._short_added >= k or self._short is None:
            if all(b.neq is not None for b in training[-k:]):  # kept: the same numbers
                self._short = None
                for b in training[-k:]:
                    self._short = self._add(self._short, b.neq)
            else:
                self._short = self._normal([r for b in training[-k:] for r in b.runs])
            self._short_blocks = min(k, len(training))
            self._short_added = 0
            return
        self._short = self._add(self._short, self._block_neq(training[-1]))
        self._short_blocks += 1
        if self._short_blocks > k:
            self._short = self._add(self._short, self._block_neq(training[-k - 1]), -1.0)
            self._short_blocks = k

    def _windows(self, index: int):
        """``(check, tune, windows)``: the newest two blocks' normal equations and the training
        windows ``{name: (sum, blocks)}`` (the short one once the full holds more blocks);
        or a "collecting" Decision before :attr:`min_train_blocks` training blocks."""
        n_train = len(self._blocks) - 1
        if n_train < self.min_train_blocks:
            return Decision(index, False, f"collecting: {n_train} of {self.min_train_blocks} "
                                          f"training blocks")
        windows = {"full": (self._sum, n_train)}
        if self.short_window_blocks and n_train > self.short_window_blocks \
                and self._short is not None:
            windows["short"] = (self._short, self._short_blocks)
        return self._blocks[-1].neq, self._blocks[-2].neq, windows

    def _decide(self, index: int) -> Decision:
        found = self._windows(index)
        if isinstance(found, Decision):
            return found
        check, tune, windows = found
        t0 = time.perf_counter()
        tuned, failure = [], None
        for name, (total, blocks) in windows.items():  # a window that fails leaves the other
            try:
                tuned.append((self._tune(tune, total, name), total, blocks))
            except np.linalg.LinAlgError as exc:
                failure = exc
        try:
            if not tuned:
                raise failure
            (_, lam, prior), total, blocks = min(tuned, key=lambda c: c[0][0])
            self._window = "short" if total is self._short else "full"
            matrix = solve(total, lam, None, prior=prior)
        except np.linalg.LinAlgError as exc:
            return Decision(index, False, f"solve failed: {exc}",
                            solve_s=time.perf_counter() - t0)
        if not np.isfinite(matrix).all():
            return Decision(index, False, "refused: the solved filter holds NaN or Inf", lam=lam,
                            solve_s=time.perf_counter() - t0)
        method = "tikhonov-integrator" if prior == "integrator" else "tikhonov"
        self._filters.append(self._make(matrix, regularization=lam, n_train=total.n_rows,
                                        method=method))
        candidate = average_filters(self._filters)
        return replace(self._judge(index, candidate, check, lam, t0), window_blocks=blocks)

    def _tune(self, tune: NormalEquations, total: NormalEquations | None = None,
              window: str = "full") -> tuple[float, float, str]:
        """The residual, λ and prior (toward zero or toward the integrator,
        :mod:`aopredict.solve`) minimising the residual on the tuning block of a fit on the
        blocks of ``total`` (default the full window) before it.

        Each prior's search starts at its λ of the previous block for this window: when λ is
        steady (the usual case) it ends after two or three evaluations instead of five or six.
        """
        outputs = self._outputs
        total = self._sum if total is None else total
        earlier = _difference(total, tune).select_outputs(outputs)
        target = tune.select_outputs(outputs)
        best = None
        scores: dict[float, dict[str, float]] = {}  # λ -> {prior: residual}, one factorisation

        def score_all(lam: float) -> dict[str, float]:
            if lam not in scores:
                scores[lam] = {p: float(np.sum(target.residual_power(f)))
                               for p, f in tikhonov_priors(earlier, lam).items()}
            return scores[lam]

        for prior in PRIORS:
            def residual(lam: float) -> float:
                return score_all(lam)[prior]

            lam, seen = search_lambda(residual, start=self._log_lam[window, prior])
            self._log_lam[window, prior] = math.log10(lam)
            score = min(seen.values())  # the residual at the λ returned
            if best is None or score < best[0]:
                best = (score, lam, prior)
        return best

    def _judge(self, index, candidate: Filter, check: NormalEquations, lam, t0) -> Decision:
        """The checks (:meth:`_screen`), then closed-loop stability under model error; an
        unstable candidate is replaced by the better least-regularised stable one (toward zero
        or the integrator, :meth:`_stabilise`), which must pass the same checks."""
        rms_old = self._residual(check, self._current)
        rms_integrator = self._residual(check, self._identity_filter)
        result, reason = self._screen(candidate, check, lam, rms_old, rms_integrator)
        if reason is _LOSES and rms_old > rms_integrator:  # the filter in use loses too
            identity = self._identity_filter
            self._current = identity
            return Decision(index, True, f"published the integrator: the candidate "
                                         f"({result['residual_rms']:.4g}) and the filter in "
                                         f"use ({rms_old:.4g}) lose to it "
                                         f"({rms_integrator:.4g} RMS) on the newest block",
                            **{**result, "filter": identity, "residual_rms": rms_integrator,
                               "noise_gain": 1.0, "dc_gain": 1.0},
                            solve_s=time.perf_counter() - t0)
        if reason is _LOSES:
            reason = (f"refused: not better than the integrator on the newest block "
                      f"({result['residual_rms']:.4g} vs {rms_integrator:.4g} RMS)")
        if reason is None:
            stability = self.stability(candidate)
            result["stability"] = stability
            if stability.stable:
                self._current = candidate
                return Decision(index, True, f"published: {result['residual_rms']:.4g} vs "
                                             f"{rms_old:.4g} RMS on the newest block",
                                **result, solve_s=time.perf_counter() - t0)
            reason = f"refused: unstable under model error ({stability.describe()})"
            best = None
            for prior, (stiffer, step_lam, passed) in self._stabilise().items():
                if stiffer is None:
                    reason += f"; toward {prior}: unstable even at λ = {step_lam:.3g}"
                    continue
                tried, why = self._screen(stiffer, check, step_lam, rms_old, rms_integrator)
                if why is not None:
                    reason += (f"; stable at λ = {step_lam:.3g} toward {prior}, but "
                               f"{'it loses to the integrator' if why is _LOSES else why}")
                elif best is None or tried["residual_rms"] < best[0]["residual_rms"]:
                    best = ({**tried, "stability": passed}, step_lam, prior)
            if best is not None:
                tried, step_lam, prior = best
                self._current = tried["filter"]
                self._stable = (prior, step_lam)
                return Decision(index, True, f"published, stabilised at λ = {step_lam:.3g} "
                                             f"toward {prior}: {tried['residual_rms']:.4g} vs "
                                             f"{rms_old:.4g} RMS on the newest block (the "
                                             f"tuned filter: {reason})", **tried,
                                solve_s=time.perf_counter() - t0)
        return Decision(index, False, reason, **result, solve_s=time.perf_counter() - t0)

    def _stabilise(self) -> dict[str, tuple[Filter | None, float, Stability | None]]:
        """For each prior, the least-regularised filter that passes the stability check
        (:func:`aopredict.stability.least_regularised_stable`, from that prior's tuned λ):
        ``{prior: (filter or None, λ, its check)}``. The prior published last time is tried
        first at its λ (every :data:`STABILITY_LOWER_EVERY` blocks √10 below it first); both
        are searched when that fails, and after :data:`STABILITY_LOWER_EVERY` blocks anyway,
        so that a prior chosen once (say toward the integrator, where the stable λ leaves
        little gain) is not kept for good when the other would now do better."""
        total = self._short if self._window == "short" else self._sum  # the candidate's window
        # Counted in blocks, not by block index: a trainer behind decides on some blocks only.
        lower_first = self.n_blocks - self._lowered >= STABILITY_LOWER_EVERY
        if lower_first:
            self._lowered = self.n_blocks

        def solve_at(lam, prior):
            return self._make(solve(total, lam, None, prior=prior), regularization=lam,
                              n_train=total.n_rows, method=_method_name(lam, None, prior))

        def search(prior, remembered):
            return least_regularised_stable(
                lambda lam: solve_at(lam, prior), self._log_lam[self._window, prior],
                self.stability,
                remembered=remembered, bisections=STABILITY_BISECTIONS,
                lower_first=lower_first)

        if self._stable is None:
            self._explored = self.n_blocks
            return {prior: search(prior, None) for prior in PRIORS}
        prior, lam = self._stable
        found = {prior: search(prior, lam)}  # its bisection, if the remembered λ fails
        explore = self.n_blocks - self._explored >= STABILITY_LOWER_EVERY
        if explore or found[prior][0] is None or found[prior][1] > lam:
            self._explored = self.n_blocks
            found.update({other: search(other, None) for other in PRIORS if other != prior})
        return found

    def _screen(self, candidate: Filter, check: NormalEquations, lam, rms_old: float,
                rms_integrator: float) -> tuple[dict, str | None]:
        """Noise gain and DC gain (the daemon's, on the float32 matrix that would be
        published), then the held-out residual against the integrator and the filter in use.
        Returns the Decision fields and why it fails (None: it passes; :data:`_LOSES`: it
        loses to the integrator)."""
        rms_new = self._residual(check, candidate)
        published = published_matrix(candidate).astype(np.float64)
        with np.errstate(over="ignore", invalid="ignore"):
            gain = float(np.max(np.sum(published * published, axis=1)))
            dc = dc_gain(published, self.m, self.order)
        result = dict(lam=lam, residual_rms=rms_new, current_rms=rms_old, noise_gain=gain,
                      dc_gain=dc, filter=candidate)
        if not math.isfinite(rms_new):
            return result, "refused: held-out residual not finite"
        if not gain <= self.noise_gain_max:
            return result, (f"refused: noise gain {gain:.3g} above the limit "
                            f"{self.noise_gain_max:.3g}")
        if not dc <= self.dc_gain_max:
            return result, f"refused: DC gain {dc:.3g} above the limit {self.dc_gain_max:.3g}"
        if not rms_new < rms_integrator:
            return result, _LOSES
        if not rms_new <= rms_old * (1.0 + self.replace_margin):
            return result, (f"refused: not better than the filter in use on the newest block "
                            f"({rms_new:.4g} vs {rms_old:.4g} RMS, margin "
                            f"{100 * self.replace_margin:g}%)")
        return result, None

    def stability(self, filt: Filter) -> Stability:
        """:func:`aopredict.stability.check` of ``filt`` at this trainer's error margins,
        around its ``pol_delay`` (``max(1, lag)`` when unknown)."""
        pol_delay = self.pol_delay if self.pol_delay is not None else max(1.0, self.lag)
        return check_stability(filt, pol_delay, self.stability_delay_frames,
                               self.stability_gain)


#: Marks a candidate that loses to the integrator (:meth:`LiveTrainer._screen`).
_LOSES = "loses to the integrator"


# --- filter checks ---

def published_matrix(matrix) -> np.ndarray:
    """``matrix`` (or a Filter's, a local one's dense form) as the filter channel carries it:
    C-contiguous float32."""
    if isinstance(matrix, Filter):
        matrix = matrix.dense().matrix if matrix.is_local else matrix.matrix
    return np.ascontiguousarray(matrix, dtype=np.float32)


def dc_gain(matrix, m_in: int, order: int) -> float:
    """DC gain ``||Σ_j F_j||_2`` of a filter matrix (m_out, order·m_in).

    ``F_j`` is the m_out×m_in block of columns ``j·m_in … (j+1)·m_in`` (history frame j), so
    ``Σ_j F_j`` is the filter's response to a constant (static) input, and its spectral norm the
    largest RMS amplification of a static wavefront (1 for the integrator): the daemon's
    ``dc_gain_max`` check (``filter_dc_gain``, by power iteration).
    """
    a = np.asarray(matrix, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != int(m_in) * int(order):
        raise ValueError(f"expected a matrix (m_out, {int(order) * int(m_in)}), got {a.shape}")
    total = a.reshape(a.shape[0], int(order), int(m_in)).sum(axis=1)
    return float(np.linalg.norm(total, 2)) if total.size else 0.0


# --- normal-equation helpers ---

def _sum_runs(runs, m: int, order: int, lag: float) -> NormalEquations | None:
    """Normal equations of every complete row of runs of consecutive frames; None if none."""
    total = None
    with np.errstate(over="ignore", invalid="ignore"):  # the caller checks for finite sums
        for run in runs:
            start, stop = row_range(len(run), order, lag)
            if stop > start:
                total = _accumulate(total, normal_equations(run, m, order, lag, start, stop))
    return total


def _accumulate(total: NormalEquations | None, neq: NormalEquations,
                sign: float = 1.0) -> NormalEquations:
    """``total + sign·neq`` in place (a copy of ``neq`` when ``total`` is None)."""
    if total is None:
        if sign != 1.0:
            raise ValueError("cannot subtract from nothing")
        return replace(neq, gram=neq.gram.copy(), cross=neq.cross.copy(),
                       target_power=neq.target_power.copy())
    op = np.add if sign > 0 else np.subtract
    op(total.gram, neq.gram, out=total.gram)
    op(total.cross, neq.cross, out=total.cross)
    op(total.target_power, neq.target_power, out=total.target_power)
    total.n_rows += neq.n_rows if sign > 0 else -neq.n_rows
    return total


def _difference(a: NormalEquations, b: NormalEquations) -> NormalEquations:
    """``a - b`` as a new set of normal equations (rows of ``a`` not in ``b``)."""
    return _accumulate(_accumulate(None, a), b, -1.0)


def _finite(neq: NormalEquations) -> bool:
    return bool(np.isfinite(neq.gram).all() and np.isfinite(neq.cross).all()
                and np.isfinite(neq.target_power).all())


def _rms(neq: NormalEquations, matrix: np.ndarray) -> float:
    """Per-element RMS prediction error of ``matrix`` over the rows of ``neq``."""
    power = float(np.sum(neq.residual_power(matrix)))
    return math.sqrt(max(power, 0.0) / (neq.n_rows * neq.m_out))


# --- shared-memory glue ---

class RunSplitter:
    """Cuts telemetry rows into runs of consecutive frames that may be learned from.

    A run ends at a skipped WFS frame number (``tag``), at a frame holding NaN or Inf (dropped),
    and at a frame whose ``flags`` have a bit of ``invalid`` (default :data:`FRAME_INVALID`):
    such a frame and the ``skip_after`` telemetry frames after it are skipped (the live
    trainer's ``skip_after`` is ``order + ceil(lag)``: every lagged product of the flagged
    frame, and the frames the daemon's reset or gap handling may still have touched). A
    flagged frame inside a skipped stretch starts it again. The state (last tag, frames still to
    skip) carries over from one :meth:`split` call to the next.

    Parameters
    ----------
    skip_after : int
        Frames skipped after each invalid frame (≥ 0).
    last_tag : int, optional
        Tag of the frame before the first one split (None: unknown, no gap before it).
    invalid : int
        Flag bits that make a frame invalid.

    Attributes
    ----------
    invalid_frames : int
        Frames seen with an invalid flag.
    skipped_frames : int
        Frames not passed on because of flags: the invalid frames and those skipped after them.
    nonfinite_frames : int
        Frames dropped for a NaN or Inf value (outside the skipped stretches).
    """

    def __init__(self, skip_after: int = 0, last_tag: int | None = None,
                 invalid: int = FRAME_INVALID):
        if int(skip_after) < 0:
            raise ValueError(f"skip_after must be ≥ 0, got {skip_after}")
        self.skip_after, self.invalid = int(skip_after), int(invalid)
        self.last_tag = None if last_tag is None else int(last_tag)
        self.pending = 0  # frames still to skip
        self._gap = False  # frames dropped at the end of the last call: the next run is broken
        self.invalid_frames = self.skipped_frames = self.nonfinite_frames = 0

    def frames_lost(self) -> None:
        """Frames were lost unseen (the ring overran): the next run is broken.

        A stretch still being skipped goes on: the lost frames may have been flagged too.
        """
        self.last_tag, self._gap = None, True

    def split(self, values, tags, flags=None) -> list:
        """Runs of the rows ``values`` (k, m) with WFS frame numbers ``tags`` (k,) and telemetry
        ``flags`` (k,; None: all valid).

        Returns
        -------
        list of (ndarray, bool)
            ``(run, broken)``: frames of one run (views of ``values``) and whether a gap (a
            skipped tag, a dropped NaN/Inf frame, skipped invalid frames) precedes it.
        """
        tags = np.asarray(tags, dtype=np.int64)
        if len(tags) != len(values):
            raise ValueError(f"{len(values)} rows but {len(tags)} tags")
        finite = np.isfinite(values).all(axis=1)
        if flags is None:
            bad = np.zeros(len(values), dtype=bool)
        else:
            flags = np.asarray(flags).astype(np.uint64)
            if len(flags) != len(values):
                raise ValueError(f"{len(values)} rows but {len(flags)} flags")
            bad = (flags & np.uint64(self.invalid)) != 0
        runs = []
        previous, gap, start = self.last_tag, self._gap, None
        for i in range(len(values)):
            tag = int(tags[i])
            if bad[i]:
                self.invalid_frames += 1
                self.pending = self.skip_after + 1  # this frame and skip_after after it
            follows = previous is None or tag == previous + 1
            previous = tag
            drop = self.pending > 0 or not finite[i]
            if drop or not follows:
                if start is not None:
                    runs.append((values[start:i], gap))
                    start, gap = None, False
                gap = gap or not follows
            if self.pending > 0:
                self.pending -= 1
                self.skipped_frames += 1
                gap = True
            elif not finite[i]:
                self.nonfinite_frames += 1
                gap = True
            elif start is None:
                start = i
        if start is not None:
            runs.append((values[start:], gap))
            gap = False
        self._gap = gap
        self.last_tag = previous
        return runs


def feed_telemetry(trainer: LiveTrainer, splitter: RunSplitter, values, tags, flags=None,
                   on_decision: Callable[[Decision], None] | None = None) -> list[Decision]:
    """Feed telemetry rows to ``trainer``: the runs of :meth:`RunSplitter.split`, the sequence
    broken before each run that follows a gap. What :func:`run_live` does with each read.

    ``on_decision`` (if given) gets each :class:`Decision` as soon as it is made, before the
    next frames are added; all of them are also returned.
    """
    decisions = []
    for run, broken in splitter.split(values, tags, flags):
        if broken:
            trainer.break_sequence()
        for decision in trainer.add(run):
            if on_decision is not None:
                on_decision(decision)
            decisions.append(decision)
    return decisions


def contiguous_runs(values: np.ndarray, tags: np.ndarray, last_tag: int | None, flags=None,
                    skip_after: int = 0):
    """Split telemetry rows into runs of consecutive, finite, valid frames (one
    :meth:`RunSplitter.split` from a fresh state; see :class:`RunSplitter`).

    Parameters
    ----------
    values : ndarray (k, m)
        POL frames as read.
    tags : ndarray (k,)
        The WFS frame number each row answers (telemetry ``tag``).
    last_tag : int or None
        Tag of the last frame fed before these (None: unknown, the first run starts a sequence).
    flags : ndarray (k,), optional
        Telemetry ``flags``; frames with a :data:`FRAME_INVALID` bit and the ``skip_after``
        frames after each are skipped.
    skip_after : int
        See ``flags``.

    Returns
    -------
    list of (ndarray, bool)
        ``(run, broken)``: frames of one run and whether a gap (a skipped tag, a dropped
        NaN/Inf frame, skipped invalid frames) precedes it.
    """
    return RunSplitter(skip_after, last_tag).split(values, tags, flags)


def _stopper(stop) -> Callable[[], bool]:
    if stop is None:
        return lambda: False
    if hasattr(stop, "is_set"):
        return stop.is_set
    return stop


def _status(core, loop: str) -> dict:
    """The daemon's latest status values by name."""
    status = read_status(loop, core)
    if status is None:
        raise RuntimeError(f"loop {loop!r}: no status frame from the daemon (is it running?)")
    return status


def _status_pol_delay(status: dict, loop: str) -> float:
    """The daemon's POL delay from its status, or RuntimeError if it does not say."""
    value = status.get("pol_delay")
    if value is None or not (math.isfinite(value) and value >= 1):
        raise RuntimeError(
            f"loop {loop!r}: the daemon's status stream has no pol_delay"
            + ("" if value is None else f" (it reads {value:g})")
            + ": every published filter must carry the POL delay of the telemetry it was "
              "trained on, and a daemon that does not report it cannot check it (an older "
              "aopredict-rtc?); refusing to start")
    return float(value)


def _filter_in_use(core, loop, m_out, m_in, order, lag, pol_delay, log) -> tuple[Filter, int]:
    """The filter on the channel and its generation; the identity and 0 if none was published or
    the channel's filter was trained for another lag or POL delay (the daemon refuses it). Whether
    the daemon applies it is followed in the telemetry (its ``aux``, :func:`run_live`)."""
    identity = Filter.identity(m_out, order, lag, m_extra=m_in - m_out)
    try:
        consumer = core.FilterConsumer(loop, m_out, m_in, order, lag=lag, pol_delay=pol_delay)
        got = consumer.poll()
    except (ValueError, RuntimeError) as exc:
        log(f"cannot read the published filter ({exc}); judging against the integrator")
        got, consumer = None, None
    if got is None:
        if consumer is not None and getattr(consumer, "last_reject", ""):
            log(f"the published filter is not one the daemon takes ({consumer.last_reject}); "
                f"judging against the integrator")
        return Filter(identity.matrix, order, lag, pol_delay=pol_delay, loop=loop), 0
    generation, matrix = got
    log(f"filter on the channel: generation {generation}")
    return Filter(np.asarray(matrix, dtype=np.float64), order, lag, pol_delay=pol_delay,
                  loop=loop), int(generation)


def run_live(loop: str, *, lag: float | None = None, interval_s: float = 1.0,
             average: int = AVERAGE, window_s: float = WINDOW_S,
             short_window_s: float | None = None, noise_gain_max: float = NOISE_GAIN_MAX,
             dc_gain_max: float = DC_GAIN_MAX,
             save_dir=None, duration_s: float | None = None,
             log: Callable[[str], None] = print, stop=None, poll_s: float = 0.01, core=None,
             backlog: bool = False, stability_delay_frames: float = DELAY_ERROR_FRAMES,
             stability_gain: float = GAIN_ERROR, identify_s: float = IDENTIFY_WINDOW_S,
             interaction_matrix=None, neighbourhood: float | None = None, positions=None,
             retune_every: int | None = None,
             replace_margin: float = REPLACE_MARGIN) -> dict:
    """Train on loop ``loop``'s telemetry and publish checked filters until stopped.

    Parameters
    ----------
    loop : str
        Loop name: segments ``aopredict.<loop>.{telemetry,status,filter}``.
    lag : float, optional
        Prediction lag in frames; default the daemon's (status ``lag``). Another lag than the
        daemon's is refused (RuntimeError): the daemon would refuse every filter.
    interval_s : float
        Seconds of telemetry per block, i.e. between solves.
    average : int
        Block filters averaged into a candidate (§3.3).
    window_s : float
        Seconds of telemetry summed for a solve.
    short_window_s : float, optional
        Seconds of the short window tried beside it (:data:`SHORT_WINDOW_S` by default; 0:
        none).
    noise_gain_max : float
        Largest ΣF² of any output row of a published filter (the daemon refuses filters above
        its own ``noise_gain_max``, default 50: keep this at most that).
    dc_gain_max : float
        Largest DC gain ``||Σ_j F_j||_2`` of a published filter (likewise, the daemon's
        ``dc_gain_max``, default 4).
    save_dir : path, optional
        Write each published filter to ``save_dir/filter_<generation>.fits``.
    duration_s : float, optional
        Stop after this many seconds.
    log : callable
        Receives one line per decision.
    stop : threading.Event or callable, optional
        Stop when set (or when it returns True).
    poll_s : float
        Sleep between reads of the telemetry ring, in seconds.
    core : module, optional
        The ``aopredict._core`` module (for tests).
    backlog : bool
        Also train on the frames already in the ring (default: only frames from now on, as
        the backlog may hold a start-up transient).
    stability_delay_frames, stability_gain : float
        Model errors a published filter must be stable under (:class:`LiveTrainer`).
    identify_s : float
        With the daemon's probe on (status ``probe_rms`` > 0): seconds of consecutive valid
        telemetry per identification of the true delay and optical gain
        (:class:`~aopredict.rtc.identifier.LiveIdentifier`); each is logged, with a warning
        when the delay differs from ``pol_delay`` by more than 0.2 frame.
    interaction_matrix : array_like (n_wfs, n_act), optional
        The daemon's IM, for the identification (the identity by default: zonal).
    neighbourhood : float, optional
        Train local filters of this radius [pitches] (§5.2,
        :class:`~aopredict.rtc.local_trainer.LocalLiveTrainer`); needs ``positions``. They
        are published in their dense form (the daemon applies dense filters).
    positions : array_like (m_in, 2) or path, optional
        The telemetry elements' coordinates in pitch units, with ``neighbourhood`` (or a
        ``.npy`` / FITS file of them, :func:`aopredict.telemetry_files.read_positions`).
    retune_every : int, optional
        With ``neighbourhood``: decisions between tunings (default
        :data:`~aopredict.rtc.local_trainer.RETUNE_EVERY`).
    replace_margin : float
        See :class:`LiveTrainer`.

    Returns
    -------
    dict
        ``blocks``, ``published``, ``refused``, ``lost_frames``, ``breaks``, ``generation``,
        ``invalid_frames`` (telemetry frames flagged :data:`FRAME_INVALID`),
        ``skipped_frames`` (those and the ``order + ceil(lag)`` frames after each, not learned
        from), ``pol_delay``, ``identifications`` (one dict per identification:
        ``delay_frames``, ``delay_uncertainty``, ``gain``, ``gain_uncertainty``).

    Notes
    -----
    Only reads the telemetry and status streams; the filter channel is the only segment
    written. The filter channel must exist (the daemon creates it); its m_out, m_in, order are
    the filter's shape, and the first m_in telemetry values (POL w) are the filter's inputs.
    The status stream must report the daemon's ``pol_delay``: each filter is published with
    the trainer's lag and that POL delay, and the saved files record both and the loop name.
    The first candidate is judged against the filter the channel holds (the identity if none,
    or if it was trained for another lag or POL delay).

    A thread of its own drains the telemetry ring into a queue (:class:`_Drain`) while the
    solves run, so that a solve longer than the ring (8.2 s at 1 kHz) loses no frame; the
    queue keeps at most :data:`BACKLOG_S` seconds (older frames are counted lost).

    Cost per block, on a 2-core VM with one BLAS thread: m=100, order 12 (q=1200) about 0.05 s
    of normal equations and 0.5 s of tuning, refit and checks; m=404, order 12 (q=4848) about
    1 s and 20 s: not real time at 1-s blocks (frames keep arriving in the 8192-slot ring
    during a solve; beyond 8 s at 1 kHz they are counted lost and the sequence broken).
    Run the trainer with a BLAS limited to the cores the daemon does not use (e.g.
    ``OPENBLAS_NUM_THREADS=1``): a multi-threaded BLAS competing for the cores with other
    busy processes (a spinning daemon) was ten times slower here.
    """
    if core is None:
        from .. import _core as core
    try:
        info = core.shm_inspect(f"aopredict.{loop}.filter")
    except (ValueError, RuntimeError, OSError) as exc:
        raise RuntimeError(f"loop {loop!r}: no filter channel ({exc}); is the daemon "
                           f"running?") from exc
    if not info.get("valid", False):
        raise RuntimeError(f"loop {loop!r}: no valid filter channel: {info.get('error', info)}")
    m_out, m_in, order = int(info["m_out"]), int(info["m_in"]), int(info["order"])
    if m_out != m_in:
        raise RuntimeError(f"the live trainer predicts its own inputs; the filter channel has "
                           f"m_out={m_out}, m_in={m_in}")
    status = _status(core, loop)
    pol_delay = _status_pol_delay(status, loop)
    daemon_lag = status.get("lag")
    if lag is None:
        lag = daemon_lag
    elif daemon_lag is not None and daemon_lag > 0 and float(lag) != float(daemon_lag):
        raise RuntimeError(f"loop {loop!r}: --lag {float(lag):g} differs from the daemon's lag "
                           f"{daemon_lag:g}: the daemon refuses filters trained for another lag")
    lag = float(lag)
    if int(status.get("order", order)) != order:
        log(f"warning: status order {status['order']:g} differs from the filter channel's "
            f"{order}; using {order}")
    rate_hz = status["rate_hz"] if status.get("rate_hz", 0) > 0 else 1000.0
    telemetry = core.ShmReader(loop, "telemetry")
    if telemetry.n < m_in:
        raise RuntimeError(f"telemetry frames hold {telemetry.n} values, fewer than m_in={m_in}")
    identifier = _identifier(status, telemetry.n, m_in, pol_delay, rate_hz, identify_s,
                             interaction_matrix, log)
    publisher = core.FilterPublisher(loop, m_out, m_in, order, attach=True)
    current, current_generation = _filter_in_use(core, loop, m_out, m_in, order, lag, pol_delay, log)
    settings = dict(rate_hz=rate_hz, block_s=interval_s,
                    window_blocks=max(MIN_TRAIN_BLOCKS, int(round(window_s / interval_s))),
                    short_window_blocks=_short_blocks(short_window_s, window_s, interval_s),
                    average=average, noise_gain_max=noise_gain_max, dc_gain_max=dc_gain_max,
                    pol_delay=pol_delay, loop=loop, current=current,
                    stability_delay_frames=stability_delay_frames,
                    stability_gain=stability_gain, replace_margin=replace_margin)
    if neighbourhood is not None:
        from .local_trainer import RETUNE_EVERY, LocalLiveTrainer

        if positions is None:
            raise ValueError("a local live trainer (neighbourhood) needs the elements' "
                             "positions")
        if isinstance(positions, (str, os.PathLike)):
            from ..telemetry_files import read_positions

            positions = read_positions(positions, m_in)
        trainer = LocalLiveTrainer(m_in, order, lag, positions=positions, radius=neighbourhood,
                                   retune_every=RETUNE_EVERY if retune_every is None
                                   else retune_every, **settings)
    elif positions is not None or retune_every is not None:
        raise ValueError("positions and retune_every are for a local live trainer: give "
                         "neighbourhood")
    else:
        trainer = LiveTrainer(m_in, order, lag, **settings)
    trainer.latest_only = True  # behind after a long solve: decide on the newest block only
    # The daemon returns to the identity when no filter came for trainer_max_age_s: publish the
    # filter in use again at a third of that, so that a trainer with nothing better is not silent.
    max_age_s = float(status.get("trainer_max_age_s", 0.0) or 0.0)
    heartbeat_s = max_age_s / 3 if max_age_s > 0 else None
    if save_dir is not None:
        os.makedirs(save_dir, exist_ok=True)
    log(f"live training on loop {loop!r}: m={m_in} order={order} lag={lag:g} frames, "
        f"pol_delay={pol_delay:g} frames, {trainer.block_frames} frames per block, window "
        f"{trainer.window_blocks} blocks, average {average}, noise gain <= {noise_gain_max:g}, "
        f"DC gain <= {dc_gain_max:g}, stable under ±{stability_delay_frames:g} frame and "
        f"±{100 * stability_gain:g}% gain"
        + ("" if neighbourhood is None else
           f", local filters of radius {float(neighbourhood):g} pitches "
           f"({len(trainer.systems)} patches, {trainer.hoods.mean_size:.1f} neighbours per "
           f"output)"))

    stopped = _stopper(stop)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    counts = dict(blocks=0, published=0, refused=0, lost_frames=0, breaks=0,
                  invalid_frames=0, skipped_frames=0, generation=publisher.generation,
                  pol_delay=pol_delay, identifications=[])
    # The last filter published, its generation, since when, and whether the daemon was seen
    # applying it (the telemetry's aux is the generation in use).
    in_use = {"filter": trainer.current, "generation": current_generation,
              "since": time.monotonic(), "seen": False}
    identity = Filter(Filter.identity(m_out, order, lag, m_extra=m_in - m_out).matrix, order, lag,
                      pol_delay=pol_delay, loop=loop)
    # Each flagged frame is skipped with the frames whose lagged products reach it.
    splitter = RunSplitter(skip_after=order + math.ceil(lag))
    report = _Reporter(trainer, publisher, counts, in_use, splitter, save_dir, log)
    # By default start with the next frame: the ring's backlog may hold a start-up transient.
    cursor = (max(1, telemetry.frame_counter - telemetry.slots + 2) if backlog
              else telemetry.frame_counter + 1)
    drain = _Drain(telemetry, cursor, poll_s, int(round(BACKLOG_S * rate_hz)))
    drain.start()
    pending: collections.deque = collections.deque()
    try:
        while not stopped() and (deadline is None or time.monotonic() < deadline):
            if (heartbeat_s is not None and in_use["generation"] != 0
                    and time.monotonic() - in_use["since"] > heartbeat_s):
                report.republish()
            if not pending:  # everything queued, consecutive chunks as one: a trainer that
                pending.extend(drain.take())  # is behind decides on the newest block only
            if not pending:
                time.sleep(poll_s)
                continue
            item = pending.popleft()
            if isinstance(item, int):  # frames lost: overwritten in the ring, or dropped
                counts["lost_frames"] += item
                splitter.frames_lost()
                continue
            frames, meta = item
            values = np.asarray(frames)[:, :m_in]
            flags = meta[:, META_FLAGS] if meta.shape[1] > META_FLAGS else None
            if identifier is not None:
                for found in identifier.add(frames, meta[:, META_FRAME], flags):
                    counts["identifications"].append(dict(
                        delay_frames=found.delay_frames,
                        delay_uncertainty=found.delay_uncertainty,
                        gain=found.gain, gain_uncertainty=found.gain_uncertainty))
                    log(f"identified: {found.describe()} (pol_delay {pol_delay:g})")
                    warning = identifier.warning(found)
                    if warning:
                        log(warning)
            feed_telemetry(trainer, splitter, values, meta[:, META_TAG], flags, report)
            counts["invalid_frames"] = splitter.invalid_frames
            counts["skipped_frames"] = splitter.skipped_frames
            _follow_daemon(int(meta[-1, META_AUX]), in_use, identity, trainer, counts, log,
                           float(meta[-1, META_TIME_NS]) * 1e-9)
    finally:
        drain.stop()
    counts["lost_frames"] += drain.pending_lost() + sum(i for i in pending if isinstance(i, int))
    counts["breaks"] = trainer.n_breaks
    counts["generation"] = publisher.generation
    return counts


#: Seconds of telemetry the drain thread keeps while the trainer is busy.
BACKLOG_S = 30.0


class _Drain:
    """Reads the telemetry ring in a thread of its own (:func:`run_live`) and queues, in
    order, ``(frames, meta)`` chunks and the counts of frames lost between them (ints).

    The thread only reads the ring; while the trainer solves (numpy releases the GIL in its
    linear algebra) it keeps reading every ``poll_s``. The queue holds at most
    ``max_frames`` frames: beyond, the oldest chunks are dropped and counted lost."""

    def __init__(self, telemetry, cursor: int, poll_s: float, max_frames: int):
        self._telemetry, self._cursor, self._poll_s = telemetry, int(cursor), float(poll_s)
        self._max_frames = max(1, int(max_frames))
        self._queue: collections.deque = collections.deque()
        self._frames = 0  # frames queued
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="telemetry-drain", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stopping.set()
        self._thread.join()

    def take(self) -> list:
        """Every queued item, oldest first, runs of frame chunks joined into one; re-raises an
        error of the reading thread once the queue is empty."""
        with self._lock:
            items, self._queue, self._frames = list(self._queue), collections.deque(), 0
        if items:
            out: list = []  # ints, and lists of consecutive (frames, meta) chunks
            for item in items:
                if isinstance(item, int) or not out or isinstance(out[-1], int):
                    out.append(item if isinstance(item, int) else [item])
                else:
                    out[-1].append(item)
            return [o if isinstance(o, int) else
                    (np.concatenate([f for f, _ in o]), np.concatenate([m for _, m in o]))
                    for o in out]
        if self._error is not None:
            raise RuntimeError(f"reading the telemetry ring failed: {self._error}") \
                from self._error
        return []

    def pending_lost(self) -> int:
        """Frames lost that were queued but not taken (at the end)."""
        with self._lock:
            return sum(item for item in self._queue if isinstance(item, int))

    def _put(self, item) -> None:
        with self._lock:
            self._queue.append(item)
            if isinstance(item, int):
                return
            self._frames += len(item[0])
            dropped = 0
            while self._frames > self._max_frames:
                old = self._queue.popleft()
                if isinstance(old, int):
                    dropped += old
                    continue
                cut = min(len(old[0]), self._frames - self._max_frames)  # its oldest rows
                self._frames -= cut
                dropped += cut
                if cut < len(old[0]):
                    self._queue.appendleft((old[0][cut:], old[1][cut:]))
            if dropped:
                self._queue.appendleft(dropped)

    def _run(self) -> None:
        telemetry, slots = self._telemetry, self._telemetry.slots
        try:
            while not self._stopping.is_set():
                newest = telemetry.frame_counter
                if newest < self._cursor:
                    self._stopping.wait(self._poll_s)
                    continue
                oldest_safe = newest - slots + 2
                if self._cursor < oldest_safe:  # fell behind by more than the ring
                    self._put(oldest_safe - self._cursor)
                    self._cursor = oldest_safe
                frames, meta = telemetry.read_range(self._cursor, newest)
                meta = np.asarray(meta)
                if len(frames) == 0:
                    self._stopping.wait(self._poll_s)
                    continue
                first = int(meta[0, META_FRAME])
                if first > self._cursor:  # overwritten while we read
                    self._put(first - self._cursor)
                self._cursor = int(meta[-1, META_FRAME]) + 1
                self._put((np.asarray(frames), meta))
                self._stopping.wait(self._poll_s)
        except BaseException as exc:  # noqa: BLE001 - handed to the main thread
            self._error = exc


def _short_blocks(short_window_s: float | None, window_s: float, interval_s: float):
    """LiveTrainer's short_window_blocks: None (its default), or 0 when the short window is
    off or not shorter than the window."""
    if short_window_s is None:
        return None
    if not (math.isfinite(short_window_s) and short_window_s >= 0):
        raise ValueError(f"short_window_s must be a finite number ≥ 0, got {short_window_s!r}")
    blocks = int(round(short_window_s / interval_s))
    window = max(MIN_TRAIN_BLOCKS, int(round(window_s / interval_s)))
    if blocks and not MIN_TRAIN_BLOCKS <= blocks < window:
        raise ValueError(f"short_window_s = {short_window_s:g} s is {blocks} blocks: it must be "
                         f"0 or {MIN_TRAIN_BLOCKS}–{window - 1} blocks (shorter than window_s)")
    return blocks


def _identifier(status: dict, width: int, n_wfs: int, pol_delay: float, rate_hz: float,
                identify_s: float, interaction_matrix, log) -> LiveIdentifier | None:
    """A :class:`LiveIdentifier` when the daemon's probe is on, else None (logged why)."""
    if not status.get("probe_rms", 0.0) > 0:
        return None
    n_act, odd = divmod(width - n_wfs, 2)
    if odd or n_act < 1:
        log(f"identification off: telemetry frames of {width} values do not hold POL "
            f"({n_wfs}), command and probe")
        return None
    if not (math.isfinite(identify_s) and identify_s > 0):
        raise ValueError(f"identify_s must be > 0, got {identify_s}")
    try:
        made = LiveIdentifier(n_wfs, n_act, pol_delay, int(round(identify_s * rate_hz)),
                              interaction_matrix, invalid_flags=FRAME_INVALID)
    except ValueError as exc:
        log(f"identification off: {exc}")
        return None
    log(f"probe on ({status['probe_rms']:g} RMS): delay and gain identified every "
        f"{identify_s:g} s of valid telemetry")
    return made


def _follow_daemon(generation: int, in_use: dict, identity: Filter, trainer: LiveTrainer,
                   counts: dict, log, frame_s: float | None = None) -> None:
    """Judge against what the daemon applies: when the telemetry says generation 0 while the
    trainer believes a published filter is in use (the daemon reverted to the identity, or never
    adopted the channel's filter), candidates are judged against the integrator again.

    ``frame_s`` is the telemetry frame's time (CLOCK_MONOTONIC, s; None or 0: now): a frame
    made before the publication (read late, from a backlog) says nothing of it."""
    made = frame_s if frame_s else time.monotonic()
    if generation != 0 and generation == in_use["generation"]:
        in_use["seen"] = True
    elif (generation == 0 and in_use["generation"] != 0
          and (in_use["seen"] or made - in_use["since"] > 2.0)):
        log(f"the daemon applies generation 0, not {in_use['generation']} (reverted, or it did "
            f"not adopt it): judging against the integrator")
        trainer.set_current(identity)
        in_use.update(filter=identity, generation=0, since=time.monotonic(), seen=False)
        counts["reverts_seen"] = counts.get("reverts_seen", 0) + 1


class _Reporter:
    """Publishes a passing candidate, counts and logs each decision (the periodic report).

    If publishing fails the trainer goes back to judging against the filter still in use.
    Each line ends with the telemetry frames skipped as invalid since the previous line.
    """

    def __init__(self, trainer: LiveTrainer, publisher, counts: dict, in_use: dict,
                 splitter: RunSplitter, save_dir, log):
        self.trainer, self.publisher, self.counts, self.in_use = trainer, publisher, counts, in_use
        self.splitter, self.save_dir, self.log = splitter, save_dir, log
        self._seen = (0, 0)  # (invalid, skipped) at the last line

    def _skipped(self) -> str:
        invalid, skipped = self.splitter.invalid_frames, self.splitter.skipped_frames
        new_invalid, new_skipped = invalid - self._seen[0], skipped - self._seen[1]
        self._seen = (invalid, skipped)
        if not new_skipped:
            return ""
        return (f" [skipped {new_skipped} frames: {new_invalid} flagged invalid and the "
                f"{new_skipped - new_invalid} after them; {skipped} in all]")

    def __call__(self, decision: Decision) -> None:
        counts, trainer = self.counts, self.trainer
        counts["blocks"] += 1
        if not decision.published:
            if decision.filter is not None:
                counts["refused"] += 1
            self.log(f"block {decision.block}: {decision.reason}{self._skipped()}")
            return
        filt = decision.filter
        try:
            generation = self.publisher.publish(published_matrix(filt), lag=trainer.lag,
                                                pol_delay=counts["pol_delay"])
        except (ValueError, RuntimeError) as exc:
            trainer.set_current(self.in_use["filter"])
            self.log(f"block {decision.block}: publish failed: {exc}{self._skipped()}")
            return
        self.in_use.update(filter=filt, generation=generation, since=time.monotonic(), seen=False)
        counts["published"] += 1
        counts["generation"] = generation
        window = ("" if decision.window_blocks is None else
                  f" window_blocks={decision.window_blocks}")
        self.log(f"generation={generation} method={filt.method} lambda={decision.lam:.3g}"
                 f"{window} "
                 f"residual_nm={decision.residual_rms:.4g} (in use {decision.current_rms:.4g}) "
                 f"noise_gain={decision.noise_gain:.3g} dc_gain={decision.dc_gain:.3g} "
                 f"solve_s={decision.solve_s:.3f}{self._skipped()}")
        if self.save_dir is not None:
            filt.save(os.path.join(self.save_dir, f"filter_{generation:06d}.fits"),
                      overwrite=True)


    def republish(self) -> None:
        """Publish the filter in use again (a heartbeat for the daemon's trainer_max_age_s)."""
        try:
            generation = self.publisher.publish(published_matrix(self.in_use["filter"]),
                                                lag=self.trainer.lag,
                                                pol_delay=self.counts["pol_delay"])
        except (ValueError, RuntimeError) as exc:
            self.log(f"heartbeat publish failed: {exc}")
            self.in_use["since"] = time.monotonic()
            return
        self.in_use.update(generation=generation, since=time.monotonic(), seen=False)
        self.counts["republished"] = self.counts.get("republished", 0) + 1
        self.counts["generation"] = generation


# --- command line ---

def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``aopredict train --live`` (``--live`` itself is the caller's)."""
    parser.add_argument("--loop", required=True, help="loop name (segments aopredict.<loop>.*)")
    add_group_argument(parser)
    parser.add_argument("--lag", type=float, default=None,
                        help="prediction lag in frames (default: the daemon's)")
    parser.add_argument("--interval-s", type=float, default=1.0,
                        help="seconds of telemetry per block, between solves (default 1)")
    parser.add_argument("--average", type=int, default=AVERAGE,
                        help=f"block filters averaged into a candidate (default {AVERAGE})")
    parser.add_argument("--window-s", type=float, default=WINDOW_S,
                        help=f"seconds of telemetry per solve (default {WINDOW_S:g})")
    parser.add_argument("--short-window-s", type=float, default=SHORT_WINDOW_S,
                        help=f"seconds of the recent telemetry tried as a training window "
                             f"beside --window-s, kept when it predicts better (changing "
                             f"turbulence; default {SHORT_WINDOW_S:g}, 0: none)")
    parser.add_argument("--noise-gain-max", type=float, default=NOISE_GAIN_MAX,
                        help=f"largest ΣF² of a published filter row (default "
                             f"{NOISE_GAIN_MAX:g}; the daemon refuses filters above its own "
                             f"noise_gain_max)")
    parser.add_argument("--dc-gain-max", type=float, default=DC_GAIN_MAX,
                        help=f"largest DC gain ||Σ_j F_j||_inf of a published filter (default "
                             f"{DC_GAIN_MAX:g}; the daemon refuses filters above its own "
                             f"dc_gain_max)")
    parser.add_argument("--stability-delay-frames", type=float, default=DELAY_ERROR_FRAMES,
                        help=f"delay error a published filter must stay stable under, frames "
                             f"(default {DELAY_ERROR_FRAMES:g}; 0 with --stability-gain 0: "
                             f"no check)")
    parser.add_argument("--stability-gain", type=float, default=GAIN_ERROR,
                        help=f"relative optical-gain error likewise (default {GAIN_ERROR:g})")
    parser.add_argument("--identify-s", type=float, default=IDENTIFY_WINDOW_S,
                        help=f"with the daemon's probe on: seconds of telemetry per "
                             f"identification of the delay and gain (default "
                             f"{IDENTIFY_WINDOW_S:g})")
    parser.add_argument("--interaction", default=None,
                        help="the daemon's interaction matrix (FITS, n_wfs x n_act), for the "
                             "identification (default: identity, zonal)")
    parser.add_argument("--neighbourhood", type=float, default=None, metavar="R",
                        help="train local filters (§5.2): each element predicted from those "
                             "within R pitches (needs --positions)")
    parser.add_argument("--positions", default=None, metavar="FILE",
                        help="with --neighbourhood: (m, 2) .npy or FITS array of the elements' "
                             "(x, y) in pitch units")
    parser.add_argument("--retune-every", type=int, default=None, metavar="N",
                        help="with --neighbourhood: decisions between tunings of lambda, prior "
                             "and identity rows (default 10; refits at the tuned settings in "
                             "between)")
    parser.add_argument("--replace-margin", type=float, default=REPLACE_MARGIN,
                        help=f"a candidate may lose by this relative RMS to the filter in use "
                             f"on the newest block and still replace it (default "
                             f"{REPLACE_MARGIN:g}; never to the integrator)")
    parser.add_argument("--save-dir", default=None,
                        help="write each published filter to DIR/filter_<generation>.fits")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")


def _read_matrix(path):
    """A FITS matrix (the primary HDU's data), or None."""
    if path is None:
        return None
    from astropy.io import fits
    try:
        with fits.open(path) as hdul:
            return np.array(hdul[0].data, dtype=np.float64)
    except (OSError, TypeError, ValueError) as exc:
        raise ValueError(f"--interaction {path}: not a readable FITS matrix ({exc})") from None


def main(args: argparse.Namespace) -> int:
    """Run :func:`run_live` from parsed :func:`add_arguments` options; SIGINT/SIGTERM stop it."""
    apply_group(args.group)
    try:
        with stop_on_signals() as stop:
            counts = run_live(args.loop, lag=args.lag, interval_s=args.interval_s,
                              average=args.average, window_s=args.window_s,
                              short_window_s=args.short_window_s,
                              noise_gain_max=args.noise_gain_max,
                              dc_gain_max=args.dc_gain_max, save_dir=args.save_dir,
                              stability_delay_frames=args.stability_delay_frames,
                              stability_gain=args.stability_gain,
                              identify_s=args.identify_s,
                              interaction_matrix=_read_matrix(args.interaction),
                              neighbourhood=args.neighbourhood, positions=args.positions,
                              retune_every=args.retune_every,
                              replace_margin=args.replace_margin,
                              duration_s=args.duration_s, stop=stop,
                              log=lambda line: print(line, flush=True))
    except (RuntimeError, ValueError) as exc:
        print(f"aopredict train --live: {exc}", flush=True)
        return 1
    print(f"stopped: {counts['blocks']} blocks, {counts['published']} published, "
          f"{counts['refused']} refused, {counts['lost_frames']} frames lost, "
          f"{counts['skipped_frames']} frames skipped ({counts['invalid_frames']} flagged "
          f"invalid), generation {counts['generation']}", flush=True)
    return 0
