"""A wall-clock runtime: camera and robot interfaces, the servo loop, its adapters and logs.

* :class:`StereoCamera` and :class:`Robot`: the two protocols a rig implements (and
  :class:`World`, the one a simulated world implements for the image loop);
* :class:`ServoRunner`: detection in its own thread, control at a fixed rate on
  ``time.monotonic``, both driving one :class:`~constrained_servo.servo.ServoCycle` (the
  feature-age, skew and camera-fault stops), ``robot.stop()`` at the end;
* :class:`ProcessMeasure`: the tag tracker in a worker process, off the control loop's GIL;
* :class:`OpenCVStereoCamera` (two ``cv2.VideoCapture``: devices, files, URLs) and
  :class:`MujocoRealtime` (the simulated world in wall-clock time, in a process of its own,
  both protocols);
* :mod:`.log`: runs recorded as ROS 2 bags (MCAP) that ROS tools open (messages and topics:
  :mod:`.bag_messages`), and replayed offline from the files they embed.

This package sits at the level of :mod:`constrained_servo.loops`; the controller never
imports it.
"""

from __future__ import annotations

from .detection_process import ProcessMeasure
from .interfaces import (
    JointReading,
    Robot,
    StampedStereoFrame,
    StereoCamera,
    World,
    as_reading,
)
from .mujoco_realtime import MujocoRealtime
from .opencv_camera import OpenCVStereoCamera
from .runner import CycleRecord, Features, RunSummary, ServoRunner
from .watchdog import FixedRate, FrameMonitor

__all__ = [
    "CycleRecord",
    "Features",
    "FixedRate",
    "FrameMonitor",
    "JointReading",
    "as_reading",
    "MujocoRealtime",
    "OpenCVStereoCamera",
    "ProcessMeasure",
    "Robot",
    "RunSummary",
    "ServoRunner",
    "StampedStereoFrame",
    "StereoCamera",
    "World",
]
