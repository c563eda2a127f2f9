"""What one control cycle returns: the command, and a status that names what was done."""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, fields, replace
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
    STALLED = "stalled"
    """The law has stopped away from its goal, at a stationary point: the image motion of the
    commanded screw has stayed negligible against g times the error for a few cycles while
    the error is above a pixel-level floor (see :mod:`constrained_servo.controller.stall`).
    A report: the command is the law's own (the arm is at rest). ``info["stall_error_px"]``
    is the RMS error per coordinate of the law's features [px]."""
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


@dataclass(frozen=True, slots=True)
class CycleInfo(Mapping[str, Any]):
    """What a cycle reports beyond its command: typed fields, None where not reported.

    Also a read-only mapping of the fields that are set, so ``out.info["dropped"]``,
    ``out.info.get("status")``, ``"gate" in out.info`` and ``dict(out.info)`` read as
    before; an unknown key raises :class:`KeyError` naming the valid ones instead of
    yielding None silently. Build a changed copy with :meth:`replace`.
    """

    dropped: list[int] | None = None
    """Points not used this cycle (lost, or dropped by the gate)."""
    stop_reason: str | None = None
    """Why a stop was commanded."""
    gate: dict[int, str] | None = None
    """Points the measurement gate dropped, with its reasons."""
    gate_hold: float | None = None
    """Factor applied to |q̇| on a cycle the gate cut (never faster than the last cycle)."""
    feature_age_s: float | None = None
    """Age of features too old to obey [s] (status 'stopped-stale')."""
    active_limits: list[int] | None = None
    """QP: joints at a position bound."""
    solve_time_s: float | None = None
    """QP: wall time of the solve [s]."""
    qp_fallback: bool | None = None
    """QP: whether a fallback was commanded instead of the QP's solution."""
    status: ControlStatus | None = None
    """QP: what the QP law commanded (its own status, before lost points are counted)."""
    fallback_cause: str | None = None
    """QP: why it fell back ('' when it did not)."""
    over_budget: bool | None = None
    """QP: whether the solve exceeded its time budget."""
    stall_error_px: float | None = None
    """RMS error per coordinate of the law's features [px] of a stalled law (status
    'stalled')."""

    def __getitem__(self, key: str) -> Any:
        value = getattr(self, key, None) if key in _INFO_KEYS else _unknown_key(key)
        if value is None:
            raise KeyError(key)
        return value

    def __iter__(self) -> Iterator[str]:
        return (k for k in _INFO_KEYS if getattr(self, k) is not None)

    def __len__(self) -> int:
        return sum(getattr(self, k) is not None for k in _INFO_KEYS)

    def get(self, key: str, default: Any = None) -> Any:
        """The field ``key`` if set, else ``default`` (an unknown key raises KeyError)."""
        if key not in _INFO_KEYS:
            _unknown_key(key)
        value = getattr(self, key)
        return default if value is None else value

    def replace(self, **changes: Any) -> CycleInfo:
        """A copy with some fields changed (an unknown field raises TypeError)."""
        return replace(self, **changes)


def _unknown_key(key: str) -> Any:
    close = difflib.get_close_matches(str(key), _INFO_KEYS, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise KeyError(f"unknown cycle info key {key!r}{hint} valid keys: {', '.join(_INFO_KEYS)}")


_INFO_KEYS: tuple[str, ...] = tuple(f.name for f in fields(CycleInfo))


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
    info: CycleInfo | None = None
    """What the cycle reports beyond its command (see :class:`CycleInfo`), or None."""
    status: ControlStatus = ControlStatus.OK
    """What was commanded: see :class:`ControlStatus`."""
