r"""C code generation helpers: the compiler, the cache folder, a symbolic SPD solve.

The compiled control steps themselves are in :mod:`constrained_servo.compiled`.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import casadi as ca


def find_compiler() -> str | None:
    """The C compiler to use: $CC, else cc, gcc or clang on PATH."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def cache_dir() -> Path:
    """Where compiled laws are kept ($CONSTRAINED_SERVO_CACHE or the user cache)."""
    root = os.environ.get("CONSTRAINED_SERVO_CACHE")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "constrained_servo"


def cholesky_solve(A: ca.SX, b: ca.SX) -> tuple[ca.SX, ca.SX]:
    """x = A^{-1} b by Cholesky (as LAPACK's dposv), and the Hadamard ratio prod(L_jj^2 / A_jj)."""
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
        y[r] = (b[r] - sum((L[r][i] * y[i] for i in range(r)), ca.SX(0.0))) / L[r][r]
    x = [ca.SX(0.0)] * k
    for r in reversed(range(k)):
        x[r] = (y[r] - sum((L[i][r] * x[i] for i in range(r + 1, k)), ca.SX(0.0))) / L[r][r]
    return ca.vertcat(*x), ratio
