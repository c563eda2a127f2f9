"""Your own hardware: a ``module:Class`` driver implementing one of the runtime's protocols.

The class is imported, checked for the protocol's methods, then constructed with the loaded
:class:`~constrained_servo.robot.setup.RobotSetup` (joint names, limits, rig). Every failure
(a module that does not import, a missing class or method, a constructor that raises) is a
:class:`~constrained_servo.exceptions.DeviceError` naming the spec, raised before any motion.
"""

from __future__ import annotations

import importlib
import math
import os
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..exceptions import DeviceError, InvalidInputError
from .interfaces import CAMERA_METHODS, ROBOT_METHODS, JointReading, as_reading

#: Largest distance [s] of a first reading's time from ``time.monotonic()`` before motion: a
#: time further away is on another clock (``time.time()``, the robot's own).
MAX_CLOCK_OFFSET_S = 5.0

#: Protocol name -> the methods a driver class must have.
PROTOCOL_METHODS: dict[str, Sequence[str]] = {"robot": ROBOT_METHODS, "camera": CAMERA_METHODS}


def load_driver_class(spec: str, kind: str) -> type:
    """The class of ``spec`` ('module:Class'), checked for the methods of ``kind``.

    Args:
        spec: ``package.module:ClassName``, importable from ``sys.path`` or the current folder
            (as ``python -m`` finds a module).
        kind: 'robot' or 'camera'.
    """
    if kind not in PROTOCOL_METHODS:
        raise InvalidInputError(
            f"unknown driver kind {kind!r}; valid choices: {', '.join(PROTOCOL_METHODS)}"
        )
    module_name, sep, class_name = spec.partition(":")
    if not sep or not module_name or not class_name:
        raise InvalidInputError(f"--{kind}-driver: expected module:Class, got {spec!r}")
    cwd = os.getcwd()
    if cwd not in sys.path and "" not in sys.path:
        sys.path.insert(0, cwd)  # my_arm.py in the current folder, as `python -m` finds it
    try:
        module = importlib.import_module(module_name)
    except Exception as e:  # any import-time failure of user code
        raise DeviceError(
            f"--{kind}-driver {spec}: cannot import module {module_name!r} "
            f"({type(e).__name__}: {e})"
        ) from e
    cls = getattr(module, class_name, None)
    if not isinstance(cls, type):
        raise DeviceError(
            f"--{kind}-driver {spec}: module {module_name!r} has no class {class_name!r}"
        )
    methods = PROTOCOL_METHODS[kind]
    missing = [m for m in methods if not callable(getattr(cls, m, None))]
    if missing:
        raise DeviceError(
            f"--{kind}-driver {spec}: class {class_name} lacks the {kind} "
            f"protocol's method(s) {', '.join(missing)} (needs "
            f"{', '.join(methods)})"
        )
    return cls


def load_driver(spec: str, kind: str, setup: Any) -> Any:
    """An instance of the driver class of ``spec``, constructed with ``setup``."""
    cls = load_driver_class(spec, kind)
    try:
        return cls(setup)
    except Exception as e:  # the driver's own failure to connect
        raise DeviceError(
            f"--{kind}-driver {spec}: {cls.__name__}(setup) failed ({type(e).__name__}: {e})"
        ) from e


def check_reading(robot: Any, spec: str, nq: int, clock: Any = time.monotonic) -> JointReading:
    """Call ``robot.read()`` once before motion and check what it returned.

    Args:
        robot: The robot driver.
        spec: Its ``--robot-driver`` spec (named in the message).
        nq: Joints of the robot file.
        clock: The runtime's clock [s] (the reading's time must be on it).

    Returns:
        The reading, normalised (:func:`~constrained_servo.runtime.interfaces.as_reading`).

    Raises:
        DeviceError: ``read()`` raised, returned something that is not ``(q, time)``, a q
            of another length than ``nq`` or not finite, or a time not finite or further
            than :data:`MAX_CLOCK_OFFSET_S` from ``clock()`` (another clock).
    """
    name = f"--robot-driver {spec}"
    try:
        reading = as_reading(robot.read())
    except Exception as e:  # noqa: BLE001 -- the driver's own failure, or a wrong shape
        raise DeviceError(f"{name}: read() failed before motion ({type(e).__name__}: {e})") from e
    q, t = reading
    if q.shape != (nq,):
        raise DeviceError(
            f"{name}: read() returned q of shape {q.shape}; the robot has {nq} joints "
            f"(expected ({nq},) [rad])"
        )
    if not np.all(np.isfinite(q)):
        raise DeviceError(f"{name}: read() returned a non-finite q {q.tolist()}")
    now = clock()
    if not (math.isfinite(t) and abs(t - now) <= MAX_CLOCK_OFFSET_S):
        raise DeviceError(
            f"{name}: read() returned time {t!r} s, {t - now:+.3g} s from time.monotonic() "
            f"({now:.3f} s); the reading's time must be on time.monotonic() (within "
            f"{MAX_CLOCK_OFFSET_S:g} s)"
        )
    return reading
