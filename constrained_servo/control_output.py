"""The per-cycle report (moved to :mod:`constrained_servo.laws.output`); this path stays."""

from .laws.output import ControlOutput, ControlStatus, CycleInfo

__all__ = ["ControlOutput", "ControlStatus", "CycleInfo"]
