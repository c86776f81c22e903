"""Real-time objects from the C++ core: the predictor and the pseudo-open-loop reconstructor.

All times are in frames. Values are float32 in the units of the telemetry.
"""
from __future__ import annotations

import numpy as np

from . import _core
from ._core import PolReconstructor

__all__ = ["Predictor", "LocalPredictor", "PolReconstructor"]


class Predictor(_core.Predictor):
    """Apply a trained filter frame by frame in C++ (float32, no allocation per frame).

    ``push(frame, inputs=None)`` enters the POL frame w(t) (``m_telemetry`` values, plus
    ``m_in - m_telemetry`` extra inputs when the filter has them) and returns the prediction of
    w(t + lag), ``lag`` frames ahead (of the targets, for a filter of targets: §2.5). ``predict`` + ``prepare`` split that call for the
    lowest latency; ``run`` pushes a whole (T, m_telemetry) sequence. Until ``order`` frames were
    pushed (``ready`` is False) the output is the newest frame, the integrator baseline.
    A frame holding NaN or Inf is counted in ``bad_frames``, enters the history as the
    previous frame, and the last prediction is returned.

    Parameters
    ----------
    filter : object with ``matrix`` (m_out, order*m_in) and ``order`` (frames), such as
        :class:`aopredict.Filter`; ``lag`` (frames) is kept when present. A local
        :class:`~aopredict.Filter` (``is_local``) makes a :class:`LocalPredictor` instead.
    """

    def __new__(cls, filter):
        if getattr(filter, "is_local", False):
            if cls is not Predictor:
                raise TypeError(f"{cls.__name__} applies dense filters: use LocalPredictor, or "
                                f"filter.dense()")
            return LocalPredictor(filter)
        return super().__new__(cls)

    def __init__(self, filter):
        m_telemetry = getattr(filter, "m_telemetry", None)
        super().__init__(np.ascontiguousarray(filter.matrix, dtype=np.float32), int(filter.order),
                         None if m_telemetry is None else int(m_telemetry))
        self.filter = filter
        self.lag = getattr(filter, "lag", None)

    def __repr__(self):
        return (f"Predictor(m_out={self.m_out}, m_in={self.m_in}, order={self.order}, "
                f"lag={self.lag}, frames={self.frames})")


class LocalPredictor(_core.LocalPredictor):
    """:class:`Predictor` for a local filter (§5.2, :mod:`aopredict.local_form`): the same
    interface and latency split, with the newest frame's sparse product (one multiply-add per
    neighbour) on the critical path.

    Parameters
    ----------
    filter : :class:`aopredict.Filter` with ``is_local``.
    """

    def __init__(self, filter):
        if not getattr(filter, "is_local", False):
            raise ValueError("LocalPredictor needs a local Filter (fit with neighbourhood=R)")
        indptr, indices = filter.neighbours
        super().__init__(indptr, indices, np.ascontiguousarray(filter.coefficients, np.float32),
                         int(filter.m_in))
        self.filter = filter
        self.lag = filter.lag

    def __repr__(self):
        return (f"LocalPredictor(m_out={self.m_out}, m_in={self.m_in}, order={self.order}, "
                f"nnz={self.nnz}, lag={self.lag}, frames={self.frames})")
