"""The runtime's timing and frame-health logic, free of threads and of the wall clock.

:class:`FixedRate` paces a loop on a monotonic clock and counts deadline misses;
:class:`FrameMonitor` turns the stream of stereo pairs into the decisions of the loop (a
pair too skewed is not used, several in a row are a desync; failed or refused pairs in a
row are a camera fault). Both take their clock as an argument, so tests drive them with an
injected one.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

from ..exceptions import InvalidInputError

Clock = Callable[[], float]
Sleep = Callable[[float], None]


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise InvalidInputError(f"{name} must be finite and > 0, got {value}")
    return float(value)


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
        self.period = _positive("period [s]", period)
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise InvalidInputError(f"spin_s [s] must be finite and >= 0, got {spin_s}")
        self.clock, self.sleep, self.spin_s = clock, sleep, float(spin_s)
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


class FrameMonitor:
    """The health of the camera stream: skew, gaps, failures, and the loop's stop decisions.

    Args:
        max_skew_s: Largest ``|t_left - t_right|`` [s] of a usable pair.
        desync_after: Skewed pairs in a row that make a desync (status 'stopped-desync').
        fault_after: Failed or refused pairs (an exception of the camera or the tracker, an
            image of the wrong size) in a row that make a camera fault
            (status 'stopped-camera-fault').

    A good pair clears both conditions. Thread-safe: the detection thread reports, the
    control thread reads :attr:`desync` and :attr:`camera_fault`.
    """

    def __init__(self, max_skew_s: float, desync_after: int = 3, fault_after: int = 5) -> None:
        self.max_skew_s = _positive("max_skew_s [s]", max_skew_s)
        for name, v in (("desync_after", desync_after), ("fault_after", fault_after)):
            if int(v) != v or v < 1:
                raise InvalidInputError(f"{name} must be a whole number >= 1, got {v}")
        self.desync_after, self.fault_after = int(desync_after), int(fault_after)
        self._lock = threading.Lock()
        self.frames = 0
        """New pairs seen (used or not)."""
        self.used = 0
        """Pairs whose features were published."""
        self.gaps = 0
        """Pairs the camera numbered but the detection never saw (sequence gaps)."""
        self.skewed = 0
        """Pairs not used: capture times further apart than ``max_skew_s``."""
        self.refused = 0
        """Pairs not used: refused by the frame check or failed in the tracker."""
        self.repeated = 0
        """Pairs not used: an image repeating that camera's last one byte for byte (a frozen
        driver; see :class:`~constrained_servo.vision.frames.FrameAge`)."""
        self.errors = 0
        """Exceptions raised by the camera's ``latest()``."""
        self._skewed_run = 0
        self._failed_run = 0
        self._last_seq: int | None = None

    @property
    def drops(self) -> int:
        """Pairs lost: never seen (gaps), skewed, repeated, refused, plus camera errors."""
        return self.gaps + self.skewed + self.repeated + self.refused + self.errors

    @property
    def desync(self) -> bool:
        """Whether the last ``desync_after`` pairs were all too skewed."""
        return self._skewed_run >= self.desync_after

    @property
    def camera_fault(self) -> bool:
        """Whether the last ``fault_after`` attempts all failed or were refused."""
        return self._failed_run >= self.fault_after

    def is_new(self, seq: int) -> bool:
        """Whether pair ``seq`` is new; counts it and any gap before it."""
        with self._lock:
            if self._last_seq is not None and seq <= self._last_seq:
                return False
            if self._last_seq is not None:
                self.gaps += seq - self._last_seq - 1
            self._last_seq = seq
            self.frames += 1
            return True

    def usable(self, t_left: float, t_right: float) -> bool:
        """Whether the capture times are close enough; counts a skewed pair."""
        skew = abs(t_left - t_right)
        with self._lock:
            if skew <= self.max_skew_s:  # NaN is not usable
                return True
            self.skewed += 1
            self._skewed_run += 1
            return False

    def refuse(self) -> None:
        """A pair refused by the frame check or failed in the tracker."""
        with self._lock:
            self.refused += 1
            self._failed_run += 1

    def repeat(self) -> None:
        """A pair repeating the last images (not new: the features age, the age limit stops)."""
        with self._lock:
            self.repeated += 1

    def error(self) -> None:
        """The camera raised instead of returning a pair."""
        with self._lock:
            self.errors += 1
            self._failed_run += 1

    def good(self) -> None:
        """A pair whose features were published: clears desync and fault."""
        with self._lock:
            self.used += 1
            self._skewed_run = 0
            self._failed_run = 0
