"""Constants and helpers shared by the command line's parser and commands."""

from __future__ import annotations

import sys

PROG = "constrained-servo"
#: Worlds a run can take place in.
WORLDS = ("kinematic", "mujoco")
#: Tag detectors of the image loop (constrained_servo.vision.BACKENDS, without importing cv2);
#: the first is the default: the AprilTag library for the AprilTag families the robots use.
DETECTORS = ("apriltag", "opencv")
#: The defaults ``run`` and ``serve`` share (docs/command-line.md says why): the AprilTag
#: library's detector (the more accurate corners, for the AprilTag families the robot files
#: use; the tracker keeps its cost per stereo pair within the camera period), and the robot
#: file's gain (``None``: each robot file's ``[control] gain``, tuned with that arm).
DEFAULT_DETECTOR = DETECTORS[0]
DEFAULT_GAIN = None
GAIN_HELP = "task gain [1/s] (default: the robot file's)"
#: Default control cycles in the kinematic world, and in the MuJoCo world (10 s of 2 ms).
KINEMATIC_STEPS = 400
WORLD_STEPS = 5000

#: One line per law for ``--help``.


def warn(message: str) -> None:
    """One warning line on stderr."""
    print(f"{PROG}: warning: {' '.join(message.split())}", file=sys.stderr)
