"""The limits of a servo cycle: one frozen record, one set of defaults, checked at construction.

Every driver of :class:`~constrained_servo.servo.ServoCycle` (the simulated image loop, the
wall-clock runtime) takes its frame, age, fault, desync and prediction limits from a
:class:`ServoPolicy`, so the safety behaviour that the simulated fault runs verify is the one
that runs on a rig.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..exceptions import InvalidInputError

#: Camera rate [Hz] unless given.
DEFAULT_CAMERA_RATE = 30.0
#: Camera periods, on top of the latency, that features may age before the controller stops
#: the arm, unless given: a healthy loop's features are at most latency + one period old
#: (latency + two after the one repeated frame of a still start), so three periods leave one
#: lost frame of margin.
AGE_PERIODS = 3
#: Failed frames in a row (refused, None, the camera or the tracker raised) after which the
#: cycle commands status 'stopped-camera-fault', unless given.
DEFAULT_MAX_DROPPED_FRAMES = 5
#: Largest skew of a usable pair, by default, as a fraction of the camera period.
SKEW_PERIODS = 0.5
#: Skewed pairs in a row that make a desync (status 'stopped-desync'), unless given.
DEFAULT_DESYNC_AFTER = 3
#: Oldest joint reading obeyed [s], unless given ('stopped-robot-stale'): a driver's reading
#: is a few ms old; 0.2 s is a robot whose time stopped.
DEFAULT_MAX_READING_AGE_S = 0.2
#: Joint motion allowed between two readings on top of the velocity limit's [rad], unless
#: given ('stopped-robot-jump').
DEFAULT_JUMP_MARGIN_RAD = 0.05
#: Window of the response check [s], unless given ('stopped-no-response').
DEFAULT_RESPONSE_WINDOW_S = 0.5
#: Predicted RMS image motion over the window [px] below which the response check decides
#: nothing, unless given.
DEFAULT_RESPONSE_MIN_PX = 8.0
#: Fraction of the predicted motion the images must show, unless given.
DEFAULT_RESPONSE_RATIO = 0.25


def _whole(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise InvalidInputError(f"{name} must be an integer >= 1, got {value!r}")
    return value


def _positive_or_none(name: str, value: float | None) -> None:
    if value is not None and not (
        isinstance(value, (int, float)) and math.isfinite(value) and value > 0
    ):
        raise InvalidInputError(f"{name} must be finite and > 0 (or None), got {value!r}")


@dataclass(frozen=True)
class ServoPolicy:
    """When frames are taken, how old features may be obeyed, and when the cycle stops.

    Args:
        rate_hz: Camera frame rate [Hz] (the default limits are in camera periods).
        latency_s: Expected delay from capture to features [s]; None: one camera period.
        predict: Advance the held features by the image motion the commands sent since their
            capture should have caused.
        max_feature_age_s: Oldest features the controller obeys [s]; None:
            :data:`AGE_PERIODS` camera periods plus the latency (see
            :attr:`feature_age_limit`). A controller with a ``max_feature_age`` of its own
            keeps it.
        max_dropped_frames: Failed frames in a row (refused by the frame check, None, the
            camera or the tracker raised) after which the cycle commands the stop
            'stopped-camera-fault' until a frame is used again.
        max_skew_s: Largest ``|t_left - t_right|`` of a usable pair [s]; None:
            :data:`SKEW_PERIODS` of a camera period.
        desync_after: Skewed pairs in a row after which the cycle commands the stop
            'stopped-desync' until a pair is used again.
        max_reading_age_s: Oldest joint reading obeyed [s]: older, or a time that goes
            back, commands the stop 'stopped-robot-stale' until a fresh reading
            (:class:`~constrained_servo.servo.readings.ReadingMonitor`).
        jump_margin_rad: A joint moving more than its velocity limit allows between two
            readings plus this [rad] stops the arm for the run ('stopped-robot-jump').
        response_window_s: Window of the response check [s]
            (:class:`~constrained_servo.servo.readings.ResponseMonitor`:
            'stopped-no-response'); None: no response check.
        response_min_px: Predicted RMS image motion over the window [px] below which the
            response check decides nothing.
        response_ratio: Fraction of the predicted image motion the measured features must
            show, in (0, 1).

    Raises:
        InvalidInputError: A value out of its range, naming the field.
    """

    rate_hz: float = DEFAULT_CAMERA_RATE
    latency_s: float | None = None
    predict: bool = False
    max_feature_age_s: float | None = None
    max_dropped_frames: int = DEFAULT_MAX_DROPPED_FRAMES
    max_skew_s: float | None = None
    desync_after: int = DEFAULT_DESYNC_AFTER
    max_reading_age_s: float = DEFAULT_MAX_READING_AGE_S
    jump_margin_rad: float = DEFAULT_JUMP_MARGIN_RAD
    response_window_s: float | None = DEFAULT_RESPONSE_WINDOW_S
    response_min_px: float = DEFAULT_RESPONSE_MIN_PX
    response_ratio: float = DEFAULT_RESPONSE_RATIO

    def __post_init__(self) -> None:
        r = self.rate_hz
        if not (isinstance(r, (int, float)) and math.isfinite(r) and r > 0):
            raise InvalidInputError(f"rate_hz: camera rate [Hz] must be finite and > 0, got {r!r}")
        lat = self.latency_s
        if lat is not None and not (
            isinstance(lat, (int, float)) and math.isfinite(lat) and lat >= 0
        ):
            raise InvalidInputError(
                f"latency_s: latency [s] must be finite and >= 0 (or None), got {lat!r}"
            )
        if not isinstance(self.predict, (bool, np.bool_)):
            raise InvalidInputError(f"predict must be True or False, got {self.predict!r}")
        object.__setattr__(self, "predict", bool(self.predict))
        _positive_or_none("max_feature_age_s [s]", self.max_feature_age_s)
        _positive_or_none("max_skew_s [s]", self.max_skew_s)
        _whole("max_dropped_frames", self.max_dropped_frames)
        _whole("desync_after", self.desync_after)
        _positive_or_none("max_reading_age_s [s]", self.max_reading_age_s)
        _positive_or_none("jump_margin_rad [rad]", self.jump_margin_rad)
        _positive_or_none("response_window_s [s]", self.response_window_s)
        _positive_or_none("response_min_px [px]", self.response_min_px)
        for name in ("max_reading_age_s", "jump_margin_rad", "response_min_px"):
            if getattr(self, name) is None:
                raise InvalidInputError(f"{name} must be finite and > 0, got None")
        r = self.response_ratio
        if not (isinstance(r, (int, float)) and 0 < r < 1):
            raise InvalidInputError(f"response_ratio must be in (0, 1), got {r!r}")

    @property
    def period(self) -> float:
        """Camera period [s]."""
        return 1.0 / self.rate_hz

    @property
    def latency(self) -> float:
        """Latency [s] (one camera period by default)."""
        return self.period if self.latency_s is None else float(self.latency_s)

    @property
    def feature_age_limit(self) -> float:
        """Oldest features obeyed [s]: ``max_feature_age_s``, or :data:`AGE_PERIODS` periods
        plus the latency (133 ms at 30 Hz with the default latency)."""
        if self.max_feature_age_s is not None:
            return float(self.max_feature_age_s)
        return AGE_PERIODS * self.period + self.latency

    @property
    def skew_limit(self) -> float:
        """Largest skew of a usable pair [s]: ``max_skew_s``, or :data:`SKEW_PERIODS` periods."""
        return SKEW_PERIODS * self.period if self.max_skew_s is None else float(self.max_skew_s)
