"""The robot layer: setups as data, the kinematic state, the screw-to-joint mapping.

* :mod:`.setup`: :class:`RobotSetup` read from ``robots/*.toml`` (URDF, tool, points, rig).
* :mod:`.schema`: the robot file's keys, types and ranges, checked as the file is read.
* :mod:`.kinematics`: :class:`KinematicState`, one object around ``pin.Model``/``pin.Data``.
* :mod:`.joint_mapping`: damped least squares screw to q̇, joint-limit clipping.

Uses :mod:`constrained_servo.geometry` only. A new robot is a TOML file, not code.
"""

from .joint_mapping import limit_joint_velocity, screw_to_joint_velocity
from .kinematics import KinematicState
from .setup import (
    ROBOTS_DIRS,
    RobotSetup,
    TagSpec,
    WorldSpec,
    available_robots,
    find_distribution_file,
    load_rig,
    load_robot,
    robot_file,
)

__all__ = [
    "ROBOTS_DIRS",
    "KinematicState",
    "RobotSetup",
    "TagSpec",
    "WorldSpec",
    "available_robots",
    "find_distribution_file",
    "limit_joint_velocity",
    "load_rig",
    "load_robot",
    "robot_file",
    "screw_to_joint_velocity",
]
