"""Live training of local filters (§5.2): the live trainer at the paper's full §5 size.

:class:`LocalLiveTrainer` is a :class:`~aopredict.rtc.trainer.LiveTrainer` whose normal
equations are held per patch of outputs (:mod:`aopredict.local_fit`): each block adds the
lagged products of its patches' halos (:class:`LocalNormalEquations`), and a solve is one small
system per output (``order·|N(k)|`` unknowns, 140 at R = 2) instead of one of ``order·m``.
The block protocol, the held-out checks (noise gain, DC gain, never worse than the integrator
or the filter in use on the newest block) and the stability check under model errors are the
dense trainer's.

What differs:

* **Tuning** is :func:`aopredict.local_fit.solve_patch` per patch: λ and the prior (toward zero
  or the integrator) chosen on the tuning block from fits on the blocks before it, and every
  output that does not beat the integrator there keeps the identity row. It runs every
  ``retune_every`` decisions (default :data:`RETUNE_EVERY`) for the full and the short window;
  in between, each block refits every patch at its remembered λ, prior and identity rows on
  the remembered window (:func:`aopredict.local_fit.refit_patch`): one Cholesky of 140 unknowns
  per output.
* **Stabilising** bisects one common λ over all patches (toward zero and toward the
  integrator, identity rows kept), from the median tuned λ.
* **Residuals** of local filters of the trainer's neighbourhoods come from the patch normal
  equations; any other filter's (a dense filter found in the channel) from a prediction pass
  over the block's frames.

Measured on the 2-core development VM, 404 elements, order 12, R = 2, one BLAS thread: a 1-s
block's patch normal equations 0.17 s, a tuning 1.7 s per window, a refit 0.12 s, a stability
check 0.34 s; a steady decision about 0.8–1.0 s (docs/rtc.md, "Live training at the §5 size",
gives the live figures of ``aopredict demo --full``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse

from .. import local_form, neighbourhood
from ..filter import Filter, average as average_filters
from ..gram import data_matrix, normal_equations, row_range
from ..local_fit import (PatchSystem, patch_residual, patch_system, refit_patch, solve_patch,
                         tikhonov_method)
from ..solve import PRIORS
from ..stability import least_regularised_stable
from .trainer import (STABILITY_BISECTIONS, STABILITY_LOWER_EVERY, Decision, LiveTrainer,
                      _accumulate, _finite)

#: Decisions between two tunings of λ, prior and identity rows; the blocks in between refit
#: at the remembered settings (one tuning costs about fifteen refits).
RETUNE_EVERY = 10
#: Every STABILITY_LOWER_EVERY blocks the stabilised λ is first tried this many decades below
#: the one remembered: the least stable λ drifts both ways with the window, and a filter at a
#: λ that drifted up loses to the one in use (measured at 404 elements: 5–7% for 0.12 decade).
LOWER_STEP = 0.125


@dataclass
class LocalNormalEquations:
    """The normal equations of some training rows, per patch: ``parts[i]`` is patch i's halo
    (:func:`aopredict.local_fit.patch_normal_equations`). Additive over rows, as the dense
    :class:`~aopredict.gram.NormalEquations`.

    ``runs`` are the frames they were summed from (a block's, for residuals of filters outside
    the local structure; None for running sums)."""

    parts: list
    n_rows: int
    runs: list | None = None


@dataclass(frozen=True)
class LocalSettings:
    """Per patch: relative λ, prior and identity outputs (what a tuning chose)."""

    regularization: np.ndarray
    prior: tuple
    identity: tuple

    @property
    def median(self) -> float:
        return float(np.median(self.regularization))


class LocalLiveTrainer(LiveTrainer):
    """A :class:`~aopredict.rtc.trainer.LiveTrainer` of local filters (module docstring).

    Parameters
    ----------
    m, order, lag
        As :class:`~aopredict.rtc.trainer.LiveTrainer`.
    positions : array_like (m, 2)
        Element coordinates in pitch units.
    radius : float
        Neighbourhood radius in pitches (:data:`aopredict.neighbourhood.DEFAULT_RADIUS`).
    retune_every : int
        Decisions between tunings (≥ 1; 1: tune at every block).
    **kwargs
        The other :class:`~aopredict.rtc.trainer.LiveTrainer` parameters.
    """

    def __init__(self, m: int, order: int, lag: float, *, positions,
                 radius: float = neighbourhood.DEFAULT_RADIUS,
                 retune_every: int = RETUNE_EVERY, **kwargs):
        xy = neighbourhood.positions_array(positions, int(m))
        self.radius = neighbourhood.radius_value(radius)
        if int(retune_every) != retune_every or retune_every < 1:
            raise ValueError(f"retune_every must be an integer ≥ 1, got {retune_every!r}")
        self.retune_every = int(retune_every)
        self.hoods = neighbourhood.neighbourhoods(xy, self.radius)
        self.systems: list[PatchSystem] = [patch_system(self.hoods, outputs, int(order))
                                           for outputs in neighbourhood.patches(xy)]
        super().__init__(m, order, lag, **kwargs)
        self._kept_blocks = self.short_window_blocks + 2  # the short window leaves no recompute
        self._identity_filter = self._local(
            [[_identity_rows(s, k, self.order) for k in range(len(s.outputs))]
             for s in self.systems], method="identity")
        self._current = self._localised(self._current)
        self._settings: dict[str, LocalSettings] = {}  # per window, from the last tuning
        self._since_tuning = self.retune_every  # decisions since the last tuning
        # The averaged candidate being judged, and the failed stability check of the
        # candidates since the last tuning (see stability()).
        self._candidate: Filter | None = None
        self._candidate_failure = None
        self._edges: dict[str, float] = {}  # per prior, the last stable λ found
        #: Tunings done (for tests and the log).
        self.n_tunings = 0

    def set_current(self, filt: Filter) -> None:
        """Declare the filter in use; one whose coefficients all lie in the neighbourhoods
        (the identity, a local filter of the same radius) is held in the local form."""
        super().set_current(filt)
        if hasattr(self, "hoods"):  # (LiveTrainer.__init__ calls this before they exist)
            self._current = self._localised(self._current)

    def _localised(self, filt: Filter) -> Filter:
        """``filt`` in this trainer's local form when its coefficients fit it, else itself."""
        if self._same_structure(filt):
            return filt
        coo = scipy.sparse.coo_array(filt.matrix)
        delay, inputs = np.divmod(coo.col.astype(np.int64), self.m)
        rows = coo.row.astype(np.int64)
        # (output, input) keys of the neighbourhoods, increasing; each coefficient's position.
        keys = np.repeat(np.arange(self.m), np.diff(self.hoods.indptr)) * self.m \
            + self.hoods.indices
        at = np.searchsorted(keys, rows * self.m + inputs)
        if np.any(at >= len(keys)) or np.any(keys[np.minimum(at, len(keys) - 1)]
                                             != rows * self.m + inputs):
            return filt
        values = np.zeros((self.hoods.nnz, self.order))
        values[at, delay] = coo.data
        return replace_matrix(filt, local_form.to_sparse(self.hoods.indptr, self.hoods.indices,
                                                         values, self.m), self.radius)

    # --- the normal equations, per patch ---

    def _normal(self, runs):
        parts, n_rows = None, 0
        with np.errstate(over="ignore", invalid="ignore"):  # the caller checks for finite sums
            for run in runs:
                start, stop = row_range(len(run), self.order, self.lag)
                if stop <= start:
                    continue
                n_rows += stop - start
                new = [normal_equations(np.ascontiguousarray(run[:, s.halo]), len(s.outputs),
                                        self.order, self.lag, start, stop)
                       for s in self.systems]
                parts = new if parts is None else [_accumulate(a, b)
                                                   for a, b in zip(parts, new)]
        return None if parts is None else LocalNormalEquations(parts, n_rows, list(runs))

    def _add(self, total, neq, sign: float = 1.0):
        if total is None:
            if sign != 1.0:
                raise ValueError("cannot subtract from nothing")
            return LocalNormalEquations([_accumulate(None, p) for p in neq.parts], neq.n_rows)
        for a, b in zip(total.parts, neq.parts):
            _accumulate(a, b, sign)
        total.n_rows += neq.n_rows if sign > 0 else -neq.n_rows
        return total

    def _is_finite(self, neq) -> bool:
        return all(_finite(p) for p in neq.parts)

    def _residual(self, check, filt: Filter) -> float:
        n = check.n_rows * self.m
        if self._same_structure(filt):
            values = filt.coefficients
            power = sum(patch_residual(s, part, [values[self.hoods.indptr[k]:
                                                        self.hoods.indptr[k + 1]].T
                                                 for k in s.outputs])
                        for s, part in zip(self.systems, check.parts))
        else:  # a filter outside the local structure: predict the block's rows
            if check.runs is None:
                raise ValueError("the residual of a filter outside the local structure needs "
                                 "a block's frames")
            matrix = filt.matrix
            power = 0.0
            for run in check.runs:
                start, stop = row_range(len(run), self.order, self.lag)
                if stop <= start:
                    continue
                d, p = data_matrix(run, self.m, self.order, self.lag, start, stop)
                power += float(np.sum((np.asarray(matrix @ d.T).T - p) ** 2))
        return math.sqrt(max(power, 0.0) / n)

    def _same_structure(self, filt: Filter) -> bool:
        return filt.is_local and all(
            np.array_equal(a, b) for a, b in zip(filt.neighbours, (self.hoods.indptr,
                                                                   self.hoods.indices)))

    # --- filters ---

    def _local(self, rows_by_patch, **attrs) -> Filter:
        """A local filter of this trainer's neighbourhoods from per-patch, per-output rows."""
        values = np.zeros((self.hoods.nnz, self.order))
        for system, rows in zip(self.systems, rows_by_patch):
            for k, r in zip(system.outputs, rows):
                values[self.hoods.indptr[k]:self.hoods.indptr[k + 1]] = r.T
        return self._make(local_form.to_sparse(self.hoods.indptr, self.hoods.indices, values,
                                               self.m), radius=self.radius, **attrs)

    def _refit(self, total: LocalNormalEquations, settings: LocalSettings, lam=None,
               prior=None) -> Filter:
        """Every patch refit on ``total`` at its settings (or a common λ and prior)."""
        rows = [refit_patch(s, part, self.order,
                            settings.regularization[i] if lam is None else lam,
                            settings.prior[i] if prior is None else prior, settings.identity[i])
                for i, (s, part) in enumerate(zip(self.systems, total.parts))]
        regularization = settings.median if lam is None else float(lam)
        return self._local(rows, regularization=regularization, n_train=total.n_rows,
                           method=tikhonov_method(settings.prior if prior is None else {prior}))

    def _tune_window(self, tune: LocalNormalEquations, total: LocalNormalEquations):
        """Tune every patch on ``tune`` from fits on ``total`` minus ``tune``: the held-out
        residual summed over all outputs, the settings, and the refit on ``total``."""
        solutions = []
        for s, t_part, all_part in zip(self.systems, tune.parts, total.parts):
            earlier = _accumulate(_accumulate(None, all_part), t_part, -1.0)
            solutions.append(solve_patch(s, earlier, t_part, self.order))
        settings = LocalSettings(np.array([sol.regularization for sol in solutions]),
                                 tuple(sol.prior for sol in solutions),
                                 tuple(sol.identity for sol in solutions))
        score = float(sum(sol.holdout_residual for sol in solutions))
        candidate = self._local([sol.rows for sol in solutions],
                                regularization=settings.median, n_train=total.n_rows,
                                method=tikhonov_method(settings.prior))
        return score, settings, candidate

    # --- decisions ---

    def _decide(self, index: int) -> Decision:
        found = self._windows(index)
        if isinstance(found, Decision):
            return found
        check, tune, windows = found
        t0 = time.perf_counter()
        try:
            if self._since_tuning >= self.retune_every or self._window not in windows \
                    or self._window not in self._settings:
                tuned = {}
                for name, (total, _) in windows.items():
                    tuned[name] = self._tune_window(tune, total)
                    self._settings[name] = tuned[name][1]
                self._window = min(tuned, key=lambda name: tuned[name][0])
                candidate = tuned[self._window][2]
                self._since_tuning = 0
                self.n_tunings += 1
                self._candidate_failure = None
            elif self._candidate_failure is not None and self._candidate is not None:
                candidate = None  # known unstable: the stabilised filters decide (no refit)
            else:
                candidate = self._refit(windows[self._window][0], self._settings[self._window])
        except np.linalg.LinAlgError as exc:
            return Decision(index, False, f"solve failed: {exc}",
                            solve_s=time.perf_counter() - t0)
        self._since_tuning += 1
        lam = self._settings[self._window].median
        if candidate is None:
            averaged = self._candidate
        elif not np.isfinite(candidate.coefficients).all():
            return Decision(index, False, "refused: the solved filter holds NaN or Inf",
                            lam=lam, solve_s=time.perf_counter() - t0)
        else:
            self._filters.append(candidate)
            averaged = self._candidate = average_filters(self._filters)
        return replace(self._judge(index, averaged, check, lam, t0),
                       window_blocks=windows[self._window][1])

    def stability(self, filt: Filter):
        """The stability check; for the averaged candidate, once per tuning: when it failed,
        the candidates refit at the same settings are taken to fail the same way (their radius
        moves little from block to block, and a skipped check only sends the trainer to the
        stabilised filters: the safe side), so until the next tuning the tuned filter is
        neither refit nor checked again (the stabilised ones are, every block)."""
        if filt is self._candidate:
            if self._candidate_failure is not None:
                return self._candidate_failure
            result = super().stability(filt)
            if not result.stable:
                self._candidate_failure = result
            return result
        return super().stability(filt)

    def _stabilise(self):
        """As :meth:`LiveTrainer._stabilise`, over one common λ for all patches (identity
        outputs kept), from the median λ of the last tuning. When the remembered λ fails, a
        step of √10 up and two bisection steps in between come before a full search (the
        least stable λ drifts with the window), every ``STABILITY_LOWER_EVERY`` blocks a λ
        :data:`LOWER_STEP` decades below it is tried first (with the search of the other
        prior, in the same decision), and the λ found is remembered,
        per prior, even when its filter is not published: the periodic search of the other
        prior starts from its own last λ."""
        total = self._short if self._window == "short" else self._sum
        settings = self._settings[self._window]
        # The periodic extras (a λ below the remembered one, the other prior) in one decision:
        # one slower decision every STABILITY_LOWER_EVERY blocks instead of two.
        due = self.n_blocks - self._explored >= STABILITY_LOWER_EVERY
        lower_first = due
        start = math.log10(max(settings.median, 1e-12))

        def search(prior, remembered):
            return least_regularised_stable(
                lambda lam: self._refit(total, settings, lam, prior), start, self.stability,
                remembered=remembered, bisections=STABILITY_BISECTIONS, lower_first=lower_first,
                step_up=True, lower_step=LOWER_STEP)

        def edge_of(prior):  # the last stable λ found for this prior, if any
            return self._edges.get(prior)

        if self._stable is None:
            self._explored = self.n_blocks
            found = {prior: search(prior, edge_of(prior)) for prior in PRIORS}
        else:
            prior, lam = self._stable
            found = {prior: search(prior, lam)}
            if found[prior][0] is not None:  # the next search starts here, published or not
                self._stable = (prior, found[prior][1])
            # The other prior is searched when due, or when this one failed.
            if due or found[prior][0] is None:
                self._explored = self.n_blocks
                found.update({other: search(other, edge_of(other)) for other in PRIORS
                              if other != prior})
        for prior, (filt, lam, _) in found.items():
            if filt is not None:
                self._edges[prior] = lam
        return found


def replace_matrix(filt: Filter, matrix, radius: float) -> Filter:
    """``filt`` with another (equal) matrix, its other attributes kept."""
    return Filter(matrix, filt.order, filt.lag, radius=radius, regularization=filt.regularization,
                  rank=filt.rank, n_train=filt.n_train, pol_delay=filt.pol_delay, loop=filt.loop,
                  method=filt.method, input_weight=filt.input_weight)


def _identity_rows(system: PatchSystem, k: int, order: int) -> np.ndarray:
    rows = np.zeros((order, len(system.columns[k]) // order))
    rows[0, system.newest_self[k]] = 1.0
    return rows


__all__ = ["LocalLiveTrainer", "LocalNormalEquations", "LocalSettings", "RETUNE_EVERY"]
