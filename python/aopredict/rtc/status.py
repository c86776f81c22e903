"""The daemon's status stream ``aopredict.<loop>.status``: one float64 frame of named values."""
from __future__ import annotations

from .. import _core

#: Names of the status values, in stream order (defined by the C++ daemon; docs/rtc.md).
STATUS_FIELDS: tuple[str, ...] = tuple(_core.STATUS_FIELDS)


def read_status(loop: str, core=_core) -> dict | None:
    """The daemon's latest status values by name; None if there is no status frame yet."""
    try:
        _, values = core.ShmReader(loop, "status").read_latest()
    except (ValueError, RuntimeError):  # missing or invalid segment, or a writer lapping us
        return None
    if values is None:
        return None
    return dict(zip(STATUS_FIELDS, (float(v) for v in values)))
