"""What one control cycle returns: the command, and a status that names what was done."""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Mapping
from enum import Enum
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray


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
    STOPPED_TARGET_LOST = "stopped-target-lost"
    """A loop servoing to a target stopped because the target was not seen (too few of its
    tags for a pose) for longer than the feature-age limit, or not yet seen: zero velocity;
    the servo resumes once the target is seen again."""
    STOPPED_ROBOT_STALE = "stopped-robot-stale"
    """A loop stopped because the robot's joint reading was older than its limit, or its time
    went back: zero velocity until a fresh reading."""
    STOPPED_ROBOT_JUMP = "stopped-robot-jump"
    """A loop stopped because a joint's reading moved more than its velocity limit allows
    since the last reading: zero velocity for the rest of the run."""
    STOPPED_NO_RESPONSE = "stopped-no-response"
    """A loop stopped because the images did not move while the commands should have moved
    the features by several pixels: zero velocity for the rest of the run."""
    STOPPED_LOG_FAILED = "stopped-log-failed"
    """A loop stopped because its log could not be written (e.g. the disk is full: the
    writer raised ``OSError`` ENOSPC): zero velocity, and the run ends; what was written
    before the failure stays readable."""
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

    @property
    def is_stop(self) -> bool:
        """Whether the cycle stopped the arm for a reason of its own (a ``stopped-*`` status:
        under-constrained, no points, stale features, camera fault, desync)."""
        return self.value.startswith("stopped-")


class _CycleFields(NamedTuple):
    """The fields of :class:`CycleInfo` (a NamedTuple cannot override tuple's protocol)."""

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


class CycleInfo(_CycleFields):
    """What a cycle reports beyond its command: typed fields, None where not reported.

    Also read as a mapping of the fields that are set, as ``ControlOutput.info`` always was:
    ``out.info["dropped"]``, ``out.info.get("status")``, ``"gate" in out.info``,
    ``dict(out.info)``, ``{**out.info}`` and iteration over its keys work as on a dict; an
    unknown key raises :class:`KeyError` naming the valid ones instead of yielding None
    silently. Immutable: build a changed copy with :meth:`replace`. (A NamedTuple, not a
    frozen dataclass: built every QP cycle, its construction must cost next to nothing.)
    """

    __slots__ = ()

    def __getitem__(self, key: Any) -> Any:  # type: ignore[override]  # str keys, as a dict
        if type(key) is int or isinstance(key, slice):
            return tuple.__getitem__(self, key)
        value = getattr(self, key, None) if key in _INFO_KEYS else _unknown_key(key)
        if value is None:
            raise KeyError(key)
        return value

    def __iter__(self) -> Iterator[str]:  # type: ignore[override]  # a mapping's keys
        return (k for k, v in zip(_INFO_KEYS, tuple.__iter__(self)) if v is not None)

    def __len__(self) -> int:
        return sum(v is not None for v in tuple.__iter__(self))

    def __contains__(self, key: object) -> bool:
        return key in _INFO_KEYS and getattr(self, str(key)) is not None

    def __getnewargs__(self) -> tuple[Any, ...]:  # pickling sees the values, not the keys
        return tuple(tuple.__iter__(self))

    def keys(self) -> list[str]:
        """The fields that are set."""
        return list(iter(self))

    def values(self) -> list[Any]:
        """Their values."""
        return [getattr(self, k) for k in self]

    def items(self) -> list[tuple[str, Any]]:
        """(field, value) of the fields that are set."""
        return [(k, getattr(self, k)) for k in self]

    def get(self, key: str, default: Any = None) -> Any:
        """The field ``key`` if set, else ``default`` (an unknown key raises KeyError)."""
        if key not in _INFO_KEYS:
            _unknown_key(key)
        value = getattr(self, key)
        return default if value is None else value

    def _asdict(self) -> dict[str, Any]:
        return dict(zip(_INFO_KEYS, tuple.__iter__(self), strict=True))

    def _replace(self, **changes: Any) -> CycleInfo:
        return self.replace(**changes)

    def replace(self, **changes: Any) -> CycleInfo:
        """A copy with some fields changed (an unknown field raises TypeError)."""
        unknown = set(changes) - set(_INFO_KEYS)
        if unknown:
            raise TypeError(
                f"unknown cycle info fields {sorted(unknown)}; valid fields: "
                f"{', '.join(_INFO_KEYS)}"
            )
        values = self._asdict()
        values.update(changes)
        return CycleInfo(**values)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, CycleInfo):
            return tuple.__eq__(self, other)
        if isinstance(other, Mapping):
            return dict(self.items()) == dict(other.items())
        return NotImplemented

    __hash__ = tuple.__hash__


def _unknown_key(key: str) -> Any:
    close = difflib.get_close_matches(str(key), _INFO_KEYS, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    raise KeyError(f"unknown cycle info key {key!r}{hint} valid keys: {', '.join(_INFO_KEYS)}")


_INFO_KEYS: tuple[str, ...] = _CycleFields._fields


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
