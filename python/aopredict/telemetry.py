"""Validation of telemetry arrays, shared by training and prediction.

Telemetry is a 2-D array of frames, shape ``(T, m)``: one row per frame
(oldest first), one column per measured value.
"""

import numpy as np

__all__ = ["as_frames", "join_inputs"]


def as_frames(array, name, *, width=None):
    """Check a sequence of frames and return it as a float64 array.

    Parameters
    ----------
    array : array_like
        Frames, shape ``(T, m)``: T frames of m values each.
    name : str
        What the array is (for example ``"telemetry"``); used in error messages.
    width : int, optional
        The required number of values per frame, m.

    Returns
    -------
    ndarray
        float64, shape ``(T, m)``. The input itself (no copy) when it is
        already a float64 array.

    Raises
    ------
    ValueError
        If the array is not numeric and real, not 2-D, has the wrong width, or
        holds NaN or Inf (the message names the first bad frame).
    """
    arr = np.asarray(array)
    if np.iscomplexobj(arr):
        raise ValueError(f"{name} must be real, got dtype {arr.dtype}")
    try:
        arr = arr.astype(np.float64, copy=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric, got dtype {arr.dtype}") from exc
    expected = f"(T, {width})" if width is not None else "(T, m)"
    if arr.ndim == 1:
        raise ValueError(
            f"expected {expected} for {name}, got 1-D shape {arr.shape}; "
            f"for one value per frame use {name}.reshape(-1, 1)")
    if arr.ndim != 2:
        raise ValueError(f"expected {expected} for {name}, got shape {arr.shape}")
    if width is not None and arr.shape[1] != width:
        raise ValueError(f"expected {expected} for {name}, got {arr.shape}")
    # Fast path: one pass over the data when all is finite.
    if not np.isfinite(arr).all():
        frame = int(np.flatnonzero(~np.isfinite(arr).all(axis=1))[0])
        raise ValueError(f"{name} frame {frame} holds NaN or Inf")
    return arr


def join_inputs(telemetry, inputs, *, m_out=None, m_extra=None):
    """Validate telemetry and extra sensor inputs, and join them frame by frame.

    Parameters
    ----------
    telemetry : array_like
        The predicted measurements, shape ``(T, m_out)``.
    inputs : array_like or None
        Extra sensors (accelerometers, ...), shape ``(T, p)``, sampled at the
        same frames as `telemetry`; None for none.
    m_out : int, optional
        The required width of `telemetry`.
    m_extra : int, optional
        The required width p of `inputs` (0 accepts None).

    Returns
    -------
    W : ndarray
        C-contiguous float64, shape ``(T, m_out + p)``: each row is one input
        frame, the telemetry values first.
    m_out : int
        The number of telemetry values per frame.

    Raises
    ------
    ValueError
        On a bad shape, a frame count mismatch, or NaN/Inf values.
    """
    telemetry = as_frames(telemetry, "telemetry", width=m_out)
    if inputs is None:
        if m_extra:
            raise ValueError(f"expected inputs of shape (T, {m_extra}) "
                             f"(extra sensors), got None")
        return np.ascontiguousarray(telemetry), telemetry.shape[1]
    inputs = as_frames(inputs, "inputs", width=m_extra)
    if inputs.shape[0] != telemetry.shape[0]:
        raise ValueError(f"inputs has {inputs.shape[0]} frames, "
                         f"telemetry has {telemetry.shape[0]}")
    return np.hstack([telemetry, inputs]), telemetry.shape[1]
