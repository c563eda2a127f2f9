"""What a controller and its law step are built from: frozen configurations, checked once.

* :class:`ControllerConfig`: every tuning value of the controller, validated at construction.
* :class:`LawConfig`: what one law step is built from (derived by the controller).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._types import FloatArray
from ..exceptions import InvalidInputError, UnknownNameError
from ..geometry.stereo import StereoRig
from ..laws.reference import AdaptiveGain, Law
from .gating import MeasurementGate

#: Where the image Jacobian of a law comes from (see :class:`~.jacobians.ImageJacobian`).
JACOBIAN_MODES: tuple[str, ...] = ("current", "desired", "estimated", "mean", "broyden")
#: Values of ``accelerate``: :data:`~.law_steps.ACCELERATIONS` (law_steps imports this module,
#: so the tuple is repeated here; a test keeps the two equal).
ACCELERATE_MODES: tuple[str, ...] = ("numpy", "compiled", "auto")
#: The default stall floor [px]: :data:`~.stall.STALL_FLOOR_PX` (stall imports this module, so
#: the value is repeated here; a test keeps the two equal).
DEFAULT_STALL_FLOOR_PX = 0.25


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


def _finite_at_least(name: str, value: object, low: float, strict: bool, unit: str) -> float:
    """``value`` as a float that is finite and > low (``strict``) or >= low, else the error."""
    what = f"{'>' if strict else '>='} {low:g}" if low else ("positive" if strict else ">= 0")
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(value, bool) or not (math.isfinite(v) and (v > low if strict else v >= low)):
        raise InvalidInputError(
            f"ControllerConfig.{name}{unit} must be a finite number, {what}, got {value!r}"
        )
    return v


@dataclass(frozen=True)
class ControllerConfig:
    """Every tuning value of a :class:`~constrained_servo.StereoServoController`, checked once.

    Frozen: build a changed copy with :func:`dataclasses.replace` (checked again). Each field
    is what the controller's keyword argument of the same name means (see
    :class:`~constrained_servo.StereoServoController`); a bad value raises
    :class:`~constrained_servo.exceptions.InvalidInputError` (or
    :class:`~constrained_servo.exceptions.UnknownNameError` for a name) naming the field and
    what was expected. What needs the robot (q_rest's length, a per-joint acceleration
    limit's) is checked when the controller is built.
    """

    law: Law | str = Law.CONSTRAINED
    """'left', 'right', 'stereo', 'constrained' or 'qp' (stored as a :class:`Law`)."""
    gain: float | AdaptiveGain = 1.0
    """Task gain [1/s], or an :class:`AdaptiveGain` of the error norm."""
    dt: float = 0.01
    """Control period [s]."""
    jacobian: str = "current"
    """Where the image Jacobian comes from: one of :data:`JACOBIAN_MODES`."""
    damping: float = 1e-3
    """Damping of the screw-to-joint least squares [-]."""
    q_rest: FloatArray | None = None
    """Rest posture [rad] of the null-space pull, or None."""
    posture_gain: float = 0.0
    """Gain of the null-space pull [1/s]; 0: off."""
    qp: Any = None
    """Options of the QP law (law 'qp'; checked by the QP law)."""
    accelerate: str = "auto"
    """'auto', 'numpy' or 'compiled'."""
    gate: MeasurementGate | bool | None = None
    """A :class:`MeasurementGate`, True (default thresholds), or None/False (off)."""
    acceleration_limit: float | FloatArray | None = None
    """Acceleration limit [rad/s^2], scalar or per joint, positive; None: off."""
    max_feature_age: float | None = None
    """Oldest features obeyed [s]; None: no age check."""
    stall_floor_px: float | None = DEFAULT_STALL_FLOOR_PX
    """RMS error [px] at or below which a law is at its goal; None: no stall report."""
    broyden_depth_factor: float = 1.5
    """jacobian='broyden': the factor [-] on every depth of the rough starting model."""

    def __post_init__(self) -> None:
        put = object.__setattr__
        try:
            put(self, "law", Law.parse(self.law))
        except UnknownNameError as err:
            raise UnknownNameError(f"ControllerConfig.law: {err}") from None
        gain = self.gain
        if isinstance(gain, AdaptiveGain):
            _finite_at_least("gain", gain.at_infinity, 0.0, True, " [1/s]")
        else:
            put(self, "gain", _finite_at_least("gain", gain, 0.0, True, " [1/s]"))
        put(self, "dt", _finite_at_least("dt", self.dt, 0.0, True, " [s]"))
        for name, choices in (("jacobian", JACOBIAN_MODES), ("accelerate", ACCELERATE_MODES)):
            value = getattr(self, name)
            if not isinstance(value, str) or value not in choices:
                raise UnknownNameError(
                    f"ControllerConfig.{name}: unknown {name} mode {value!r}; "
                    f"valid choices: {', '.join(choices)}"
                )
        put(self, "damping", _finite_at_least("damping", self.damping, 0.0, False, " [-]"))
        put(
            self,
            "posture_gain",
            _finite_at_least("posture_gain", self.posture_gain, 0, False, " [1/s]"),
        )
        put(
            self,
            "broyden_depth_factor",
            _finite_at_least("broyden_depth_factor", self.broyden_depth_factor, 0.0, True, " [-]"),
        )
        for name, low, strict, unit in (
            ("max_feature_age", 0.0, True, " [s]"),
            ("stall_floor_px", 0.0, False, " [px]"),
        ):
            if getattr(self, name) is not None:
                put(self, name, _finite_at_least(name, getattr(self, name), low, strict, unit))
        if self.q_rest is not None:
            put(self, "q_rest", _frozen_array("q_rest", self.q_rest, " [rad]", None))
        if self.acceleration_limit is not None:
            a = _frozen_array("acceleration_limit", self.acceleration_limit, " [rad/s^2]", 0.0)
            put(self, "acceleration_limit", a)
        if not (self.gate is None or isinstance(self.gate, (bool, MeasurementGate))):
            raise InvalidInputError(
                "ControllerConfig.gate must be a MeasurementGate, True, False or None, "
                f"got {self.gate!r}"
            )


def _frozen_array(name: str, value: object, unit: str, above: float | None) -> FloatArray:
    """A read-only finite float array (scalar or vector), every entry > ``above`` if given."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        arr = np.array([np.nan])
    if arr.ndim > 1 or not arr.size or not np.all(np.isfinite(arr)):
        raise InvalidInputError(
            f"ControllerConfig.{name}{unit} must be a finite scalar or vector, got {value!r}"
        )
    if above is not None and not np.all(arr > above):
        raise InvalidInputError(
            f"ControllerConfig.{name}{unit} must be positive (scalar or per joint), got {value!r}"
        )
    arr.flags.writeable = False
    return arr
