r"""The closed-form control step generated as C by CasADi, compiled once, called via ctypes.

The numpy path of :class:`~constrained_servo.controller.StereoServoController` is the
readable reference; this module builds the *same* algebra (features, image Jacobian
at the current pose, epipolar weighting, eq. 4 / eq. 9, damped joint mapping with the
null-space term, joint-limit clipping) as one CasADi ``SX`` function, generates C,
compiles it with the system C compiler into a cache folder and calls it through
ctypes. Python then only copies the inputs of a cycle into preallocated buffers.

The rig, the points, the gains and the limits are parameters, not constants, so one
compiled library serves every rig of a given (law, m, n): a study over 99 rig
positions compiles once.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import NamedTuple

import casadi as ca
import numpy as np
from numpy.typing import NDArray

from .exceptions import BackendNotInstalledError, SolverError
from .fast_laws import gradient_operator
from .laws import Law

FloatArray = NDArray[np.float64]
_DP = ctypes.POINTER(ctypes.c_double)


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


class Layout(NamedTuple):
    """Sizes of the generated function's inputs and output."""

    m: int
    n: int

    @property
    def n_cycle(self) -> int:
        """Per-cycle input: R (9), o (3), J_tool (6n), s (4m), s* (4m), q (n)."""
        return 12 + 6 * self.n + 8 * self.m + self.n

    @property
    def n_params(self) -> int:
        """Fixed input: rig and F (66), points (3m), gain, damping, dt, posture gain, limits (4n)."""
        return 66 + 3 * self.m + 4 + 4 * self.n

    @property
    def n_out(self) -> int:
        """Output: qdot (n), screw (6), at-limit flags (n), min depth, min |g|^2, Hadamard ratio."""
        return 2 * self.n + 9


def _row_major(x: ca.SX, rows: int, cols: int) -> ca.SX:
    return ca.reshape(x, cols, rows).T


def _cholesky_solve(A: ca.SX, b: ca.SX) -> tuple[ca.SX, ca.SX]:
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


def build_function(law: Law, layout: Layout) -> ca.Function:
    """The symbolic control step (see module docstring) for one law and size."""
    m, n = layout
    x = ca.SX.sym("x", layout.n_cycle)
    p = ca.SX.sym("p", layout.n_params)
    off = 0

    def cut(vec: ca.SX, size: int) -> ca.SX:
        nonlocal off
        part = vec[off : off + size]
        off += size
        return part

    R = _row_major(cut(x, 9), 3, 3)
    o = cut(x, 3)
    J_tool = _row_major(cut(x, 6 * n), 6, n)
    s = cut(x, 4 * m)
    s_goal = cut(x, 4 * m)
    q = cut(x, n)
    off = 0
    lin = _row_major(cut(p, 18), 3, 6)
    proj_off = cut(p, 6)
    M = [_row_major(cut(p, 6), 2, 3) for _ in range(2)]
    axis = [cut(p, 3) for _ in range(2)]
    centre = [cut(p, 2) for _ in range(2)]
    B = _row_major(cut(p, 16), 4, 4)
    b0 = cut(p, 4)
    pts = _row_major(cut(p, 3 * m), m, 3)
    gain, damping, dt, posture_gain = (cut(p, 1) for _ in range(4))
    lower, upper, vlim, q_rest = (cut(p, n) for _ in range(4))

    rows: list[ca.SX] = []
    min_depth = ca.SX(ca.inf)
    for i in range(m):
        r = R @ pts[i, :].T
        pw = r + o
        for c in range(2):
            h = lin[:, 3 * c : 3 * c + 3].T @ pw + proj_off[3 * c : 3 * c + 3]
            Z = h[2]
            min_depth = ca.fmin(min_depth, Z)
            for k in range(2):
                d = h[k] / Z - centre[c][k]
                a = (M[c][k, :].T - d * axis[c]) / Z
                rows.append(ca.horzcat(a.T, ca.cross(r, a).T))
    J = ca.vertcat(*rows)
    e = s - s_goal
    if law in (Law.LEFT, Law.RIGHT):
        first = 0 if law is Law.LEFT else 2
        idx = [4 * i + first + k for i in range(m) for k in range(2)]
        J, e = J[idx, :], e[idx]
    A, b = J.T @ J, J.T @ e
    min_g2 = ca.SX(1.0)
    if law is Law.CONSTRAINED:
        min_g2 = ca.SX(ca.inf)
        for i in range(m):
            g = (s[4 * i : 4 * i + 4].T @ B).T + b0
            g2 = ca.dot(g, g)
            min_g2 = ca.fmin(min_g2, g2)
            n_i = (g.T @ J[4 * i : 4 * i + 4, :]).T
            A = A - (n_i @ n_i.T) / g2
            b = b - n_i * (ca.dot(g, e[4 * i : 4 * i + 4]) / g2)
    x_task, ratio = _cholesky_solve(A, b)
    screw = -gain * x_task
    D = J_tool @ J_tool.T + damping * damping * ca.SX.eye(6)
    z = -posture_gain * (q - q_rest)
    qdot = z + J_tool.T @ _cholesky_solve(D, screw - J_tool @ z)[0]
    worst = ca.mmax(ca.fabs(qdot) / vlim)
    v = qdot * ca.if_else(worst > 1, 1 / worst, 1)
    vmin = ca.fmin(lower - q, 0) / dt
    vmax = ca.fmax(upper - q, 0) / dt
    clipped = ca.fmin(ca.fmax(v, vmin), vmax)
    at_limit = ca.fabs(clipped - v) > 0
    out = ca.vertcat(clipped, J_tool @ clipped, at_limit, min_depth, min_g2, ratio)
    return ca.Function(f"cs_{law.value}_{m}_{n}", [x, p], [out])


def compile_function(f: ca.Function) -> Path:
    """Generate C for ``f`` and compile it into the cache (reused when the source matches)."""
    compiler = find_compiler()
    if compiler is None:
        raise BackendNotInstalledError(
            "the compiled control law needs a C compiler: install one "
            "(e.g. 'apt-get install gcc') or use accelerate='numpy'"
        )
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"{f.name()}.c"
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            f.generate(src.name)
        finally:
            os.chdir(cwd)
        code = src.read_text()
    digest = hashlib.sha256(code.encode()).hexdigest()[:16]
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    lib = folder / f"{f.name()}_{digest}.so"
    if lib.exists():
        return lib
    c_file = folder / f"{f.name()}_{digest}.c"
    c_file.write_text(code)
    tmp_lib = lib.with_suffix(f".{os.getpid()}.tmp")
    cmd = [compiler, "-O2", "-shared", "-fPIC", "-o", str(tmp_lib), str(c_file)]
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    except subprocess.CalledProcessError as e:
        raise SolverError(f"compiling the control law failed: {e.stderr.strip()[:500]}") from e
    os.replace(tmp_lib, lib)  # atomic: parallel workers may compile the same law
    return lib


class CompiledStep(NamedTuple):
    """Raw outputs of one compiled cycle."""

    qdot: FloatArray
    screw: FloatArray
    at_limit: NDArray[np.intp]
    min_depth: float
    min_gradient_norm2: float
    hadamard_ratio: float


class CompiledLaw:
    """A closed-form law compiled to C for fixed (law, m, n); parameters set at runtime."""

    def __init__(self, law: Law, m: int, n: int) -> None:
        if law not in (Law.LEFT, Law.RIGHT, Law.STEREO, Law.CONSTRAINED):
            raise SolverError(f"law {law.value!r} has no compiled form")
        self.layout = Layout(m, n)
        f = build_function(law, self.layout)
        self._lib = ctypes.CDLL(str(compile_function(f)))
        self._fn = getattr(self._lib, f.name())
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._x = np.zeros(self.layout.n_cycle)
        self._p = np.zeros(self.layout.n_params)
        self._out = np.zeros(self.layout.n_out)
        self._iw = np.zeros(max(1, f.sz_iw()), dtype=np.int64)
        self._w = np.zeros(max(1, f.sz_w()))
        self._args = (_DP * max(2, f.sz_arg()))(
            self._x.ctypes.data_as(_DP), self._p.ctypes.data_as(_DP)
        )
        self._res = (_DP * max(1, f.sz_res()))(self._out.ctypes.data_as(_DP))
        self._ptrs = (
            ctypes.cast(self._args, ctypes.c_void_p),
            ctypes.cast(self._res, ctypes.c_void_p),
            self._iw.ctypes.data,
            self._w.ctypes.data,
        )
        m4, n6 = 4 * m, 6 * n
        x = self._x
        self._R, self._o, self._Jt = x[0:9], x[9:12], x[12 : 12 + n6]
        self._s = x[12 + n6 : 12 + n6 + m4]
        self._sg = x[12 + n6 + m4 : 12 + n6 + 2 * m4]
        self._q = x[12 + n6 + 2 * m4 :]

    def set_parameters(
        self,
        rig: object,
        points_tool: FloatArray,
        gain: float,
        damping: float,
        dt: float,
        posture_gain: float,
        lower: FloatArray,
        upper: FloatArray,
        velocity_limit: FloatArray,
        q_rest: FloatArray,
    ) -> None:
        """Load the rig (a :class:`StereoRig`), points, gains [1/s], dt [s] and limits."""
        B, b0 = gradient_operator(rig.F)  # type: ignore[attr-defined]
        parts = [
            rig._proj_lin.reshape(-1), rig._proj_off,  # type: ignore[attr-defined]
            rig._M[0].reshape(-1), rig._M[1].reshape(-1),  # type: ignore[attr-defined]
            rig._axis[0], rig._axis[1], rig._c[0], rig._c[1],  # type: ignore[attr-defined]
            B.reshape(-1), b0, np.asarray(points_tool, float).reshape(-1),
            [gain, damping, dt, posture_gain], lower, upper, velocity_limit, q_rest,
        ]
        self._p[:] = np.concatenate([np.ravel(a) for a in parts])

    def __call__(
        self,
        R: FloatArray,
        o: FloatArray,
        J_tool: FloatArray,
        s: FloatArray,
        s_goal: FloatArray,
        q: FloatArray,
    ) -> CompiledStep:
        """One cycle: inputs as the numpy path gets them (R, o, J_tool from Pinocchio)."""
        np.copyto(self._R, R.reshape(-1))
        np.copyto(self._o, o)
        np.copyto(self._Jt, J_tool.reshape(-1))
        np.copyto(self._s, s)
        np.copyto(self._sg, s_goal)
        np.copyto(self._q, q)
        if self._fn(*self._ptrs, 0) != 0:
            raise SolverError("the compiled control law reported an evaluation error")
        n = self.layout.n
        out = self._out.copy()
        flags = out[n + 6 : 2 * n + 6]
        at_limit = np.flatnonzero(flags) if flags.any() else _NONE
        return CompiledStep(out[:n], out[n : n + 6], at_limit, out[-3], out[-2], out[-1])


_NONE = np.zeros(0, dtype=np.intp)
