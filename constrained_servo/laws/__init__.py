r"""Control laws: screw from image error, and the per-cycle report.

* :mod:`.reference`: the paper's laws as written (eqs. 2, 4, 9), for reading and testing.
* :mod:`.fused`: the same laws fused for the loop (:math:`[J\,e]^\top W [J\,e]`, no P formed).
* :mod:`.output`: :class:`ControlOutput`, :class:`ControlStatus`, :class:`CycleInfo`.

A new closed-form law goes in :mod:`.reference` (its definition) and :mod:`.fused` (its
per-cycle form); its step object goes in :mod:`constrained_servo.controller.law_steps`.
"""

from .output import ControlOutput, ControlStatus, CycleInfo
from .reference import (
    CLOSED_FORM_LAWS,
    AdaptiveGain,
    Law,
    constrained_screw,
    monocular_screw,
    stacked_screw,
)

__all__ = [
    "CLOSED_FORM_LAWS",
    "AdaptiveGain",
    "ControlOutput",
    "ControlStatus",
    "CycleInfo",
    "Law",
    "constrained_screw",
    "monocular_screw",
    "stacked_screw",
]
