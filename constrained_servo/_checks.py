"""Input checks shared by the public functions (raise, never assert).

Scalars: :func:`finite`, :func:`positive`, :func:`non_negative`, :func:`in_range`,
:func:`positive_int` return the checked value as a Python number or raise ``error``
(:class:`~constrained_servo.exceptions.InvalidInputError` unless told otherwise) with a message
naming the value and what was expected: ``gain [1/s] must be finite and > 0, got -1``.
Arrays: :func:`as_array`, :func:`fast_vector`, :func:`as_feature_vector`, :func:`as_points`.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .exceptions import InvalidInputError, NonFiniteError, ShapeError


def is_number(value: Any) -> bool:
    """Whether ``value`` is a real number (Python or numpy), a bool not counted."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def interval(
    low: float | None, high: float | None, low_open: bool = False, high_open: bool = False
) -> str:
    """A range in words: ``> 0``, ``>= 0``, ``<= 1``, ``in (0, 0.01]``; "" for no bound."""

    def num(x: float) -> str:
        return str(int(x)) if x == int(x) and abs(x) < 1e16 else f"{x:g}"

    if low is not None and high is not None:
        return f"in {'(' if low_open else '['}{num(low)}, {num(high)}{')' if high_open else ']'}"
    if low is not None:
        return f"{'>' if low_open else '>='} {num(low)}"
    if high is not None:
        return f"{'<' if high_open else '<='} {num(high)}"
    return ""


def in_range(
    value: Any,
    name: str,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    high_open: bool = False,
    error: type[Exception] = InvalidInputError,
) -> float:
    """``value`` as a float, finite and inside the range, or ``error`` naming ``name``.

    Args:
        value: The number to check (a bool is not a number).
        name: What it is, with its unit, for the message (``"dt [s]"``).
        low: Lower bound, or None.
        high: Upper bound, or None.
        low_open: Whether ``low`` itself is excluded.
        high_open: Whether ``high`` itself is excluded.
        error: The exception class raised.

    Raises:
        error: ``NAME must be finite and RANGE, got VALUE``.
    """
    rng = interval(low, high, low_open, high_open)
    want = f"finite and {rng}" if rng else "finite"
    if not is_number(value):
        raise error(f"{name} must be a number ({want}), got {value!r}")
    v = float(value)
    ok = math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v < high if high_open else v <= high
    if not ok:
        raise error(f"{name} must be {want}, got {value!r}")
    return v


def finite(value: Any, name: str, error: type[Exception] = InvalidInputError) -> float:
    """``value`` as a finite float, or ``error``: ``NAME must be finite, got VALUE``."""
    return in_range(value, name, error=error)


def positive(value: Any, name: str, error: type[Exception] = InvalidInputError) -> float:
    """``value`` as a finite float > 0, or ``error``: ``NAME must be finite and > 0, got V``."""
    return in_range(value, name, 0.0, low_open=True, error=error)


def non_negative(value: Any, name: str, error: type[Exception] = InvalidInputError) -> float:
    """``value`` as a finite float >= 0, or ``error``: ``NAME must be finite and >= 0, got V``."""
    return in_range(value, name, 0.0, error=error)


def positive_int(value: Any, name: str, error: type[Exception] = InvalidInputError) -> int:
    """``value`` as an int >= 1 (an integral float is not one), or ``error`` naming it."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise error(f"{name} must be a positive integer, got {value!r}")
    if value < 1:
        raise error(f"{name} must be a positive integer, got {value!r}")
    return int(value)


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
