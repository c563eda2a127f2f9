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
    """No point was measured (or the gate dropped every point): zero velocity."""
    STOPPED_STALE = "stopped-stale"
    """The features are older than the controller's ``max_feature_age``: the defined stop
    (zero velocity, or the fastest stop an acceleration limit allows);
    ``info["feature_age_s"]`` is their age [s]."""
    STOPPED_CAMERA_FAULT = "stopped-camera-fault"
    """A loop stopped after several dropped frames in a row (refused, missing or failed
    frames): zero velocity."""
    STOPPED_DESYNC = "stopped-desync"
    """A loop stopped because the two cameras' capture times stayed further apart than its
    skew limit: zero velocity."""
    STAGE1_ONLY = "stage1-only"
    """QP: the second (secondary-task) stage failed; the first stage's solution is commanded."""
    CLOSED_FORM_FALLBACK = "closed-form-fallback"
    """QP: the solve failed or ran out of time; the closed-form law clipped to the limits is
    commanded. ``info["fallback_cause"]`` says why."""
    ZERO_FALLBACK = "zero-fallback"
    """QP: the solve failed and no closed form could stand in (or the data was absurd): the
    bounded velocity nearest zero. ``info["fallback_cause"]`` says why."""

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
