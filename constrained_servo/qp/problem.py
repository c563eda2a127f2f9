r"""The QP of one control cycle, as data: build it, inspect it, then hand it to a backend.

.. math::
    \min_x \tfrac12 x^\top P x + q^\top x \quad\text{s.t.}\quad
    G x \le h,\; A x = b,\; lb \le x \le ub

(qpsolvers' convention). x is the joint velocity :math:`\dot q` [rad/s] for the
main stage, or the null-space coordinates z for the strict-priority stage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._types import FloatArray
from ..exceptions import InvalidInputError, ShapeError


@dataclass
class QPProblem:
    """One quadratic program. Arrays may be views of a builder's buffers: :meth:`copy` to keep
    one."""

    P: FloatArray
    """(n, n) symmetric positive semi-definite cost matrix."""
    q: FloatArray
    """(n,) linear cost."""
    G: FloatArray | None = None
    """(k, n) inequality rows, G x <= h."""
    h: FloatArray | None = None
    """(k,) inequality bounds."""
    A: FloatArray | None = None
    """(p, n) equality rows, A x = b."""
    b: FloatArray | None = None
    """(p,) equality values."""
    lb: FloatArray | None = None
    """(n,) lower bounds on x."""
    ub: FloatArray | None = None
    """(n,) upper bounds on x."""

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self.q.shape[0])

    @property
    def n_ineq(self) -> int:
        """Number of inequality rows."""
        return 0 if self.G is None else int(self.G.shape[0])

    @property
    def n_eq(self) -> int:
        """Number of equality rows."""
        return 0 if self.A is None else int(self.A.shape[0])

    @property
    def structure(self) -> tuple[int, int, int, bool]:
        """(n, inequality rows, equality rows, has bounds): what a persistent solver is set up
        for."""
        return (self.n, self.n_ineq, self.n_eq, self.lb is not None)

    def copy(self) -> QPProblem:
        """A deep copy, independent of the builder's buffers."""
        return QPProblem(
            np.array(self.P),
            np.array(self.q),
            _copied(self.G),
            _copied(self.h),
            _copied(self.A),
            _copied(self.b),
            _copied(self.lb),
            _copied(self.ub),
        )

    def box(self) -> tuple[FloatArray, FloatArray]:
        """The bounds (lb, ub) on x.

        Raises:
            ShapeError: the problem has no bounds.
        """
        if self.lb is None or self.ub is None:
            raise ShapeError("this QP has no bounds lb, ub")
        return self.lb, self.ub

    def rows(self) -> tuple[FloatArray, FloatArray] | None:
        """The inequality rows (G, h), or None when there is none."""
        if self.G is None or self.h is None or not self.G.shape[0]:
            return None
        return self.G, self.h

    def check(self) -> None:
        """Raise unless shapes match, values are finite and lb <= ub."""
        n = self.n
        if self.P.shape != (n, n):
            raise ShapeError(f"P must have shape ({n}, {n}), got {self.P.shape}")
        for rows, rhs, name in ((self.G, self.h, "G, h"), (self.A, self.b, "A, b")):
            if (rows is None) != (rhs is None):
                raise ShapeError(f"{name}: give both or neither")
            if (
                rows is not None
                and rhs is not None
                and (rows.ndim != 2 or rows.shape[1] != n or rhs.shape != (rows.shape[0],))
            ):
                raise ShapeError(f"{name}: shapes {rows.shape} and {rhs.shape} do not fit n = {n}")
        if (self.lb is None) != (self.ub is None):
            raise ShapeError("lb, ub: give both or neither")
        for a, name in ((self.P, "P"), (self.q, "q"), (self.G, "G"), (self.A, "A"), (self.b, "b")):
            if a is not None and not np.all(np.isfinite(a)):
                raise InvalidInputError(f"QP data {name} contains NaN or inf")
        if self.lb is not None and self.ub is not None and not np.all(self.lb <= self.ub):
            bad = np.flatnonzero(~(self.lb <= self.ub)).tolist()
            raise InvalidInputError(f"QP bounds have lb > ub for variables {bad}")

    def objective(self, x: FloatArray) -> float:
        r"""Cost :math:`\tfrac12 x^\top P x + q^\top x` at x."""
        return float(0.5 * x @ self.P @ x + self.q @ x)

    def violation(self, x: FloatArray) -> float:
        """Largest constraint violation at x (0 if x is feasible)."""
        v = 0.0
        if self.G is not None and self.h is not None and self.G.shape[0]:
            v = max(v, float(np.max(self.G @ x - self.h)))
        if self.A is not None and self.b is not None and self.A.shape[0]:
            v = max(v, float(np.max(np.abs(self.A @ x - self.b))))
        if self.lb is not None and self.ub is not None:
            v = max(v, float(np.max(self.lb - x)), float(np.max(x - self.ub)))
        return max(v, 0.0)


def _copied(a: FloatArray | None) -> FloatArray | None:
    return None if a is None else np.array(a)
