"""What a law step is built from: one frozen configuration, checked once by the controller."""

from __future__ import annotations

from dataclasses import dataclass

from .._types import FloatArray
from ..geometry.stereo import StereoRig
from ..laws.reference import AdaptiveGain, Law

#: Where the image Jacobian of a law comes from (see :class:`~.jacobians.ImageJacobian`).
JACOBIAN_MODES: tuple[str, ...] = ("current", "desired", "estimated", "mean", "broyden")


@dataclass(frozen=True)
class LawConfig:
    """The fixed parameters of one law (the controller validates them before building it).

    A law step holds this and a :class:`~constrained_servo.robot.KinematicState` that its
    caller updates at q before each step; it never holds or reads the controller.
    """

    law: Law
    rig: StereoRig
    points_tool: FloatArray
    """(m, 3) control points in the tool frame [m]."""
    gain: float
    """Nominal gain [1/s] (for an adaptive gain, its value for large errors)."""
    gain_schedule: AdaptiveGain | None
    dt: float
    """Control period [s]."""
    damping: float
    """Damping of the screw-to-joint least squares [-]."""
    q_rest: FloatArray | None
    """Rest posture [rad] of the null-space pull, or None."""
    posture_gain: float
    """Gain of the null-space pull [1/s]."""
    jacobian_mode: str = "current"
    """'current', 'desired', 'estimated', 'mean' or 'broyden' (see :class:`ImageJacobian`)."""
    acceleration_limit: FloatArray | None = None
    """Per-joint acceleration limit [rad/s^2], or None."""
    broyden_depth_factor: float = 1.5
    """'broyden': the factor [-] on every depth of the rough starting model (the Jacobian at
    the goal); 1 starts from the goal Jacobian itself."""

    @property
    def m(self) -> int:
        """Number of control points."""
        return int(self.points_tool.shape[0])

    @property
    def F(self) -> FloatArray:
        """The rig's fundamental matrix (the paper's way round, unit Frobenius norm)."""
        return self.rig.F
