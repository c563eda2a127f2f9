"""What one control cycle returns: the command, and a status that names what was done."""

from __future__ import annotations

from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class ControlStatus(str, Enum):
    """What the cycle commanded. A ``str`` subclass: JSON-ready, compares equal to its value."""

    OK = "ok"
    """The law ran on every point."""
    REDUCED = "reduced"
    """Some points were lost (NaN features or a False in the mask): the law ran on the others;
    ``info["dropped"]`` lists the lost points."""
    STOPPED_UNDERCONSTRAINED = "stopped-underconstrained"
    """The visible points no longer constrain the 6 DOF of the tool: zero velocity;
    ``info["stop_reason"]`` says why."""
    STOPPED_NO_POINTS = "stopped-no-points"
    """No point was measured: zero velocity."""

    def __str__(self) -> str:
        return self.value


class ControlOutput(NamedTuple):
    """What one control cycle commands, and why."""

    qdot: FloatArray
    """(nv,) joint velocities [rad/s], within the velocity and position limits."""
    screw: FloatArray
    """(6,) tool screw (v [m/s], w [rad/s]) actually commanded, world-aligned at the tool."""
    error: FloatArray
    """(4m,) feature error s - s* [px] (zero for lost points: they weigh zero)."""
    at_limit: NDArray[np.intp]
    """Joints whose position bound clipped the command this cycle."""
    info: dict[str, Any] | None = None
    """Law-specific details (QP: active limits, solve time; lost points: ``dropped``)."""
    status: ControlStatus = ControlStatus.OK
    """What was commanded: see :class:`ControlStatus`."""
