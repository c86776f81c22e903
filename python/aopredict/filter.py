"""The linear auto-regressive predictive filter, its files, and filter averaging.

A `Filter` predicts the wavefront measurement `lag` frames ahead from the last
`order` input frames (Guyon & Males 2017, §2):

    ŵ(t + lag) = F · h(t),   h(t) = [w(t); w(t-1); …; w(t-order+1)]

F has shape ``(m_out, order*m_in)``; column ``j*m_in + i`` is input value i
at delay j (newest first). The first ``m_telemetry`` input values of a frame
are telemetry, the remaining ``m_extra = m_in - m_telemetry`` are extra
sensors. The filter predicts the first m_out telemetry values (then
``m_telemetry = m_out``), or with ``targets`` another quantity of m_out values
recorded only during training (§2.5). Time is counted in frames.
"""

import operator
import os
import warnings

import numpy as np
import scipy.sparse
from astropy.io import fits
from astropy.utils.exceptions import AstropyWarning

from . import local_form
from .errors import FilterError
from .telemetry import join_inputs

__all__ = ["Filter", "average", "blend", "FORMAT_VERSION"]

#: Version of the FITS filter file layout written by `Filter.save`: 1, or 2 for a filter of
#: targets (its AOPMTEL card changes what the columns mean: an older reader refuses it).
FORMAT_VERSION = 1
TARGETS_FORMAT_VERSION = 2

# Header cards of a filter file: keyword, attribute, comment.
_CARDS = [
    ("AOPFMT", None, "aopredict filter file format version"),
    ("AOPORDER", "order", "filter order: frames in the history"),
    ("AOPLAG", "lag", "prediction lag [frames]"),
    ("AOPMIN", "m_in", "values per input frame (telemetry + extra)"),
    ("AOPMOUT", "m_out", "values per predicted frame"),
    ("AOPREG", "regularization", "Tikhonov lambda, relative to mean diag(DtD)"),
    ("AOPRANK", "rank", "truncated SVD rank; -1 for none"),
    ("AOPNTRN", "n_train", "training rows (history vectors)"),
]
# Optional cards, written only when the attribute is known (None: no card). Files
# without them (all files before these existed) load with the attribute None.
_OPTIONAL_CARDS = [
    ("AOPPOLD", "pol_delay", "POL command-to-WFS delay [frames]"),
    ("AOPLOOP", "loop", "loop the filter was trained for"),
    ("AOPMETH", "method", "how the filter was chosen (Filter.METHODS)"),
    ("AOPINW", "input_weight", "penalty weight of the extra sensors"),
    ("AOPMTEL", "m_telemetry", "telemetry values per input frame"),
]
#: A local filter file (local_form) carries this card; its value is the radius, or -1 if
#: unknown.
_LOCAL_CARD = "AOPLOCAL"


def _integer(value, name, minimum):
    """`value` as an int >= `minimum`, or FilterError."""
    try:
        if isinstance(value, (bool, np.bool_)):
            raise TypeError
        value = operator.index(value)
    except TypeError:
        raise FilterError(f"{name} must be an integer, got {value!r}") from None
    if value < minimum:
        raise FilterError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _real(value, name):
    """`value` as a finite float >= 0, or FilterError."""
    try:
        if isinstance(value, (bool, np.bool_, str, bytes)):
            raise TypeError
        value = float(value)
    except (TypeError, ValueError):
        raise FilterError(f"{name} must be a real number, got {value!r}") from None
    if not np.isfinite(value) or value < 0:
        raise FilterError(f"{name} must be finite and >= 0, got {value}")
    return value


def _pol_delay(value):
    """`value` as a finite float >= 1 [frames], None for None, or FilterError."""
    if value is None:
        return None
    value = _real(value, "pol_delay")
    if value < 1:
        raise FilterError(f"pol_delay must be >= 1 frame, got {value}")
    return value


def _loop_name(value):
    """`value` as a loop name (1-64 of [A-Za-z0-9_-]), None for None, or FilterError."""
    if value is None:
        return None
    if not (isinstance(value, str) and 1 <= len(value) <= 64
            and all(c.isascii() and (c.isalnum() or c in "_-") for c in value)):
        raise FilterError(f"loop must be 1-64 characters of [A-Za-z0-9_-], got {value!r}")
    return value


def _method(value):
    """`value` as one of Filter.METHODS, None for None, or FilterError."""
    if value is None:
        return None
    if value not in Filter.METHODS:
        raise FilterError(f"method must be one of {Filter.METHODS}, got {value!r}")
    return value


def _restore(matrix, order, lag, attrs):
    """Unpickle a Filter (see Filter.__reduce__)."""
    return Filter(matrix, order, lag, **attrs)


def _radius(value):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not np.isfinite(value) or value < 0:
        raise FilterError(f"radius must be a finite number >= 0 (pitches), got {value!r}")
    return float(value)


def _input_weight(value):
    """`value` as a finite float > 0, None for None, or FilterError."""
    if value is None:
        return None
    value = _real(value, "input_weight")
    if value <= 0:
        raise FilterError(f"input_weight must be > 0, got {value}")
    return value


class Filter:
    """A linear auto-regressive predictive filter.

    Parameters
    ----------
    matrix : array_like or scipy.sparse matrix
        The filter F, shape ``(m_out, order*m_in)``; copied to float64.
        Column ``j*m_in + i`` multiplies input value i at delay j frames.
        A scipy.sparse matrix makes a **local filter** (§5.2): output k
        sees its neighbourhood, the inputs it holds at any delay, at every
        delay (:mod:`aopredict.local_form`; `neighbours`, `coefficients`).
    order : int
        Number of past frames in the history (the paper's n), >= 1.
    lag : float
        Frames between the newest input frame and the predicted one
        (the paper's δt/dt), >= 0.
    regularization : float
        Tikhonov λ used in training, relative to the mean diagonal of DᵀD.
    rank : int or None
        Number of singular values kept by a truncated SVD; None for all.
    n_train : int
        Number of training rows (history vectors) the filter was fitted on.
    pol_delay : float or None
        Command-to-WFS delay [frames] of the pseudo-open-loop telemetry the
        filter was trained on, >= 1; None if unknown.
    loop : str or None
        Name of the loop the filter was trained for (1-64 characters of
        [A-Za-z0-9_-]); None if unknown.
    method : str or None
        How training chose the filter, one of `METHODS`; None if unknown:
        ``"tikhonov"`` (penalty toward zero, §2.4), ``"tikhonov-integrator"``
        (penalty toward the integrator ``[I, 0, …, 0]``), ``"tikhonov-frozen-flow"``
        (toward the frozen-flow predictor, :mod:`aopredict.flow_model`),
        ``"tikhonov-telemetry"`` (a filter of targets toward the filter of its telemetry,
        ``fit(targets=...)``), ``"truncated-svd"``
        (a rank, §2.3), ``"least-squares"`` (λ = 0), ``"identity"`` (no
        trained filter beat the integrator on held-out data), ``"local"`` (a
        local filter whose λ and prior were chosen per patch of outputs,
        :mod:`aopredict.local_fit`; `regularization` is then their median).
    input_weight : float or None
        Penalty weight of the extra sensors relative to their own power
        (sensor fusion, §3.5), > 0; None without extra sensors or if unknown.
    radius : float or None
        A local filter's neighbourhood radius [pitches], ≥ 0; None if unknown
        (and for a dense filter).
    m_telemetry : int or None
        Telemetry values per input frame, ``m_out <= m_telemetry <= m_in``
        (the rest are extra sensors); None: m_out. It differs from m_out only
        with ``targets``.
    targets : bool
        True when the filter predicts a quantity other than its telemetry
        (``fit(targets=...)``, §2.5): m_out values, value j paired with
        telemetry value j by :meth:`identity`.

    Raises
    ------
    FilterError
        If the matrix or an attribute is invalid or inconsistent.
    """

    #: The values of `method`.
    METHODS = ("tikhonov", "tikhonov-integrator", "tikhonov-frozen-flow", "tikhonov-telemetry",
               "truncated-svd",
               "least-squares", "identity",
               "local")

    __slots__ = ("_matrix", "_order", "_lag", "_regularization", "_rank",
                 "_n_train", "_pol_delay", "_loop", "_method", "_input_weight",
                 "_local", "_radius", "_shape", "_m_telemetry", "_targets")

    def __init__(self, matrix, order, lag, *, regularization=0.0, rank=None,
                 n_train=0, pol_delay=None, loop=None, method=None, input_weight=None,
                 radius=None, m_telemetry=None, targets=False):
        order = _integer(order, "order", 1)
        lag = _real(lag, "lag")
        regularization = _real(regularization, "regularization")
        n_train = _integer(n_train, "n_train", 0)
        pol_delay = _pol_delay(pol_delay)
        loop = _loop_name(loop)
        method = _method(method)
        input_weight = _input_weight(input_weight)
        if not isinstance(targets, (bool, np.bool_)):
            raise FilterError(f"targets must be True or False, got {targets!r}")
        self._targets = bool(targets)
        self._m_telemetry = None if m_telemetry is None else _integer(
            m_telemetry, "m_telemetry", 1)
        if self._targets and self._m_telemetry is None:
            raise FilterError("a filter of targets needs m_telemetry, its telemetry's width")
        self._local = None
        if scipy.sparse.issparse(matrix):
            if len(matrix.shape) != 2:
                raise FilterError(f"filter matrix must be 2-D and non-empty, "
                                  f"got shape {matrix.shape}")
            m_out, n_cols = matrix.shape
            if m_out < 1 or n_cols < 1:
                raise FilterError(f"filter matrix must be 2-D and non-empty, "
                                  f"got shape {matrix.shape}")
            if self._targets:
                raise FilterError("a filter of targets is dense: a local filter predicts each "
                                  "output from its neighbours in the telemetry itself")
            indptr, indices, values, m_in = local_form.from_sparse(matrix, order)
            if m_in < m_out:
                raise FilterError(f"filter matrix shape {matrix.shape} with order "
                                  f"{order} gives m_in = {m_in} < m_out = {m_out}")
            self._local = local_form.check(indptr, indices, values, m_out, m_in, order)
            matrix = None
        elif radius is not None:
            raise FilterError("radius is for a local (scipy.sparse) filter matrix")
        self._radius = None if radius is None else _radius(radius)
        if self._local is not None:
            self._finish(None, (m_out, n_cols), order, lag, regularization, rank, n_train,
                         pol_delay, loop, method, input_weight)
            return
        try:
            if np.iscomplexobj(matrix):
                raise TypeError
            matrix = np.array(matrix, dtype=np.float64)
        except (TypeError, ValueError):
            raise FilterError("filter matrix must be a real numeric array") from None
        if matrix.ndim != 2 or matrix.size == 0:
            raise FilterError(f"filter matrix must be 2-D and non-empty, "
                              f"got shape {matrix.shape}")
        m_out, n_cols = matrix.shape
        if n_cols % order:
            raise FilterError(f"filter matrix has {n_cols} columns, "
                              f"not a multiple of order {order}")
        if n_cols // order < m_out:
            raise FilterError(f"filter matrix shape {matrix.shape} with order "
                              f"{order} gives m_in = {n_cols // order} < "
                              f"m_out = {m_out}")
        if not np.isfinite(matrix).all():
            row, col = np.argwhere(~np.isfinite(matrix))[0]
            raise FilterError(f"filter matrix holds NaN or Inf "
                              f"(first at row {row}, column {col})")
        matrix.flags.writeable = False
        self._finish(matrix, matrix.shape, order, lag, regularization, rank, n_train,
                     pol_delay, loop, method, input_weight)

    def _finish(self, matrix, shape, order, lag, regularization, rank, n_train, pol_delay,
                loop, method, input_weight):
        m_in = shape[1] // order
        if self._m_telemetry is None:
            self._m_telemetry = shape[0]
        if not shape[0] <= self._m_telemetry <= m_in:
            raise FilterError(f"m_telemetry must lie between m_out = {shape[0]} and "
                              f"m_in = {m_in}, got {self._m_telemetry}")
        if not self._targets and self._m_telemetry != shape[0]:
            raise FilterError(f"m_telemetry {self._m_telemetry} differs from m_out "
                              f"{shape[0]}: only a filter of targets predicts fewer values "
                              f"than its telemetry")
        if rank is not None:
            rank = _integer(rank, "rank", 1)
            if rank > shape[1]:
                raise FilterError(f"rank {rank} exceeds the {shape[1]} "
                                  f"filter coefficients per output")
        self._matrix = matrix
        self._shape = tuple(shape)
        self._order = order
        self._lag = lag
        self._regularization = regularization
        self._rank = rank
        self._n_train = n_train
        self._pol_delay = pol_delay
        self._loop = loop
        self._method = method
        self._input_weight = input_weight

    def __reduce__(self):
        # Pickled as its constructor's arguments: unpickling validates again and leaves the
        # arrays read-only (a default __slots__ pickle would make them writable).
        attrs = dict(regularization=self._regularization, rank=self._rank,
                     n_train=self._n_train, pol_delay=self._pol_delay, loop=self._loop,
                     method=self._method, input_weight=self._input_weight,
                     radius=self._radius, m_telemetry=self._m_telemetry,
                     targets=self._targets)
        return _restore, (self.matrix, self._order, self._lag, attrs)

    # --- attributes (read-only: a Filter never changes once built) ---

    @property
    def matrix(self):
        """The filter F, float64 ``(m_out, order*m_in)``, read-only: an ndarray, or for a
        local filter a new scipy.sparse CSR array (see `is_local`)."""
        if self._local is not None:
            return local_form.to_sparse(*self._local, self.m_in)
        return self._matrix

    @property
    def is_local(self):
        """True for a local filter (§5.2, :mod:`aopredict.local_form`)."""
        return self._local is not None

    @property
    def neighbours(self):
        """A local filter's ``(indptr, indices)``: output k sees inputs
        ``indices[indptr[k]:indptr[k+1]]``; None for a dense filter."""
        return None if self._local is None else self._local[:2]

    @property
    def coefficients(self):
        """A local filter's ``(nnz, order)`` coefficients, read-only: row p multiplies
        input ``indices[p]`` at delays 0 … order − 1; None for a dense filter."""
        return None if self._local is None else self._local[2]

    @property
    def radius(self):
        """A local filter's neighbourhood radius [pitches], or None."""
        return self._radius

    def dense(self):
        """This filter with a dense matrix (itself if it is one)."""
        if self._local is None:
            return self
        return Filter(self.matrix.toarray(), self._order, self._lag,
                      regularization=self._regularization, rank=self._rank,
                      n_train=self._n_train, pol_delay=self._pol_delay, loop=self._loop,
                      method=self._method, input_weight=self._input_weight,
                      m_telemetry=self._m_telemetry, targets=self._targets)

    @property
    def order(self):
        """Number of past frames in the history."""
        return self._order

    @property
    def lag(self):
        """Prediction lag [frames]."""
        return self._lag

    @property
    def m_out(self):
        """Values per predicted frame."""
        return self._shape[0]

    @property
    def m_in(self):
        """Values per input frame (telemetry, then extra sensors)."""
        return self._shape[1] // self._order

    @property
    def m_telemetry(self):
        """Telemetry values per input frame (m_out unless `targets`)."""
        return self._m_telemetry

    @property
    def targets(self):
        """True when the filter predicts a quantity other than its telemetry (§2.5)."""
        return self._targets

    @property
    def m_extra(self):
        """Extra sensor values per input frame, ``m_in - m_telemetry``."""
        return self.m_in - self._m_telemetry

    @property
    def regularization(self):
        """Relative Tikhonov λ used in training (0 for none)."""
        return self._regularization

    @property
    def rank(self):
        """Truncated SVD rank used in training, or None."""
        return self._rank

    @property
    def n_train(self):
        """Number of training rows."""
        return self._n_train

    @property
    def pol_delay(self):
        """Command-to-WFS delay of the training telemetry [frames], or None."""
        return self._pol_delay

    @property
    def loop(self):
        """Name of the loop the filter was trained for, or None."""
        return self._loop

    @property
    def method(self):
        """How training chose the filter (one of `METHODS`), or None."""
        return self._method

    @property
    def input_weight(self):
        """Penalty weight of the extra sensors used in training, or None."""
        return self._input_weight

    @property
    def noise_gain(self):
        """Noise propagation per output, ΣF² over each row, shape ``(m_out,)``.

        The paper's σ_P²/σ² (§2.4): the variance of white input noise of
        variance σ² (the same on every input) after the filter.
        """
        if self._local is not None:
            indptr, _, values = self._local
            power = np.zeros(self.m_out)
            np.add.at(power, np.repeat(np.arange(self.m_out), np.diff(indptr)),
                      np.sum(values**2, axis=1))
            return power
        return np.einsum("ij,ij->i", self._matrix, self._matrix)

    def blocks(self):
        """F as a read-only view of shape ``(m_out, order, m_in)``.

        ``blocks()[:, j, :]`` is F_j, the block applied to the frame j frames
        before the newest. A local filter's is dense (m_out·order·m_in values).
        """
        return self.dense()._matrix.reshape(self.m_out, self._order, self.m_in)

    def __repr__(self):
        return (f"Filter(m_out={self.m_out}, m_in={self.m_in}, "
                f"order={self._order}, lag={self._lag!r}, "
                f"regularization={self._regularization!r}, "
                f"rank={self._rank!r}, n_train={self._n_train}, "
                f"pol_delay={self._pol_delay!r}, loop={self._loop!r}, "
                f"method={self._method!r}, input_weight={self._input_weight!r}"
                + (f", targets: m_telemetry={self._m_telemetry}" if self._targets else "")
                + ("" if self._local is None else
                   f", local: {len(self._local[1])} neighbours, radius={self._radius!r}")
                + ")")

    # --- prediction ---

    def predict(self, telemetry, inputs=None):
        """Apply the filter to a telemetry sequence.

        Parameters
        ----------
        telemetry : array_like
            Measurements, shape ``(T, m_telemetry)``, oldest frame first.
        inputs : array_like, optional
            Extra sensors, shape ``(T, m_extra)``; required when m_extra > 0.

        Returns
        -------
        ndarray
            Shape ``(T, m_out)``. Row t is the prediction of
            ``telemetry[t + lag]`` (with `targets`, of the targets) from frames up to t:
            ``Σ_j F_j · W[t-j]``. Rows ``t < order-1`` (incomplete history)
            are NaN.

        Raises
        ------
        ValueError
            On a shape mismatch or NaN/Inf input.
        """
        W, _ = join_inputs(telemetry, inputs, m_out=self._m_telemetry,
                           m_extra=self.m_extra)
        T, n, m_in, m_out = W.shape[0], self._order - 1, self.m_in, self.m_out
        out = np.full((T, m_out), np.nan)
        if T <= n:
            return out
        # One product per delay over shifted views: no (T, order*m_in) matrix.
        acc = out[n:]
        if self._local is not None:
            acc[:] = 0.0
            for j in range(self._order):
                block = local_form.to_sparse(*self._local, m_in, delay=j)
                acc += (block @ W[n - j:T - j].T).T
            return out
        np.matmul(W[n:], self._matrix[:, :m_in].T, out=acc)
        tmp = np.empty_like(acc)
        for j in range(1, self._order):
            np.matmul(W[n - j:T - j], self._matrix[:, j * m_in:(j + 1) * m_in].T,
                      out=tmp)
            acc += tmp
        return out

    @classmethod
    def identity(cls, m, order, lag, *, m_extra=0, m_telemetry=None):
        """The baseline filter ``[I, 0, …, 0]``: apply the last measurement.

        This is the paper's open-loop integrator with unity gain. With
        ``m_telemetry`` (> m), a filter of targets: target value j is the newest
        telemetry value j (the integrator in target space).

        Parameters
        ----------
        m : int
            Values per predicted frame (m_out).
        order : int
            Number of frames in the history (all but the newest get 0).
        lag : float
            Prediction lag [frames].
        m_extra : int
            Extra sensor inputs per frame, all with weight 0, so that the
            baseline has the same shape as a trained sensor-fusion filter.
        m_telemetry : int, optional
            Telemetry values per input frame, ≥ m (a filter of targets); None: m.
        """
        m = _integer(m, "m", 1)
        n_tel = m if m_telemetry is None else _integer(m_telemetry, "m_telemetry", m)
        m_in = n_tel + _integer(m_extra, "m_extra", 0)
        order = _integer(order, "order", 1)
        matrix = np.zeros((m, order * m_in))
        matrix[:, :m] = np.eye(m)
        if m_telemetry is None:
            return cls(matrix, order, lag, method="identity")
        return cls(matrix, order, lag, method="identity", m_telemetry=n_tel, targets=True)

    # --- files ---

    def save(self, path, overwrite=False):
        """Write the filter to a FITS file.

        The primary HDU holds the matrix (float64) and one header card per
        attribute (``pol_delay``, ``loop``, ``method`` and ``input_weight``
        only when known, ``m_telemetry`` only for a filter of targets, whose
        file is format version 2), and carries
        CHECKSUM and DATASUM cards.

        Parameters
        ----------
        path : str or os.PathLike
            The file to write.
        overwrite : bool
            Replace an existing file; otherwise an existing file raises OSError.
        """
        values = {"order": self._order, "lag": self._lag, "m_in": self.m_in,
                  "m_out": self.m_out, "regularization": self._regularization,
                  "rank": -1 if self._rank is None else self._rank,
                  "n_train": self._n_train}
        values.update(pol_delay=self._pol_delay, loop=self._loop, method=self._method,
                      input_weight=self._input_weight,
                      m_telemetry=self._m_telemetry if self._targets else None)
        cards = _CARDS + [c for c in _OPTIONAL_CARDS if values[c[1]] is not None]
        if self._local is not None:
            values["local"] = -1.0 if self._radius is None else self._radius
            cards = cards + [(_LOCAL_CARD, "local", "local filter: radius [pitches], -1 unknown")]
        header = fits.Header()
        version = TARGETS_FORMAT_VERSION if self._targets else FORMAT_VERSION
        for key, attr, comment in cards:
            value = version if attr is None else values[attr]
            if isinstance(value, float):
                # repr is the shortest exact form; astropy's default rounds
                # to ~15 digits. A longer real is valid free-format FITS.
                header.append(fits.Card.fromstring(
                    f"{key:8}= {repr(value).upper():>20} / {comment}"))
            elif isinstance(value, str):
                # One card, no CONTINUE: a 64-character loop name leaves no
                # room for the comment, which is then left out.
                image = f"{key:8}= '{value:<8}'"
                if len(image) + 3 + len(comment) <= 80:
                    image += f" / {comment}"
                header.append(fits.Card.fromstring(image))
            else:
                header[key] = (value, comment)
        data = self._matrix if self._local is None else local_form.to_file_rows(*self._local)
        hdu = fits.PrimaryHDU(data=data, header=header)
        hdu.writeto(os.fspath(path), overwrite=overwrite, checksum=True,
                    output_verify="exception")

    @classmethod
    def load(cls, path):
        """Read a filter written by `save`, verifying everything first.

        Parameters
        ----------
        path : str or os.PathLike
            The file to read.

        Returns
        -------
        Filter

        Raises
        ------
        FileNotFoundError
            If the file does not exist.
        FilterError
            If the file is not a valid filter file: not FITS, truncated, a
            missing or failed checksum, a missing card, an unknown format
            version, dimensions that disagree with the data, or NaN/Inf, or
            an optional card (AOPPOLD, AOPLOOP, AOPMETH, AOPINW, AOPMTEL) of the wrong
            type or value.
        """
        path = os.fspath(path)
        try:
            _check_primary_header(path)
            # astropy only warns on a failed checksum or a truncated file.
            with warnings.catch_warnings():
                warnings.simplefilter("error", AstropyWarning)
                with fits.open(path, mode="readonly", checksum=True,
                               memmap=False, lazy_load_hdus=False) as hdul:
                    return cls._from_hdul(hdul)
        except (FileNotFoundError, IsADirectoryError, PermissionError):
            raise
        except FilterError as exc:
            raise FilterError(f"{path}: {exc}") from None
        except Exception as exc:  # astropy raises many types for a corrupt file
            found = " ".join(f"{type(exc).__name__}: {exc}".split())
            raise FilterError(f"{path}: expected a FITS filter file with valid "
                              f"checksums, found {found}") from exc

    @classmethod
    def _from_hdul(cls, hdul):
        """Build a Filter from an open HDU list, or raise FilterError."""
        if len(hdul) != 1:
            raise FilterError(f"expected 1 HDU, found {len(hdul)}")
        hdu = hdul[0]
        header = hdu.header
        for key in ("CHECKSUM", "DATASUM"):
            if key not in header:
                raise FilterError(f"expected a {key} card, found none")
        cards = {}
        for key, attr, _ in _CARDS:
            if key not in header:
                raise FilterError(f"expected a {key} card, found none")
            value = header[key]
            want = float if attr in ("lag", "regularization") else int
            if isinstance(value, bool) or not isinstance(value, (int, float)) \
                    or (want is int and not isinstance(value, int)):
                raise FilterError(f"expected {key} to be {want.__name__}, "
                                  f"found {value!r}")
            cards[key] = value
        for key, attr, _ in _OPTIONAL_CARDS:
            value = header.get(key)
            want = {"pol_delay": float, "input_weight": float, "m_telemetry": int}.get(attr, str)
            kinds = {float: (int, float), int: int, str: str}[want]
            if value is not None and (isinstance(value, bool) or not isinstance(value, kinds)):
                raise FilterError(f"expected {key} to be {want.__name__}, "
                                  f"found {value!r}")
            cards[key] = value
        expected_version = (TARGETS_FORMAT_VERSION if cards["AOPMTEL"] is not None
                            else FORMAT_VERSION)
        if cards["AOPFMT"] != expected_version:
            raise FilterError(f"expected format version AOPFMT = {expected_version}"
                              f"{' (a filter of targets, AOPMTEL)' if expected_version == 2 else ''}"
                              f", found {cards['AOPFMT']}")
        if header.get("BITPIX") != -64:
            raise FilterError(f"expected BITPIX = -64 (float64 data), "
                              f"found {header.get('BITPIX')}")
        for key in ("BSCALE", "BZERO"):
            if key in header:
                raise FilterError(f"expected unscaled data, found a {key} card")
        data = hdu.data
        if data is None:
            raise FilterError("expected a filter matrix, found no data")
        order, m_in, m_out = cards["AOPORDER"], cards["AOPMIN"], cards["AOPMOUT"]
        if order < 1 or m_in < 1 or m_out < 1:
            raise FilterError(f"expected AOPORDER, AOPMIN and AOPMOUT >= 1, "
                              f"found {order}, {m_in} and {m_out}")
        rank = cards["AOPRANK"]
        attrs = dict(regularization=cards["AOPREG"], rank=None if rank == -1 else rank,
                     n_train=cards["AOPNTRN"], pol_delay=cards["AOPPOLD"],
                     loop=cards["AOPLOOP"], method=cards["AOPMETH"],
                     input_weight=cards["AOPINW"], m_telemetry=cards["AOPMTEL"],
                     targets=cards["AOPMTEL"] is not None)
        if _LOCAL_CARD in header:
            radius = header[_LOCAL_CARD]
            if isinstance(radius, bool) or not isinstance(radius, (int, float)) or not (
                    radius == -1 or (np.isfinite(radius) and radius >= 0)):
                raise FilterError(f"expected {_LOCAL_CARD} to be a radius >= 0 or -1, "
                                  f"found {radius!r}")
            if m_in < m_out:
                raise FilterError(f"expected AOPMIN >= AOPMOUT, found {m_in} < {m_out}")
            indptr, indices, values = local_form.from_file_rows(data, m_out, m_in, order)
            return cls(local_form.to_sparse(indptr, indices, values, m_in), order,
                       cards["AOPLAG"], radius=None if radius == -1 else radius, **attrs)
        expected = (m_out, order * m_in)
        if data.shape != expected:
            raise FilterError(
                f"header says AOPMOUT={m_out}, AOPORDER={order}, "
                f"AOPMIN={m_in}: expected data shape {expected}, "
                f"found {data.shape}")
        return cls(data, order, cards["AOPLAG"], **attrs)


# --- filter averaging (§3.3) ---

def _check_primary_header(path):
    """Refuse, before astropy parses it, a file that is not exactly one HDU with a sane
    NAXIS (astropy would loop over 10⁹ axes, of any HDU, or allocate a huge array)."""
    with open(path, "rb") as f:
        head = f.read(2880 * 16)
        size = os.fstat(f.fileno()).st_size
    end = head.find(b"END" + b" " * 77)
    if end < 0 or end % 80:
        raise FilterError("no END card in the first 16 header blocks")
    header = fits.Header.fromstring(head[:end + 80].decode("ascii", errors="replace"))
    naxis = header.get("NAXIS", 0)
    if not isinstance(naxis, int) or not 0 <= naxis <= 2:
        raise FilterError(f"NAXIS = {naxis!r}, a filter file has 2")
    n = abs(int(header.get("BITPIX", 8))) // 8
    for k in range(1, naxis + 1):
        axis = header.get(f"NAXIS{k}", 0)
        if not isinstance(axis, int) or axis < 0:
            raise FilterError(f"NAXIS{k} = {axis!r}")
        n *= axis
    expected = (end // 2880 + 1) * 2880 + -(-n // 2880) * 2880  # header + data, in 2880-byte blocks
    if size != expected:
        raise FilterError(f"the file has {size} bytes; one HDU with this header has {expected} "
                          "(a filter file is one HDU: truncated, or more follows)")


def _check_compatible(filters):
    """Raise ValueError unless all filters share order, lag, m_in and m_out."""
    for k, f in enumerate(filters):
        if not isinstance(f, Filter):
            raise TypeError(f"filter {k} is a {type(f).__name__}, not a Filter")
    first = filters[0]
    for k, f in enumerate(filters[1:], start=1):
        for attr in ("order", "lag", "m_in", "m_out", "m_telemetry", "targets"):
            if getattr(f, attr) != getattr(first, attr):
                raise ValueError(f"filter {k} has {attr} {getattr(f, attr)}, "
                                 f"filter 0 has {attr} {getattr(first, attr)}")


def average(filters, weights=None):
    """Weighted mean of filters (rolling filter average, §3.3).

    Parameters
    ----------
    filters : sequence of Filter
        Filters with the same order, lag, m_in and m_out.
    weights : array_like, optional
        One finite, non-negative weight per filter, not all zero; equal
        weights by default.

    Returns
    -------
    Filter
        Matrix and regularization are the weighted means. Over the filters
        with a positive weight: n_train is the sum, and rank, pol_delay,
        loop, method and input_weight are their common value (None unless
        all are equal).

    Raises
    ------
    ValueError
        If the filters differ (the message says in what) or a weight is bad.
    """
    filters = list(filters)
    if not filters:
        raise ValueError("average needs at least one filter")
    _check_compatible(filters)
    if weights is None:
        weights = np.ones(len(filters))
    weights = np.asarray(weights, dtype=np.float64)
    if weights.shape != (len(filters),):
        raise ValueError(f"expected {len(filters)} weights, got shape "
                         f"{weights.shape}")
    if not np.isfinite(weights).all() or (weights < 0).any():
        raise ValueError(f"weights must be finite and >= 0, got {weights}")
    total = weights.sum()
    if total <= 0:
        raise ValueError("weights are all zero")
    weights = weights / total
    used = [(w, f) for w, f in zip(weights, filters) if w > 0]
    local = [f.is_local for f in filters]
    if any(local):
        first = filters[0]
        if not all(local) or not all(
                np.array_equal(f.neighbours[0], first.neighbours[0])
                and np.array_equal(f.neighbours[1], first.neighbours[1]) for f in filters):
            raise ValueError("local filters average only with local filters of the same "
                             "neighbourhoods")
        values = sum(w * f.coefficients for w, f in used)
        matrix = local_form.to_sparse(*first.neighbours, values, first.m_in)
    else:
        # Accumulate one matrix at a time: memory stays at one filter.
        matrix = np.zeros(filters[0].matrix.shape)
        for w, f in used:
            matrix += w * f.matrix

    def common(attr):
        values = {getattr(f, attr) for _, f in used}
        return values.pop() if len(values) == 1 else None

    return Filter(matrix, filters[0].order, filters[0].lag, radius=common("radius"),
                  regularization=sum(w * f.regularization for w, f in used),
                  rank=common("rank"), n_train=sum(f.n_train for _, f in used),
                  pol_delay=common("pol_delay"), loop=common("loop"),
                  method=common("method"), input_weight=common("input_weight"),
                  m_telemetry=filters[0].m_telemetry, targets=filters[0].targets)


def blend(current, new, gain):
    """Exponential blending, ``F ← (1-g)·F + g·F_new``.

    Parameters
    ----------
    current, new : Filter
        The filter in use and a newly trained one, with the same order, lag,
        m_in and m_out.
    gain : float
        The blending gain g, ``0 < g <= 1``; g = 1 returns `new`'s values.

    Returns
    -------
    Filter
        The weighted mean of the two, as for `average` with weights
        ``(1-g, g)``.
    """
    gain = float(gain)
    if not 0.0 < gain <= 1.0:
        raise ValueError(f"gain must be in (0, 1], got {gain}")
    return average([current, new], [1.0 - gain, gain])
