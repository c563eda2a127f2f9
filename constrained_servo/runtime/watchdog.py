"""The runtime's timing and frame-health logic, free of threads and of the wall clock.

:class:`FixedRate` paces a loop on a monotonic clock and counts deadline misses;
:class:`~constrained_servo.servo.monitor.FrameMonitor` (re-exported here) turns the stream
of stereo pairs into the decisions of the servo cycle. Both take no wall clock of their own,
so tests drive them with an injected one.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

from .._checks import non_negative, positive
from ..exceptions import InvalidInputError
from ..servo.monitor import FrameMonitor

__all__ = ["Clock", "FixedRate", "FrameMonitor", "Sleep", "Tick"]

Clock = Callable[[], float]
Sleep = Callable[[float], None]


class Tick(NamedTuple):
    """One wake-up of a fixed-rate loop."""

    now: float
    """Clock reading at the wake-up [s]."""
    deadline: float
    """The deadline it was due at [s]."""

    @property
    def lateness(self) -> float:
        """now - deadline [s] (>= 0 unless the clock went backwards)."""
        return self.now - self.deadline


class FixedRate:
    """Deadlines every ``period`` [s] on ``clock``: sleep to just before each, then spin.

    A sleep overshoots by the scheduler's latency (often 50-100 us, far more on a loaded
    machine); sleeping to ``spin_s`` before the deadline and spinning the rest trades a
    little CPU for a wake-up close to the deadline.

    A cycle that ends after the next deadline has missed it: :meth:`finish` counts every
    deadline skipped that way in :attr:`misses` and moves to the next one still ahead, so a
    late loop does not run a burst of cycles to catch up.

    Args:
        period: Period [s].
        clock: Monotonic clock [s].
        sleep: Sleep function [s].
        spin_s: Spin this long before each deadline [s] (0: sleep only).
    """

    def __init__(
        self,
        period: float,
        clock: Clock = time.monotonic,
        sleep: Sleep = time.sleep,
        spin_s: float = 0.0002,
    ) -> None:
        self.period = positive(period, "period [s]")
        self.clock, self.sleep = clock, sleep
        self.spin_s = non_negative(spin_s, "spin_s [s]")
        self.deadline: float | None = None
        self.misses = 0
        """Deadlines skipped because a cycle ended after them."""
        self.cycles = 0

    def start(self, at: float | None = None) -> None:
        """The first deadline: ``at`` or now."""
        self.deadline = self.clock() if at is None else float(at)
        self.misses = self.cycles = 0

    def wait(self) -> Tick:
        """Wait until the current deadline; the wake-up time and the deadline."""
        deadline = self.clock() if self.deadline is None else self.deadline
        self.deadline = deadline
        remaining = deadline - self.clock()
        if remaining > self.spin_s:
            self.sleep(remaining - self.spin_s)
        now = self.clock()
        while now < deadline:  # the last stretch: spin
            now = self.clock()
        return Tick(now, deadline)

    def finish(self) -> int:
        """End a cycle: move to the next deadline; the deadlines missed by this cycle."""
        if self.deadline is None:
            raise InvalidInputError("FixedRate.finish() before start() or wait()")
        self.cycles += 1
        self.deadline += self.period
        late = self.clock() - self.deadline
        if late <= 0:
            return 0
        missed = int(late // self.period) + 1
        self.deadline += missed * self.period
        self.misses += missed
        return missed
