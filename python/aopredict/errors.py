"""Exceptions raised by aopredict."""

__all__ = ["FilterError"]


class FilterError(ValueError):
    """A filter file or filter object is truncated, inconsistent or corrupted.

    A subclass of `ValueError`, so that callers that validate any input with
    ``except ValueError`` also catch it.
    """
