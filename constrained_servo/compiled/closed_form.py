r"""The whole control step from q to qdot generated as C by CasADi: one C call per cycle.

The numpy laws are the readable reference; this module builds the *same* step as one
CasADi graph and compiles it once:

- the tool pose and Jacobian from the ``pin.Model`` itself
  (:mod:`constrained_servo.compiled.symbolic_kinematics`), so Pinocchio is not called;
- per point, with CasADi's ``map`` (a loop in C, so the code size does not grow with m):
  the image Jacobian rows and the point's share of the 7x7 normal matrix
  :math:`[J \mid e]^\top W [J \mid e]`, the law's own
  (:meth:`~constrained_servo.laws.base.ClosedFormLaw.point_share`, in the law's module);
  a lost point (``visible[i]`` false or a NaN in its features) weighs zero; the goal's
  rate (an input, zero when none) is fed forward there: the law sees
  :math:`s^*_i + \dot s^*_i / g`, the error output stays :math:`s_i - s^*_i`
  (:mod:`constrained_servo.controller.feedforward`);
- the solve (Cholesky with the Hadamard-ratio rank test), the damped joint
  mapping with the posture term, the joint-limit clipping (the QP law's step, built on
  the same per-point loop, is in :mod:`constrained_servo.compiled.qp`);
- every input check the numpy path makes, as a status code (:data:`STATUS`); Python maps a
  non-zero status to the project exception the numpy path raises, with its message.

The rig, the points, the gains and the limits are parameters, so one library serves every
rig of a given (law, m, model). Libraries are built and cached by
:mod:`constrained_servo.compiled.build` per (law, m, model digest) and the sources this
module and the law's depend on: a second process loads them without building a graph or
calling the compiler. Each library exports one entry point per step,
``int cs_run(double *mem)``, working on one preallocated buffer (inputs, parameters,
outputs, work): Python calls it through ctypes with a cached pointer.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..constants import ABSURD_PX, MIN_DEPTH, SINGULAR_RATIO
from ..exceptions import SolverError, UnknownNameError
from ..geometry.stereo import StereoRig
from ..laws.base import ClosedFormLaw
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.registry import get_law
from ..robot.joints import angles_of
from .build import FLAGGED, Entry
from .codegen import Reader, cholesky_solve
from .gate import GATE_FIXED, GateIO, GateLayout, gate_inputs, gate_outputs, state_copy, with_gate
from .projection import RIG_SIZE, project_point, rig_parameters, rig_symbols
from .step import NO_INDICES, STATUS, CompiledStep, Reference, c_name
from .symbolic_kinematics import joint_coordinates, tool_kinematics, wrapped_difference

__all__ = [
    "STATUS",
    "CompiledClosedFormStep",
    "StepLayout",
    "build_step",
    "per_point",
    "point_function",
    "step_kinematics",
]

_OK, _REDUCED = ControlStatus.OK, ControlStatus.REDUCED
#: The status code in an entry point's return value (a gate flag above it).
_STATUS_BITS = 255
#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any
#: A law as the graphs take it: a registered law, its name or its :class:`~.reference.Law`.
LawLike = ClosedFormLaw | str


# -- layouts -------------------------------------------------------------------------------
class StepLayout(NamedTuple):
    """Offsets of the closed-form step's buffer: x (inputs), p (parameters), out, w."""

    m: int
    nq: int
    n: int

    @property
    def n_x(self) -> int:
        """q (nq), s (4m), s* (4m), visible (m), the goal's rate (4m)."""
        return self.nq + 13 * self.m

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


def point_function(law: LawLike, stacked: bool = False, rows: int = 0) -> ca.Function:
    r"""One point's share of [J | e]^T W [J | e] (A 6x6, b 6, e^T W e), its error and flags.

    The share is the law's own (:meth:`~constrained_servo.laws.base.ClosedFormLaw.point_share`).

    Inputs: R (3x3), o (3), point in the tool frame (3), s_i (4), s*_i (4), visible (1), rig,
    then (after the rows' inputs, below) the goal's rate (4) [px/s] and the inverse gain
    1/g [s]. The law sees the shifted goal :math:`s^*_i + \dot s^*_i / g` (the
    feed-forward, :mod:`constrained_servo.controller.feedforward`): its error
    :math:`e_{ff} = s_i - s^*_i - \dot s^*_i / g`; the error output is the true
    :math:`s_i - s^*_i` (zero for a lost point, whose features are taken as the shifted goal).
    Flags: goal (or, shifted, its rate) not finite, s infinite, behind a camera (measured
    points), vanishing gradient, lost. With ``stacked``, the share of the unweighted
    J^T J follows (36), for the rank test of the visible points.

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
    rate, inv_gain = ca.SX.sym("rate", 4), ca.SX.sym("inv_gain")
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
    sg_ff = sg + rate * inv_gain  # the goal the law sees (a zero rate: sg itself)
    bad_goal = ca.logic_not(finite(sg_ff))
    s_safe = ca.if_else(lost, sg_ff, s)
    r = R @ pt
    pw = r + o
    seen = project_point(rs, pw)
    min_z = ca.SX(ca.inf)
    for Z in seen.depths:
        min_z = ca.fmin(min_z, Z)
    J = ca.vertcat(*[ca.horzcat(a.T, ca.cross(r, a).T) for a in seen.rates])
    e = s_safe - sg_ff
    A, b, ee, bad_grad = get_law(law).point_share(J, e, s_safe, B, b0)
    keep = ca.logic_not(lost)
    e_true = ca.if_else(keep, s_safe - sg, ca.SX.zeros(4))
    share: Sym = ca.vertcat(ca.vec(A), b, ee)
    if stacked:
        share = ca.vertcat(share, ca.vec(J.T @ J))
    normal = ca.if_else(keep, share, ca.SX.zeros(share.numel(), 1))
    flags = ca.vertcat(
        bad_goal, bad_s, ca.logic_and(keep, ca.logic_not(min_z > MIN_DEPTH)), bad_grad, lost
    )
    name = (
        f"cs_point_{c_name(get_law(law))}"
        + ("_rank" if stacked else "")
        + (f"_rows{rows}" if rows else "")
    )
    if not rows:
        return ca.Function(
            name, [R, o, pt, s, sg, vis, rig, rate, inv_gain], [normal, flags, e_true]
        )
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
        [R, o, pt, s, sg, vis, rig, Jt, vpar, rate, inv_gain],
        [
            normal,
            flags,
            e_true,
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
    gate: Sym | None = None
    """The gate block's output region, when asked for (``gate`` given)."""


def per_point(
    law: LawLike,
    m: int,
    R: Sym,
    o: Sym,
    x: Reader,
    p_points: Sym,
    rig: Sym,
    stacked: bool = False,
    Jt: Sym | None = None,
    vpar: Sym | None = None,
    gate: tuple[Sym, Sym, Sym] | None = None,
    gain: Sym = 1.0,
) -> PointSums:
    """Sum over the points (a C loop) of the normal matrix shares; flags summed; e stacked.

    ``x`` reads s, s*, visible and the goal's rate (4m) [px/s], fed forward with the fixed
    ``gain`` [1/s] (the law sees s* + rate / gain; see :func:`point_function`). With ``Jt``
    and ``vpar`` (see :func:`point_function`), the image rows too. With ``gate`` = (q, tool
    Jacobian, the gate's input region), the measurement gate's per-point block in the same
    loop (:mod:`constrained_servo.compiled.gate`).
    """
    rows = 0 if Jt is None else int(Jt.shape[1])
    f = point_function(law, stacked, rows)
    s = ca.reshape(x.take(4 * m), 4, m)
    sg = ca.reshape(x.take(4 * m), 4, m)
    vis = ca.reshape(x.take(m), 1, m)
    rate = ca.reshape(x.take(4 * m), 4, m)
    pts = ca.reshape(p_points, 3, m)
    args = [R, o, pts, s, sg, vis, rig] + ([Jt, vpar] if rows else []) + [rate, 1.0 / gain]
    fixed = [0, 1, 6] + ([7, 8] if rows else []) + [len(args) - 1]
    reduced = [0, 1] + ([4, 5, 10] if rows else [])
    n_law = f.n_out()
    if gate is not None:  # the gate's per-point inputs and outputs after the law's
        gin = gate_inputs(m, gate[1], gate[2])
        fixed += [len(args) + k for k in GATE_FIXED]
        reduced.append(n_law)  # the flags, summed
        args += list(gin)
        f = with_gate(f, int(gate[1].shape[1]))
    if m == 1:
        res = f(*args)
    else:
        res = f.map(f"{f.name()}_map{m}", "serial", m, fixed, reduced)(*args)
    gate_out = None if gate is None else gate_outputs(gate[0], *res[n_law:])
    res = res[:n_law]
    if not rows:
        return PointSums(res[0], res[1], ca.vec(res[2]), None, gate_out)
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
        gate_out,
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


def _closed_form_tail(
    law: ClosedFormLaw, layout: StepLayout, model: pin.Model | None = None
) -> ca.Function:
    """Normal matrix, kinematics and parameters -> the closed-form step's output (``model``
    for a model with continuous joints: the limits and the rest posture then bound its joint
    coordinates, per velocity index)."""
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
    if model is not None and nq != n:  # a continuous joint's angle, its posture wrapped
        qc = joint_coordinates(model, q)
        z = -posture_gain * wrapped_difference(model, qc, q_rest)
    else:
        qc = q
        z = -posture_gain * (q - q_rest)
    D = Jt @ Jt.T + damping * damping * ca.SX.eye(6)
    both = Jt.T @ cholesky_solve(D, ca.horzcat(screw, Jt @ z))[0]  # one factorisation
    task, null = both[:, 0], z - both[:, 1]
    worst = ca.mmax(ca.fabs(task) / vlim)
    v = task * ca.if_else(worst > 1, 1 / ca.if_else(worst > 1, worst, 1.0), 1)
    lo = ca.fmax(ca.fmin(lower - qc, 0) / dt, -vlim)
    hi = ca.fmin(ca.fmax(upper - qc, 0) / dt, vlim)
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
    nxt = qc + qdot_out * dt
    inexact = ca.logic_or(ca.mmax(nxt - upper) > 0, ca.mmax(lower - nxt) > 0)
    inexact = ca.logic_or(inexact, ca.mmax(ca.fabs(qdot_out) - vlim) > 0)
    out = ca.vertcat(
        qdot_out, screw_out, at_limit, ca.sum1(at_limit), inexact, status, ratio, flags[4]
    )
    return ca.Function(f"cs_tail_{c_name(law)}", [normal, flags, q, Jt, par], [out])


def build_step(
    law: LawLike, model: pin.Model, frame: str, m: int, gated: bool = False
) -> ca.Function:
    """The closed-form step ``(x, p) -> out`` (see :class:`StepLayout`) as one CasADi function;
    ``gated``: ``(x, p, g) -> (out, g_out)`` with the measurement gate's block
    (:mod:`constrained_servo.compiled.gate`, its regions :class:`~.gate.GateLayout`)."""
    law = get_law(law)
    layout = StepLayout(m, int(model.nq), int(model.nv))
    x, p = ca.MX.sym("x", layout.n_x), ca.MX.sym("p", layout.n_p)
    xr, pr = Reader(x), Reader(p)
    q = xr.take(layout.nq)
    rig = pr.take(RIG_SIZE)
    points = pr.take(3 * m)
    fk = step_kinematics(model, frame)
    R, o, Jt = fk(q)
    n = layout.n
    g = ca.MX.sym("g", GateLayout(m, n).n_in) if gated else None
    par = pr.take(6 + 4 * layout.n)  # its first entry: the gain (at infinity)
    gate = None if g is None else (q, Jt, g)
    sums = per_point(law, m, R, o, xr, points, rig, gate=gate, gain=par[0])
    normal, flags, e = sums[:3]
    tail = _closed_form_tail(law, layout, model)(normal, flags, q, Jt, par)
    out = ca.vertcat(tail[: n + 6], e, tail[n + 6 :])
    name = f"cs_step_{c_name(law)}"
    if g is None:
        return ca.Function(name, [x, p], [out])
    g_out: Sym = sums.gate
    return ca.Function(f"{name}_gated", [x, p, g], [out, g_out])


def step_kinematics(model: pin.Model, frame: str) -> ca.Function:
    """The tool kinematics of ``frame`` as a CasADi function of q (for tests and tools)."""
    qs = ca.SX.sym("q", model.nq)
    k = tool_kinematics(model, frame, qs)
    return ca.Function("cs_kinematics", [qs], [k.rotation, k.position, k.jacobian])


# -- the steps -----------------------------------------------------------------------------
def gain_parameters(gain: float, schedule: object | None) -> list[float]:
    """(g_inf, span, slope): a fixed gain, or an :class:`AdaptiveGain`'s."""
    if schedule is None:
        return [float(gain), 0.0, 0.0]
    g_inf = float(schedule.at_infinity)  # type: ignore[attr-defined]
    span = float(schedule.at_zero) - g_inf  # type: ignore[attr-defined]
    return [g_inf, span, float(schedule.slope_at_zero)]  # type: ignore[attr-defined]


class CompiledClosedFormStep(CompiledStep):
    """A closed-form step (left, right, stereo, constrained or a registered law) as one C call.

    Args:
        law: The closed-form law (a registered law, or its name).
        model: The Pinocchio model (its kinematics are generated from it).
        frame: The tool frame.
        rig: The :class:`StereoRig`.
        points_tool: (m, 3) control points in the tool frame [m].
        gain: Task gain [1/s] (with ``schedule``, its value at infinity).
        damping: Damping of the joint mapping [-].
        dt: Control period [s].
        posture_gain: Null-space posture gain [1/s] (0: none).
        q_rest: Rest posture (nq,) [rad].
        lower: Lower joint limits (nv,) per velocity index [rad] (-inf: continuous).
        upper: Upper joint limits (nv,) per velocity index [rad] (+inf: continuous).
        velocity_limit: Joint velocity limits [rad/s].
        schedule: An :class:`AdaptiveGain`, or None.
        reference: A callable (q, s, s_goal, visible) running the numpy step, called only
            to raise the numpy path's exception when the compiled step reports a failure.
        gated: Build the measurement gate's block into the step (:mod:`.gate`): then
            ``gate_io`` holds its views and :meth:`gated_step` runs it.
    """

    kind = "step"
    graph_module = "compiled.closed_form"

    def __init__(
        self,
        law: LawLike,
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
        gated: bool = False,
    ) -> None:
        try:
            closed_form = get_law(law)
        except UnknownNameError as e:
            raise SolverError(f"law {law!r} has no compiled closed form: {e}") from e
        m = int(points_tool.shape[0])
        layout = StepLayout(m, int(model.nq), int(model.nv))

        gl = GateLayout(m, layout.n)
        end = layout.n_x + layout.n_p + layout.n_out  # the gate's regions follow

        def build():
            f = build_step(closed_form, model, frame, m, gated)
            n_x, n_p = layout.n_x, layout.n_p
            st = n_x + n_p + layout.n_out - 3
            if not gated:
                return [Entry("cs_run", f, (0, n_x), n_x + n_p, st)], end, {}
            g_in, g_out = end, end + gl.n_in
            # after the call: the state (when nothing was flagged), and qdot as the previous
            copies = (state_copy(g_in, g_out, gl), (n_x + n_p, g_in, layout.n, -1))
            entry = Entry("cs_run", f, (0, n_x, g_in), n_x + n_p, st, (g_out,), copies, g_out)
            return [entry], g_out + gl.n_out, {}

        self._setup(
            closed_form,
            model,
            frame,
            m,
            layout,
            build,
            ("cs_run",),
            reference,
            "_gated" if gated else "",
        )
        self.gate_io = GateIO(self.library.mem, end, end + gl.n_in, gl) if gated else None
        """Views of the gate block's regions (``gated``), else None."""
        self._p[:] = np.concatenate(
            [
                rig_parameters(rig),
                np.asarray(points_tool, float).reshape(-1),
                gain_parameters(gain, schedule),
                [damping, dt, posture_gain],
                lower,
                upper,
                velocity_limit,
                angles_of(model, q_rest),  # per velocity index (nv)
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
        self._what = f"law {closed_form.name!r}"

    def step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: object = None,
        previous_qdot: object = None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        """One cycle from q [rad], features s and goal s* [px] (NaN or not visible: lost),
        and optionally the goal's rate [px/s], fed forward in C: the law sees the goal
        s* + rate / g (g the fixed gain, a schedule's at infinity), ``error`` is s - s*."""
        self._load(q, s, s_goal, visible, s_goal_rate)
        return self._result(self._run(self._ptr) & _STATUS_BITS, q, s, s_goal, visible)

    def gated_step(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        previous_qdot: object = None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput | None:
        """:meth:`step` with every point measured and the gate's pre-test in the same call
        (a step built ``gated``; the previous command is the one in ``gate_io``): None when
        it flagged a point (then nothing is raised and the gate's state is unchanged: the
        caller runs the gate in Python), else the cycle's output."""
        self._load(q, s, s_goal, None, s_goal_rate)
        status = self._run(self._ptr)
        if not status:  # (the common cycle, in full here)
            at_limit = np.flatnonzero(self._flags) if self._count[0] else NO_INDICES
            return ControlOutput(
                qdot=self._qdot.copy(),
                screw=self._screw.copy(),
                error=self._e.copy(),
                at_limit=at_limit,
                info=None,
                status=_OK,
            )
        if status >= FLAGGED:
            return None
        return self._result(status, q, s, s_goal, None)

    def _result(
        self, status: int, q: ArrayLike, s: ArrayLike, s_goal: ArrayLike, visible: object
    ) -> ControlOutput:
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
