"""Training of EOF predictive filters from pseudo-open-loop telemetry (paper §2–3)."""
from __future__ import annotations

import math
import numbers
import warnings

import numpy as np
import scipy.linalg
from tqdm.auto import tqdm

from .filter import Filter, average
from .gram import NormalEquations, data_matrix, normal_equations, penalty_weights, row_range
from .solve import PRIORS, solve, tikhonov_priors, truncated_path
from .telemetry import as_frames, join_inputs
from .tuning import search_lambda

#: Fraction of the most recent training rows held out to choose λ.
HOLDOUT_FRACTION = 0.2
#: Fewest training rows for ``regularization="auto"`` (it needs a held-out part).
MIN_ROWS_AUTO = 10
#: Predicted values on which λ is scored when there are more (a fixed random subset): the
#: held-out residual summed over them has the same minimum, at a fraction of the solve cost.
TUNING_OUTPUTS = 100
#: Search domain (log10) of the other sensors' penalty weight relative to the telemetry's.
INPUT_WEIGHT_RANGE = (-6.0, 6.0)
#: ``"auto"`` also tries a truncated SVD (§2.3) when the filter has at most this many
#: coefficients per output (order·m_in): one eigen-decomposition of the q×q Gram matrix per
#: evaluation, about 1 s at q = 1200 and 7 s at q = 2400 on the 2-core VM.
RANK_SEARCH_MAX_Q = 2500
#: Ranks tried: every rank up to RANK_ALL (a few lines of vibration or a few layers need
#: an exact count: 2 states per oscillator), then RANK_GRID steps of a geometric grid below q.
RANK_ALL = 32
RANK_GRID = 16
#: With other sensors, the truncated SVD's own search of their penalty weight (an
#: eigen-decomposition per weight tried) runs up to this q; above it, the weight that
#: Tikhonov toward zero chose is used.
RANK_WEIGHT_SEARCH_MAX_Q = 1500


#: The prior toward the frozen-flow predictor identified from the telemetry (fit's ``prior``).
FROZEN_FLOW = "frozen-flow"
#: With ``targets``: the prior toward the filter that predicts the telemetry itself.
TELEMETRY = "telemetry"


def fit(
    telemetry,
    *,
    order: int,
    lag: float,
    inputs=None,
    regularization="auto",
    prior: str = "auto",
    rank: int | None = None,
    blocks: int | None = None,
    solver: str = "gram",
    progress: bool = False,
    neighbourhood: float | None = None,
    positions=None,
    client=None,
    targets=None,
) -> Filter:
    """Train a predictive filter on telemetry.

    Parameters
    ----------
    telemetry : array (T, m_out)
        Pseudo-open-loop measurements, time first, one frame per row.
    order : int
        Frames in the history (the paper's n).
    lag : float
        Frames ahead to predict (δt/dt). A fractional lag interpolates the target linearly.
    inputs : array (T, p), optional
        Other sensors (sensor fusion, §3.5): they join the history but are not predicted.
    regularization : "auto" or float
        Tikhonov λ relative to the mean diagonal of ``DᵀD``; ``0`` for plain least squares.
        Coefficients of other sensors (``inputs``) are weighted by each sensor's own mean
        power instead, so λ does not depend on their units. ``"auto"`` fits on the oldest
        80% of the rows and scores on the most recent 20%: for each prior it picks λ (then,
        with inputs, the weight of the sensors' penalty) and, unless ``rank`` or ``prior`` is
        given and for at most :data:`RANK_SEARCH_MAX_Q` coefficients per output, the best
        rank of a truncated SVD (§2.3, with inputs at its own penalty weight); it keeps the
        candidate that scores best and refits it on all the rows. The integrator (:meth:`Filter.identity`) is scored
        on the same rows: when no fitted filter beats it, ``fit`` returns the identity
        filter (``method="identity"``) with a ``UserWarning`` saying why.
    prior : "auto", "zero", "integrator" or "frozen-flow"
        What the Tikhonov penalty pulls the filter toward (:func:`aopredict.solve.tikhonov`):
        zero (the paper's §2.4), or the integrator ``[I, 0, …, 0]``, so that with little or
        noisy data the filter stays near the integrator instead of near "predict nothing",
        or (``"frozen-flow"``, with ``positions`` and no ``neighbourhood``) the frozen-flow
        predictor identified on the training rows (:mod:`aopredict.flow_model`: the newest
        frame shifted by the dominant layer's velocity times the lag; §7.2's hybrid of EOF
        and a physical model; λ tuned as for the others with ``"auto"``). ``"auto"``: zero
        and the integrator are tried with ``regularization="auto"``, and the frozen flow too
        when ``positions`` are given (on the paper's 7-layer profile it gains 0.3–3% at 2–15 s
        of training, docs/paper.md); zero with a given λ. A rank needs ``"zero"`` (or
        ``"auto"``).
        With ``targets`` there is also ``"telemetry"``: toward the filter that predicts the
        telemetry itself (fit with ``"auto"`` on all the training rows, target value j from
        that filter's row j), the filter one would run without the targets. It has seen the
        held-out rows' telemetry, so their score favours it: a bias toward that baseline.
        ``"auto"`` tries it too (Gram solver).
    rank : int, optional
        Keep only the ``rank`` largest singular values of D (truncated SVD, §2.3). Other
        sensors' columns are scaled by their penalty weight first (each in units of its own
        power times the input weight: 1 with a given λ, searched with ``"auto"``; see
        :func:`aopredict.solve.truncated`).
    blocks : int, optional
        Fit one filter per block of T/blocks frames and average them (§3.3).
    solver : "gram" or "svd"
        ``"gram"`` accumulates ``DᵀD`` without holding D; ``"svd"`` is a float64 SVD of D,
        the reference.
    progress : bool
        Show a tqdm progress bar.
    neighbourhood : float, optional
        Train a **local filter** (§5.2): each output is predicted from the inputs within this
        radius R of it (pitches), at every delay (:mod:`aopredict.local_fit`; 2 is the
        documented default, :data:`aopredict.neighbourhood.DEFAULT_RADIUS`). λ and the prior
        are chosen per patch of outputs, and each output keeps the integrator row when its
        filter does not beat it held out. Needs ``positions``; not with ``inputs``, ``rank``,
        ``blocks`` or ``solver="svd"``.
    positions : array_like (m_out, 2), optional
        Element or actuator coordinates in pitch units, with ``neighbourhood`` (a local
        filter) or, without it, for the frozen-flow prior (on a unit grid), which
        ``prior="auto"`` then tries as well.
    client : distributed.Client, str or None
        With ``neighbourhood``: solve the patches on Dask (:mod:`aopredict.distributed_fit`):
        a client, a scheduler address, or ``"local"`` for a LocalCluster. None: in this
        process, unless ``telemetry`` is a dask array or an
        :class:`~aopredict.distributed_fit.NpyFrames` file, which get a LocalCluster.
    targets : array (T, k), optional
        Predict this instead of the telemetry (§2.5, §7.1): a quantity recorded only during
        training, frame for frame with ``telemetry``, for example a truth sensor in a science
        direction without a WFS. The filter maps the history of the telemetry (and
        ``inputs``) to ``targets`` ``lag`` frames ahead, and has ``m_out = k`` and
        ``targets=True``. ``k`` is at most the telemetry's width, and target value j is
        paired with telemetry value j: that is the integrator in target space
        (:meth:`Filter.identity`), which ``"auto"`` scores, shrinks toward and falls back to,
        as for the telemetry itself (for example the same modes or actuators in another
        direction). Not with ``neighbourhood`` or ``prior="frozen-flow"``.

    Returns
    -------
    Filter
        With ``method`` (one of :attr:`Filter.METHODS`), ``regularization``, ``rank`` and,
        with inputs, ``input_weight`` as chosen.
    """
    order = _positive_int(order, "order")
    lag = _lag(lag)
    if neighbourhood is not None:
        if targets is not None:
            raise ValueError("targets are predicted by dense filters: a local filter predicts "
                             "each output from its neighbours in the telemetry itself")
        return _fit_local(telemetry, order, lag, inputs, regularization, prior, rank, blocks,
                          solver, progress, neighbourhood, positions, client)
    if prior == FROZEN_FLOW and positions is None:
        raise ValueError("prior 'frozen-flow' needs the elements' positions")
    if positions is not None and prior not in (FROZEN_FLOW, "auto"):
        raise ValueError("positions without neighbourhood are for the frozen-flow prior: "
                         "give neighbourhood for a local filter, or prior 'frozen-flow' (or "
                         "'auto', which then tries it)")
    if positions is not None and prior == "auto" and (solver != "gram" or targets is not None
                                                      or not _is_auto(regularization)):
        raise ValueError("positions with prior 'auto' let it try the frozen-flow prior, which "
                         "needs regularization 'auto', the Gram solver and no targets")
    if client is not None:
        raise ValueError("client (Dask) trains local filters: give neighbourhood and positions")
    w, m_out = join_inputs(telemetry, inputs)
    n_frames, m_in = w.shape
    n_telemetry = m_out
    if targets is not None:
        targets = _targets(targets, n_frames, n_telemetry, prior)
        m_out = targets.shape[1]
    elif prior == TELEMETRY:
        raise ValueError("prior 'telemetry' is for targets: toward the telemetry's own filter")
    q = order * m_in
    if rank is not None:
        rank = _positive_int(rank, "rank")
        if rank > q:
            raise ValueError(f"rank must be at most order*m_in = {q}, got {rank}")
    auto, regularization = _tuning_settings(regularization, prior)
    if rank is not None and prior in ("integrator", FROZEN_FLOW, TELEMETRY):
        raise ValueError("a truncated SVD (rank) shrinks toward zero: prior must be "
                         "'zero' or 'auto' with a rank")
    if positions is not None:
        from .neighbourhood import positions_array

        positions = positions_array(positions, m_out)
    if solver not in ("gram", "svd"):
        raise ValueError(f'solver must be "gram" or "svd", got {solver!r}')
    if prior == FROZEN_FLOW and solver != "gram":
        raise ValueError("the frozen-flow prior is solved on the Gram path: solver 'gram'")
    if prior == TELEMETRY and solver != "gram":
        raise ValueError("the telemetry prior is solved on the Gram path: solver 'gram'")
    every = PRIORS + ((TELEMETRY,) if targets is not None and solver == "gram" else ()) + (
        (FROZEN_FLOW,) if positions is not None else ())
    priors = ("zero",) if rank is not None or (prior == "auto" and not auto) else (
        every if prior == "auto" else (prior,))
    n_blocks = 1 if blocks is None else _positive_int(blocks, "blocks")

    start, stop = row_range(n_frames, order, lag)
    needed = (MIN_ROWS_AUTO if auto else 1) * n_blocks
    if stop - start < needed:
        raise ValueError(
            f"too few frames: order={order} and lag={lag} need at least "
            f"{order + math.ceil(lag) + needed - 1} frames"
            f"{' for regularization=auto' if auto else ''}"
            f"{f' with blocks={n_blocks}' if n_blocks > 1 else ''}, got {n_frames}"
        )

    problem = _Problem(w, m_out, order, lag, solver, rank, n_telemetry, targets)
    if (FROZEN_FLOW in priors or TELEMETRY in priors) and not auto and regularization == 0:
        priors = ("zero",)  # no penalty: the prior does nothing (plain least squares)
    if TELEMETRY in priors:  # the filter one would run without the targets: all the rows
        problem.prior_matrices[TELEMETRY] = _telemetry_prior(w, n_telemetry, m_out, order, lag)
    if FROZEN_FLOW in priors:  # identified on the rows it is fit on (before the held-out)
        last = holdout_split(start, stop) if auto else stop
        try:
            problem.prior_matrices[FROZEN_FLOW] = _flow_prior(
                w[: last + math.ceil(lag)], m_out, positions, order, lag)
        except ValueError as exc:
            if prior == FROZEN_FLOW:
                raise
            # "auto": a candidate the data cannot give is not tried; the others are.
            warnings.warn(f"fit: the frozen-flow prior is not tried: {exc}", UserWarning,
                          stacklevel=2)
            priors = tuple(p for p in priors if p != FROZEN_FLOW)
    bar = tqdm(desc="fit", unit="solve", disable=None if progress and auto else True, leave=False)
    problem.tick = bar.update
    input_weight, chosen = 1.0, priors[0]
    fusion = m_in > n_telemetry
    kind = dict(m_telemetry=n_telemetry, targets=targets is not None)
    if auto:
        split = holdout_split(start, stop)
        problem.rank_search = rank is None and prior == "auto" and q <= RANK_SEARCH_MAX_Q
        try:
            candidates = problem.tune(start, split, stop, n_blocks, priors)
        finally:
            bar.close()
        _, regularization, input_weight, chosen, found_rank = min(candidates,
                                                                  key=lambda c: c[0])
        if found_rank is not None:  # a truncated SVD won
            rank = problem.rank = found_rank
        # The choice against the integrator, on the same held-out rows, over every output.
        score, integrator = problem.holdout(start, split, stop, n_blocks, regularization,
                                            input_weight, chosen)
        if not score < integrator:
            warnings.warn(
                f"fit: no trained filter beats the integrator on the held-out "
                f"{stop - split} most recent rows (best: prior {chosen!r}, λ = "
                f"{regularization:.3g}, residual {_ratio(score, integrator)} of the "
                f"integrator's); returning the identity filter", UserWarning, stacklevel=2)
            identity = Filter.identity(m_out, order, lag, m_extra=m_in - m_out)
            return Filter(identity.matrix, order, lag, n_train=stop - start, method="identity",
                          **kind)
    matrix = problem.fit_blocks(start, stop, n_blocks, regularization, input_weight, chosen)
    return Filter(
        matrix, order, lag, regularization=regularization, rank=rank, n_train=stop - start,
        method=_method_name(regularization, rank, chosen),
        input_weight=input_weight if fusion else None, **kind,
    )


def _targets(targets, n_frames: int, n_telemetry: int, prior: str) -> np.ndarray:
    """``targets`` checked against the telemetry (fit's ``targets``)."""
    if prior == FROZEN_FLOW:
        raise ValueError("the frozen-flow prior shifts the telemetry itself: it does not "
                         "predict other targets")
    y = np.ascontiguousarray(as_frames(targets, "targets"))
    if y.shape[0] != n_frames:
        raise ValueError(f"targets has {y.shape[0]} frames, telemetry has {n_frames}")
    if y.shape[1] > n_telemetry:
        raise ValueError(
            f"targets has {y.shape[1]} values per frame, more than the telemetry's "
            f"{n_telemetry}: target value j is paired with telemetry value j (the integrator "
            f"in target space, which fit scores and the real-time path starts with)")
    return y


def _fit_local(telemetry, order, lag, inputs, regularization, prior, rank, blocks, solver,
               progress, neighbourhood, positions, client) -> Filter:
    """fit(..., neighbourhood=R, positions=xy): checks, then :func:`local_fit.fit_local`."""
    from .local_fit import fit_local

    if neighbourhood is None or positions is None:
        raise ValueError("a local filter needs both neighbourhood (a radius in pitches) and "
                         "positions ((m_out, 2) in pitch units)")
    for name, value, default in (("inputs", inputs, None), ("rank", rank, None),
                                 ("blocks", blocks, None), ("solver", solver, "gram")):
        if (value is not None) if default is None else (value != default):
            raise ValueError(f"a local filter (neighbourhood) does not take {name}")
    auto, regularization = _tuning_settings(regularization, prior)
    if prior == FROZEN_FLOW:
        raise ValueError("a local filter shrinks toward zero or the integrator, not the frozen "
                         "flow (yet): prior 'auto', 'zero' or 'integrator'")
    w = _local_frames(telemetry)
    m_out = w.shape[1]
    if client is None and not isinstance(w, np.ndarray):
        client = "local"  # a dask array or a file: a LocalCluster by default
    start, stop = row_range(len(w), order, lag)
    needed = MIN_ROWS_AUTO if auto else 1
    if stop - start < needed:
        raise ValueError(f"too few frames: order={order} and lag={lag} need at least "
                         f"{order + math.ceil(lag) + needed - 1} frames for a local filter"
                         f"{' with regularization=auto' if auto else ''}, got {len(w)}")
    filt, summary = fit_local(w, m_out, order=order, lag=lag, positions=positions,
                              radius=neighbourhood, regularization=regularization,
                              prior=prior, progress=progress, client=client)
    if summary["identity_outputs"] == m_out:
        warnings.warn(f"fit: no output's local filter beats the integrator on the held-out "
                      f"rows; returning the integrator in local form", UserWarning,
                      stacklevel=3)
    return filt


def _local_frames(telemetry):
    """Telemetry for a local fit: a dask array as it is (its chunks are checked where they
    are read), float32 or float64 frames checked in blocks without a copy, anything else
    through :func:`~aopredict.telemetry.as_frames`."""
    from .distributed_fit import NpyFrames

    if isinstance(telemetry, NpyFrames):
        return telemetry
    if hasattr(telemetry, "dask") and hasattr(telemetry, "chunks"):
        if telemetry.ndim != 2 or telemetry.dtype.kind not in "iuf":
            raise ValueError(f"telemetry must be real frames (T, m), got a {telemetry.dtype} "
                             f"dask array of shape {telemetry.shape}")
        return telemetry
    arr = np.asarray(telemetry)
    if arr.dtype not in (np.float32, np.float64) or arr.ndim != 2:
        return as_frames(arr, "telemetry")
    for a in range(0, len(arr), 4096):
        block = arr[a:a + 4096]
        if not np.isfinite(block).all():
            frame = a + int(np.flatnonzero(~np.isfinite(block).all(axis=1))[0])
            raise ValueError(f"telemetry frame {frame} holds NaN or Inf")
    return arr


def _method_name(regularization: float, rank: int | None, prior: str) -> str:
    """Filter.method for a solution of one kind."""
    if rank is not None:
        return "truncated-svd"
    if regularization == 0:
        return "least-squares"
    return {"integrator": "tikhonov-integrator", FROZEN_FLOW: "tikhonov-frozen-flow",
            TELEMETRY: "tikhonov-telemetry"}.get(prior, "tikhonov")


def _telemetry_prior(w: np.ndarray, n_telemetry: int, m_out: int, order: int,
                     lag: float) -> np.ndarray:
    """The first m_out rows of the filter that predicts the telemetry of ``w`` (its first
    n_telemetry columns; the rest are other sensors), fit with ``"auto"``."""
    inputs = w[:, n_telemetry:] if w.shape[1] > n_telemetry else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the identity is a prior like any
        own = fit(w[:, :n_telemetry], order=order, lag=lag, inputs=inputs)
    return np.asarray(own.matrix)[:m_out]


def _flow_prior(w: np.ndarray, m_out: int, positions, order: int, lag: float) -> np.ndarray:
    """The frozen-flow predictor identified on the telemetry of ``w`` (its first m_out
    values), as a filter matrix over all of w's inputs (other sensors get 0)."""
    from .flow_model import identify_flow, physical_filter

    found = identify_flow(w[:, :m_out], positions)
    model = physical_filter(positions, found.velocity, order, lag).matrix
    m_in = w.shape[1]
    matrix = np.zeros((m_out, order * m_in))
    matrix[:, :m_out] = model[:, :m_out]
    return matrix


def _ratio(score: float, reference: float) -> str:
    return f"{score / reference:.3g}×" if reference > 0 else f"{score:.3g} (vs 0)"


def fit_normal_equations(
    neq: NormalEquations, regularization: float, rank: int | None = None,
    prior: str = "zero",
) -> Filter:
    """Filter from accumulated normal equations (Tikhonov toward ``prior``, as
    :func:`aopredict.solve.tikhonov`; a rank needs ``prior="zero"``)."""
    regularization = _nonnegative(regularization, "regularization")
    matrix = solve(neq, regularization, rank, prior=prior)
    return Filter(
        matrix, neq.order, neq.lag, regularization=regularization, rank=rank,
        n_train=neq.n_rows, method=_method_name(regularization, rank, prior),
    )


class _Problem:
    """One training set, solved by the Gram or SVD path over row ranges."""

    def __init__(self, w, m_out, order, lag, solver, rank, n_telemetry=None, targets=None):
        self.w, self.m_out, self.order, self.lag = w, m_out, order, lag
        self.n_telemetry = m_out if n_telemetry is None else n_telemetry
        self.targets = targets  # (T, m_out) to predict instead of w's first m_out columns
        self.solver, self.rank = solver, rank
        self.rank_search = False  # tune() also tries truncated SVDs (fit sets it)
        self.tick = lambda: None  # called once per solve of the search (a progress bar)
        self._neqs: dict[tuple[int, int], NormalEquations] = {}
        self.prior_matrices: dict[str, np.ndarray] = {}  # named priors (the frozen flow)

    def normal_equations(self, start: int, stop: int) -> NormalEquations:
        """Normal equations of rows [start, stop), summed from two cached halves if possible."""
        key = (start, stop)
        if key not in self._neqs:
            halves = [(a, b) for a, b in self._neqs if a == start and (b, stop) in self._neqs]
            if halves:
                self._neqs[key] = self._neqs[halves[0]] + self._neqs[(halves[0][1], stop)]
            else:
                self._neqs[key] = normal_equations(
                    self.w, self.n_telemetry if self.targets is not None else self.m_out,
                    self.order, self.lag, start, stop, self.targets)
        return self._neqs[key]

    def bounds(self, start: int, stop: int, n_blocks: int) -> list[tuple[int, int]]:
        edges = np.linspace(start, stop, n_blocks + 1).round().astype(int)
        return list(zip(edges[:-1], edges[1:]))

    def fit_blocks(self, start, stop, n_blocks, regularization, input_weight=1.0,
                   prior="zero") -> np.ndarray:
        mats = [self.fit_rows(a, b, regularization, input_weight, prior)
                for a, b in self.bounds(start, stop, n_blocks)]
        if len(mats) == 1:
            return mats[0]
        weights = [b - a for a, b in self.bounds(start, stop, n_blocks)]
        parts = [Filter(m, self.order, self.lag) for m in mats]
        return average(parts, weights).matrix

    def fit_rows(self, start, stop, regularization, input_weight=1.0, prior="zero") -> np.ndarray:
        if self.solver == "svd":
            return self._svd(start, stop, input_weight).matrix(regularization, self.rank, prior)
        return solve(self.normal_equations(start, stop), regularization, self.rank, input_weight,
                     prior, self.prior_matrices)

    def tune(self, start, split, stop, n_blocks, priors=("zero",)):
        """For each prior, λ, then the weight of the other sensors' penalty (when there are
        any), that minimise the residual on rows [split, stop) of filters fit before split.

        Returns ``[(residual, λ, input_weight, prior, rank), …]`` (rank None but for the
        truncated-SVD candidate, with :attr:`rank_search`), every residual summed over the
        same rows and predicted values (a subset of them, :func:`_tuning_outputs`)."""
        parts = self.bounds(start, split, n_blocks)
        weights = np.array([b - a for a, b in parts], dtype=float) / (split - start)
        outputs = _tuning_outputs(self.m_out)
        m_in = self.w.shape[1]

        if self.solver == "svd":
            d_val, p_val = self._data_matrix(split, stop)
            fits = {}

            def residual(lam, input_weight=1.0, prior="zero"):
                self.tick()
                if input_weight not in fits:
                    fits[input_weight] = [self._svd(a, b, input_weight) for a, b in parts]
                f = sum(wt * ft.matrix(lam, self.rank, prior)
                        for wt, ft in zip(weights, fits[input_weight]))
                return float(np.sum((d_val @ f.T - p_val)[:, outputs] ** 2))

            def rank_path(ranks, input_weight):
                residual(0.0, input_weight)  # the blocks' SVDs at this weight
                return [{r: ft.matrix(0.0, r) for r in ranks} for ft in fits[input_weight]]

            def held_out(f):
                return float(np.sum((d_val @ f.T - p_val)[:, outputs] ** 2))
        else:
            neqs = [self.normal_equations(a, b).select_outputs(outputs) for a, b in parts]
            val = self.normal_equations(split, stop).select_outputs(outputs)
            scores = {}  # (λ, input weight) -> {prior: residual}: one factorisation for all priors

            def residual(lam, input_weight=1.0, prior="zero"):
                key = (lam, input_weight)
                if key not in scores:
                    self.tick()
                    if self.rank is None:
                        sols = [tikhonov_priors(n, lam, input_weight, priors,
                                                self.prior_matrices) for n in neqs]
                        mats = {p: sum(wt * s[p] for wt, s in zip(weights, sols)) for p in priors}
                    else:
                        mats = {"zero": sum(wt * solve(n, lam, self.rank, input_weight)
                                            for wt, n in zip(weights, neqs))}
                    scores[key] = {p: float(np.sum(val.residual_power(f)))
                                   for p, f in mats.items()}
                return scores[key][prior]

            def rank_path(ranks, input_weight):
                self.tick()
                return [truncated_path(n, ranks, 0.0, input_weight) for n in neqs]

            def held_out(f):
                return float(np.sum(val.residual_power(f)))
        candidates = []
        for prior in priors:
            lam, seen = search_lambda(lambda x: residual(x, 1.0, prior),
                                      from_top=prior != "zero")
            weight, score = 1.0, min(seen.values())  # the residual at the λ returned
            if m_in > self.n_telemetry:
                # Other sensors: how strongly to regularise them relative to the telemetry.
                weight, seen = search_lambda(lambda wt: residual(lam, wt, prior), start=0.0,
                                             domain=INPUT_WEIGHT_RANGE)
                score = min(seen.values())
            candidates.append((score, lam, weight, prior, None))
        if self.rank_search and self.rank is None:
            zero = [c for c in candidates if c[3] == "zero"]
            weight = zero[0][2] if zero else 1.0
            candidates.append(self._rank_candidate(rank_path, held_out, weights, weight))
        return candidates

    def _rank_candidate(self, rank_path, score, weights, input_weight):
        """The truncated SVD (rank, λ = 0) scoring best: one decomposition per block gives
        every rank of a geometric grid (``rank_path(ranks, input_weight)``, per block
        ``{rank: matrix}``; ``score(matrix)``, the held-out residual). With other sensors,
        their penalty weight is searched too when q is small, else ``input_weight`` is used."""
        q = self.order * self.w.shape[1]
        # Below q: keeping every singular value is least squares, the λ → 0 end of Tikhonov.
        ranks = rank_grid(q)
        best = {}  # input weight -> (residual, rank)

        def residual(weight):
            paths = rank_path(ranks, weight)
            scores = {r: score(sum(wt * p[r] for wt, p in zip(weights, paths))) for r in ranks}
            rank = min(scores, key=scores.get)
            best[weight] = (scores[rank], rank)
            return scores[rank]

        if self.w.shape[1] > self.n_telemetry and q <= RANK_WEIGHT_SEARCH_MAX_Q:
            search_lambda(residual, start=float(np.log10(input_weight)),
                          domain=INPUT_WEIGHT_RANGE)
        else:
            residual(input_weight)
        weight = min(best, key=lambda k: best[k][0])
        score, rank = best[weight]
        return (score, 0.0, weight, "zero", rank)

    def holdout(self, start, split, stop, n_blocks, regularization, input_weight, prior):
        """Residuals on rows [split, stop), summed over every predicted value, of the filter
        fit before split with these settings and of the integrator (:meth:`Filter.identity`).

        The settings were chosen on these rows (on a subset of the outputs), so the first
        is slightly optimistic: a tie goes to the integrator."""
        f = self.fit_blocks(start, split, n_blocks, regularization, input_weight, prior)
        identity = Filter.identity(self.m_out, self.order, self.lag,
                                   m_extra=self.w.shape[1] - self.m_out).matrix
        if self.solver == "svd":
            d_val, p_val = self._data_matrix(split, stop)
            return (float(np.sum((d_val @ f.T - p_val) ** 2)),
                    float(np.sum((d_val @ identity.T - p_val) ** 2)))
        val = self.normal_equations(split, stop)
        return float(np.sum(val.residual_power(f))), float(np.sum(val.residual_power(identity)))

    def _data_matrix(self, start, stop):
        return data_matrix(self.w, self.m_out, self.order, self.lag, start, stop, self.targets)

    def _svd(self, start, stop, input_weight):
        return _SvdFit(*self._data_matrix(start, stop), self.order, self.n_telemetry,
                       input_weight)


class _SvdFit:
    """Float64 SVD of the explicit data matrix of rows [start, stop): the reference solver.

    Columns are scaled by the square root of their Tikhonov weight (see
    :meth:`NormalEquations.penalty`) so that a scalar ridge on the scaled matrix is the same
    problem as the Gram path's weighted one.
    """

    def __init__(self, d, p, order, n_telemetry, input_weight=1.0):
        diagonal = np.sum(d**2, axis=0)  # diag(DᵀD)
        weights = penalty_weights(diagonal, order, n_telemetry, input_weight)
        self.telemetry_power = float(weights[0])
        # As solve.truncated: a sensor without power (all zeros) is not scaled.
        self.scale = np.sqrt(np.where(weights > 0, weights, self.telemetry_power)
                             / self.telemetry_power)
        u, self.s, self.vt = scipy.linalg.svd(d / self.scale, full_matrices=False,
                                              lapack_driver="gesdd")
        self.utp = u.T @ p

    def matrix(self, regularization: float, rank: int | None, prior: str = "zero") -> np.ndarray:
        """The solution for one λ, rank and prior (as :func:`aopredict.solve.tikhonov`: toward
        the integrator F₀, the ridge acts on ``F − F₀``, i.e. on the targets ``P − D F₀ᵀ``)."""
        s = self.s
        keep = s > s[0] * max(self.vt.shape) * np.finfo(float).eps
        if rank is not None:
            keep[rank:] = False
        gain = np.zeros_like(s)
        gain[keep] = s[keep] / (s[keep] ** 2 + regularization * self.telemetry_power)
        if prior == "zero" or regularization == 0:
            return ((self.vt.T * gain) @ self.utp).T / self.scale
        if rank is not None:
            raise ValueError("a truncated SVD (rank) shrinks toward zero: prior must be 'zero'")
        m_out = self.utp.shape[1]
        f0s = np.zeros((m_out, self.vt.shape[1]))  # F₀ in the scaled columns
        f0s[:, :m_out] = np.diag(self.scale[:m_out])
        utp = self.utp - s[:, None] * (self.vt @ f0s.T)  # Uᵀ(P − D_s F₀ₛᵀ), as D_s = U S Vᵀ
        return (f0s + ((self.vt.T * gain) @ utp).T) / self.scale


def rank_grid(q: int) -> list[int]:
    """Ranks the truncated-SVD candidate tries for q coefficients per output (below q)."""
    dense = set(range(1, min(RANK_ALL, q - 1) + 1))
    if q - 1 > RANK_ALL:
        dense |= {int(r) for r in np.round(np.geomspace(RANK_ALL, q, RANK_GRID + 1))[:-1]}
    return sorted(dense) or [q]


def _tuning_outputs(m_out: int) -> np.ndarray:
    """Indices of the predicted values that score λ: all, or a fixed random subset."""
    if m_out <= TUNING_OUTPUTS:
        return np.arange(m_out)
    return np.sort(np.random.default_rng(0).choice(m_out, TUNING_OUTPUTS, replace=False))


def holdout_split(start: int, stop: int) -> int:
    """The first held-out row of training rows ``[start, stop)``: the most recent
    :data:`HOLDOUT_FRACTION` of them, at least one."""
    return stop - max(1, round(HOLDOUT_FRACTION * (stop - start)))


def _tuning_settings(regularization, prior: str) -> tuple[bool, object]:
    """``(auto, regularization)`` checked, and the prior checked: ValueError otherwise."""
    auto = _is_auto(regularization)
    if not auto:
        regularization = _nonnegative(regularization, "regularization")
    if prior != "auto" and prior not in PRIORS + (FROZEN_FLOW, TELEMETRY):
        raise ValueError(f'prior must be "auto" or one of {PRIORS + (FROZEN_FLOW, TELEMETRY)}, '
                         f'got {prior!r}')
    return auto, regularization


def _is_auto(regularization) -> bool:
    if isinstance(regularization, str):
        if regularization != "auto":
            raise ValueError(f'regularization must be "auto" or a number ≥ 0, got {regularization!r}')
        return True
    return False


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
        raise ValueError(f"{name} must be an integer ≥ 1, got {value!r}")
    return int(value)


def _nonnegative(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value) \
            or value < 0:
        raise ValueError(f"{name} must be a finite number ≥ 0, got {value!r}")
    return float(value)


def _lag(value) -> float:
    return _nonnegative(value, "lag")
