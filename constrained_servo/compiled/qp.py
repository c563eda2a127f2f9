r"""The QP law's step generated as C around daqp: cost, bounds, rows and tasks in one call.

The numpy QP law (:mod:`constrained_servo.qp`) is the reference; one C call
(:func:`build_qp_cost`) builds *its* cycle from q, s and s*: the kinematics, the
normalised primary cost with its self-motion damping, the joint bounds of one period, the
visibility rows :math:`\pm J_q \Delta t` (per point, in the C loop of
:mod:`constrained_servo.compiled.closed_form`) and the secondary tasks
(:mod:`constrained_servo.compiled.tasks`). Lost points weigh zero, as in numpy.

- **Weighted priority** (or no secondary task), :class:`CompiledQPStep`: the tasks are in
  the cost; daqp's own workspace solves it (bounds as simple bounds, visibility rows as
  general ones, warm-started by the last active set) straight from the C buffers; a
  second C call checks the solution (finite, feasible to tolerance), clips it into its
  bounds and forms the screw.
- **Strict priority** with secondary tasks, :class:`CompiledStrictQPStep`: the C call
  also returns the tasks' Gram form and the null direction of the primary Hessian with a
  certificate that numpy's null-space basis is exactly it; stage 1 as above, then the
  solution-check C call solves the second stage exactly along that direction (within the
  stage's time budget). Without the certificate (a singularity, more than one redundant
  joint) the numpy law's :meth:`~constrained_servo.qp.QPLaw.solve_cycle` runs the second
  stage and the fallback chain on the compiled data.

A solve the numpy law would fall back from raises :class:`CompiledSolveFailed`: the
controller redoes the cycle in numpy, whose fallback chain decides the command.
"""

from __future__ import annotations

import hashlib
import time
from functools import partial
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..constants import SELF_MOTION_EPS2, SINGULAR_RATIO
from ..exceptions import CompiledSolveFailed, SolverError
from ..laws.base import ClosedFormLaw
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.registry import get_law
from ..qp.backends.daqp_backend import DaqpWorkspace, failure_error
from ..qp.law import constraint_violation_error, non_finite_solution_error
from .build import FLAGGED, Entry
from .closed_form import (
    LawLike,
    adaptive_gain,
    finite,
    first_failure,
    gain_parameters,
    per_point,
    step_kinematics,
)
from .codegen import Reader, cholesky_solve, row_major
from .gate import GateIO, GateLayout, state_copy
from .projection import RIG_SIZE, rig_parameters
from .step import NO_INDICES, CompiledStep, Reference, c_name
from .symbolic_kinematics import joint_coordinates, wrapped_difference
from .tasks import TaskInputs, parameter_size, task_gram, task_kinds, task_parameters

#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any
_clock = time.perf_counter
_copyto = np.copyto
_REDUCED = ControlStatus.REDUCED
#: Size of the visibility block of the parameters: upper bounds (4), lower bound, recovery, dt.
VISIBILITY_SIZE = 7


class QPConfig(NamedTuple):
    """What a compiled QP library is generated for (its numbers are parameters)."""

    tasks: tuple[str, ...] = ()
    """Kinds of the secondary tasks, in order (:data:`compiled_tasks.COMPILED_TASKS`)."""
    strict: bool = False
    """Strict priority: the tasks are kept apart for the second stage."""
    visibility: bool = False
    """Visibility rows."""

    @property
    def rows(self) -> bool:
        """Whether the per-point loop forms the joint-space image rows."""
        return self.visibility or "image-centre" in self.tasks

    def tag(self) -> str:
        """A short name for the library (empty for the primary task alone)."""
        if self == QPConfig():
            return ""
        text = f"{'+'.join(self.tasks)}|{self.strict}|{self.visibility}"
        return "_" + hashlib.sha256(text.encode()).hexdigest()[:8]


def qp_config(qp: Any) -> QPConfig | None:
    """The config of a numpy :class:`~constrained_servo.qp.QPLaw`, or None when some part
    of it has no compiled form (a task of another class)."""
    kinds = task_kinds(qp.tasks)
    if kinds is None:
        return None
    return QPConfig(kinds, bool(qp.strict), qp.builder.visibility is not None)


class QPLayout(NamedTuple):
    """Offsets of the QP step's buffer: x (inputs), p (parameters), out, post, w."""

    m: int
    nq: int
    n: int
    config: QPConfig = QPConfig()

    @property
    def n_x(self) -> int:
        """q (nq), s (4m), s* (4m), visible (m), the goal's rate (4m), the solver's solution
        (n)."""
        return self.nq + 13 * self.m + self.n

    @property
    def n_tasks(self) -> int:
        """Size of the tasks' parameter block."""
        return sum(parameter_size(k, self.n) for k in self.config.tasks)

    @property
    def n_p(self) -> int:
        """Rig (66), points (3m), gain (3), dampings (2), dt, recovery, q box (2n), vmax (n),
        visibility block, tasks."""
        vis = VISIBILITY_SIZE if self.config.rows else 0
        stage2 = 1 if self.config.strict else 0  # the second stage's switch, set per cycle
        return RIG_SIZE + 3 * self.m + 7 + 3 * self.n + vis + self.n_tasks + stage2

    @property
    def vmax(self) -> int:
        """Offset of vmax in the parameters."""
        return RIG_SIZE + 3 * self.m + 7 + 2 * self.n

    def segments(self) -> list[tuple[str, int]]:
        """The cost call's output, in order."""
        n, m = self.n, self.m
        seg = [
            ("H", n * n),
            ("f", n),
            ("lb", n),
            ("ub", n),
            ("e", 4 * m),
            ("relaxed", n),
            ("n_relaxed", 1),
            ("status", 1),
            ("sigma", 1),
            ("lost", 1),
            ("Jt", 6 * n),
        ]
        if self.config.visibility:
            seg += [("G", 8 * m * n), ("h", 8 * m), ("n_vis_relaxed", 1)]
        if self.config.strict:
            seg += [("H1", n * n), ("T", n * n), ("t", n), ("z", n), ("cert", 1)]
        return seg

    def offsets(self) -> dict[str, tuple[int, int]]:
        """(start, size) of each output segment, relative to the output."""
        out, k = {}, 0
        for name, size in self.segments():
            out[name] = (k, size)
            k += size
        return out

    @property
    def n_out(self) -> int:
        """Size of the cost call's output."""
        return sum(size for _, size in self.segments())

    @property
    def n_post(self) -> int:
        """qdot (n), screw (6), active flags (n), count, status, violation; strict: whether
        the second stage's data was not finite."""
        return 2 * self.n + 9 + (1 if self.config.strict else 0)


def _qp_tail(
    objective: ClosedFormLaw, layout: QPLayout, model: pin.Model | None = None
) -> ca.Function:
    """Normal matrix, kinematics, sums and parameters -> the QP data (see :class:`QPLayout`;
    ``model`` for continuous joints: the bounds and tasks then read its joint coordinates)."""
    n, nq, cfg = layout.n, layout.nq, layout.config
    normal, flags = ca.SX.sym("normal", 79), ca.SX.sym("flags", 5)
    q, Jt, R = ca.SX.sym("q", nq), ca.SX.sym("J", 6, n), ca.SX.sym("R", 3, 3)
    par = ca.SX.sym("par", 7 + 3 * n)
    tpar = ca.SX.sym("tasks", layout.n_tasks)
    jq_sum, s_sum, row_bad = ca.SX.sym("jq_sum", 4 * n), ca.SX.sym("s_sum", 4), ca.SX.sym("bad")
    rd = Reader(par)
    g_inf, span, slope, damping, smd, dt, recovery = (rd.take(1) for _ in range(7))
    q_lo, q_hi, vmax = (rd.take(n) for _ in range(3))
    A0 = ca.reshape(normal[:36], 6, 6)
    b, ee = normal[36:42], normal[42]
    gain = adaptive_gain(ee, g_inf, span, slope)
    JJ = Jt @ Jt.T
    sigma = ca.sum1(ca.sum2(A0 * JJ)) / n
    sigma = ca.if_else(sigma > 0, sigma, 1.0)
    eye6 = ca.SX.eye(6)
    inv_jj = cholesky_solve(JJ + SELF_MOTION_EPS2 * eye6, eye6)[0]
    A = A0 / sigma - smd * inv_jj
    H = Jt.T @ A @ Jt + (damping + smd) * ca.SX.eye(n)
    f = (Jt.T @ b) * (gain / sigma)
    extra: list[Sym] = []
    continuous = model is not None and nq != n
    qc = joint_coordinates(model, q) if continuous else q  # per velocity index
    if cfg.tasks:
        inputs = TaskInputs(
            qc,
            R,
            Jt,
            row_major(jq_sum, 4, n) / layout.m,
            s_sum / layout.m,
            1.0 / sigma,
            partial(wrapped_difference, model) if continuous else None,
        )
        T, t = task_gram(cfg.tasks, tpar, inputs)
        if cfg.strict:
            H1 = Jt.T @ (A0 / sigma) @ Jt
            z, cert = _null_direction(H1, Jt, JJ)
            extra = [ca.vec(H1), ca.vec(T), t, z, cert]
        else:
            H, f = H + T, f - t
    lo, hi = (q_lo - qc) / dt, (q_hi - qc) / dt
    out_lo, out_hi = lo > 0, hi < 0
    lo = ca.if_else(out_lo, lo * recovery, lo)
    hi = ca.if_else(out_hi, hi * recovery, hi)
    relaxed = ca.logic_or(out_lo, out_hi)
    lo = ca.fmax(ca.fmin(lo, vmax), -vmax)
    hi = ca.fmax(ca.fmin(hi, vmax), -vmax)
    # With lost points, the visible ones must constrain the 6 DOF (Hadamard ratio of J^T J).
    rank_ratio = cholesky_solve(ca.reshape(normal[43:79], 6, 6), ca.SX.zeros(6))[1]
    data_ok = ca.logic_and(finite(H), finite(f))
    for x in extra:
        data_ok = ca.logic_and(data_ok, finite(x))
    status = first_failure(
        [
            flags[0] > 0,
            flags[1] > 0,
            ca.logic_not(finite(q)),
            flags[2] > 0,
            flags[3] > 0,
            ca.logic_and(flags[4] > 0, ca.logic_not(rank_ratio > SINGULAR_RATIO)),
            ca.logic_not(ca.logic_and(data_ok, row_bad == 0)),
        ]
    )
    out = ca.vertcat(
        ca.vec(H), f, lo, hi, relaxed, ca.sum1(relaxed), status, sigma, flags[4], ca.vec(Jt), *extra
    )
    return ca.Function(
        f"cs_qptail_{c_name(objective)}",
        [normal, flags, q, Jt, R, par, tpar, jq_sum, s_sum, row_bad],
        [out],
    )


def _positive_definite(A: Sym) -> Sym:
    """1 when the symmetric A is positive definite (every Cholesky pivot positive)."""
    ok = ca.SX(1.0)
    for j in range(A.shape[0]):
        ok = ca.logic_and(ok, A[j, j] > 0)
    return ca.logic_and(ok, cholesky_solve(A, ca.SX.zeros(A.shape[0]))[1] > 0)


def _null_direction(H1: Sym, Jt: Sym, JJ: Sym) -> tuple[Sym, Sym]:
    r"""The null space of the primary Hessian for the second stage, when it is simple.

    For n = 7 the unit vector z spanning the null space of :math:`J_{tool}` (the largest
    column of :math:`I - J_{tool}^\top (J_{tool} J_{tool}^\top)^{-1} J_{tool}`), for n = 6
    none. ``cert`` is 1 when :func:`~constrained_servo.qp.priority.null_space_basis` of
    H1 is exactly span{z} (or empty): every other eigenvalue exceeds its tolerance, shown by
    :math:`H_1 + \mathrm{tr}(H_1) z z^\top - \tau I \succ 0` with
    :math:`\tau = \mathrm{NULL\_SPACE\_TOL}\, \mathrm{tr}(H_1) \ge` the tolerance. Other
    arms, and a Hessian that fails the test (near a singularity), leave the second stage to
    numpy.
    """
    from ..constants import NULL_SPACE_TOL

    n = H1.shape[0]
    tr = ca.trace(H1)
    tau = NULL_SPACE_TOL * tr
    if n == 6:
        return ca.SX.zeros(n), _positive_definite(H1 - tau * ca.SX.eye(n))
    if n != 7:
        return ca.SX.zeros(n), ca.SX(0.0)
    inv = cholesky_solve(JJ, ca.SX.eye(6))[0]
    N = ca.SX.eye(n) - Jt.T @ inv @ Jt
    best, z = N[0, 0], N[:, 0]
    for k in range(1, n):
        better = N[k, k] > best
        z = ca.if_else(better, N[:, k], z)
        best = ca.if_else(better, N[k, k], best)
    z = z / ca.sqrt(ca.fmax(best, 1e-300))
    cert = _positive_definite(H1 + tr * (z @ z.T) - tau * ca.SX.eye(n))
    return z, ca.logic_and(cert, best > 0)


def build_qp_cost(
    objective: LawLike,
    model: pin.Model,
    frame: str,
    m: int,
    config: QPConfig | None = None,
    gated: bool = False,
) -> ca.Function:
    """The QP step's data ``(x, p) -> out`` (see :class:`QPLayout`) as one CasADi function
    (``config`` None: the primary task alone); ``gated``: ``(x, p, g) -> (out, g_out)`` with
    the measurement gate's block (:mod:`constrained_servo.compiled.gate`)."""
    config = QPConfig() if config is None else config
    objective = get_law(objective)
    layout = QPLayout(m, int(model.nq), int(model.nv), config)
    n = layout.n
    x, p = ca.MX.sym("x", layout.n_x), ca.MX.sym("p", layout.n_p)
    xr, pr = Reader(x), Reader(p)
    q = xr.take(layout.nq)
    rig = pr.take(RIG_SIZE)
    points = pr.take(3 * m)
    par = pr.take(7 + 3 * n)
    vpar = pr.take(VISIBILITY_SIZE) if config.rows else None
    tpar = pr.take(layout.n_tasks)
    R, o, Jt = step_kinematics(model, frame)(q)
    g = ca.MX.sym("g", GateLayout(m, n).n_in) if gated else None
    sums = per_point(
        objective,
        m,
        R,
        o,
        xr,
        points,
        rig,
        stacked=True,
        Jt=Jt if config.rows else None,
        vpar=vpar,
        gate=None if g is None else (q, Jt, g),
        gain=par[0],
    )
    img = sums.rows
    if img is not None:  # config.rows
        jq_sum, s_sum, row_bad = img.jq_sum, img.s_sum, img.row_flags[1]
    else:
        jq_sum, s_sum, row_bad = ca.MX.zeros(4 * n), ca.MX.zeros(4), ca.MX(0.0)
    tail = _qp_tail(objective, layout, model)(
        sums.normal, sums.flags, q, Jt, R, par, tpar, jq_sum, s_sum, row_bad
    )
    k = n * n + 3 * n
    head = n + 4 + 6 * n  # relaxed .. Jt
    parts = [tail[:k], sums.e, tail[k : k + head]]
    if config.visibility and img is not None:  # visibility implies the rows
        parts += [img.G, img.h, img.row_flags[0]]
    parts.append(tail[k + head :])
    name = f"cs_qpcost_{c_name(objective)}"
    if g is None:
        return ca.Function(name, [x, p], [ca.vertcat(*parts)])
    g_out: Sym = sums.gate
    return ca.Function(f"{name}_gated", [x, p, g], [ca.vertcat(*parts), g_out])


def _post_output(
    x: Sym,
    xf: Sym,
    viol: Sym,
    lo: Sym,
    hi: Sym,
    Jt: Sym,
    vmax: Sym,
    active_tol: float,
    feasibility_tol: float,
) -> list[Sym]:
    """The solution check's output for the solver's x and the command xf: qdot, screw (zero
    when the check fails), active position bounds and their count, status, violation."""
    n = x.numel()
    active = ca.logic_or(
        ca.logic_and(xf >= hi - active_tol, hi < vmax),
        ca.logic_and(xf <= lo + active_tol, lo > -vmax),
    )
    status = first_failure([ca.logic_not(finite(x)), viol > feasibility_tol])
    ok = status == 0
    return [
        ca.if_else(ok, xf, ca.SX.zeros(n)),
        ca.if_else(ok, Jt @ xf, ca.SX.zeros(6)),
        active,
        ca.sum1(active),
        status,
        viol,
    ]


def build_qp_post(n: int, feasibility_tol: float, active_tol: float, rows: int = 0) -> ca.Function:
    """The solution check: clip into the bounds, violation (bounds, and ``rows`` general rows
    G x <= h), active position bounds, screw."""
    core_x, lo, hi = ca.SX.sym("x", n), ca.SX.sym("lb", n), ca.SX.sym("ub", n)
    Jt, vmax, row_viol = ca.SX.sym("J", 6, n), ca.SX.sym("vmax", n), ca.SX.sym("row_viol")
    xc = ca.fmin(ca.fmax(core_x, lo), hi)
    viol = ca.fmax(ca.mmax(ca.fabs(xc - core_x)), row_viol)
    out = ca.vertcat(*_post_output(core_x, xc, viol, lo, hi, Jt, vmax, active_tol, feasibility_tol))
    core = ca.Function("cs_qppost_core", [core_x, lo, hi, Jt, vmax, row_viol], [out])
    if not rows:
        return ca.Function(
            "cs_qppost", [core_x, lo, hi, Jt, vmax], [core(core_x, lo, hi, Jt, vmax, 0.0)]
        )
    # the rows' product in MX: a loop in C, whatever the number of rows
    x, lo_mx, u = ca.MX.sym("x", n), ca.MX.sym("lb", n), ca.MX.sym("ub", n)
    J, v = ca.MX.sym("J", 6, n), ca.MX.sym("vmax", n)
    G, h = ca.MX.sym("G", n * rows), ca.MX.sym("h", rows)
    xc_mx = ca.fmin(ca.fmax(x, lo_mx), u)
    row_viol_mx = ca.mmax(ca.reshape(G, n, rows).T @ xc_mx - h)
    return ca.Function(
        "cs_qppost", [x, lo_mx, u, J, v, G, h], [core(x, lo_mx, u, J, v, row_viol_mx)]
    )


def build_strict_post(
    n: int, feasibility_tol: float, active_tol: float, rows: int = 0
) -> ca.Function:
    r"""The strict QP's solution check and its second stage along one null direction z.

    The stage-1 solution x (daqp's) is checked and clipped as :func:`build_qp_post` does,
    giving x1; then, when ``cert`` and ``on`` are 1, the second stage of
    :func:`constrained_servo.qp.priority.line_stage` (its cost from the tasks' Gram form
    (T, t), its interval from the bounds and the ``rows`` general rows G x <= h), and the
    final clip into the bounds.
    """
    from ..constants import NULL_SPACE_ACTION_TOL

    x, lo_mx, u = ca.MX.sym("x", n), ca.MX.sym("lb", n), ca.MX.sym("ub", n)
    J, v = ca.MX.sym("J", 6, n), ca.MX.sym("vmax", n)
    T, t, z = ca.MX.sym("T", n * n), ca.MX.sym("t", n), ca.MX.sym("z", n)
    cert, damping, on = ca.MX.sym("cert"), ca.MX.sym("damping"), ca.MX.sym("on")
    G, h = ca.MX.sym("G", n * rows), ca.MX.sym("h", rows)
    x1 = ca.fmin(ca.fmax(x, lo_mx), u)
    if rows:  # the rows' products in MX: loops in C, whatever the number of rows
        Gm = ca.reshape(G, n, rows).T
        gx1 = Gm @ x1
        row_viol = ca.mmax(gx1 - h)
        a, b = Gm @ z, ca.fmax(h - gx1, 0.0)
        safe = ca.if_else(a == 0, 1.0, a)
        row_hi = ca.mmin(ca.if_else(a > 0, b / safe, ca.inf))
        row_lo = ca.mmax(ca.if_else(a < 0, b / safe, -ca.inf))
        rows_ok = ca.logic_and(ca.mmax(ca.fabs(a)) < ca.inf, ca.mmax(b) < ca.inf)
    else:
        row_viol, row_hi, row_lo, rows_ok = ca.MX(-ca.inf), ca.MX(ca.inf), ca.MX(-ca.inf), ca.MX(1)

    sx, slo, shi = ca.SX.sym("x", n), ca.SX.sym("lb", n), ca.SX.sym("ub", n)
    sJ, svmax, sT, st, sz = (
        ca.SX.sym("J", 6, n),
        ca.SX.sym("vmax", n),
        ca.SX.sym("T", n, n),
        ca.SX.sym("t", n),
        ca.SX.sym("z", n),
    )
    sc, sd, son = ca.SX.sym("cert"), ca.SX.sym("damping"), ca.SX.sym("on")
    sviol_rows, shi_rows, slo_rows, sok_rows = (ca.SX.sym(k) for k in ("rv", "rh", "rl", "rok"))
    sx1 = ca.fmin(ca.fmax(sx, slo), shi)
    viol = ca.fmax(ca.mmax(ca.fabs(sx1 - sx)), sviol_rows)
    Tz = sT @ sz
    p_raw = ca.dot(sz, Tz)
    acts = p_raw > NULL_SPACE_ACTION_TOL * ca.trace(sT)
    c = ca.dot(Tz, sx1) - ca.dot(sz, st)
    p = p_raw + sd * ca.fmax(p_raw, 1.0) + 1e-12
    b_up, b_lo = ca.fmax(shi - sx1, 0.0), ca.fmax(sx1 - slo, 0.0)
    safe_z = ca.if_else(sz == 0, 1.0, sz)
    hi = ca.fmin(
        ca.mmin(ca.if_else(sz > 0, b_up / safe_z, ca.inf)),
        ca.mmin(ca.if_else(sz < 0, -b_lo / safe_z, ca.inf)),
    )
    lo = ca.fmax(
        ca.mmax(ca.if_else(sz < 0, b_up / safe_z, -ca.inf)),
        ca.mmax(ca.if_else(sz > 0, -b_lo / safe_z, -ca.inf)),
    )
    hi, lo = ca.fmin(hi, shi_rows), ca.fmax(lo, slo_rows)
    step = ca.fmin(ca.fmax(-c / p, lo), hi)
    stage_finite = ca.logic_and(ca.logic_and(finite(ca.vertcat(p, c)), sok_rows), finite(sT))
    use = ca.logic_and(ca.logic_and(sc > 0, son > 0), acts)
    bad2 = ca.logic_and(ca.logic_and(sc > 0, son > 0), ca.logic_not(stage_finite))
    step = ca.if_else(ca.logic_and(use, stage_finite), step, 0.0)
    xf = ca.fmin(ca.fmax(sx1 + sz * step, slo), shi)
    out = ca.vertcat(
        *_post_output(sx, xf, viol, slo, shi, sJ, svmax, active_tol, feasibility_tol), bad2
    )
    core = ca.Function(
        "cs_strictpost_core",
        [
            sx,
            slo,
            shi,
            sJ,
            svmax,
            sT,
            st,
            sz,
            sc,
            sd,
            son,
            sviol_rows,
            shi_rows,
            slo_rows,
            sok_rows,
        ],
        [out],
    )
    res = core(
        x,
        lo_mx,
        u,
        J,
        v,
        ca.reshape(T, n, n),
        t,
        z,
        cert,
        damping,
        on,
        row_viol,
        row_hi,
        row_lo,
        rows_ok,
    )
    inputs = [x, lo_mx, u, J, v, T, t, z, cert, damping, on] + ([G, h] if rows else [])
    return ca.Function("cs_strictpost", inputs, [res])


class _QPBase(CompiledStep):
    """The compiled QP's C calls, buffers and daqp workspace, shared by both priorities.

    Args:
        qp: The numpy :class:`~constrained_servo.qp.QPLaw` of the controller (its options,
            limits, tasks, visibility limit and gain), which the compiled step reproduces.
        model: The Pinocchio model (its kinematics are generated from it).
        frame: The tool frame.
        rig: The stereo rig.
        points_tool: (m, 3) control points [m].
        gain: Task gain [1/s] (with ``schedule``, its value at infinity).
        schedule: An :class:`AdaptiveGain`, or None.
        reference: A callable (q, s, s_goal, visible) running the numpy step, called only
            to raise the numpy path's exception when the compiled step reports a failure.
        gated: Build the measurement gate's block into the cost call (:mod:`.gate`): then
            ``gate_io`` holds its views and ``gated_step`` runs it.
    """

    kind = "qp"
    graph_module = "compiled.qp"

    def __init__(
        self,
        qp: Any,
        model: pin.Model,
        frame: str,
        rig: Any,
        points_tool: FloatArray,
        gain: float,
        schedule: object | None = None,
        reference: Reference | None = None,
        gated: bool = False,
    ) -> None:
        from ..constants import ACTIVE_TOL, FEASIBILITY_TOL, INFINITY

        config = qp_config(qp)
        if config is None:
            raise SolverError("a secondary task of this QP has no compiled form")
        # the QP's objective: the closed form its builder poses (eq. 9 or eq. 4)
        objective = get_law("constrained" if qp.builder.constrained else "stereo")
        self.qp, self.options = qp, qp.options
        m, n = int(points_tool.shape[0]), int(model.nv)
        layout = QPLayout(m, int(model.nq), n, config)
        self.config = config
        n_rows = 8 * m if config.visibility else 0
        off = layout.offsets()
        gl = GateLayout(m, n)
        end = layout.n_x + layout.n_p + layout.n_out + layout.n_post  # the gate's regions

        def build():
            f = build_qp_cost(objective, model, frame, m, config, gated)
            n_x, n_p = layout.n_x, layout.n_p
            o = n_x + n_p
            post = o + layout.n_out
            args = [
                n_x - n,
                o + off["lb"][0],
                o + off["ub"][0],
                o + off["Jt"][0],
                n_x + layout.vmax,
            ]
            if config.strict:
                g = build_strict_post(n, FEASIBILITY_TOL, ACTIVE_TOL, n_rows)
                damping = n_x + RIG_SIZE + 3 * m + 3
                args += [o + off[k][0] for k in ("T", "t", "z", "cert")]
                args += [damping, n_x + n_p - 1]
            else:
                g = build_qp_post(n, FEASIBILITY_TOL, ACTIVE_TOL, n_rows)
            if n_rows:
                args += [o + off["G"][0], o + off["h"][0]]
            cost = Entry("cs_cost", f, (0, n_x), o, o + off["status"][0])
            check = Entry("cs_post", g, tuple(args), post, post + 2 * n + 7)
            if gated:  # after the calls: the gate's state (nothing flagged), qdot as previous
                g_in, g_out = end, end + gl.n_in
                copies = (state_copy(g_in, g_out, gl),)
                cost = Entry("cs_cost", f, (0, n_x, g_in), o, cost.status, (g_out,), copies, g_out)
                check = check._replace(copies=((post, g_in, n, -1),))
            return [cost, check], end + (gl.n_in + gl.n_out if gated else 0), {}

        self._setup(
            objective,
            model,
            frame,
            m,
            layout,
            build,
            ("cs_cost", "cs_post"),
            reference,
            config.tag() + ("_gated" if gated else ""),
        )
        self.gate_io = GateIO(self.library.mem, end, end + gl.n_in, gl) if gated else None
        """Views of the gate block's regions (``gated``), else None."""
        self._gating = False
        lim = qp.limits
        par = [
            rig_parameters(rig),
            np.asarray(points_tool, float).reshape(-1),
            gain_parameters(gain, schedule),
            [self.options.damping, qp.builder.self_motion_damping, lim.dt, lim.recovery],
            lim.position_box[0],
            lim.position_box[1],
            lim.vmax,
        ]
        if config.rows:
            vis = qp.builder.visibility
            high = vis.high[:4] if vis is not None else np.zeros(4)
            par.append(
                [
                    *high,
                    vis.margin if vis is not None else 0.0,
                    vis.recovery if vis is not None else 1.0,
                    lim.dt,
                ]
            )
        par.append([v for t in qp.tasks for v in task_parameters(t)])
        if config.strict:
            par.append([1.0])  # the second stage's switch
        self._p[:] = np.concatenate([np.asarray(a, float).reshape(-1) for a in par])
        out = self._out

        def seg(name: str) -> FloatArray:
            start, size = off[name]
            return out[start : start + size]

        self._seg = seg
        self._H, self._f = seg("H").reshape(n, n), seg("f")  # H^T, the same symmetric matrix
        self._lb, self._ub, self._e = seg("lb"), seg("ub"), seg("e")
        self._relaxed, self._n_relaxed = seg("relaxed"), seg("n_relaxed")
        self.sigma, self._lost = seg("sigma"), seg("lost")
        self._Jt = seg("Jt").reshape(n, 6).T  # column-major in the buffer
        self._G = seg("G").reshape(n_rows, n) if n_rows else np.zeros((0, n))
        self._h = seg("h") if n_rows else np.zeros(0)
        self._n_vis = seg("n_vis_relaxed") if n_rows else np.zeros(1)
        self._cost, self._post = self.library.functions
        self.strict_flag = np.zeros(1)
        """1 when the command needs the controller's exact limit pass: only a zero limit margin
        or a start outside the limits can put q + qdot dt within an ulp of a bound."""
        self._margin_zero = not self.options.limit_margin > 0
        # the solution check's output and daqp's workspace (set up at the first solve)
        self._sol = self.library.mem[layout.n_x - n : layout.n_x]
        post = self.library.mem[layout.n_x + layout.n_p + layout.n_out :][: layout.n_post]
        self._qdot, self._screw = post[:n], post[n : n + 6]
        self._active, self._n_active = post[n + 6 : 2 * n + 6], post[2 * n + 6 : 2 * n + 7]
        self._viol = post[2 * n + 8 : 2 * n + 9]
        self._workspace = DaqpWorkspace(qp.backend.settings)
        self._t0 = 0.0
        self._sense = np.zeros(n + n_rows, dtype=np.int32)
        if n_rows:  # simple bounds first, then the rows' upper sides (their lower sides open)
            self._bu, self._bl = np.empty(n + n_rows), np.full(n + n_rows, -INFINITY)
        else:
            self._bu, self._bl = self._ub, self._lb

    def _built(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: object,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput | None:
        """Load the inputs and run the cost call; the stop or the raise of a failed check.
        In :meth:`gated_step`, :data:`GATE_FLAGGED` when the gate's pre-test flagged a point.
        ``s_goal_rate`` [px/s] is fed forward in C (the QP's reference rate -g e + rate)."""
        self._load(q, s, s_goal, visible, s_goal_rate)
        status = self._cost(self._ptr)
        if status >= FLAGGED:
            if self._gating:
                return GATE_FLAGGED
            status -= FLAGGED
        if status:
            if status == 6:
                return self._stopped(
                    self._e.copy(), "the visible points constrain fewer than 6 DOF of the tool"
                )
            if status == 7:  # QP data not finite: the numpy law's zero fallback decides
                raise CompiledSolveFailed("the compiled QP data is not finite")
            self._raise(status, q, s, s_goal, visible)
        self.strict_flag[0] = 1.0 if (self._margin_zero or self._n_relaxed[0]) else 0.0
        if self._n_relaxed[0] or self._n_vis[0] or self.qp.warned_relaxed:
            joints = tuple(np.flatnonzero(self._relaxed).tolist()) if self._n_relaxed[0] else ()
            self.qp.warn_relaxed(joints, bool(self._n_vis[0]))
        return None

    def gated_step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        previous_qdot: object = None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput | None:
        """``step`` with every point measured and the gate's pre-test in the cost call (a
        step built ``gated``; the previous command is the one in ``gate_io``): None when it
        flagged a point (nothing raised, the gate's state unchanged), else the cycle's
        output."""
        self._gating = True
        try:
            out: ControlOutput = self.step(  # type: ignore[attr-defined]
                q, s, s_goal, None, None, s_goal_rate
            )
        finally:
            self._gating = False
        return None if out is GATE_FLAGGED else out

    def _solve(self) -> int:
        """Stage 1 with daqp's workspace, then the C check; 0 when the solution is usable."""
        k = self._G.shape[0]
        if k:
            n = self.layout.n
            _copyto(self._bu[:n], self._ub)
            _copyto(self._bu[n:], self._h)
            _copyto(self._bl[:n], self._lb)
        x, flag, _ = self._workspace.solve(
            self._H, self._f, self._G, self._bu, self._bl, self._sense
        )
        if flag != 1 and flag != 2:  # the workspace is set up again at the next solve
            return 10
        _copyto(self._sol, x)
        self._before_post()
        status = self._post(self._ptr)
        if status:
            self._workspace.reset()
        return status

    def _before_post(self) -> None:
        """Called between daqp and the solution check (the strict step's budget switch)."""

    def _solved(self) -> float:
        """Solve and check (:meth:`_solve`), raising what the QP law's failure handling does:
        the error (``on_failure='raise'``), else :class:`CompiledSolveFailed` for the numpy
        law to redo the cycle. Returns the time it took [s]."""
        self._t0 = _clock()
        status = self._solve()
        if status:
            err = self._error(status)
            if self.options.on_failure == "raise":
                raise err
            raise CompiledSolveFailed(str(err)) from err
        return _clock() - self._t0

    def _error(self, status: int) -> SolverError:
        """The error the numpy law's daqp backend and solution check give for this failure."""
        if status == 1:
            return non_finite_solution_error("daqp")
        if status == 2:
            return constraint_violation_error("daqp", float(self._viol[0]))
        return failure_error(self._workspace.flag)

    def _output(
        self, qdot: FloatArray, screw: FloatArray, active: Any, info: CycleInfo
    ) -> ControlOutput:
        status = info.status or ControlStatus.OK
        if self._lost[0]:
            info = info.replace(dropped=self._dropped())
            if status is ControlStatus.OK:
                status = _REDUCED
        return ControlOutput(
            qdot=qdot, screw=screw, error=self._e.copy(), at_limit=active, info=info, status=status
        )


class CompiledQPStep(_QPBase):
    """The QP step, weighted priority (or no secondary task): one C call builds the cycle,
    daqp's own workspace solves it (warm-started), a second C call checks and clips the
    solution and forms the screw. Arguments: as :class:`_QPBase`."""

    def __init__(
        self,
        qp: Any,
        model: pin.Model,
        frame: str,
        rig: Any,
        points_tool: FloatArray,
        gain: float,
        schedule: object | None = None,
        reference: Reference | None = None,
        gated: bool = False,
    ) -> None:
        from ..constants import TIME_BUDGET_FRACTION

        super().__init__(qp, model, frame, rig, points_tool, gain, schedule, reference, gated)
        self.time_budget = float(self.options.time_budget or TIME_BUDGET_FRACTION * qp.dt)

    def step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: object = None,
        previous_qdot: object = None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        """One cycle: the QP's data (C), daqp, check and clip (C); ``s_goal_rate`` [px/s]:
        the goal's rate, fed forward."""
        stop = self._built(q, s, s_goal, visible, s_goal_rate)
        if stop is not None:
            return stop
        elapsed = self._solved()
        active = np.flatnonzero(self._active) if self._n_active[0] else NO_INDICES
        info = CycleInfo(
            active_limits=active.tolist(),
            solve_time_s=elapsed,
            qp_fallback=False,
            status=ControlStatus.OK,
            fallback_cause="",
            over_budget=elapsed > self.time_budget,
        )
        return self._output(self._qdot.copy(), self._screw.copy(), active, info)


class CompiledStrictQPStep(_QPBase):
    """The QP step, strict priority with secondary tasks.

    The C call builds both stages' data (primary cost, bounds, visibility rows, the tasks'
    Gram form, the undamped primary Hessian and its null direction). When that direction is
    certain (:func:`_null_direction`: one redundant joint, or none, away from singularities)
    daqp solves stage 1 and the second C call checks it and solves the second stage exactly
    (as :func:`~constrained_servo.qp.priority.line_stage`), within the stage's time budget.
    Otherwise the numpy law's :meth:`~constrained_servo.qp.QPLaw.solve_cycle` runs both
    stages on the compiled data (stage 1 still with this workspace). Arguments: as
    :class:`_QPBase`.
    """

    def __init__(
        self,
        qp: Any,
        model: pin.Model,
        frame: str,
        rig: Any,
        points_tool: FloatArray,
        gain: float,
        schedule: object | None = None,
        reference: Reference | None = None,
        gated: bool = False,
    ) -> None:
        from ..qp.builder import CycleQP
        from ..qp.limits import JointBounds
        from ..qp.problem import QPProblem
        from ..qp.tasks import TaskGram

        super().__init__(qp, model, frame, rig, points_tool, gain, schedule, reference, gated)
        n, seg = self.layout.n, self._seg
        G = self._G if self._G.shape[0] else None
        problem = QPProblem(
            self._H, self._f, G, self._h if G is not None else None, lb=self._lb, ub=self._ub
        )
        gram = TaskGram(seg("T").reshape(n, n), seg("t"))
        self._cycle = CycleQP(
            problem,
            JointBounds(self._lb, self._ub, NO_INDICES),
            seg("H1").reshape(n, n),
            1.0,
            (),
            NO_INDICES,
            self._q,
            gram,
        )
        self._cert = seg("cert")
        self._on = self._p[-1:]
        post = self.library.mem[self.layout.n_x + self.layout.n_p + self.layout.n_out :]
        self._bad2 = post[self.layout.n_post - 1 : self.layout.n_post]
        self.stage_budget = qp.stage_budget
        self._stage2_in_c = True

    def _before_post(self) -> None:
        on = self._stage2_in_c and _clock() - self._t0 <= self.stage_budget
        self._on[0] = 1.0 if on else 0.0

    def _stage1(self, cyc: object) -> FloatArray:
        self._stage2_in_c = False  # the second stage is numpy's on this route
        status = self._solve()
        if status:
            raise self._error(status)
        return self._qdot.copy()

    def step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: object = None,
        previous_qdot: object = None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        """One cycle: both stages' data (C), stage 1 (daqp), check and stage 2 (C).
        ``s_goal_rate`` [px/s]: the goal's rate, fed forward."""
        stop = self._built(q, s, s_goal, visible, s_goal_rate)
        if stop is not None:
            return stop
        if not self._cert[0]:
            return self._numpy_stages()
        self._stage2_in_c = True
        elapsed = self._solved()
        cause = ""
        if not self._on[0]:
            cause = "stage 1 spent the stage's time budget"
        elif self._bad2[0]:
            cause = "stage 2: stage-2 QP data rejected: not finite"
            self.qp.warn_once(
                "stage2:UnsafeQPDataError",
                "QP law: stage 2 failed (stage-2 QP data rejected: not finite); "
                "commanding the stage-1 solution (the secondary tasks are skipped)",
            )
        active = np.flatnonzero(self._active) if self._n_active[0] else NO_INDICES
        info = CycleInfo(
            active_limits=active.tolist(),
            solve_time_s=elapsed,
            qp_fallback=bool(cause),
            status=ControlStatus.STAGE1_ONLY if cause else ControlStatus.OK,
            fallback_cause=cause,
            over_budget=elapsed > self.qp.time_budget,
        )
        return self._output(self._qdot.copy(), self._screw.copy(), active, info)

    def _numpy_stages(self) -> ControlOutput:
        cyc = self._cycle
        if self._n_relaxed[0] or self._n_vis[0]:  # the notices' state, as _built left it
            cyc = cyc._replace(
                bounds=cyc.bounds._replace(relaxed=np.flatnonzero(self._relaxed)),
                visibility_relaxed=np.flatnonzero(self._h < 0) if self._n_vis[0] else NO_INDICES,
            )
        res = self.qp.solve_cycle(cyc, _redo_in_numpy, self._stage1)
        qdot = res.qdot
        return self._output(qdot, self._Jt @ qdot, res.at_limit, res.info)


#: What the cost call returns in :meth:`_QPBase.gated_step` when the gate flagged a point.
GATE_FLAGGED = ControlOutput(
    qdot=np.zeros(0),
    screw=np.zeros(6),
    error=np.zeros(0),
    at_limit=NO_INDICES,
    info=None,
    status=ControlStatus.OK,
)


def _redo_in_numpy() -> FloatArray:
    """The compiled cycle's stand-in for the closed-form fallback: the numpy law redoes the
    whole cycle (its fallback has the image Jacobian the compiled step never forms)."""
    raise CompiledSolveFailed("stage 1 of the compiled QP failed")
