"""Exceptions raised by aopredict."""

__all__ = ["FilterError", "TelemetryFileError"]


class FilterError(ValueError):
    """A filter file or filter object is truncated, inconsistent or corrupted.

    A subclass of `ValueError`, so that callers that validate any input with
    ``except ValueError`` also catch it.
    """


class TelemetryFileError(ValueError):
    """A telemetry file is unreadable, malformed, or holds values that cannot be frames.

    The message names the file and the field (an HDU, an AOT attribute, the mask)."""
