"""A stereo camera over two ``cv2.VideoCapture``: device indices, video files or URLs.

Each side grabs in its own thread and keeps only its newest image, stamped on
``time.monotonic`` when the grab returned. ``VideoCapture`` reads a file as fast as asked,
so a video file is paced here: frame k is released at start + k / fps (the file's own frame
rate), stamped with that time, as a camera would deliver it; when the file ends no new frame
comes. Two files are read in lockstep by one thread (frame k of both, published together), so
their frames pair without skew however slowly a loaded machine decodes them.
"""

from __future__ import annotations

import math
import os
import threading
import time
from typing import Any

from numpy.typing import NDArray

from ..exceptions import DeviceError, InvalidInputError
from .interfaces import StampedStereoFrame
from .watchdog import Clock, Sleep

#: Frame rate assumed for a video file that does not say its own [Hz].
FALLBACK_FPS = 30.0
#: Failed grabs in a row after which a device counts as gone.
MAX_FAILED_GRABS = 30


def quiet_opencv() -> None:
    """Keep OpenCV's own warnings (``can't open camera by index``, ``findDecoder``) off
    stderr: a source that does not open is one error line, this module's own."""
    import cv2

    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except AttributeError:  # an OpenCV build without the logging utilities
        pass


def parse_source(text: str | int) -> int | str:
    """A device index (a whole number) or a path/URL."""
    if isinstance(text, int):
        return text
    s = str(text).strip()
    if not s:
        raise InvalidInputError(
            "a camera source must be a device index, a video file or a URL, got an empty string"
        )
    return int(s) if s.isdigit() else s


class _Side:
    """One capture: its newest image and the thread grabbing it."""

    def __init__(self, name: str, source: int | str) -> None:
        import cv2

        self.name, self.source = name, source
        self.is_file = isinstance(source, str) and os.path.isfile(source)
        quiet_opencv()
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            self.cap.release()
            raise DeviceError(
                f"cannot open the {name} camera {source!r}: expected a device "
                "index, a readable video file or a stream URL"
            )
        fps = float(self.cap.get(cv2.CAP_PROP_FPS) or 0.0)
        self.fps = fps if math.isfinite(fps) and fps > 0 else FALLBACK_FPS
        self.image: NDArray[Any] | None = None
        self.stamp = math.nan
        self.count = 0
        self.ended = False
        self.error: str | None = None
        self.thread: threading.Thread | None = None


class OpenCVStereoCamera:
    """Two OpenCV captures as a :class:`~constrained_servo.runtime.interfaces.StereoCamera`.

    Args:
        left: Left source: a device index (``0``), a video file or a URL.
        right: Right source.
        clock: Monotonic clock [s] of the stamps.
        sleep: Sleep function [s].

    A new pair (a new ``seq``) comes with each new left image, paired with the newest right
    one: their stamps tell the runner how far apart they were taken.

    Raises:
        DeviceError: When a source cannot be opened (at construction, before any motion).
    """

    def __init__(
        self,
        left: int | str,
        right: int | str,
        clock: Clock = time.monotonic,
        sleep: Sleep = time.sleep,
    ) -> None:
        self.clock, self.sleep = clock, sleep
        first = _Side("left", parse_source(left))
        try:
            second = _Side("right", parse_source(right))
        except BaseException:
            first.cap.release()
            raise
        self._sides = (first, second)
        self._lock = threading.Lock()
        self._running = threading.Event()

    @property
    def fps(self) -> float:
        """The left source's frame rate [Hz] (a file's own; a device's as it reports it)."""
        return self._sides[0].fps

    @property
    def ended(self) -> bool:
        """Whether a video file has played to its end (or a device is gone)."""
        return any(s.ended for s in self._sides)

    def start(self) -> None:
        """Start grabbing (both files from the same start time)."""
        if self._running.is_set():
            return
        self._running.set()
        t_start = self.clock()
        if all(s.is_file for s in self._sides):
            thread = threading.Thread(
                target=self._grab_files, args=(t_start,), name="opencv-files", daemon=True
            )
            for side in self._sides:
                side.thread = thread
            thread.start()
            return
        for side in self._sides:
            side.thread = threading.Thread(
                target=self._grab, args=(side, t_start), name=f"opencv-{side.name}", daemon=True
            )
            side.thread.start()

    def _grab_files(self, t_start: float) -> None:
        """Frame k of both files, released together at start + k / fps."""
        import cv2

        left, right = self._sides
        while self._running.is_set():
            read = [side.cap.read() for side in self._sides]
            if not all(ok for ok, _ in read):
                break  # either file's end: no new pair
            stamp = t_start + left.count / left.fps
            remaining = stamp - self.clock()
            if remaining > 0:
                self.sleep(remaining)
            rgb = [
                cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img for _, img in read
            ]
            with self._lock:
                for side, img in zip(self._sides, rgb):
                    side.image, side.stamp = img, stamp
                    side.count += 1
        left.ended = right.ended = True

    def _grab(self, side: _Side, t_start: float) -> None:
        import cv2

        failed = 0
        while self._running.is_set():
            ok, img = side.cap.read()
            if not ok:
                if side.is_file:
                    break  # the file's end: no new frame
                failed += 1
                if failed >= MAX_FAILED_GRABS:
                    side.error = f"{failed} failed grabs in a row"
                    break
                continue
            failed = 0
            if side.is_file:  # pace the file at its own rate, as a camera would deliver it
                stamp = t_start + side.count / side.fps
                remaining = stamp - self.clock()
                if remaining > 0:
                    self.sleep(remaining)
            else:
                stamp = self.clock()
            rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB) if img.ndim == 3 else img
            with self._lock:
                side.image, side.stamp = rgb, stamp
                side.count += 1
        side.ended = True

    def latest(self) -> StampedStereoFrame | None:
        """The newest left image with the newest right one (None until both exist)."""
        left, right = self._sides
        with self._lock:
            if left.image is None or right.image is None:
                return None
            return StampedStereoFrame(left.image, right.image, left.stamp, right.stamp, left.count)

    def stop(self) -> None:
        """Stop grabbing and release both captures."""
        self._running.clear()
        for thread in {s.thread for s in self._sides if s.thread is not None}:
            thread.join(timeout=2.0)
        for side in self._sides:
            side.cap.release()

    def __repr__(self) -> str:
        return "OpenCVStereoCamera(" + ", ".join(repr(s.source) for s in self._sides) + ")"


def read_image_pair(left: str, right: str, what: str = "goal image") -> tuple[Any, Any]:
    """Two RGB images read from files (the goal images of a real rig, or ``what``).

    Raises:
        DeviceError: When a file cannot be read as an image.
    """
    import cv2

    quiet_opencv()
    out = []
    for name, path in (("left", left), ("right", right)):
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise DeviceError(f"cannot read the {name} {what} {path!r}: expected an image file")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return out[0], out[1]
