"""What the runtime needs from a stereo camera and from a robot, and what the simulated image
loop needs from a world: three small protocols.

Every time of the camera and robot protocols is on ``time.monotonic()`` [s]: the capture
times of the images, the time of an encoder reading and the control loop's own clock, so
that the age of the features and the prediction from their capture time compare like with
like.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray

if TYPE_CHECKING:
    import pinocchio as pin

    from ..geometry.stereo import StereoRig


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


def as_reading(value: Any) -> JointReading:
    """A driver's ``read()`` result as a :class:`JointReading`: a ``JointReading``, or any
    ``(q, time)`` pair (a tuple, a list, a NamedTuple of another name), or an object with
    ``q`` and ``time`` attributes; q as a float array, time as a float. The one place a
    reading is normalised.

    Raises:
        ShapeError: Not a pair, or a q that is not a vector of numbers.
    """
    from ..exceptions import ShapeError

    if isinstance(value, JointReading):
        q, t = value
    elif hasattr(value, "q") and hasattr(value, "time"):
        q, t = value.q, value.time
    else:
        try:
            q, t = value
        except (TypeError, ValueError) as e:
            raise ShapeError(
                f"read() must return a JointReading or a (q, time) pair, got {type(value).__name__}"
            ) from e
    try:
        qa = np.asarray(q, dtype=float)
        tf = float(t)
    except (TypeError, ValueError) as e:
        raise ShapeError(
            f"read() must return (q, time) with q a vector [rad] and time a number [s]: {e}"
        ) from e
    if qa.ndim != 1:
        raise ShapeError(f"read(): q must be a vector (nq,) [rad], got shape {qa.shape}")
    return JointReading(qa, tf)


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

    def read(self) -> JointReading | tuple[ArrayLike, float]:
        """Measured joint positions [rad] and their time [s] on ``time.monotonic()``: a
        :class:`JointReading` or any ``(q, time)`` pair (:func:`as_reading`)."""

    def command(self, qdot: ArrayLike) -> None:
        """Command joint velocities (nv,) [rad/s], held until the next command."""

    def stop(self) -> None:
        """Command zero velocity (the arm holds where it is)."""


@runtime_checkable
class World(Protocol):
    """The plant and the image source of the simulated image loop
    (:func:`~constrained_servo.loops.image_loop.simulate_images`): a
    :class:`~constrained_servo.world.MujocoWorld`, a
    :class:`~constrained_servo.world.kinematic.KinematicWorld`, or a test's fake.

    The loop reads only its encoders (:attr:`q`) and its frames (:meth:`render`); the true
    points, tool pose and rig give the trace its truth. A world may also have a ``measure``
    (frame -> features, mask: the tracker of its frames) and a ``name``.
    """

    rig: StereoRig
    """The true rig (the cameras that render the frames)."""

    def reset(self, q: ArrayLike) -> None:
        """Joint positions [rad], zero command, time 0."""

    def command(self, qdot: ArrayLike) -> None:
        """Joint velocities (nv,) [rad/s], held until the next command."""

    def advance(self, duration: float) -> None:
        """Advance the simulation by ``duration`` [s]."""

    def render(self) -> Any:
        """The stereo frame of now (``left``/``right`` images, or ``features``), with its
        capture time ``time_s`` [s] on the world's clock."""

    @property
    def q(self) -> FloatArray:
        """Joint encoders [rad]."""

    @property
    def time(self) -> float:
        """Simulated time [s]."""

    def points_world(self) -> FloatArray:
        """True control points in the world, (m, 3) [m]."""

    def tool_pose(self) -> pin.SE3:
        """True world_T_tool."""


#: Method names each protocol needs (what a ``--robot-driver``/``--camera-driver`` class is
#: checked for before it is used).
CAMERA_METHODS: tuple[str, ...] = ("start", "latest", "stop")
ROBOT_METHODS: tuple[str, ...] = ("read", "command", "stop")
