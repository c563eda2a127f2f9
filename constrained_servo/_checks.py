"""Input checks shared by the public functions (raise, never assert)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import NonFiniteError, ShapeError


def as_array(
    value: ArrayLike, name: str, shape: tuple[int | None, ...] | None = None
) -> NDArray[np.float64]:
    """Return ``value`` as a finite float64 array, checking its shape.

    Args:
        value: Anything ``numpy.asarray`` accepts.
        name: Argument name used in error messages.
        shape: Expected shape; ``None`` entries accept any length.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ShapeError(f"{name} must be numeric, got {type(value).__name__}") from e
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            want is None or want == got for want, got in zip(shape, arr.shape)
        )
        if not ok:
            want_s = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise ShapeError(f"{name} must have shape {want_s}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name} contains NaN or inf: {arr}")
    return arr


def fast_vector(value: ArrayLike, n: int, name: str) -> NDArray[np.float64]:
    """A finite float64 vector of length n; fast when it already is one (control-loop path)."""
    if (
        type(value) is np.ndarray
        and value.dtype == np.float64
        and value.shape == (n,)
        and math.isfinite(np.add.reduce(value))  # NaN and inf both propagate into the sum
    ):
        return value
    arr = as_array(value, name, None)
    if arr.shape != (n,):
        raise ShapeError(f"{name} must be a vector of length {n}, got shape {arr.shape}")
    return arr


def as_feature_vector(
    value: ArrayLike, name: str = "features", per_point: int = 4
) -> NDArray[np.float64]:
    """Return a 1-D finite feature vector whose length is a positive multiple of ``per_point``."""
    arr = as_array(value, name, (None,))
    if arr.size == 0 or arr.size % per_point:
        raise ShapeError(
            f"{name} must have a length that is a positive multiple of {per_point} "
            f"({per_point} pixel coordinates per point), got {arr.size}"
        )
    return arr


def as_points(value: ArrayLike, name: str = "points") -> NDArray[np.float64]:
    """Return an (m, 3) finite array of 3-D points (a single point is promoted)."""
    arr = np.asarray(value, dtype=np.float64) if not isinstance(value, np.ndarray) else value
    if arr.ndim == 1 and arr.shape == (3,):
        arr = arr[None, :]
    arr = as_array(arr, name, (None, 3))
    if arr.shape[0] == 0:
        raise ShapeError(f"{name} must hold at least one point, got none")
    return arr
