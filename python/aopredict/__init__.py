"""aopredict: predictive wavefront control for adaptive optics with Empirical Orthogonal Functions.

Implements Guyon & Males (2017): a linear auto-regressive filter, trained by least squares on
pseudo-open-loop telemetry (:func:`fit`) and applied in real time by the C++ core
(:class:`Predictor`), with pseudo-open-loop reconstruction (:class:`PolReconstructor`).
"""
from .errors import FilterError
from .filter import Filter, average, blend
from .training import fit, fit_normal_equations
from .gram import NormalEquations, normal_equations
from .identification import Identification, identify

try:
    from .realtime import LocalPredictor, PolReconstructor, Predictor
except ImportError as exc:  # the compiled core is missing: say so when it is used
    _core_error = exc

    def __getattr__(name):
        if name in ("Predictor", "LocalPredictor", "PolReconstructor"):
            raise ImportError(f"aopredict's compiled core is not built: {_core_error}")
        raise AttributeError(name)

__version__ = "0.1.0"
__all__ = [
    "Filter", "FilterError", "Identification", "LocalPredictor", "NormalEquations",
    "PolReconstructor",
    "Predictor", "average", "blend", "fit", "fit_normal_equations", "identify",
    "normal_equations",
]
