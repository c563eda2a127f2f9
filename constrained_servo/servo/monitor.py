"""The health of a camera stream: new pairs, gaps, skew, failures, and the stop decisions.

:class:`FrameMonitor` turns the stream of stereo pairs into the decisions of a servo cycle
(a pair too skewed is not used, several in a row are a desync; failed or refused pairs in a
row are a camera fault). It keeps no clock and no thread of its own.
"""

from __future__ import annotations

import math
import threading

from ..exceptions import InvalidInputError


def _positive(name: str, value: float) -> float:
    if not (math.isfinite(value) and value > 0):
        raise InvalidInputError(f"{name} must be finite and > 0, got {value}")
    return float(value)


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
    def failed_run(self) -> int:
        """Failed or refused attempts in a row so far."""
        return self._failed_run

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
