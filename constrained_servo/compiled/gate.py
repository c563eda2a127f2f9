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


def gate_block(
    m: int, q: Sym, R: Sym, o: Sym, Jt: Sym, points: Sym, rig: Sym, s: Sym, g: Sym
) -> Sym:
    """The gate block's output region (see :class:`GateLayout`) from the step's kinematics,
    its points, rig and features s (4m), and the gate's input region g."""
    n = int(Jt.shape[1])
    lay = GateLayout(m, n)
    off = 0

    def take(size: int) -> Sym:
        nonlocal off
        part = g[off : off + size]
        off += size
        return part

    speed = ca.fabs(take(n))
    ref, allowed, abs_prev = take(4 * m), take(4 * m), take(4 * m * n)
    par = take(GATE_PARAMS)
    assert off == lay.n_in
    f = gate_point_function(n)
    args = [
        R,
        o,
        ca.reshape(points, 3, m),
        rig,
        Jt,
        speed,
        ca.reshape(s, 4, m),
        ca.reshape(ref, 4, m),
        ca.reshape(allowed, 4, m),
        ca.reshape(abs_prev, 4 * n, m),
        par,
    ]
    if m == 1:
        flag, s_new, allowed_new, abs_jq = f(*args)
    else:
        mapped = f.map(f"{f.name()}_map{m}", "serial", m, [0, 1, 3, 4, 5, 10], [0])
        flag, s_new, allowed_new, abs_jq = mapped(*args)
    bad_q = ca.logic_not(ca.fabs(ca.sum1(q)) < ca.inf)  # NaN or inf: the Python path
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
