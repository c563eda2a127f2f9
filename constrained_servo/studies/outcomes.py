"""How a study's run ended: one vocabulary for every study.

:class:`Outcome` is a ``str`` Enum, so the values written to ``summary.json`` and the
reports are its plain strings (``"reached"``, ``"settled elsewhere"``, ...), and a member
compares equal to its string. The trials (:mod:`~constrained_servo.studies.trials`) and the
images study decide reached / stalled / settled elsewhere / unsettled with :func:`classify`;
the basins study adds the two ways its open-loop runs end early (left the image, singular).
"""

from __future__ import annotations

from enum import Enum


class Outcome(str, Enum):
    """How a run ended."""

    REACHED = "reached"
    """Final 3-D error and pixel error within the reach thresholds
    (:data:`~constrained_servo.loops.simulation.REACHED_3D_M`, ``REACHED_PX``)."""
    STALLED = "stalled"
    """Not reached, and the controller's last status was 'stalled'."""
    SETTLED_ELSEWHERE = "settled elsewhere"
    """Neither, and the run came to rest (settled) away from the goal."""
    UNSETTLED = "unsettled"
    """Neither, and still moving when the run ended (its cycle or time cap)."""
    LEFT_IMAGE = "left-image"
    """A control point left an image before the end (basins study)."""
    SINGULAR = "singular"
    """The law's task became singular (or under-constrained) before the end (basins study)."""

    def __str__(self) -> str:
        return self.value

    @property
    def key(self) -> str:
        """The value as a ``summary.json`` key (spaces as underscores): ``settled_elsewhere``."""
        return self.value.replace(" ", "_")


#: The outcomes :func:`classify` decides, in the order it decides them.
SETTLING_OUTCOMES: tuple[Outcome, ...] = (
    Outcome.REACHED,
    Outcome.STALLED,
    Outcome.SETTLED_ELSEWHERE,
    Outcome.UNSETTLED,
)


def classify(reached: bool, stalled: bool, settled: bool) -> Outcome:
    """Reached, else stalled, else settled elsewhere, else unsettled (in that order)."""
    if reached:
        return Outcome.REACHED
    if stalled:
        return Outcome.STALLED
    return Outcome.SETTLED_ELSEWHERE if settled else Outcome.UNSETTLED
