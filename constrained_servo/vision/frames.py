"""Camera frames before the tracker sees them: refuse malformed ones, tell new from repeated.

Two watchdogs of a rig's image stream, usable by any loop (the simulated image loop, a
wall-clock runtime):

* :func:`check_frame` refuses a frame that is not an image of the calibrated camera: None,
  not an array, a dtype other than uint8, channels other than 1 or 3 (RGBA, a depth map),
  or a size other than the camera's (a 320x240 stream from a 640x480 calibration would give
  half-scale features that the controller would obey);
* :class:`FrameAge` tells whether a frame is *new*: a frame whose capture time does not
  advance, or whose pixels repeat the previous frame of that camera byte for byte, is not.
  A real sensor's noise never repeats a frame exactly, so a repeat is a driver handing out
  its last buffer again (a frozen camera). The stamp of a camera (the capture time of its
  newest new frame) then stops advancing, and the controller's ``max_feature_age`` stops
  the arm.

A simulated scene rendered without noise does repeat its frames while it is still. A loop
that knows it commanded no motion since the camera's last *new* frame says so
(``at_rest=True``), and a repeat is then new. Since the last new frame, not the last frame:
after a stale stop the arm is still, and a frozen driver's repeats would otherwise count as
new again and drive the arm on old features.

Cost of the repeat test (with :func:`check_frame`), measured on the 2-core machine under
load: 0.16 ms per 640x480 RGB frame that differs from the last, 0.28 ms per repeat (the whole
comparison runs), i.e. one copy to bytes and one ``memcmp``; hashing the same bytes cost
0.9 ms (crc32) to 4 ms (BLAKE2), ``np.array_equal`` 0.3 ms.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError, ShapeError

__all__ = ["FrameAge", "check_frame"]


def check_frame(image: Any, width: int, height: int, name: str = "left") -> NDArray[np.uint8]:
    """The frame as a (height, width) grey or (height, width, 3) RGB uint8 image, or an error.

    Args:
        image: The camera driver's frame.
        width: The calibrated camera's image width [px].
        height: The calibrated camera's image height [px].
        name: The camera's name, for the messages.

    Returns:
        ``image`` itself (no copy); a (H, W, 1) image as its (H, W) view.

    Raises:
        InvalidInputError: None, not a numpy array, or a dtype other than uint8.
        ShapeError: Not (H, W), (H, W, 1) or (H, W, 3), or a size other than (width, height).
    """
    expected = (
        f"a {width}x{height} uint8 image of shape ({height}, {width}) or ({height}, {width}, 3)"
    )
    if image is None:
        raise InvalidInputError(f"{name} frame: expected {expected}, got None (no image delivered)")
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(f"{name} frame: expected {expected}, got {type(image).__name__}")
    if image.dtype != np.uint8:
        raise InvalidInputError(
            f"{name} frame: expected {expected}, got dtype {image.dtype} (shape {image.shape}); "
            "a float or 16-bit stream must be converted by the driver, not guessed here"
        )
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))):
        channels = f"{image.shape[2]} channels" if image.ndim == 3 else f"{image.ndim} dimensions"
        raise ShapeError(
            f"{name} frame: expected {expected} (1 or 3 channels), got shape {image.shape} "
            f"({channels})"
        )
    if image.shape[:2] != (height, width):
        h, w = image.shape[:2]
        raise ShapeError(
            f"{name} frame: expected {expected}, got {w}x{h} px (shape {image.shape}): not the "
            f"calibrated camera's size; features would be at the wrong scale"
        )
    return image[:, :, 0] if image.ndim == 3 and image.shape[2] == 1 else image


class FrameAge:
    """Per camera, whether each frame is new, and the capture time of the newest new one.

    Args:
        names: The cameras watched (default the rig's two).
    """

    def __init__(self, names: Sequence[str] = ("left", "right")) -> None:
        if not names or len(set(names)) != len(names):
            raise InvalidInputError(f"names must be distinct camera names, got {list(names)}")
        self.names = tuple(names)
        self.repeats: dict[str, int] = {}
        """Frames per camera found not new so far (a repeated image or a stuck clock)."""
        self.reset()

    def reset(self) -> None:
        """Forget every camera's last frame (a new run)."""
        self._bytes: dict[str, bytes | None] = {n: None for n in self.names}
        self._last_time: dict[str, float] = {n: -math.inf for n in self.names}
        self._stamp: dict[str, float] = {n: -math.inf for n in self.names}
        self.repeats = {n: 0 for n in self.names}

    def observe(self, name: str, image: Any, capture_time: float, at_rest: bool = False) -> bool:
        """Whether this frame of camera ``name`` is new; remembers it.

        Args:
            name: One of :attr:`names`.
            image: The frame's pixels (any numpy array; compared byte for byte).
            capture_time: The frame's capture time [s]; it must exceed the previous frame's.
            at_rest: Nothing moved in view since this camera's last new frame (the loop
                commanded zero velocity throughout), so a repeated image is expected and
                counts as new.

        Returns:
            True for a new frame (its capture time becomes the camera's :meth:`stamp`).
        """
        if name not in self._stamp:
            raise InvalidInputError(
                f"unknown camera {name!r}; valid choices: {', '.join(self.names)}"
            )
        t = float(capture_time)
        data = np.ascontiguousarray(image).tobytes()  # the copy that outlives a reused buffer
        advanced = t > self._last_time[name]  # False for NaN too
        repeated = data == self._bytes[name]
        if advanced:
            self._last_time[name] = t
        self._bytes[name] = data
        new = advanced and (at_rest or not repeated)
        if new:
            self._stamp[name] = t
        else:
            self.repeats[name] += 1
        return new

    def stamp(self, name: str | None = None) -> float:
        """Capture time [s] of camera ``name``'s newest new frame; None: the oldest of the
        cameras' (what a stereo measurement is as old as); -inf before any new frame."""
        if name is None:
            return min(self._stamp.values())
        if name not in self._stamp:
            raise InvalidInputError(
                f"unknown camera {name!r}; valid choices: {', '.join(self.names)}"
            )
        return self._stamp[name]
