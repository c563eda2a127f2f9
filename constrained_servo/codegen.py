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

from .epipolar import gradient_operator
from .exceptions import BackendNotInstalledError, SolverError
from .fast_laws import SELF_MOTION_EPS2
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
    def n_params_qp(self) -> int:
        """Fixed input of the QP cost: rig and F (66), points (3m), gain, two dampings."""
        return 66 + 3 * self.m + 3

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


class _Reader:
    """Consecutive slices of a flat symbolic vector."""

    def __init__(self, vec: ca.SX) -> None:
        self.vec, self.off = vec, 0

    def take(self, size: int) -> ca.SX:
        part = self.vec[self.off : self.off + size]
        self.off += size
        return part

    def matrix(self, rows: int, cols: int) -> ca.SX:
        return _row_major(self.take(rows * cols), rows, cols)


class _Cycle(NamedTuple):
    R: ca.SX
    o: ca.SX
    J_tool: ca.SX
    s: ca.SX
    s_goal: ca.SX
    q: ca.SX


def _read_cycle(x: ca.SX, m: int, n: int) -> _Cycle:
    r = _Reader(x)
    return _Cycle(r.matrix(3, 3), r.take(3), r.matrix(6, n), r.take(4 * m), r.take(4 * m), r.take(n))


def _image_jacobian(cycle: _Cycle, rig: _Reader, m: int) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX]:
    """Image Jacobian (4m x 6) at the current pose, min depth, and the gradient operator (B, b0).

    Reads the rig block of the parameters: projection (18 + 6), M (2 x 6), optical axes
    (2 x 3), principal points (2 x 2), B (16), b0 (4), then the points (3m).
    """
    lin = rig.matrix(3, 6)
    proj_off = rig.take(6)
    M = [rig.matrix(2, 3) for _ in range(2)]
    axis = [rig.take(3) for _ in range(2)]
    centre = [rig.take(2) for _ in range(2)]
    B = rig.matrix(4, 4)
    b0 = rig.take(4)
    pts = rig.matrix(m, 3)
    rows: list[ca.SX] = []
    min_depth = ca.SX(ca.inf)
    for i in range(m):
        r = cycle.R @ pts[i, :].T
        pw = r + cycle.o
        for c in range(2):
            h = lin[:, 3 * c : 3 * c + 3].T @ pw + proj_off[3 * c : 3 * c + 3]
            Z = h[2]
            min_depth = ca.fmin(min_depth, Z)
            for k in range(2):
                d = h[k] / Z - centre[c][k]
                a = (M[c][k, :].T - d * axis[c]) / Z
                rows.append(ca.horzcat(a.T, ca.cross(r, a).T))
    return ca.vertcat(*rows), min_depth, B, b0


def _normal_equations(
    law: Law, J: ca.SX, e: ca.SX, s: ca.SX, B: ca.SX, b0: ca.SX, m: int
) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(J^T W J, J^T W e, min |g_i|^2) as in :mod:`constrained_servo.fast_laws`."""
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
    return A, b, min_g2


def build_function(law: Law, layout: Layout) -> ca.Function:
    """The symbolic closed-form control step (see module docstring) for one law and size."""
    m, n = layout
    x = ca.SX.sym("x", layout.n_cycle)
    p = ca.SX.sym("p", layout.n_params)
    cyc = _read_cycle(x, m, n)
    rd = _Reader(p)
    J, min_depth, B, b0 = _image_jacobian(cyc, rd, m)
    gain, damping, dt, posture_gain = (rd.take(1) for _ in range(4))
    lower, upper, vlim, q_rest = (rd.take(n) for _ in range(4))
    A, b, min_g2 = _normal_equations(law, J, cyc.s - cyc.s_goal, cyc.s, B, b0, m)
    x_task, ratio = _cholesky_solve(A, b)
    screw = -gain * x_task
    J_tool, q = cyc.J_tool, cyc.q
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


def build_qp_cost_function(objective: Law, layout: Layout) -> ca.Function:
    r"""The QP law's primary cost, as :class:`~constrained_servo.qp.builder.QPBuilder` forms it.

    Output: the Hessian :math:`J_{tool}^\top A J_{tool}` + damping (n x n, row-major), the
    gradient (n), sigma, min depth, min |g|^2. Parameters after the rig block: gain [1/s],
    damping and self-motion damping [-] (relative to the normalised cost).
    """
    m, n = layout
    x = ca.SX.sym("x", layout.n_cycle)
    p = ca.SX.sym("p", layout.n_params_qp)
    cyc = _read_cycle(x, m, n)
    rd = _Reader(p)
    J, min_depth, B, b0 = _image_jacobian(cyc, rd, m)
    gain, damping, smd = (rd.take(1) for _ in range(3))
    A0, b, min_g2 = _normal_equations(objective, J, cyc.s - cyc.s_goal, cyc.s, B, b0, m)
    Jt = cyc.J_tool
    JJ = Jt @ Jt.T
    sigma = ca.sum1(ca.sum2(A0 * JJ)) / n
    sigma = ca.if_else(sigma > 0, sigma, 1.0)
    A = A0 / sigma
    eye6 = ca.SX.eye(6)
    inv_jj = ca.horzcat(*[_cholesky_solve(JJ + SELF_MOTION_EPS2 * eye6, eye6[:, k])[0]
                          for k in range(6)])
    A = A - smd * inv_jj
    H = Jt.T @ A @ Jt + (damping + smd) * ca.SX.eye(n)
    f = (Jt.T @ b) * (gain / sigma)
    out = ca.vertcat(ca.reshape(H.T, n * n, 1), f, sigma, min_depth, min_g2)
    name = f"cs_qpcost_{objective.value}_{m}_{n}"
    return ca.Function(name, [x, p], [out])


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


class _CompiledFunction:
    """A generated CasADi function of (x, p) -> out behind ctypes, with preallocated buffers."""

    def __init__(self, f: ca.Function, layout: Layout, n_params: int, n_out: int) -> None:
        self.layout = layout
        self._lib = ctypes.CDLL(str(compile_function(f)))
        self._fn = getattr(self._lib, f.name())
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn.restype = ctypes.c_int
        self._x = np.zeros(layout.n_cycle)
        self._p = np.zeros(n_params)
        self._out = np.zeros(n_out)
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
        m4, n6 = 4 * layout.m, 6 * layout.n
        x = self._x
        self._R, self._o, self._Jt = x[0:9], x[9:12], x[12 : 12 + n6]
        self._s = x[12 + n6 : 12 + n6 + m4]
        self._sg = x[12 + n6 + m4 : 12 + n6 + 2 * m4]
        self._q = x[12 + n6 + 2 * m4 :]

    def _set_parameters(self, rig: object, points_tool: FloatArray, rest: list[object]) -> None:
        B, b0 = gradient_operator(rig.F)  # type: ignore[attr-defined]
        parts = [
            rig._proj_lin.reshape(-1), rig._proj_off,  # type: ignore[attr-defined]
            rig._M[0].reshape(-1), rig._M[1].reshape(-1),  # type: ignore[attr-defined]
            rig._axis[0], rig._axis[1], rig._c[0], rig._c[1],  # type: ignore[attr-defined]
            B.reshape(-1), b0, np.asarray(points_tool, float).reshape(-1), *rest,
        ]
        self._p[:] = np.concatenate([np.ravel(np.asarray(a, dtype=float)) for a in parts])

    def _evaluate(
        self,
        R: FloatArray,
        o: FloatArray,
        J_tool: FloatArray,
        s: FloatArray,
        s_goal: FloatArray,
        q: FloatArray,
    ) -> FloatArray:
        np.copyto(self._R, R.reshape(-1))
        np.copyto(self._o, o)
        np.copyto(self._Jt, J_tool.reshape(-1))
        np.copyto(self._s, s)
        np.copyto(self._sg, s_goal)
        np.copyto(self._q, q)
        if self._fn(*self._ptrs, 0) != 0:
            raise SolverError("the compiled control law reported an evaluation error")
        return self._out.copy()


class CompiledLaw(_CompiledFunction):
    """A closed-form law compiled to C for fixed (law, m, n); parameters set at runtime."""

    def __init__(self, law: Law, m: int, n: int) -> None:
        if law not in (Law.LEFT, Law.RIGHT, Law.STEREO, Law.CONSTRAINED):
            raise SolverError(f"law {law.value!r} has no compiled form")
        layout = Layout(m, n)
        super().__init__(build_function(law, layout), layout, layout.n_params, layout.n_out)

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
        rest = [[gain, damping, dt, posture_gain], lower, upper, velocity_limit, q_rest]
        self._set_parameters(rig, points_tool, rest)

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
        out = self._evaluate(R, o, J_tool, s, s_goal, q)
        n = self.layout.n
        flags = out[n + 6 : 2 * n + 6]
        at_limit = np.flatnonzero(flags) if flags.any() else _NONE
        return CompiledStep(out[:n], out[n : n + 6], at_limit, out[-3], out[-2], out[-1])


class CompiledCost(NamedTuple):
    """The QP's primary cost from the compiled function."""

    hessian: FloatArray
    """(n, n) normalised, damped Hessian."""
    gradient: FloatArray
    """(n,) gradient."""
    scale: float
    """sigma, the normalisation of the cost."""
    min_depth: float
    min_gradient_norm2: float


class CompiledQPCost(_CompiledFunction):
    """The QP law's primary cost compiled to C for fixed (objective, m, n)."""

    def __init__(self, objective: Law, m: int, n: int) -> None:
        if objective not in (Law.STEREO, Law.CONSTRAINED):
            raise SolverError(f"objective {objective.value!r} has no compiled QP cost")
        layout = Layout(m, n)
        f = build_qp_cost_function(objective, layout)
        super().__init__(f, layout, layout.n_params_qp, n * n + n + 3)

    def set_parameters(
        self, rig: object, points_tool: FloatArray, gain: float, damping: float,
        self_motion_damping: float,
    ) -> None:
        """Load the rig, points, gain [1/s] and the two relative dampings [-]."""
        self._set_parameters(rig, points_tool, [[gain, damping, self_motion_damping]])

    def __call__(
        self,
        R: FloatArray,
        o: FloatArray,
        J_tool: FloatArray,
        s: FloatArray,
        s_goal: FloatArray,
        q: FloatArray,
    ) -> CompiledCost:
        """The cost of one cycle (q is unused by the cost; kept for one input layout)."""
        out = self._evaluate(R, o, J_tool, s, s_goal, q)
        n = self.layout.n
        return CompiledCost(
            out[: n * n].reshape(n, n), out[n * n : n * n + n], out[-3], out[-2], out[-1]
        )


_NONE = np.zeros(0, dtype=np.intp)
