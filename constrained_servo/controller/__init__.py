"""The controller: one object that checks a cycle's inputs and runs the chosen law step.

* :mod:`.controller`: :class:`StereoServoController`, for your own Pinocchio loop.
* :mod:`.law_steps`: the law as a stand-alone step object (numpy or compiled, closed form or
  QP), built from a frozen configuration.
* :mod:`.config`: :class:`ControllerConfig`, the controller's validated tuning values.
* :mod:`.fallback`: a compiled step that redoes a failed cycle in its numpy twin.
* :mod:`.gating`: :class:`MeasurementGate`, outlier and jump rejection, and the controller's
  :class:`GateFilter` (the gate and its hold).

Never imports the worlds, vision, viz or studies.
"""

from ..laws.output import ControlOutput, ControlStatus
from .config import ControllerConfig
from .controller import JACOBIAN_MODES, StereoServoController

__all__ = [
    "JACOBIAN_MODES",
    "ControlOutput",
    "ControlStatus",
    "ControllerConfig",
    "StereoServoController",
]
