"""Kinematic state of the arm: one object around ``pin.Model`` and ``pin.Data``.

Forward kinematics and the tool Jacobian run once per cycle in :meth:`update`
and are reused by everything that needs them in that cycle.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._checks import as_array, fast_vector
from .._types import FloatArray
from ..exceptions import RobotConfigError
from ..geometry.stereo import FeaturesAndJacobian, StereoRig
from .joints import angles_of, has_continuous, velocity_position_limits


class KinematicState:
    """Tool pose and Jacobian of a Pinocchio model at the last configuration.

    Args:
        model: The Pinocchio model (not modified).
        tool_frame: Name of the tool frame.
    """

    def __init__(self, model: pin.Model, tool_frame: str) -> None:
        if not model.existFrame(tool_frame):
            names = ", ".join(f.name for f in model.frames)
            raise RobotConfigError(f"unknown frame {tool_frame!r}; the model's frames are: {names}")
        self.model = model
        self.data = model.createData()
        self.tool_frame = tool_frame
        self.frame_id = model.getFrameId(tool_frame)
        self._nq = int(model.nq)
        self.continuous = has_continuous(model)
        """Whether a joint has nq != nv (a continuous joint's (cos, sin)): limits and
        commands then work per velocity index, through :meth:`coordinates`."""
        self.refresh_limits()
        self.q = pin.neutral(model)
        self.tool_jacobian: FloatArray = np.zeros((6, model.nv))
        self.tool_rotation: FloatArray = np.eye(3)
        self.tool_position: FloatArray = np.zeros(3)
        self.update(self.q)

    @property
    def nq(self) -> int:
        """Number of configuration variables."""
        return self._nq

    @property
    def nv(self) -> int:
        """Number of joint velocities."""
        return int(self.model.nv)

    def refresh_limits(self) -> None:
        """Re-read the joint limits from the model (call after changing them on the model)."""
        lower, upper = velocity_position_limits(self.model)
        self.lower: FloatArray = lower
        """Lower joint position limits (nv,) per velocity index [rad or m] (-inf on a
        continuous joint; the model's own limits when nq == nv)."""
        self.upper: FloatArray = upper
        """Upper joint position limits (nv,) per velocity index [rad or m] (+inf on a
        continuous joint)."""
        self.velocity_limit: FloatArray = np.array(self.model.velocityLimit)
        """Joint velocity limits [rad/s or m/s]."""
        if not np.all(self.velocity_limit > 0):
            raise RobotConfigError(f"velocity limits must be positive, got {self.velocity_limit}")

    def check_configuration(self, q: ArrayLike, name: str = "q") -> FloatArray:
        """q as a finite array of length nq, or a clear error."""
        return as_array(q, name, (self.nq,))

    def coordinates(self, q: FloatArray) -> FloatArray:
        """The joint coordinates (nv,) the limits :attr:`lower` and :attr:`upper` bound, at
        the configuration q (nq,): q itself when nq == nv (the same object), else a
        continuous joint's angle (see :func:`~constrained_servo.robot.joints.angles_of`)."""
        return angles_of(self.model, q) if self.continuous else q

    def difference(self, q0: FloatArray, q1: FloatArray) -> FloatArray:
        """The velocity (nv,) that moves q0 to q1 in unit time: ``q1 - q0`` when nq == nv,
        else ``pin.difference`` (the shortest way round a continuous joint)."""
        if self.continuous:
            return np.asarray(pin.difference(self.model, q0, q1))
        return np.asarray(q1, float) - q0

    def update(self, q: ArrayLike) -> None:
        """Run forward kinematics and the tool Jacobian at ``q`` (once per cycle)."""
        q = fast_vector(q, self.nq, "q")
        self.q = q
        # computeFrameJacobian runs the forward kinematics it needs and updates oMf[frame].
        self.tool_jacobian = pin.computeFrameJacobian(
            self.model, self.data, q, self.frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        M = self.data.oMf[self.frame_id]
        self.tool_rotation = M.rotation
        self.tool_position = M.translation

    def tool_pose(self) -> pin.SE3:
        """world_T_tool at the last update."""
        return pin.SE3(self.tool_rotation, self.tool_position)

    def points_world(self, points_tool: FloatArray) -> FloatArray:
        """Tool-fixed points (m, 3) expressed in the world at the last update [m]."""
        return points_tool @ self.tool_rotation.T + self.tool_position

    def image_jacobian(
        self, rig: StereoRig, points_tool: FloatArray, check: bool = False
    ) -> FeaturesAndJacobian:
        """Features (4m,) [px] and image Jacobian (4m, 6) w.r.t. the tool screw (v, w),
        world-aligned at the tool origin, of tool-fixed points at the last update.

        Args:
            rig: The stereo rig the points are seen by.
            points_tool: (m, 3) points in the tool frame [m] (unchecked: hot path).
            check: Raise :class:`~constrained_servo.exceptions.VisibilityError` for a point
                behind a camera.
        """
        return rig.features_and_jacobian(self.points_world(points_tool), self.tool_position, check)

    def joint_image_jacobian(self, rig: StereoRig, points_tool: FloatArray) -> FloatArray:
        """The joint-space image Jacobian J(s) J_tool(q), (4m, nv) [px/rad], at the last
        update: the one place that product is formed (see :meth:`image_jacobian`)."""
        out: FloatArray = self.image_jacobian(rig, points_tool).jacobian @ self.tool_jacobian
        return out

    def image_motion(self, rig: StereoRig, points_tool: FloatArray, qdot: FloatArray) -> FloatArray:
        """ds/dt = J(s) (J_tool(q) qdot) (4m,) [px/s] of a joint velocity ``qdot``
        [rad/s] at the last update (the tool screw first: cheaper than
        :meth:`joint_image_jacobian` times qdot)."""
        out: FloatArray = self.image_jacobian(rig, points_tool).jacobian @ (
            self.tool_jacobian @ qdot
        )
        return out

    def integrate(self, q: FloatArray, qdot: FloatArray, dt: float) -> FloatArray:
        """q advanced by qdot over dt [s] on the configuration manifold."""
        return pin.integrate(self.model, q, qdot * dt)
