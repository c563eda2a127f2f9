"""One generic finite-difference check for every Jacobian of the project."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def numerical_jacobian(
    f: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    step: float = 1e-6,
    retract: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Central differences of f at x0; ``retract(x0, dx)`` moves on a manifold (default x0 + dx)."""
    move = retract or (lambda x, dx: x + dx)
    cols = []
    for k in range(x0.size if retract is None else _dim(retract, x0)):
        dx = np.zeros(x0.size if retract is None else _dim(retract, x0))
        dx[k] = step
        cols.append((f(move(x0, dx)) - f(move(x0, -dx))) / (2 * step))
    return np.column_stack(cols)


def _dim(retract, x0) -> int:
    return getattr(retract, "dim", x0.size)


def assert_jacobian(
    f: Callable[[np.ndarray], np.ndarray],
    x0: np.ndarray,
    J: np.ndarray,
    rtol: float = 1e-6,
    step: float = 1e-6,
    retract=None,
) -> None:
    """Assert that J matches central finite differences of f at x0, relative to |J|."""
    Jn = numerical_jacobian(f, x0, step, retract)
    scale = max(1.0, float(np.abs(J).max()))
    err = float(np.abs(Jn - J).max())
    assert err <= rtol * scale, f"Jacobian mismatch {err:.3g} > {rtol:.1g} * {scale:.3g}"
