r"""Control laws: screw from image error, and the per-cycle report.

A closed-form law is one module, holding its rows, its normal equations (the readable
reference and the fused per-cycle form) and its CasADi graph, registered by name:

* :mod:`.base`: :class:`ClosedFormLaw`, what a law gives (the defaults: W = I).
* :mod:`.monocular` (``left``, ``right``, eq. 2), :mod:`.stereo` (eq. 4),
  :mod:`.constrained` (eq. 9): the built-in laws.
* :mod:`.registry`: :func:`register`, :func:`get_law`, :data:`LAWS`.
* :mod:`.reference`: :class:`Law` (the names), :class:`AdaptiveGain`, and the paper's laws
  as written (eqs. 2, 4, 9); :mod:`.fused` re-exports the fused forms.
* :mod:`.output`: :class:`ControlOutput`, :class:`ControlStatus`, :class:`CycleInfo`.

Adding a law is one new module and a ``register(...)`` line (``docs/laws.md``): the
controller's steps (numpy and compiled), the pink task and the stall monitor take it from
the registry.
"""

from . import constrained, monocular, stereo  # noqa: F401  (the built-in laws register)
from .base import ClosedFormLaw
from .output import ControlOutput, ControlStatus, CycleInfo
from .reference import (
    CLOSED_FORM_LAWS,
    AdaptiveGain,
    Law,
    constrained_screw,
    monocular_screw,
    stacked_screw,
)
from .registry import LAWS, get_law, register

__all__ = [
    "CLOSED_FORM_LAWS",
    "LAWS",
    "AdaptiveGain",
    "ClosedFormLaw",
    "ControlOutput",
    "ControlStatus",
    "CycleInfo",
    "Law",
    "constrained_screw",
    "get_law",
    "monocular_screw",
    "register",
    "stacked_screw",
]
