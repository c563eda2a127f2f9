r"""The whole control step from q to qdot generated as C by CasADi: one C call per cycle.

The numpy laws are the readable reference; this module builds the *same* step as one
CasADi graph and compiles it once:

- the tool pose and Jacobian from the ``pin.Model`` itself
  (:mod:`constrained_servo.compiled.symbolic_kinematics`), so Pinocchio is not called;
- per point, with CasADi's ``map`` (a loop in C, so the code size does not grow with m):
  the image Jacobian rows, the epipolar weighting and the point's share of the 7x7 normal
  matrix :math:`[J \mid e]^\top W [J \mid e]` (see :mod:`constrained_servo.laws.fused`);
  a lost point (``visible[i]`` false or a NaN in its features) weighs zero;
- the law (eq. 2/4/9, Cholesky with the Hadamard-ratio rank test), the damped joint
  mapping with the posture term, the joint-limit clipping (the QP law's step, built on
  the same per-point loop, is in :mod:`constrained_servo.compiled.qp`);
- every input check the numpy path makes, as a status code (:data:`STATUS`); Python maps a
  non-zero status to the project exception the numpy path raises, with its message.

The rig, the points, the gains and the limits are parameters, so one library serves every
rig of a given (law, m, model). Libraries are cached on disk per (law, m, model digest,
generator version) in :func:`constrained_servo.compiled.codegen.cache_dir`: a second process loads
them without building a graph or calling the compiler. Each library exports one entry
point per step, ``int cs_run(double *mem)``, working on one preallocated buffer (inputs,
parameters, outputs, work): Python calls it through ctypes with a cached pointer.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..constants import ABSURD_PX, DEGENERATE_GRADIENT_TOL, MIN_DEPTH, SINGULAR_RATIO
from ..exceptions import SolverError
from ..geometry.stereo import StereoRig
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.reference import Law
from .codegen import (
    Reader,
    build_shared_library,
    cache_dir,
    cholesky_solve,
    require_compiler,
)
from .projection import RIG_SIZE, project_point, rig_parameters, rig_symbols
from .symbolic_kinematics import model_digest, tool_kinematics

#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any

#: Status codes of the generated step, in the order the numpy path checks.
STATUS = {
    0: "ok",
    1: "s_goal is not finite",
    2: "s has infinite entries",
    3: "q is not finite",
    4: "a point is behind a camera",
    5: "the epipolar gradient vanishes",
    6: "the normal matrix is singular",
    7: "the step is not finite",
}
PACKAGE_ROOT = Path(__file__).resolve().parent.parent


def generator_version(root: Path = PACKAGE_ROOT) -> str:
    """Hash of every source file of the package and of CasADi's version.

    The generated C bakes in constants from many modules (checks, tolerances, layouts):
    hashing them all is the only key that cannot go stale when one of them changes.
    """
    h = hashlib.sha256(getattr(ca, "__version__", "").encode())
    for path in sorted(root.rglob("*.py")):
        h.update(path.relative_to(root).as_posix().encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


_VERSION = generator_version()


# -- layouts -------------------------------------------------------------------------------
class StepLayout(NamedTuple):
    """Offsets of the closed-form step's buffer: x (inputs), p (parameters), out, w."""

    m: int
    nq: int
    n: int

    @property
    def n_x(self) -> int:
        """q (nq), s (4m), s* (4m), visible (m)."""
        return self.nq + 9 * self.m

    @property
    def n_p(self) -> int:
        """Rig (66), points (3m), gain (3), damping, dt, posture gain, limits and rest (4n)."""
        return RIG_SIZE + 3 * self.m + 6 + 4 * self.n

    @property
    def n_out(self) -> int:
        """qdot (n), screw (6), e (4m), at-limit flags (n), count, inexact, status, Hadamard
        ratio, lost."""
        return 2 * self.n + 6 + 4 * self.m + 5


# -- symbolic pieces ----------------------------------------------------------------------
def finite(x: Sym) -> Sym:
    """1 when every entry is finite (NaN and inf fail |x| < inf)."""
    ok = ca.SX(1.0)
    for k in range(x.numel()):
        ok = ca.logic_and(ok, ca.fabs(x[k]) < ca.inf)
    return ok


def point_function(law: Law, stacked: bool = False, rows: int = 0) -> ca.Function:
    r"""One point's share of [J | e]^T W [J | e] (A 6x6, b 6, e^T W e), its error and flags.

    Inputs: R (3x3), o (3), point in the tool frame (3), s_i (4), s*_i (4), visible (1), rig.
    Flags: goal not finite, s infinite, behind a camera (measured points), vanishing
    gradient, lost. With ``stacked``, the share of the unweighted J^T J follows (36), for
    the rank test of the visible points.

    With ``rows = n`` (the QP's visibility rows or image-centre task), two more inputs, the
    tool Jacobian (6 x n) and the visibility block (upper bounds (4), lower bound, recovery,
    dt), and more outputs: the point's joint-space image Jacobian rows
    :math:`J_{q,i} = J_i J_{tool}` row-major (4n, zero for a lost point) twice (stacked and
    summed), its features (its goal when lost) for the sum, its visibility rows
    :math:`\pm J_{q,i} \Delta t` and bounds (relaxed by ``recovery`` where already
    violated), the count of relaxed rows and a flag for non-finite rows.
    """
    R, o = ca.SX.sym("R", 3, 3), ca.SX.sym("o", 3)
    pt, s, sg, vis = ca.SX.sym("pt", 3), ca.SX.sym("s", 4), ca.SX.sym("sg", 4), ca.SX.sym("vis")
    rig = ca.SX.sym("rig", RIG_SIZE)
    rs = rig_symbols(rig)
    B, b0 = rs.B, rs.b0
    # NaN features mark a lost point (as the controller's mask); inf is an error.
    # A finite feature beyond ABSURD_PX is tracker garbage: lost too, as in the numpy path.
    has_nan, bad_s = ca.SX(0.0), ca.SX(0.0)
    for k in range(4):
        has_nan = ca.logic_or(has_nan, ca.logic_not(ca.fabs(s[k]) <= ca.inf))
        has_nan = ca.logic_or(
            has_nan, ca.logic_and(ca.fabs(s[k]) >= ABSURD_PX, ca.fabs(s[k]) < ca.inf)
        )
        bad_s = ca.logic_or(bad_s, ca.fabs(s[k]) == ca.inf)
    lost = ca.logic_or(vis == 0, has_nan)
    bad_goal = ca.logic_not(finite(sg))
    s_safe = ca.if_else(lost, sg, s)
    r = R @ pt
    pw = r + o
    seen = project_point(rs, pw)
    min_z = ca.SX(ca.inf)
    for Z in seen.depths:
        min_z = ca.fmin(min_z, Z)
    J = ca.vertcat(*[ca.horzcat(a.T, ca.cross(r, a).T) for a in seen.rates])
    e = s_safe - sg
    if law in (Law.LEFT, Law.RIGHT):
        first = 0 if law is Law.LEFT else 2
        Jc, ec = J[first : first + 2, :], e[first : first + 2]
        A, b, ee = Jc.T @ Jc, Jc.T @ ec, ca.dot(ec, ec)
        bad_grad = ca.SX(0.0)
    else:
        A, b, ee = J.T @ J, J.T @ e, ca.dot(e, e)
        bad_grad = ca.SX(0.0)
        if law is Law.CONSTRAINED:
            g = (s_safe.T @ B).T + b0
            g2 = ca.dot(g, g)
            bad_grad = ca.logic_not(g2 > DEGENERATE_GRADIENT_TOL**2)
            g2 = ca.if_else(bad_grad, 1.0, g2)
            n_i = J.T @ g
            ge = ca.dot(g, e)
            A = A - (n_i @ n_i.T) / g2
            b = b - n_i * (ge / g2)
            ee = ee - ge * ge / g2
    keep = ca.logic_not(lost)
    share = ca.vertcat(ca.vec(A), b, ee)
    if stacked:
        share = ca.vertcat(share, ca.vec(J.T @ J))
    normal = ca.if_else(keep, share, ca.SX.zeros(share.numel(), 1))
    flags = ca.vertcat(
        bad_goal, bad_s, ca.logic_and(keep, ca.logic_not(min_z > MIN_DEPTH)), bad_grad, lost
    )
    name = f"cs_point_{law.value}" + ("_rank" if stacked else "") + (f"_rows{rows}" if rows else "")
    if not rows:
        return ca.Function(name, [R, o, pt, s, sg, vis, rig], [normal, flags, e])
    Jt, vpar = ca.SX.sym("Jt", 6, rows), ca.SX.sym("vpar", 7)
    high, low, recovery, dt = vpar[:4], vpar[4], vpar[5], vpar[6]
    jq = ca.if_else(keep, ca.vec((J @ Jt).T), ca.SX.zeros(4 * rows, 1))
    h_up, h_lo = high - s_safe, s_safe - low
    n_relaxed = ca.sum1(h_up < 0) + ca.sum1(h_lo < 0)
    h_up = ca.if_else(h_up < 0, h_up * recovery, h_up)
    h_lo = ca.if_else(h_lo < 0, h_lo * recovery, h_lo)
    bad_rows = ca.logic_not(ca.logic_and(finite(jq), finite(ca.vertcat(h_up, h_lo))))
    return ca.Function(
        name,
        [R, o, pt, s, sg, vis, rig, Jt, vpar],
        [
            normal,
            flags,
            e,
            jq,
            jq,
            s_safe,
            jq * dt,
            -jq * dt,
            h_up,
            h_lo,
            ca.vertcat(n_relaxed, bad_rows),
        ],
    )


class ImageRows(NamedTuple):
    """The per-point loop's joint-space image rows, summed or stacked (see :func:`per_point`)."""

    jq_sum: Sym
    """(4n,) sum of the joint-space image Jacobian rows (row-major 4 x n)."""
    s_sum: Sym
    """(4,) sum of the (goal-filled) features."""
    G: Sym
    """(8m n,) visibility rows, row-major (8m, n): upper sides of all features, then lower."""
    h: Sym
    """(8m,) their bounds."""
    row_flags: Sym
    """(2,) relaxed row count, non-finite rows."""


class PointSums(NamedTuple):
    """The per-point outputs over all points (the C loop of :func:`per_point`)."""

    normal: Sym
    """Summed normal matrix shares (43, or 79 with the rank block)."""
    flags: Sym
    """Summed flags (5)."""
    e: Sym
    """(4m,) errors."""
    rows: ImageRows | None = None
    """The image rows, when asked for (``Jt`` given)."""


def per_point(
    law: Law,
    m: int,
    R: Sym,
    o: Sym,
    x: Reader,
    p_points: Sym,
    rig: Sym,
    stacked: bool = False,
    Jt: Sym | None = None,
    vpar: Sym | None = None,
) -> PointSums:
    """Sum over the points (a C loop) of the normal matrix shares; flags summed; e stacked.

    With ``Jt`` and ``vpar`` (see :func:`point_function`), the image rows too.
    """
    rows = 0 if Jt is None else int(Jt.shape[1])
    f = point_function(law, stacked, rows)
    s = ca.reshape(x.take(4 * m), 4, m)
    sg = ca.reshape(x.take(4 * m), 4, m)
    vis = ca.reshape(x.take(m), 1, m)
    pts = ca.reshape(p_points, 3, m)
    args = [R, o, pts, s, sg, vis, rig] + ([Jt, vpar] if rows else [])
    if m == 1:
        res = f(*args)
    else:
        fixed = [0, 1, 6] + ([7, 8] if rows else [])
        reduced = [0, 1] + ([4, 5, 10] if rows else [])
        res = f.map(f"{f.name()}_map{m}", "serial", m, fixed, reduced)(*args)
    if not rows:
        return PointSums(res[0], res[1], ca.vec(res[2]))
    normal, flags, e, jq, jq_sum, s_sum, g_up, g_lo, h_up, h_lo, row_flags = res
    return PointSums(
        normal,
        flags,
        ca.vec(e),
        ImageRows(
            jq_sum,
            s_sum,
            ca.vertcat(ca.vec(g_up), ca.vec(g_lo)),
            ca.vertcat(ca.vec(h_up), ca.vec(h_lo)),
            row_flags,
        ),
    )


def adaptive_gain(ee: Sym, g_inf: Sym, span: Sym, slope: Sym) -> Sym:
    """The adaptive gain of the weighted error norm (a fixed one when span = 0)."""
    x = ca.sqrt(ca.fmax(ee, 0.0))
    return (
        ca.if_else(span > 0, span * ca.exp(-slope * x / ca.if_else(span > 0, span, 1.0)), 0.0)
        + g_inf
    )


def first_failure(checks: list[Sym]) -> Sym:
    """The code of the first failing check (1-based), 0 if none fails."""
    status = ca.SX(0.0)
    for code in reversed(range(len(checks))):
        status = ca.if_else(checks[code], code + 1, status)
    return status


def _closed_form_tail(law: Law, layout: StepLayout) -> ca.Function:
    """Normal matrix, kinematics and parameters -> the closed-form step's output."""
    n, nq = layout.n, layout.nq
    normal, flags = ca.SX.sym("normal", 43), ca.SX.sym("flags", 5)
    q, Jt = ca.SX.sym("q", nq), ca.SX.sym("J", 6, n)
    par = ca.SX.sym("par", 6 + 4 * n)
    rd = Reader(par)
    g_inf, span, slope, damping, dt, posture_gain = (rd.take(1) for _ in range(6))
    lower, upper, vlim, q_rest = (rd.take(n) for _ in range(4))
    A = ca.reshape(normal[:36], 6, 6)
    b, ee = normal[36:42], normal[42]
    gain = adaptive_gain(ee, g_inf, span, slope)
    x_task, ratio = cholesky_solve(A, b)
    screw = -gain * x_task
    # Task and null-space parts of the damped least squares (joint_mapping's
    # screw_to_joint_velocity_parts), limited as limit_with_secondary: the task part scaled
    # into the velocity limits and clipped to the position bounds, the posture part then
    # scaled (never clipped per joint, which would leak it into the task) to fit.
    z = -posture_gain * (q - q_rest)
    D = Jt @ Jt.T + damping * damping * ca.SX.eye(6)
    both = Jt.T @ cholesky_solve(D, ca.horzcat(screw, Jt @ z))[0]  # one factorisation
    task, null = both[:, 0], z - both[:, 1]
    worst = ca.mmax(ca.fabs(task) / vlim)
    v = task * ca.if_else(worst > 1, 1 / ca.if_else(worst > 1, worst, 1.0), 1)
    lo = ca.fmax(ca.fmin(lower - q, 0) / dt, -vlim)
    hi = ca.fmin(ca.fmax(upper - q, 0) / dt, vlim)
    t = ca.fmin(ca.fmax(v, lo), hi)
    at_limit = ca.fabs(t - v) > 0
    safe_null = ca.if_else(null == 0, 1.0, null)
    room = ca.if_else(
        null > 0, (hi - t) / safe_null, ca.if_else(null < 0, (lo - t) / safe_null, ca.inf)
    )
    alpha = ca.fmin(ca.fmax(ca.mmin(room), 0.0), 1.0)
    clipped = ca.fmin(ca.fmax(t + alpha * null, lo), hi)
    status = first_failure(
        [
            flags[0] > 0,
            flags[1] > 0,
            ca.logic_not(finite(q)),
            flags[2] > 0,
            flags[3] > 0,
            ca.logic_not(ratio > SINGULAR_RATIO),
            ca.logic_not(finite(clipped)),
        ]
    )
    ok = status == 0
    qdot_out = ca.if_else(ok, clipped, ca.SX.zeros(n))
    screw_out = ca.if_else(ok, Jt @ clipped, ca.SX.zeros(6))
    # Rounding can leave q + qdot dt an ulp past a bound (or q starts outside): flag the
    # command for the exact limit pass of the controller, which then runs in numpy.
    nxt = q + qdot_out * dt
    inexact = ca.logic_or(ca.mmax(nxt - upper) > 0, ca.mmax(lower - nxt) > 0)
    inexact = ca.logic_or(inexact, ca.mmax(ca.fabs(qdot_out) - vlim) > 0)
    out = ca.vertcat(
        qdot_out, screw_out, at_limit, ca.sum1(at_limit), inexact, status, ratio, flags[4]
    )
    return ca.Function(f"cs_tail_{law.value}", [normal, flags, q, Jt, par], [out])


def build_step(law: Law, model: pin.Model, frame: str, m: int) -> ca.Function:
    """The closed-form step ``(x, p) -> out`` (see :class:`StepLayout`) as one CasADi function."""
    layout = StepLayout(m, int(model.nq), int(model.nv))
    x, p = ca.MX.sym("x", layout.n_x), ca.MX.sym("p", layout.n_p)
    xr, pr = Reader(x), Reader(p)
    q = xr.take(layout.nq)
    rig = pr.take(RIG_SIZE)
    points = pr.take(3 * m)
    fk = step_kinematics(model, frame)
    R, o, Jt = fk(q)
    normal, flags, e = per_point(law, m, R, o, xr, points, rig)[:3]
    tail = _closed_form_tail(law, layout)(normal, flags, q, Jt, pr.take(6 + 4 * layout.n))
    n = layout.n
    out = ca.vertcat(tail[: n + 6], e, tail[n + 6 :])
    return ca.Function(f"cs_step_{law.value}", [x, p], [out])


def step_kinematics(model: pin.Model, frame: str) -> ca.Function:
    """The tool kinematics of ``frame`` as a CasADi function of q (for tests and tools)."""
    qs = ca.SX.sym("q", model.nq)
    k = tool_kinematics(model, frame, qs)
    return ca.Function("cs_kinematics", [qs], [k.rotation, k.position, k.jacobian])


# -- C generation, compilation, cache ----------------------------------------------------
class Entry(NamedTuple):
    """One exported entry point: a generated function and where its arguments live in mem."""

    name: str
    function: ca.Function
    args: tuple[int, ...]
    """Offsets (in doubles) of each input inside mem."""
    out: int
    """Offset of the (single) output inside mem."""
    status: int
    """Offset of the status inside mem."""


def _wrapper(entries: list[Entry], w_offset: int) -> str:
    lines = ["", "/* constrained_servo: one entry point per step on one buffer */"]
    for e in entries:
        f = e.function
        lines += [
            f"int {e.name}(casadi_real* mem) {{",
            f"  const casadi_real* arg[{max(1, f.sz_arg())}];",
            f"  casadi_real* res[{max(1, f.sz_res())}];",
            f"  casadi_int iw[{max(1, f.sz_iw())}];",
        ]
        lines += [f"  arg[{i}] = mem + {off};" for i, off in enumerate(e.args)]
        lines += [
            f"  res[0] = mem + {e.out};",
            f"  if ({f.name()}(arg, res, iw, mem + {w_offset}, 0)) return -1;",
            f"  return (int) mem[{e.status}];",
            "}",
        ]
    return "\n".join(lines) + "\n"


def _compile(name: str, build, cache_key: str) -> tuple[Path, dict]:
    """The cached library for ``cache_key``, building it with ``build()`` when missing.

    ``build()`` returns (entries, n_mem_without_work, extra metadata).
    """
    folder = cache_dir()
    lib = folder / f"{name}_{cache_key}.so"
    meta_file = lib.with_suffix(".json")
    if lib.exists() and meta_file.exists():
        return lib, json.loads(meta_file.read_text())
    require_compiler()
    entries, n_mem, meta = build()
    sz_w = max(max(1, e.function.sz_w()) for e in entries)
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for e in entries:
            cg.add(e.function)
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            cg.generate()
        finally:
            os.chdir(cwd)
        code = (Path(tmp) / f"{name}.c").read_text() + _wrapper(entries, n_mem)
    build_shared_library(code, lib)
    meta = {**meta, "n_mem": n_mem + sz_w}
    tmp_meta = meta_file.with_suffix(f".{os.getpid()}.jsontmp")
    tmp_meta.write_text(json.dumps(meta))
    os.replace(tmp_meta, meta_file)
    return lib, meta


def cache_key(kind: str, law: Law, m: int, model: pin.Model, frame: str) -> str:
    """The cache key of a compiled step: (kind, law, m, model digest, generator version)."""
    text = f"{kind} {law.value} {m} {model_digest(model, frame)} {_VERSION}"
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class Library:
    """A loaded step library: its buffer ``mem`` and its entry points as ctypes functions."""

    def __init__(self, path: Path, meta: dict, entries: tuple[str, ...]) -> None:
        self.path = path
        self._lib = ctypes.CDLL(str(path))
        self.mem = np.zeros(int(meta["n_mem"]))
        self.pointer = ctypes.c_void_p(self.mem.ctypes.data)
        self.functions = []
        for name in entries:
            fn = getattr(self._lib, name)
            fn.argtypes = [ctypes.c_void_p]
            fn.restype = ctypes.c_int
            self.functions.append(fn)


# -- the steps -----------------------------------------------------------------------------
def gain_parameters(gain: float, schedule: object | None) -> list[float]:
    """(g_inf, span, slope): a fixed gain, or an :class:`AdaptiveGain`'s."""
    if schedule is None:
        return [float(gain), 0.0, 0.0]
    g_inf = float(schedule.at_infinity)  # type: ignore[attr-defined]
    span = float(schedule.at_zero) - g_inf  # type: ignore[attr-defined]
    return [g_inf, span, float(schedule.slope_at_zero)]  # type: ignore[attr-defined]


def _error_class(status: int) -> type[Exception]:
    from ..exceptions import DegenerateRigError, NonFiniteError, SingularTaskError, VisibilityError

    return {
        1: NonFiniteError,
        2: NonFiniteError,
        3: NonFiniteError,
        4: VisibilityError,
        5: DegenerateRigError,
        6: SingularTaskError,
    }.get(status, SolverError)


Reference = Callable[[object, object, object, object], object]


class CompiledStep:
    """Shared input handling of the compiled steps: buffers, shape checks, error mapping.

    Values (finite, depth, rank) are checked in C; when C reports a failure, ``reference``
    (the numpy path) runs on the same inputs to raise its exception with its message.
    """

    kind: str
    implementation = "compiled"

    def _setup(
        self,
        law: Law,
        model: pin.Model,
        frame: str,
        m: int,
        layout,
        build,
        entries: tuple[str, ...],
        reference: Reference | None,
        variant: str = "",
    ) -> None:
        """Load (or build and cache) the library; ``variant`` names a compile-time option set."""
        self.law, self.m, self.layout, self.reference = law, m, layout, reference
        kind = f"{self.kind}{variant}"
        key = cache_key(kind, law, m, model, frame)
        path, meta = _compile(f"cs_{kind}_{law.value}_{m}", build, key)
        self.library = Library(path, meta, entries)
        mem = self.library.mem
        nq = layout.nq
        x = mem[: layout.n_x]
        self._q, self._s = x[:nq], x[nq : nq + 4 * m]
        self._sg, self._vis = x[nq + 4 * m : nq + 8 * m], x[nq + 8 * m : nq + 9 * m]
        self._vis[:] = 1.0
        self._all_visible = True
        self.last_q = self._q
        """The q of the last cycle (a view of the buffer)."""
        self._p = mem[layout.n_x : layout.n_x + layout.n_p]
        self._out = mem[layout.n_x + layout.n_p : layout.n_x + layout.n_p + layout.n_out]
        self._ptr = self.library.pointer
        self._n_nan = np.zeros(1)

    def _load(self, q: ArrayLike, s: ArrayLike, s_goal: ArrayLike, visible: object) -> None:
        """Copy one cycle's inputs into the buffer (shapes checked here, values in C)."""
        for value, buf, name in (
            (s_goal, self._sg, "s_goal"),
            (s, self._s, "s"),
            (q, self._q, "q"),
        ):
            if type(value) is np.ndarray and value.shape == buf.shape and value.dtype == np.float64:
                _copyto(buf, value)
            else:
                _copyto(buf, _vector(value, buf.size, name))
        if visible is None:
            if not self._all_visible:
                self._vis[:] = 1.0
                self._all_visible = True
        elif (
            type(visible) is np.ndarray and visible.dtype == np.bool_ and visible.shape == (self.m,)
        ):
            _copyto(self._vis, visible, casting="unsafe")
            self._all_visible = False
        else:
            from ..exceptions import ShapeError

            vis = np.asarray(visible)
            raise ShapeError(
                f"visible must be a boolean vector of length {self.m}, "
                f"got {vis.dtype} of shape {vis.shape}"
            )

    def _raise(
        self, status: int, q: ArrayLike, s: ArrayLike, s_goal: ArrayLike, visible: object
    ) -> None:
        """Raise what the numpy path raises for this failure (its message), else the mapped
        class."""
        if self.reference is not None:
            self.reference(q, s, s_goal, visible)  # raises with the numpy path's details
        raise _error_class(status)(
            f"law {self.law.value!r}: compiled step failed: {STATUS.get(status, status)}"
        )

    def _dropped(self) -> list[int]:
        vis = self._vis.copy()
        with np.errstate(invalid="ignore"):
            bad = np.isnan(self._s) | (np.abs(self._s) >= ABSURD_PX)
        vis[bad.reshape(-1, 4).any(axis=1)] = 0.0
        return np.flatnonzero(vis == 0.0).tolist()

    def _stopped(self, e: FloatArray, why: str | None) -> ControlOutput:
        """Zero velocity when the measured points constrain fewer than 6 DOF, or none is left."""
        dropped = self._dropped()
        n = self.layout.n
        if len(dropped) == self.m:
            return ControlOutput(
                qdot=np.zeros(n),
                screw=np.zeros(6),
                error=np.zeros(4 * self.m),
                at_limit=NO_INDICES,
                info=CycleInfo(dropped=dropped, stop_reason="no point measured"),
                status=ControlStatus.STOPPED_NO_POINTS,
            )
        return ControlOutput(
            qdot=np.zeros(n),
            screw=np.zeros(6),
            error=e,
            at_limit=NO_INDICES,
            info=CycleInfo(stop_reason=why, dropped=dropped),
            status=ControlStatus.STOPPED_UNDERCONSTRAINED,
        )


def _vector(value: ArrayLike, n: int, name: str) -> FloatArray:
    from .._checks import as_array
    from ..exceptions import ShapeError

    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = as_array(value, name)  # raises the numpy path's message
    if arr.shape != (n,):
        raise ShapeError(f"{name} must be a vector of length {n}, got shape {arr.shape}")
    return arr


_copyto = np.copyto
_clock = time.perf_counter
NO_INDICES = np.zeros(0, dtype=np.intp)
_OK, _REDUCED = ControlStatus.OK, ControlStatus.REDUCED


class CompiledClosedFormStep(CompiledStep):
    """The closed-form step (left, right, stereo, constrained) as one C call.

    Args:
        law: The closed-form law.
        model: The Pinocchio model (its kinematics are generated from it).
        frame: The tool frame.
        rig: The :class:`StereoRig`.
        points_tool: (m, 3) control points in the tool frame [m].
        gain: Task gain [1/s] (with ``schedule``, its value at infinity).
        damping: Damping of the joint mapping [-].
        dt: Control period [s].
        posture_gain: Null-space posture gain [1/s] (0: none).
        q_rest: Rest posture [rad].
        lower: Lower joint limits [rad].
        upper: Upper joint limits [rad].
        velocity_limit: Joint velocity limits [rad/s].
        schedule: An :class:`AdaptiveGain`, or None.
        reference: A callable (q, s, s_goal, visible) running the numpy step, called only
            to raise the numpy path's exception when the compiled step reports a failure.
    """

    kind = "step"

    def __init__(
        self,
        law: Law,
        model: pin.Model,
        frame: str,
        rig: StereoRig,
        points_tool: FloatArray,
        gain: float,
        damping: float,
        dt: float,
        posture_gain: float,
        q_rest: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        velocity_limit: FloatArray,
        schedule: object | None = None,
        reference: Reference | None = None,
    ) -> None:
        if law not in (Law.LEFT, Law.RIGHT, Law.STEREO, Law.CONSTRAINED):
            raise SolverError(f"law {law.value!r} has no compiled closed form")
        m = int(points_tool.shape[0])
        layout = StepLayout(m, int(model.nq), int(model.nv))

        def build():
            f = build_step(law, model, frame, m)
            n_x, n_p = layout.n_x, layout.n_p
            st = n_x + n_p + layout.n_out - 3
            return [Entry("cs_run", f, (0, n_x), n_x + n_p, st)], n_x + n_p + layout.n_out, {}

        self._setup(law, model, frame, m, layout, build, ("cs_run",), reference)
        self._p[:] = np.concatenate(
            [
                rig_parameters(rig),
                np.asarray(points_tool, float).reshape(-1),
                gain_parameters(gain, schedule),
                [damping, dt, posture_gain],
                lower,
                upper,
                velocity_limit,
                q_rest,
            ]
        )
        n, out = layout.n, self._out
        self._qdot, self._screw = out[:n], out[n : n + 6]
        self._e = out[n + 6 : n + 6 + 4 * m]
        self._flags = out[n + 6 + 4 * m : 2 * n + 6 + 4 * m]
        self._count = out[2 * n + 6 + 4 * m :][:1]
        self.strict_flag = out[2 * n + 7 + 4 * m :][:1]
        """1 when the command needs the controller's exact limit pass (a view of the buffer)."""
        self._lost = out[-1:]
        self._run = self.library.functions[0]
        self._what = f"law {law.value!r}"

    def step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: object = None,
        previous_qdot: object = None,
    ) -> ControlOutput:
        """One cycle from q [rad], features s and goal s* [px] (NaN or not visible: lost)."""
        self._load(q, s, s_goal, visible)
        status = self._run(self._ptr)
        lost = self._lost[0]
        if status:
            if status == 6 and lost:
                return self._stopped(
                    self._e.copy(),
                    (
                        f"{self._what}: the normal matrix is singular; the features constrain "
                        "fewer than 6 DOF of the tool (too few points?)"
                    ),
                )
            self._raise(status, q, s, s_goal, visible)
        at_limit = np.flatnonzero(self._flags) if self._count[0] else NO_INDICES
        if lost:
            return ControlOutput(
                qdot=self._qdot.copy(),
                screw=self._screw.copy(),
                error=self._e.copy(),
                at_limit=at_limit,
                info=CycleInfo(dropped=self._dropped()),
                status=_REDUCED,
            )
        return ControlOutput(
            qdot=self._qdot.copy(),
            screw=self._screw.copy(),
            error=self._e.copy(),
            at_limit=at_limit,
            info=None,
            status=_OK,
        )
