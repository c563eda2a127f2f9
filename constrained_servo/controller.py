"""The stereo servo controller: plugs into an existing Pinocchio stack.

Build it once from a ``pin.Model``, a tool frame, a :class:`StereoRig` and the
control points; call :meth:`StereoServoController.compute` each cycle with q,
the measured features and the goal features.
"""

from __future__ import annotations

import math
from typing import Any, Literal, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from ._checks import as_array, fast_vector
from .epipolar import (
    DEGENERATE_GRADIENT_TOL,
    check_gradient_rank,
    epipolar_gradient_rows,
    gradient_operator,
)
from .exceptions import (
    InvalidInputError,
    ShapeError,
    SingularTaskError,
    SolverError,
    UnknownNameError,
)
from .fast_laws import (
    SINGULAR_RATIO,
    constrained_normal_matrix,
    screw_from_normal_matrix,
    stacked_normal_matrix,
)
from .joint_mapping import limit_joint_velocity, screw_to_joint_velocity
from .kinematics import KinematicState
from .laws import AdaptiveGain, Law
from .pose import estimate_tool_pose, estimate_tool_pose_monocular
from .stereo import StereoRig, camera_rows

FloatArray = NDArray[np.float64]
JacobianMode = Literal["current", "desired", "estimated"]
JACOBIAN_MODES: tuple[str, ...] = ("current", "desired", "estimated")
ACCELERATIONS: tuple[str, ...] = ("numpy", "compiled", "auto")


class ControlOutput(NamedTuple):
    """What one control cycle commands, and why."""

    qdot: FloatArray
    """(nv,) joint velocities [rad/s], within the velocity and position limits."""
    screw: FloatArray
    """(6,) tool screw (v [m/s], w [rad/s]) actually commanded, world-aligned at the tool."""
    error: FloatArray
    """(4m,) feature error s - s* [px]."""
    at_limit: NDArray[np.intp]
    """Joints whose position bound clipped the command this cycle."""
    info: dict[str, Any] | None = None
    """Law-specific details (QP: active limits, solve time)."""


class StereoServoController:
    """Image-based servoing of a tool seen by a fixed stereo rig.

    Args:
        model: Pinocchio model of the arm (the controller owns its own ``pin.Data``).
        tool_frame: Name of the tool frame carrying the points.
        rig: The calibrated stereo rig.
        points_tool: (m, 3) control points in the tool frame [m].
        law: 'left', 'right', 'stereo', 'constrained' or 'qp'.
        gain: Task gain g [1/s], or an :class:`AdaptiveGain` of the error norm.
        dt: Control period [s], used to keep q inside its limits over one cycle.
        jacobian: 'current' (true depth and pose from the kinematics), 'desired' (at
            the goal, estimated once per goal from the goal images by triangulation) or
            'estimated' (re-estimated every cycle from the measured images alone:
            triangulation for stereo laws, planar PnP in the law's camera for monocular
            ones).
        damping: Damping lambda of the screw-to-joint least squares [-].
        q_rest: Rest posture [rad] pulled toward in the null space (redundant arms).
        posture_gain: Gain of that null-space pull [1/s]; 0 disables it.
        qp: Options of the QP law (see :mod:`constrained_servo.qp`), for law='qp'.
        accelerate: 'numpy' (the readable reference), 'compiled' (the same step generated
            as C by CasADi and compiled once, see :mod:`constrained_servo.codegen`; needs
            a C compiler; fixed gain, 'current' Jacobian; for law 'qp' the primary cost is
            compiled, without secondary tasks or visibility rows) or 'auto' (compiled where
            possible, numpy otherwise).
    """

    def __init__(
        self,
        model: pin.Model,
        tool_frame: str,
        rig: StereoRig,
        points_tool: ArrayLike,
        law: str | Law = Law.CONSTRAINED,
        gain: float | AdaptiveGain = 1.0,
        dt: float = 0.01,
        jacobian: JacobianMode | str = "current",
        damping: float = 1e-3,
        q_rest: ArrayLike | None = None,
        posture_gain: float = 0.0,
        qp: Any = None,
        accelerate: Literal["numpy", "compiled", "auto"] = "numpy",
    ) -> None:
        self.kin = KinematicState(model, tool_frame)
        self.rig = rig
        self.points_tool = as_array(points_tool, "points_tool", (None, 3))
        self.m = self.points_tool.shape[0]
        if self.m == 0:
            raise ShapeError("points_tool must hold at least one point")
        self._n_features = 4 * self.m
        self.law = Law.parse(law)
        if jacobian not in JACOBIAN_MODES:
            raise UnknownNameError(
                f"unknown jacobian mode {jacobian!r}; valid choices: {', '.join(JACOBIAN_MODES)}"
            )
        self.jacobian_mode = jacobian
        self.gain_schedule = gain if isinstance(gain, AdaptiveGain) else None
        nominal = gain.at_infinity if isinstance(gain, AdaptiveGain) else float(gain)
        for name, val in (("gain [1/s]", nominal), ("dt [s]", dt)):
            if not np.isfinite(val) or val <= 0:
                raise InvalidInputError(f"{name} must be finite and positive, got {val}")
        if not np.isfinite(damping) or damping < 0 or not np.isfinite(posture_gain) or posture_gain < 0:
            raise InvalidInputError("damping and posture_gain must be finite and non-negative")
        self.gain = nominal
        """Nominal gain [1/s] (for an adaptive gain, its value for large errors)."""
        self.dt = float(dt)
        self.damping = float(damping)
        self.posture_gain = float(posture_gain)
        self.q_rest = (
            self.kin.check_configuration(q_rest, "q_rest") if q_rest is not None else None
        )
        self.F = rig.F
        self._grad_B, self._grad_b0 = gradient_operator(self.F)
        self._Je = np.empty((4 * self.m, 7))  # [J | e], reused every cycle
        self._rows = (
            camera_rows(self.law.value, self.m) if self.law in (Law.LEFT, Law.RIGHT) else None
        )
        self._desired_key: bytes | None = None
        self._desired_J: FloatArray | None = None
        self._qp = None
        if self.law is Law.QP:
            from .qp import QPLaw  # optional dependency tree, imported only when asked

            self._qp = QPLaw.for_controller(self, qp)
        self._compiled = self._make_compiled(accelerate)

    def _make_compiled(self, accelerate: str) -> Any:
        if accelerate not in ACCELERATIONS:
            raise UnknownNameError(
                f"unknown accelerate {accelerate!r}; valid choices: {', '.join(ACCELERATIONS)}"
            )
        if accelerate == "numpy":
            return None
        supported = (
            self.gain_schedule is None
            and self.jacobian_mode == "current"
            and (self._qp is None or self._qp.primary_only)
        )
        if not supported:
            if accelerate == "compiled":
                raise InvalidInputError(
                    "accelerate='compiled' supports a fixed gain, jacobian='current', and for "
                    "law 'qp' neither secondary tasks nor visibility constraints (got "
                    f"law={self.law.value!r}, jacobian={self.jacobian_mode!r}, "
                    f"gain={self.gain_schedule or self.gain})"
                )
            return None
        from .codegen import CompiledLaw, CompiledQPCost, find_compiler

        if accelerate == "auto" and find_compiler() is None:
            return None
        if self._qp is not None:
            objective = Law.CONSTRAINED if self._qp.builder.constrained else Law.STEREO
            cost = CompiledQPCost(objective, self.m, self.kin.nv)
            cost.set_parameters(
                self.rig, self.points_tool, self.gain, self._qp.builder.damping,
                self._qp.builder.self_motion_damping,
            )
            return cost
        compiled = CompiledLaw(self.law, self.m, self.kin.nv)
        rest = self.q_rest if self.q_rest is not None else np.zeros(self.kin.nq)
        compiled.set_parameters(
            self.rig, self.points_tool, self.gain, self.damping, self.dt,
            self.posture_gain if self.q_rest is not None else 0.0,
            self.kin.lower, self.kin.upper, self.kin.velocity_limit, rest,
        )
        return compiled

    # -- Jacobians ---------------------------------------------------------------
    def image_jacobian(self, s: FloatArray, s_goal: FloatArray) -> FloatArray:
        """Image Jacobian (4m, 6) for this cycle (after :meth:`KinematicState.update`)."""
        if self.jacobian_mode == "desired":
            return self._desired_jacobian(s_goal)
        if self.jacobian_mode == "estimated":
            return self._jacobian_at(self._estimate_pose(s))
        p = self.kin.points_world(self.points_tool)
        return self.rig.features_and_jacobian(p, self.kin.tool_position).jacobian

    def _jacobian_at(self, world_T_tool: pin.SE3) -> FloatArray:
        p = self.points_tool @ world_T_tool.rotation.T + world_T_tool.translation
        return self.rig.features_and_jacobian(p, world_T_tool.translation).jacobian

    def _estimate_pose(self, s: FloatArray) -> pin.SE3:
        if self._rows is None:
            return estimate_tool_pose(self.rig, s, self.points_tool)
        cam = self.rig.camera(self.law.value)
        return estimate_tool_pose_monocular(cam, s[self._rows].reshape(-1, 2), self.points_tool)

    def _desired_jacobian(self, s_goal: FloatArray) -> FloatArray:
        key = s_goal.tobytes()
        if key != self._desired_key or self._desired_J is None:
            self._desired_J = self._jacobian_at(estimate_tool_pose(self.rig, s_goal, self.points_tool))
            self._desired_key = key
        return self._desired_J

    # -- the cycle ----------------------------------------------------------------
    def compute(self, q: ArrayLike, s: ArrayLike, s_goal: ArrayLike) -> ControlOutput:
        """One control cycle.

        Args:
            q: (nq,) joint configuration [rad].
            s: (4m,) measured features [px], layout (u_l, v_l, u_r, v_r) per point.
            s_goal: (4m,) goal features [px].

        Returns:
            The joint velocities and the screw, inside the joint limits.
        """
        s = fast_vector(s, self._n_features, "s")
        s_goal = fast_vector(s_goal, self._n_features, "s_goal")
        self.kin.update(q)
        q_now = self.kin.q
        if self._compiled is not None:
            if self._qp is not None:
                return self._compute_compiled_qp(q_now, s, s_goal)
            return self._compute_compiled(q_now, s, s_goal)
        J = self.image_jacobian(s, s_goal)
        e = s - s_goal
        info = None
        if self._qp is not None:
            step = self._qp.compute(self.kin, J, e, s)
            qdot, at_limit, info = step.qdot, step.at_limit, step.info
        else:
            screw = self.closed_form_screw(J, e, s)
            z = None
            if self.q_rest is not None and self.posture_gain > 0.0:
                z = -self.posture_gain * (q_now - self.q_rest)
            qdot = screw_to_joint_velocity(self.kin.tool_jacobian, screw, self.damping, z)
            qdot, at_limit, _ = limit_joint_velocity(
                q_now, qdot, self.dt, self.kin.lower, self.kin.upper, self.kin.velocity_limit
            )
        if not math.isfinite(np.add.reduce(qdot)):
            raise SolverError(f"law {self.law.value!r} produced a non-finite velocity: {qdot}")
        return ControlOutput(qdot, self.kin.tool_jacobian @ qdot, e, at_limit, info)

    def _check_compiled(self, s: FloatArray, min_depth: float, min_gradient_norm2: float) -> None:
        if not min_gradient_norm2 > DEGENERATE_GRADIENT_TOL**2:
            check_gradient_rank(epipolar_gradient_rows(self.F, s))
        if not min_depth > 1e-9:
            self.rig.features(self.kin.points_world(self.points_tool))  # raises with the details

    def _compute_compiled_qp(self, q: FloatArray, s: FloatArray, s_goal: FloatArray) -> ControlOutput:
        kin, qp = self.kin, self._qp
        cost = self._compiled(kin.tool_rotation, kin.tool_position, kin.tool_jacobian, s, s_goal, q)
        self._check_compiled(s, cost.min_depth, cost.min_gradient_norm2)
        step = qp.solve_cycle(qp.builder.build_from_cost(kin, cost.hessian, cost.gradient, cost.scale))
        qdot = step.qdot
        if not math.isfinite(np.add.reduce(qdot)):
            raise SolverError(f"law 'qp' produced a non-finite velocity: {qdot}")
        return ControlOutput(qdot, kin.tool_jacobian @ qdot, s - s_goal, step.at_limit, step.info)

    def _compute_compiled(self, q: FloatArray, s: FloatArray, s_goal: FloatArray) -> ControlOutput:
        kin = self.kin
        out = self._compiled(kin.tool_rotation, kin.tool_position, kin.tool_jacobian, s, s_goal, q)
        self._check_compiled(s, out.min_depth, out.min_gradient_norm2)
        if not (out.hadamard_ratio > SINGULAR_RATIO and math.isfinite(np.add.reduce(out.qdot))):
            raise SingularTaskError(
                f"law {self.law.value!r}: the normal matrix is singular; the features "
                "constrain fewer than 6 DOF of the tool (too few points?)"
            )
        return ControlOutput(out.qdot, out.screw, s - s_goal, out.at_limit, None)

    def closed_form_screw(self, J: FloatArray, e: FloatArray, s: FloatArray) -> FloatArray:
        """Screw of the closed-form law for image Jacobian J, error e, measured features s."""
        Je = self._Je
        Je[:, :6] = J
        Je[:, 6] = e
        if self.law is Law.CONSTRAINED:
            M = constrained_normal_matrix(Je, s, self._grad_B, self._grad_b0)
        elif self._rows is not None:
            M = stacked_normal_matrix(Je[self._rows])
        else:
            M = stacked_normal_matrix(Je)
        gain = self.gain
        if self.gain_schedule is not None:
            gain = self.gain_schedule(float(np.sqrt(M[6, 6])))  # M[6, 6] = |W^1/2 e|^2
        return screw_from_normal_matrix(M, gain, f"law {self.law.value!r}")
