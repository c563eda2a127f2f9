"""Tag tracking: detect in a region of interest around the last detections.

A camera watching a tool sees the tags move a few pixels per frame, so searching the
whole image every frame wastes most of the detector's time (it scales with the pixels it
scans). :class:`TagTracker` runs :func:`~constrained_servo.vision.detect_tags` in the
bounding box of the last frame's tags, grown by a margin, and on the whole image when
that finds fewer tags than the last frame did, every ``full_every`` frames (tags that
came into view elsewhere), and at the start. The corners are the detector's own (offset
by the crop's origin), so tracking changes the time, not the measurement.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..exceptions import InvalidInputError
from .tags import DEFAULT_REFINEMENT, as_grey_image, detect_tags

FloatArray = NDArray[np.float64]


class TagTracker:
    """Tags of one camera, frame after frame.

    Args:
        family: Tag family (see :func:`detect_tags`).
        refinement: Corner refinement of the OpenCV backend.
        backend: 'opencv' or 'apriltag' (see :func:`detect_tags`).
        margin_px: Margin around the last tags' bounding box [px], at least; the margin
            also grows with the tags' size (half the largest side), for fast motion.
        full_every: Search the whole image every this many frames (0: only when lost).
    """

    def __init__(self, family: str = "tag36h11", refinement: str = DEFAULT_REFINEMENT,
                 backend: str = "opencv", margin_px: float = 40.0, full_every: int = 30) -> None:
        if not (np.isfinite(margin_px) and margin_px >= 0) or full_every < 0:
            raise InvalidInputError(
                f"margin_px must be >= 0 and full_every >= 0, got {margin_px}, {full_every}"
            )
        self.family, self.refinement, self.backend = family, refinement, backend
        self.margin_px, self.full_every = float(margin_px), int(full_every)
        self.reset()

    def reset(self) -> None:
        """Forget the last detections: the next frame is searched whole."""
        self._last: dict[int, FloatArray] = {}
        self._frames = 0
        self.full_searches = 0
        """Frames searched whole so far."""

    def _detect(self, grey: NDArray[np.uint8]) -> dict[int, FloatArray]:
        return detect_tags(grey, self.family, self.refinement, self.backend)

    def __call__(self, image: NDArray[np.uint8]) -> dict[int, FloatArray]:
        """Tag id -> (4, 2) corners [px] in this frame (as :func:`detect_tags`)."""
        grey = as_grey_image(image)
        self._frames += 1
        periodic = self.full_every > 0 and self._frames % self.full_every == 0
        tags: dict[int, FloatArray] | None = None
        if self._last and not periodic:
            tags = self._in_window(grey)
            if len(tags) < len(self._last):
                tags = None  # a tag left the window, or was lost: search everywhere
        if tags is None:
            tags = self._detect(grey)
            self.full_searches += 1
        self._last = tags
        return tags

    def _in_window(self, grey: NDArray[np.uint8]) -> dict[int, FloatArray]:
        pts = np.concatenate(list(self._last.values()))
        side = max(float(np.ptp(c, axis=0).max()) for c in self._last.values())
        m = max(self.margin_px, 0.5 * side)
        h, w = grey.shape
        x0, y0 = max(int(pts[:, 0].min() - m), 0), max(int(pts[:, 1].min() - m), 0)
        x1, y1 = min(int(np.ceil(pts[:, 0].max() + m)) + 1, w), min(int(np.ceil(pts[:, 1].max() + m)) + 1, h)
        # a window origin on a multiple of 4 keeps the pixel grid of a decimated search (the
        # AprilTag library quad-detects at half resolution) the same as the whole image's
        x0, y0 = x0 - x0 % 4, y0 - y0 % 4
        if x1 - x0 < 8 or y1 - y0 < 8:
            return {}
        found = self._detect(np.ascontiguousarray(grey[y0:y1, x0:x1]))
        return {i: c + [x0, y0] for i, c in found.items()}
