"""Your own hardware: a ``module:Class`` driver implementing one of the runtime's protocols.

The class is imported, checked for the protocol's methods, then constructed with the loaded
:class:`~constrained_servo.robot.setup.RobotSetup` (joint names, limits, rig). Every failure
(a module that does not import, a missing class or method, a constructor that raises) is a
:class:`~constrained_servo.exceptions.DeviceError` naming the spec, raised before any motion.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence
from typing import Any

from ..exceptions import DeviceError, InvalidInputError
from .interfaces import CAMERA_METHODS, ROBOT_METHODS

#: Protocol name -> the methods a driver class must have.
PROTOCOL_METHODS: dict[str, Sequence[str]] = {"robot": ROBOT_METHODS, "camera": CAMERA_METHODS}


def load_driver_class(spec: str, kind: str) -> type:
    """The class of ``spec`` ('module:Class'), checked for the methods of ``kind``.

    Args:
        spec: ``package.module:ClassName`` (the module must be importable: on ``PYTHONPATH``).
        kind: 'robot' or 'camera'.
    """
    if kind not in PROTOCOL_METHODS:
        raise InvalidInputError(
            f"unknown driver kind {kind!r}; valid choices: {', '.join(PROTOCOL_METHODS)}"
        )
    module_name, sep, class_name = spec.partition(":")
    if not sep or not module_name or not class_name:
        raise InvalidInputError(f"--{kind}-driver: expected module:Class, got {spec!r}")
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
