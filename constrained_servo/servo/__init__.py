"""The servo cycle: everything between a stereo frame and a command, written once.

* :class:`ServoCycle`: frame checks and freshness, the tracker call, the feature-age,
  camera-fault and desync watchdogs, the prediction from the capture time and the
  controller call (driven by :func:`~constrained_servo.loops.image_loop.simulate_images` and
  by :class:`~constrained_servo.runtime.ServoRunner`);
* :class:`ServoPolicy`: its limits, one frozen record with one set of defaults;
* :class:`MotionIntegral`, :class:`MotionLog`, :func:`image_motion`: what the commands since
  a capture did (:mod:`.prediction`);
* :class:`FrameMonitor`: the stream's counters and stop decisions (:mod:`.monitor`);
* :class:`Measurement`: the default tracker (tag detection, ids to control points);
* :class:`TargetGoalSource`: goals from a target the cameras see (:mod:`.target`).

This package sits above :mod:`constrained_servo.vision` and below the loops and the runtime;
it imports no world.
"""

from __future__ import annotations

from .cycle import (
    Features,
    FrameStatus,
    Intake,
    Measure,
    ServoCycle,
    checked_frame,
)
from .measurement import Measurement
from .monitor import FrameMonitor
from .policy import ServoPolicy
from .prediction import MotionIntegral, MotionLog, image_motion
from .target import GoalState, TargetGoalSource, frame_target_tags

__all__ = [
    "Features",
    "FrameMonitor",
    "FrameStatus",
    "GoalState",
    "Intake",
    "Measure",
    "Measurement",
    "MotionIntegral",
    "MotionLog",
    "ServoCycle",
    "ServoPolicy",
    "TargetGoalSource",
    "checked_frame",
    "frame_target_tags",
    "image_motion",
]
