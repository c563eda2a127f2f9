r"""The measurement gate's per-point tests as a block of the compiled steps' first C call.

:class:`~constrained_servo.controller.gating.MeasurementGate` is the reference; this block
runs, in the same C call as the law, the whole-array pre-test of its fast path
(:meth:`~constrained_servo.controller.gating.MeasurementGate._fast_filter`), which may only
flag *more* than the exact tests, and, when no point is flagged, its update of the gate's
state. Per point i (a C loop over the points, as the law's):

* **range**: every feature finite and below ``range`` [px] (beyond it a point is lost or
  garbage, which only the Python path names);
* **image**: :math:`|s - c| > r` for a row (c the image centres, r half the sizes plus the
  margin; r infinite: no image test);
* **epipolar**: :math:`(2h_i)^2 \ge 4k^2 (1 - 10^{-9}) \|\nabla h_i\|^2` from one product
  :math:`z_i S` with :math:`z_i = (s_i, 1)`, as the fast path;
* **jump**: a row moved more than :math:`(1 - 10^{-9})` of its bound plus its allowance,
  the bound :math:`\sigma (|J_{q,k-1}|\, |\dot q_{k-1}|) \Delta t + \delta` from the
  previous call's :math:`|J_q|` (carried in the buffer) and the previous command; a NaN
  bound flags.

Outputs: the number of flagged points (one more when q is not finite), the state after a
pass (references s, allowances reset on new rows, grown by the bound less the floor on held
ones) and :math:`|J_q| = |J(s) J_{tool}|` (4m, n) row-major at this call's q, for the next
call's bound. The step's entry point copies them onto the state inputs after the call only
when nothing was flagged (:attr:`~constrained_servo.compiled.build.Entry.copies`), and adds
:data:`~constrained_servo.compiled.build.FLAGGED` to its return value when something was.
Decisions that a flag leaves open are the Python gate's, on the same state: the block never
accepts what the gate rejects. The previous command is the step's own last qdot (copied
after each call), overwritten by the caller whenever its command differs.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from .._types import FloatArray
from .projection import RIG_SIZE, project_point, rig_symbols

#: A CasADi expression, SX or MX.
Sym = Any

#: Size of the gate's parameter block: centres (4), reach (4), S (25), 4k^2(1 - margin),
#: epipolar on, jump on, slack, floor, dt, range.
GATE_PARAMS = 4 + 4 + 25 + 7
#: Relative margin of the jump pre-test (rounding of the bound: C against numpy).
JUMP_MARGIN = 1e-9


class GateLayout(NamedTuple):
    """Sizes of the gate block's input and output regions in a step's buffer."""

    m: int
    n: int

    @property
    def n_in(self) -> int:
        """Previous command (n), references (4m), allowances (4m), |J_q| (4mn), parameters."""
        return self.n + 8 * self.m + 4 * self.m * self.n + GATE_PARAMS

    @property
    def n_out(self) -> int:
        """Flagged points (1), references (4m), allowances (4m), |J_q| (4mn)."""
        return 1 + 8 * self.m + 4 * self.m * self.n

    @property
    def n_state(self) -> int:
        """References, allowances and |J_q|: carried from the outputs to the inputs."""
        return 8 * self.m + 4 * self.m * self.n


def gate_parameters(
    centre: FloatArray,
    reach: FloatArray | None,
    S: FloatArray,
    epi_k2: float | None,
    jump_slack: float | None,
    jump_floor: float,
    dt: float,
    feature_range: float,
) -> FloatArray:
    """The parameter block (:data:`GATE_PARAMS`); None switches a test off."""
    return np.concatenate(
        [
            np.asarray(centre, float),
            np.full(4, np.inf) if reach is None else np.asarray(reach, float),
            np.asarray(S, float).reshape(-1),  # symmetric: row- or column-major alike
            [
                0.0 if epi_k2 is None else float(epi_k2),
                0.0 if epi_k2 is None else 1.0,
                0.0 if jump_slack is None else 1.0,
                0.0 if jump_slack is None else float(jump_slack),
                float(jump_floor),
                float(dt),
                float(feature_range),
            ],
        ]
    )


def gate_point_function(n: int) -> ca.Function:
    """One point's pre-test, its state after a pass and its |J_q| rows (see the module)."""
    R, o, pt = ca.SX.sym("R", 3, 3), ca.SX.sym("o", 3), ca.SX.sym("pt", 3)
    rig, Jt, speed = ca.SX.sym("rig", RIG_SIZE), ca.SX.sym("Jt", 6, n), ca.SX.sym("speed", n)
    s, ref, allowed = ca.SX.sym("s", 4), ca.SX.sym("ref", 4), ca.SX.sym("allowed", 4)
    abs_prev, par = ca.SX.sym("abs_prev", 4 * n), ca.SX.sym("gpar", GATE_PARAMS)
    centre, reach, S = par[0:4], par[4:8], ca.reshape(par[8:33], 5, 5)
    epi_k2, epi_on, jump_on, slack, floor, dt, limit = (par[33 + k] for k in range(7))
    flag = ca.SX(0.0)
    for k in range(4):
        flag = ca.logic_or(flag, ca.logic_not(ca.fabs(s[k]) < limit))  # NaN too
        flag = ca.logic_or(flag, ca.fabs(s[k] - centre[k]) > reach[k])
    z = ca.vertcat(s, 1.0)
    zS = S @ z
    h2 = ca.dot(z, zS)
    g = zS[:4]
    flag = ca.logic_or(flag, ca.logic_and(epi_on > 0, h2 * h2 >= epi_k2 * ca.dot(g, g)))
    bound = slack * (ca.reshape(abs_prev, n, 4).T @ speed) * dt + floor
    moved = ca.fabs(s - ref)
    for k in range(4):
        jumped = ca.logic_not(moved[k] <= (bound[k] + allowed[k]) * (1.0 - JUMP_MARGIN))
        flag = ca.logic_or(flag, ca.logic_and(jump_on > 0, jumped))
    grow = ca.if_else(jump_on > 0, bound - floor, ca.SX.zeros(4))
    new_allowed = ca.if_else(s == ref, allowed + grow, ca.SX.zeros(4))
    r = R @ pt
    seen = project_point(rig_symbols(rig), r + o)
    # J_i J_tool with J_i's rows (a, r x a): a . (v_j - r x w_j) per joint column j
    P = ca.horzcat(*[Jt[:3, j] - ca.cross(r, Jt[3:, j]) for j in range(n)])
    abs_jq = ca.vec(ca.fabs(ca.vertcat(*[a.T @ P for a in seen.rates])).T)  # row-major (4, n)
    return ca.Function(
        f"cs_gate_point_{n}",
        [R, o, pt, rig, Jt, speed, s, ref, allowed, abs_prev, par],
        [flag, s, new_allowed, abs_jq],
    )


class GateInputs(NamedTuple):
    """The gate block's input region as the per-point loop takes it (see :func:`gate_inputs`)."""

    Jt: Sym
    """(6, n) the tool Jacobian (fixed over the points)."""
    speed: Sym
    """(n,) |previous command| (fixed)."""
    ref: Sym
    """(4, m) references."""
    allowed: Sym
    """(4, m) allowances."""
    abs_prev: Sym
    """(4n, m) the previous |J_q| rows."""
    par: Sym
    """The parameter block (fixed)."""


def gate_inputs(m: int, Jt: Sym, g: Sym) -> GateInputs:
    """The gate's input region g (see :class:`GateLayout`) split for the per-point loop."""
    n = int(Jt.shape[1])
    lay, off = GateLayout(m, n), n
    ref, allowed = ca.reshape(g[off : off + 4 * m], 4, m), g[off + 4 * m : off + 8 * m]
    off += 8 * m
    abs_prev = ca.reshape(g[off : off + 4 * m * n], 4 * n, m)
    par = g[off + 4 * m * n : lay.n_in]
    return GateInputs(Jt, ca.fabs(g[:n]), ref, ca.reshape(allowed, 4, m), abs_prev, par)


#: Which of the gate's per-point inputs stay fixed over the points (Jt, speed, parameters).
GATE_FIXED = (0, 1, 5)


def with_gate(law_point: ca.Function, n: int) -> ca.Function:
    """A law's per-point function and the gate's in one (their shared projection computed
    once): the law's inputs (R, o, point, s, ..., rig at index 6) and then the gate's
    (:class:`GateInputs` order); the law's outputs and then the gate's (flag, s, allowances,
    |J_q| rows)."""
    ins = law_point.sx_in()
    R, o, pt, s, rig = ins[0], ins[1], ins[2], ins[3], ins[6]
    Jt, speed = ca.SX.sym("Jt_gate", 6, n), ca.SX.sym("speed", n)
    ref, allowed = ca.SX.sym("ref", 4), ca.SX.sym("allowed", 4)
    abs_prev, par = ca.SX.sym("abs_prev", 4 * n), ca.SX.sym("gpar", GATE_PARAMS)
    gate = gate_point_function(n)
    outs = law_point.call(ins) + gate.call(
        [R, o, pt, rig, Jt, speed, s, ref, allowed, abs_prev, par]
    )
    extra = [Jt, speed, ref, allowed, abs_prev, par]
    return ca.Function(f"{law_point.name()}_gated", ins + extra, ca.cse(outs))


def gate_outputs(q: Sym, flag: Sym, s_new: Sym, allowed_new: Sym, abs_jq: Sym) -> Sym:
    """The gate block's output region (see :class:`GateLayout`) from the per-point loop's
    summed flag and stacked outputs; q not finite counts as a flag (the Python path)."""
    bad_q = ca.logic_not(ca.fabs(ca.sum1(q)) < ca.inf)
    return ca.vertcat(flag + bad_q, ca.vec(s_new), ca.vec(allowed_new), ca.vec(abs_jq))


def state_copy(g_in: int, g_out: int, layout: GateLayout) -> tuple[int, int, int, int]:
    """The gated entry point's copy of the new state onto the state inputs, when nothing was
    flagged (an :attr:`~constrained_servo.compiled.build.Entry.copies` item)."""
    return (g_out + 1, g_in + layout.n, layout.n_state, g_out)


class GateIO:
    """Views of a gated step's buffer: what the controller's gate reads and writes.

    Args:
        mem: The step's buffer.
        g_in: Offset of the gate's input region (see :class:`GateLayout`).
        g_out: Offset of its output region.
        layout: The sizes.
    """

    def __init__(self, mem: FloatArray, g_in: int, g_out: int, layout: GateLayout) -> None:
        m, n = layout.m, layout.n
        gi, go = mem[g_in : g_in + layout.n_in], mem[g_out : g_out + layout.n_out]
        self.previous_qdot = gi[:n]
        """(n,) the previous command [rad/s]: the step's own, unless the caller wrote one."""
        self.reference = gi[n : n + 4 * m]
        """(4m,) the gate's references [px]."""
        self.allowed = gi[n + 4 * m : n + 8 * m]
        """(4m,) the motion allowed on top of the next bound [px]."""
        self.abs_jq_in = gi[n + 8 * m : n + 8 * m + 4 * m * n].reshape(4 * m, n)
        """(4m, n) |J_q| [px/rad] at the q of the last cycle that kept its state."""
        self.parameters = gi[n + 8 * m + 4 * m * n :]
        """The gate's parameter block (:func:`gate_parameters`)."""
        self.flagged = go[:1]
        """The number of points the last call's pre-test flagged."""
        self.abs_jq = go[1 + 8 * m :].reshape(4 * m, n)
        """(4m, n) |J_q| [px/rad] at the last call's q."""
