r"""The goal update of a target, s* and its rate through the pose filter, as one generated C call.

:class:`CompiledTargetGoal` is :class:`~constrained_servo.geometry.target_goal.TargetGoal` with
the live frame's work done in C: the constant-velocity (alpha-beta) filter's update of the
target's pose (:class:`~constrained_servo.geometry.target_goal.PoseFilter`'s formulas: the
prediction :math:`p + v\,dt`, :math:`\exp_3(\omega\,dt) R`, the innovations :math:`p_m - p`,
:math:`\log_3(R_m R^\top)`, the gains), the projection of the tool's control points at the
goal placement through the believed rig's projection rows and the goal's image rate of the
filtered twist, in one call on one buffer; :meth:`CompiledTargetGoal.goal_at` (the prediction
to a later time) is a second entry of the same library. The numpy class stays the reference
(the same numbers to 1e-9 px, tested) and the fallback when there is no C compiler.

The state lives in the buffer between calls. A snapshot for the cycle's predictor
(:meth:`CompiledTargetGoal.snapshot`) is a copy of its 18 numbers and the time, not a copy of
the object; its :meth:`~CompiledGoalSnapshot.goal_at` evaluates the prediction entry on the
snapshot's state under the library's lock (a runtime's logger may call it from another thread).

``exp3`` and ``log3`` are Pinocchio's formulas (Rodrigues' with its Taylor branch below
:data:`TAYLOR_EPS`; the logarithm from the antisymmetric part, from the diagonal within
:data:`LOG_PI_MARGIN` of pi), so the two paths agree to rounding for any rotation.

Buffer: ``state`` (18: p, R row-major, v, w); ``inputs`` (18: the measured pose's top three
rows [R_m | p_m] row-major, dt, alpha, beta, init, take, raw); ``params`` (3m + 18 + 6: the
control points in the target's frame, the rig's projection rows and offsets); ``pred`` (18 +
1: a state and the time step to predict over); the update's outputs: the new state (18,
copied back into ``state``), s* (4m), its rate (4m); the prediction's: s* (4m), its rate (4m).
"""

from __future__ import annotations

import math
import threading
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.stereo import StereoRig
from ..geometry.target_goal import (
    DEFAULT_ALPHA,
    FilteredPose,
    GoalMode,
    GoalUpdate,
    PoseFilter,
    TargetGoal,
    as_pose,
)
from .build import Entry, Library, load_library
from .codegen import row_major

#: Below this rotation angle [rad] exp3 and log3 use their Taylor expansions (Pinocchio's
#: third-order precision for doubles, eps^(1/3)).
TAYLOR_EPS = float(np.finfo(float).eps) ** (1.0 / 3.0)
#: Within this of pi [rad] log3 takes the axis from the diagonal (as Pinocchio does).
LOG_PI_MARGIN = 1e-2
_N_STATE = 18
_N_IN = 18


def _skew(w: Any) -> Any:
    return ca.vertcat(
        ca.horzcat(0.0, -w[2], w[1]), ca.horzcat(w[2], 0.0, -w[0]), ca.horzcat(-w[1], w[0], 0.0)
    )


def exp3(w: Any) -> Any:
    """Rotation matrix of the rotation vector w (3, 1) [rad], symbolic (Rodrigues)."""
    t2 = ca.dot(w, w)
    t = ca.sqrt(t2)
    big = t > TAYLOR_EPS
    ct, st = ca.cos(t), ca.sin(t)
    safe2 = ca.if_else(big, t2, 1.0)
    a_vx = ca.if_else(big, st / ca.if_else(big, t, 1.0), 1.0 - t2 / 6.0)
    a_vxvx = ca.if_else(big, (1.0 - ct) / safe2, 0.5 - t2 / 24.0)
    return ct * ca.SX.eye(3) + a_vx * _skew(w) + a_vxvx * (w @ w.T)


def log3(R: Any) -> Any:
    """Rotation vector (3, 1) [rad] of the rotation matrix R, symbolic (Pinocchio's way)."""
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = ca.fmin(ca.fmax((tr - 1.0) / 2.0, -1.0), 1.0)
    theta = ca.acos(c)
    # the nominal case: the antisymmetric part
    half = ca.if_else(theta > TAYLOR_EPS, theta / ca.sin(ca.fmax(theta, TAYLOR_EPS)), 1.0) / 2.0
    anti = ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    nominal = half * anti
    # near pi: the axis from the diagonal, the signs from the antisymmetric part
    cphi = ca.cos(theta - math.pi)
    beta = theta * theta / (1.0 + cphi)
    diag = ca.vertcat(R[0, 0], R[1, 1], R[2, 2])
    tmp = (diag + cphi) * beta
    mag = ca.if_else(tmp > 0.0, ca.sqrt(ca.fmax(tmp, 0.0)), 0.0)
    sign = ca.if_else(anti > 0.0, 1.0, -1.0)
    near_pi = sign * mag
    return ca.if_else(theta >= math.pi - LOG_PI_MARGIN, near_pi, nominal)


def _project(rel: list[Any], p: Any, v: Any, w: Any, rows: Any, offsets: Any) -> tuple[Any, Any]:
    """s* (4m, 1) [px] and its rate [px/s] of the points ``rel`` (offsets from the target's
    origin ``p``, world axes) for the target's twist (v, w)."""
    pix, rates = [], []
    for r in rel:
        H = (r + p).T @ rows + offsets.T  # (1, 6)
        Hd = (v + ca.cross(w, r)).T @ rows
        for c in (0, 3):
            inv_z = 1.0 / H[0, c + 2]
            uv = H[0, c : c + 2] * inv_z
            pix.append(uv.T)
            rates.append(((Hd[0, c : c + 2] - uv * Hd[0, c + 2]) * inv_z).T)
    return ca.vertcat(*pix), ca.vertcat(*rates)


def _unpack_state(st: Any) -> tuple[Any, Any, Any, Any]:
    return st[0:3], row_major(st[3:12], 3, 3), st[12:15], st[15:18]


def goal_functions(m: int) -> tuple[ca.Function, ca.Function]:
    """``update(state, inputs, params) -> (state', s*, rate)`` and ``predict(pred, params) ->
    (s*, rate)`` for m control points (see the module)."""
    st = ca.SX.sym("state", _N_STATE)
    u = ca.SX.sym("inputs", _N_IN)
    prm = ca.SX.sym("params", 3 * m + 24)
    pts = row_major(prm[: 3 * m], m, 3)
    rows = row_major(prm[3 * m : 3 * m + 18], 3, 6)
    offsets = prm[3 * m + 18 : 3 * m + 24]
    p, R, v, w = _unpack_state(st)
    Tm = row_major(u[0:12], 3, 4)
    Rm, pm = Tm[:, :3], Tm[:, 3]
    dt, alpha, beta, init, take, raw = (u[12 + k] for k in range(6))
    # the filter (PoseFilter.update)
    p_pred = p + v * dt
    R_pred = exp3(w * dt) @ R
    r_p = pm - p_pred
    r_R = log3(Rm @ R_pred.T)
    gain = beta / dt
    v_new = ca.if_else(init, ca.SX.zeros(3), v + gain * r_p)
    w_new = ca.if_else(init, ca.SX.zeros(3), w + gain * r_R)
    keep = ca.logic_or(init, take)
    p_new = ca.if_else(keep, pm, p_pred + alpha * r_p)
    R_new = ca.if_else(keep, Rm, exp3(alpha * r_R) @ R_pred)
    # the goal from the filtered pose (raw: the measured one) and the filtered twist
    R_goal = ca.if_else(raw, Rm, R_new)
    p_goal = ca.if_else(raw, pm, p_new)
    rel = [R_goal @ pts[i, :].T for i in range(m)]
    s, rate = _project(rel, p_goal, v_new, w_new, rows, offsets)
    state_new = ca.vertcat(p_new, ca.reshape(R_new.T, 9, 1), v_new, w_new)
    update = ca.Function(f"cs_goal_update_{m}", [st, u, prm], [state_new, s, rate])
    # the prediction (PoseFilter.predict and TargetGoal._features)
    pr = ca.SX.sym("pred", _N_STATE + 1)
    p, R, v, w = _unpack_state(pr[:_N_STATE])
    h = pr[_N_STATE]
    Rh = exp3(w * h) @ R
    ph = p + v * h
    rel = [Rh @ pts[i, :].T for i in range(m)]
    s, rate = _project(rel, ph, v, w, rows, offsets)
    predict = ca.Function(f"cs_goal_predict_{m}", [pr, prm], [s, rate])
    return update, predict


class GoalKernel:
    """The generated library of m control points, loaded, with its buffer's views and a lock.

    Args:
        rig: The believed rig (its projection rows and offsets are written into the buffer).
        in_target: (m, 3) the control points at the goal placement in the target's frame [m].

    Raises:
        BackendNotInstalledError: no C compiler and no library built before.
        SolverError: the build failed.
    """

    def __init__(self, rig: StereoRig, in_target: FloatArray) -> None:
        m = len(in_target)
        self.m = m
        n_prm = 3 * m + 24
        o_state, o_in = 0, _N_STATE
        o_prm = o_in + _N_IN
        o_pred = o_prm + n_prm
        o_out = o_pred + _N_STATE + 1  # update: state', s*, rate; predict: s*, rate
        o_s, o_rate = o_out + _N_STATE, o_out + _N_STATE + 4 * m
        o_ps, o_prate = o_rate + 4 * m, o_rate + 8 * m
        status = o_prate + 4 * m

        def build() -> tuple[list[Entry], int, dict[str, Any]]:
            update, predict = goal_functions(m)
            entries = [
                Entry(
                    "cs_goal_update",
                    update,
                    (o_state, o_in, o_prm),
                    o_out,
                    status,
                    (o_s, o_rate),
                    ((o_out, o_state, _N_STATE, -1),),
                ),
                Entry("cs_goal_predict", predict, (o_pred, o_prm), o_ps, status, (o_prate,)),
            ]
            return entries, status + 1, {}

        lib: Library = load_library(
            f"cs_goal_{m}",
            build,
            f"target goal {m}",
            ("compiled.target_goal",),
            ("cs_goal_update", "cs_goal_predict"),
        )
        self._lib = lib
        self._update, self._predict = lib.functions
        self._ptr = lib.pointer
        mem = lib.mem
        mem[o_prm : o_prm + n_prm] = np.concatenate(
            [
                np.asarray(in_target, float).reshape(-1),
                np.asarray(rig.projection_rows, float).reshape(-1),
                np.asarray(rig.projection_offsets, float),
            ]
        )
        self.state = mem[o_state : o_state + _N_STATE]
        """(18,) the filter's state: p [m], R (row-major), v [m/s], w [rad/s]."""
        self.inputs = mem[o_in : o_in + _N_IN]
        self.pred = mem[o_pred : o_pred + _N_STATE + 1]
        self._meas = self.inputs[:12].reshape(3, 4)
        self._out = mem[o_s : o_s + 8 * m]  # s*, its rate
        self._m4 = 4 * m
        self._ps, self._prate = mem[o_ps : o_ps + 4 * m], mem[o_prate : o_prate + 4 * m]
        self.lock = threading.Lock()

    def update(
        self, T: FloatArray, dt: float, gains: tuple[float, float, bool, bool, bool] | None
    ) -> tuple[FloatArray, FloatArray] | None:
        """One filter update with the measured pose ``T`` (4, 4) after ``dt`` [s], with
        ``gains`` (alpha, beta, init, take, raw; None: those of the last call): (s*, its rate)
        [px, px/s] (copies); None on an evaluation error (the state is then unchanged)."""
        with self.lock:
            np.copyto(self._meas, T[:3])
            u = self.inputs
            u[12] = dt
            if gains is not None:
                u[13:18] = gains
            if self._update(self._ptr) != 0:
                return None
            out = self._out.copy()
        return out[: self._m4], out[self._m4 :]

    def predict(self, state: FloatArray, dt: float) -> tuple[FloatArray, FloatArray] | None:
        """s* and its rate (copies) of ``state`` (18,) extrapolated by ``dt`` [s]; None on an
        evaluation error."""
        with self.lock:
            self.pred[:_N_STATE] = state
            self.pred[_N_STATE] = dt
            if self._predict(self._ptr) != 0:
                return None
            return self._ps.copy(), self._prate.copy()


def _pose_of(state: FloatArray, dt: float) -> FilteredPose:
    """The pose of a state (18,) extrapolated by ``dt`` [s] (numpy, for inspection)."""
    import pinocchio as pin

    v, w = state[12:15], state[15:18]
    T = np.eye(4)
    T[:3, :3] = pin.exp3(w * dt) @ state[3:12].reshape(3, 3)
    T[:3, 3] = state[0:3] + v * dt
    return FilteredPose(T, state[12:18].copy())


class CompiledPoseFilter(PoseFilter):
    """:class:`~constrained_servo.geometry.target_goal.PoseFilter` whose state is the
    kernel's buffer (updated by :class:`CompiledTargetGoal`; :meth:`update` here is the same
    update without the goal's projection)."""

    def __init__(self, kernel: GoalKernel, alpha: float, beta: float | None = None) -> None:
        self.kernel = kernel
        super().__init__(alpha, beta)

    def reset(self) -> None:
        """Forget every measurement."""
        self.count = 0
        self.time_s = -math.inf
        self._steady: bool | None = None  # the gains of a filter past its start are set (raw)
        self.kernel.state[:] = 0.0
        self.kernel.state[3:12] = np.eye(3).reshape(-1)

    def predict(self, time_s: float) -> FilteredPose:
        """The pose extrapolated at constant velocity to ``time_s`` [s] (no update)."""
        if self.count == 0:
            raise InvalidInputError("the pose filter has no measurement yet")
        return _pose_of(self.kernel.state, time_s - self.time_s)

    def step(self, T: FloatArray, time_s: float, raw: bool = False) -> GoalUpdate | None:
        """Take a measured pose (4, 4) [m] at ``time_s`` [s]: the goal of the filtered pose
        (``raw``: of ``T``) with the filtered twist's rate; None on an evaluation error.

        Raises:
            InvalidInputError: a time not after the last measurement's.
        """
        count = self.count
        if count > 1 and self._steady == raw:
            dt = time_s - self.time_s
            if not dt > 0.0:
                raise InvalidInputError(
                    f"measurement times must increase, got {time_s} after {self.time_s} [s]"
                )
            res = self.kernel.update(T, dt, None)
        else:
            dt = 1.0  # the first measurement: no step
            if count > 0:
                dt = time_s - self.time_s
                if not dt > 0.0:
                    raise InvalidInputError(
                        f"measurement times must increase, got {time_s} after {self.time_s} [s]"
                    )
            one = count == 1
            gains = (1.0 if one else self.alpha, 1.0 if one else self.beta, count == 0, one, raw)
            res = self.kernel.update(T, dt, gains)
            self._steady = raw if count > 1 else None
        if res is None:
            return None
        self.count = count + 1
        self.time_s = float(time_s)
        return GoalUpdate(res[0], res[1], True, 0.0)

    def update(self, world_T_target: FloatArray, time_s: float) -> FilteredPose:
        """Take a measured pose (4, 4) [m] at ``time_s`` [s]; returns the filtered pose then.

        Raises:
            InvalidInputError: a time not after the last measurement's, or an evaluation
                error of the generated code.
        """
        if self.step(np.asarray(world_T_target, float), time_s) is None:
            raise InvalidInputError("the compiled pose filter failed to evaluate")
        return _pose_of(self.kernel.state, 0.0)


class CompiledGoalSnapshot:
    """The goal's filter as one frame left it: its state and time, predicted in C."""

    __slots__ = ("_kernel", "_state", "time_s")

    def __init__(self, kernel: GoalKernel, state: FloatArray, time_s: float) -> None:
        self._kernel, self._state, self.time_s = kernel, state, time_s

    def goal_at(self, time_s: float) -> GoalUpdate:
        """s* and its rate extrapolated to ``time_s`` [s] (as
        :meth:`~constrained_servo.geometry.target_goal.TargetGoal.goal_at`)."""
        res = self._kernel.predict(self._state, time_s - self.time_s)
        m4 = 4 * self._kernel.m
        if res is None:
            return GoalUpdate(np.full(m4, np.nan), np.zeros(m4), False, time_s - self.time_s)
        return GoalUpdate(res[0], res[1], False, time_s - self.time_s)


class CompiledTargetGoal(TargetGoal):
    """:class:`~constrained_servo.geometry.target_goal.TargetGoal` with the live frame's filter
    update, projection and rate as one C call (see the module; the same arguments).

    Raises:
        BackendNotInstalledError: no C compiler and no library built before.
        SolverError: the build failed.
    """

    def __init__(
        self,
        rig: StereoRig,
        points_tool: ArrayLike,
        tool_in_target: ArrayLike,
        mode: GoalMode = "live",
        alpha: float = DEFAULT_ALPHA,
        filtered: bool = True,
    ) -> None:
        super().__init__(rig, points_tool, tool_in_target, mode, alpha, filtered)
        self.kernel = GoalKernel(rig, self._in_target)
        self.filter: CompiledPoseFilter = CompiledPoseFilter(
            self.kernel, self.filter.alpha, self.filter.beta
        )
        self.reset()

    implementation = "compiled"

    def goal_at(self, time_s: float) -> GoalUpdate:
        """The goal extrapolated to ``time_s`` [s] at constant velocity (e.g. to the command
        time, or while the target is not seen)."""
        if self._fixed is not None or self.filter.count == 0:
            return super().goal_at(time_s)
        return CompiledGoalSnapshot(self.kernel, self.kernel.state, self.filter.time_s).goal_at(
            time_s
        )

    def update(self, measurement: Any, time_s: float) -> GoalUpdate:
        """The goal at ``time_s`` [s] from this frame's measurement of the target (see
        :meth:`~constrained_servo.geometry.target_goal.TargetGoal.update`)."""
        T = as_pose(measurement)
        if T is None:
            return self.goal_at(time_s)
        return self.update_pose(T, time_s)

    def update_pose(self, world_T_target: FloatArray, time_s: float) -> GoalUpdate:
        """:meth:`update` with a measured pose known to be a finite (4, 4) array [m] (see
        :meth:`~constrained_servo.geometry.target_goal.TargetGoal.update_pose`)."""
        if self._fixed is not None or self.mode == "once":
            return super().update_pose(world_T_target, time_s)
        up = self.filter.step(world_T_target, time_s, raw=not self.filtered)
        if up is None:  # an evaluation error: the frame is not used
            return self.goal_at(time_s)
        return up

    def snapshot(self) -> CompiledGoalSnapshot | None:
        """The filter's state after this frame, for the cycle's prediction (None: no
        measurement yet)."""
        if self.filter.count == 0:
            return None
        return CompiledGoalSnapshot(self.kernel, self.kernel.state.copy(), self.filter.time_s)
