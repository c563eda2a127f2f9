r"""Symbolic helpers of the graphs: a buffer reader, row-major views, a symbolic SPD solve.

The compiler, the cache and the ctypes loading are in :mod:`constrained_servo.compiled.build`
(re-exported here: :func:`find_compiler`, :func:`require_compiler`, :func:`cache_dir`,
:func:`build_shared_library`); the graphs in :mod:`.closed_form`, :mod:`.qp`,
:mod:`.pink_task`.
"""

from __future__ import annotations

from typing import Any

import casadi as ca

from .build import build_shared_library, cache_dir, find_compiler, require_compiler

__all__ = [
    "Reader",
    "Sym",
    "build_shared_library",
    "cache_dir",
    "cholesky_solve",
    "find_compiler",
    "require_compiler",
    "row_major",
]

#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any


class Reader:
    """Consecutive slices of a symbolic vector (a buffer's layout read in order)."""

    def __init__(self, vec: Sym) -> None:
        self.vec, self.off = vec, 0

    def take(self, size: int) -> Sym:
        """The next ``size`` entries."""
        part = self.vec[self.off : self.off + size]
        self.off += size
        return part


def row_major(x: Sym, rows: int, cols: int) -> Sym:
    """The (rows, cols) matrix stored row-major in the vector x."""
    return ca.reshape(x, cols, rows).T


def cholesky_solve(A: Sym, b: Sym) -> tuple[Sym, Sym]:
    """X = A^{-1} B by one Cholesky factorisation (as LAPACK's dposv), B a vector or a matrix
    of right-hand sides, and the Hadamard ratio prod(L_jj^2 / A_jj)."""
    k = A.shape[0]
    L = [[ca.SX(0.0)] * k for _ in range(k)]
    ratio = ca.SX(1.0)
    for j in range(k):
        diag = A[j, j] - sum((L[j][i] * L[j][i] for i in range(j)), ca.SX(0.0))
        ratio = ratio * diag / A[j, j]
        L[j][j] = ca.sqrt(diag)  # NaN when A is not positive definite: caught by the caller
        for r in range(j + 1, k):
            L[r][j] = (A[r, j] - sum((L[r][i] * L[j][i] for i in range(j)), ca.SX(0.0))) / L[j][j]
    y = [ca.SX(0.0)] * k
    for r in range(k):
        y[r] = (b[r, :] - sum((L[r][i] * y[i] for i in range(r)), ca.SX(0.0))) / L[r][r]
    x = [ca.SX(0.0)] * k
    for r in reversed(range(k)):
        x[r] = (y[r] - sum((L[i][r] * x[i] for i in range(r + 1, k)), ca.SX(0.0))) / L[r][r]
    return ca.vertcat(*x), ratio
