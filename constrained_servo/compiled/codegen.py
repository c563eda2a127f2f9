r"""C code generation helpers: the compiler, the cache folder, a symbolic SPD solve.

The compiled control steps themselves are in :mod:`constrained_servo.compiled.closed_form`.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import casadi as ca

from ..exceptions import BackendNotInstalledError, SolverError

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


def require_compiler() -> str:
    """The C compiler, or a clear error saying how to get one."""
    compiler = find_compiler()
    if compiler is None:
        raise BackendNotInstalledError(
            "the compiled control law needs a C compiler: install one "
            "(e.g. 'apt-get install gcc') or use accelerate='numpy'"
        )
    return compiler


def build_shared_library(code: str, lib: Path) -> Path:
    """Compile C source ``code`` into the shared library ``lib`` (atomically: parallel
    workers may build the same library)."""
    compiler = require_compiler()
    lib.parent.mkdir(parents=True, exist_ok=True)
    c_file = lib.with_suffix(f".{os.getpid()}.c")
    c_file.write_text(code)
    tmp_lib = lib.with_suffix(f".{os.getpid()}.tmp")
    cmd = [compiler, "-O2", "-shared", "-fPIC", "-o", str(tmp_lib), str(c_file)]
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    except subprocess.CalledProcessError as e:
        raise SolverError(f"compiling the control law failed: {e.stderr.strip()[:500]}") from e
    finally:
        c_file.unlink(missing_ok=True)
    os.replace(tmp_lib, lib)
    return lib


def compile_function(f: ca.Function) -> Path:
    """Generate C for one CasADi function and compile it into the cache (reused when the
    generated source is the same)."""
    require_compiler()
    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            f.generate(f"{f.name()}.c")
        finally:
            os.chdir(cwd)
        code = (Path(tmp) / f"{f.name()}.c").read_text()
    digest = hashlib.sha256(code.encode()).hexdigest()[:16]
    lib = cache_dir() / f"{f.name()}_{digest}.so"
    return lib if lib.exists() else build_shared_library(code, lib)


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
