"""What the runtime needs from a stereo camera and from a robot: two small protocols.

Every time here is on ``time.monotonic()`` [s]: the capture times of the images, the time of
an encoder reading and the control loop's own clock, so that the age of the features and
the prediction from their capture time compare like with like.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class StampedStereoFrame(NamedTuple):
    """One stereo pair with the capture time of each image."""

    left: NDArray[np.uint8]
    """(H, W, 3) RGB (or (H, W) grey) image of the left camera."""
    right: NDArray[np.uint8]
    """The right camera's image."""
    t_left: float
    """Capture time of the left image [s] (time.monotonic)."""
    t_right: float
    """Capture time of the right image [s] (time.monotonic)."""
    seq: int
    """Sequence number of the pair, increasing by one per new pair (gaps are dropped pairs)."""

    @property
    def stamp(self) -> float:
        """The pair's capture time [s]: the older of the two (its age is the larger one)."""
        return min(self.t_left, self.t_right)

    @property
    def skew(self) -> float:
        """``|t_left - t_right|`` [s]."""
        return abs(self.t_left - self.t_right)


class JointReading(NamedTuple):
    """Measured joint positions and when they were measured."""

    q: FloatArray
    """(nq,) joint positions [rad]."""
    time: float
    """Time of the reading [s] (time.monotonic)."""


@runtime_checkable
class StereoCamera(Protocol):
    """Two synchronised (or nearly) cameras delivering stamped pairs.

    ``latest()`` never blocks: it returns the newest pair, or None before the first one.
    Calling it twice without a new capture returns the same ``seq``.
    """

    def start(self) -> None:
        """Open the devices and start capturing."""

    def latest(self) -> StampedStereoFrame | None:
        """The newest stereo pair, or None when none has been captured yet."""

    def stop(self) -> None:
        """Stop capturing and release the devices."""


@runtime_checkable
class Robot(Protocol):
    """A velocity-controlled arm with joint encoders."""

    def read(self) -> JointReading:
        """Measured joint positions [rad] and their time [s]."""

    def command(self, qdot: ArrayLike) -> None:
        """Command joint velocities (nv,) [rad/s], held until the next command."""

    def stop(self) -> None:
        """Command zero velocity (the arm holds where it is)."""


#: Method names each protocol needs (what a ``--robot-driver``/``--camera-driver`` class is
#: checked for before it is used).
CAMERA_METHODS: tuple[str, ...] = ("start", "latest", "stop")
ROBOT_METHODS: tuple[str, ...] = ("read", "command", "stop")
