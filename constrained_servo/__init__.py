"""constrained_servo: epipolar-constrained stereo visual servoing with Pinocchio.

After "Controlling Robots With Two Cameras: How to Do it Properly" (ICRA 2000).
"""

from __future__ import annotations

from .controller.controller import StereoServoController
from .exceptions import (
    BackendNotInstalledError,
    CalibrationError,
    CameraError,
    ConstrainedServoError,
    DegenerateRigError,
    InfeasibleProblemError,
    InvalidInputError,
    NonFiniteError,
    OutputPathError,
    PoseEstimationError,
    RobotConfigError,
    RobotDataNotFoundError,
    ShapeError,
    SingularTaskError,
    SolverError,
    UnknownNameError,
    VisibilityError,
)
from .geometry.camera import Camera, Projection, look_at
from .geometry.epipolar import (
    correct_goal,
    epipolar_gradient,
    epipolar_projector,
    epipolar_residual,
    fundamental_matrix,
)
from .geometry.pose import estimate_tool_pose, estimate_tool_pose_monocular, fit_rigid_transform
from .geometry.stereo import StereoRig, camera_rows
from .laws.output import ControlOutput, ControlStatus, CycleInfo
from .laws.reference import AdaptiveGain, Law, constrained_screw, monocular_screw, stacked_screw
from .loops.simulation import Scenario, Trace, make_controller, simulate
from .robot.joint_mapping import limit_joint_velocity, screw_to_joint_velocity
from .robot.kinematics import KinematicState
from .robot.setup import RobotSetup, available_robots, load_robot

__version__ = "0.1.0"

__all__ = [
    "AdaptiveGain",
    "BackendNotInstalledError",
    "CalibrationError",
    "Camera",
    "CameraError",
    "ConstrainedServoError",
    "ControlOutput",
    "ControlStatus",
    "CycleInfo",
    "DegenerateRigError",
    "InfeasibleProblemError",
    "InvalidInputError",
    "KinematicState",
    "Law",
    "NonFiniteError",
    "OutputPathError",
    "PoseEstimationError",
    "Projection",
    "RobotConfigError",
    "RobotDataNotFoundError",
    "RobotSetup",
    "Scenario",
    "ShapeError",
    "SingularTaskError",
    "SolverError",
    "StereoRig",
    "StereoServoController",
    "Trace",
    "UnknownNameError",
    "VisibilityError",
    "available_robots",
    "camera_rows",
    "constrained_screw",
    "correct_goal",
    "epipolar_gradient",
    "epipolar_projector",
    "epipolar_residual",
    "estimate_tool_pose",
    "estimate_tool_pose_monocular",
    "fit_rigid_transform",
    "fundamental_matrix",
    "limit_joint_velocity",
    "load_robot",
    "look_at",
    "make_controller",
    "monocular_screw",
    "screw_to_joint_velocity",
    "simulate",
    "stacked_screw",
]
