"""Tag tracking: detect in a region of interest around the last detections.

A camera watching a tool sees the tags move a few pixels per frame, so searching the
whole image every frame wastes most of the detector's time (it scales with the pixels it
scans). :class:`TagTracker` runs the detector in the bounding box of the tags' last known
corners, grown by a margin, and on the whole image at the start, every ``full_every`` frames,
and whenever an expected id is absent from the window (a tag came into view elsewhere, or
the scene jumped), as often as a time budget allows. The window keeps the last corners of an
expected tag that went missing, so a tag that was occluded is found again on the first frame
it shows. The corners are the detector's own (offset by the crop's origin), so tracking changes
the time, not the measurement.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import InvalidInputError
from .features import _quad_centres
from .tags import (
    DEFAULT_REFINEMENT,
    FULL_SEARCH,
    AprilTagSettings,
    DetectionLog,
    Selection,
    TagDetection,
    as_grey_image,
    default_backend,
    detect_all,
    min_margin,
    prepare_refine,
    refine_found,
    refine_quads,
    select_unique,
    tracked_settings,
)

#: Default time budget of the whole-image searches for missing ids [s per frame, averaged].
DEFAULT_FULL_BUDGET_S = 0.01
#: Frames of budget that can be saved up (so a search costing more than one frame's share runs).
_BUDGET_FRAMES = 30
#: Crop origins on multiples of this keep the pixel grid of a decimated search (quad decimation
#: 2 or 3, and OpenCV's pyramid) the same as the whole image's.
_GRID = 12
#: The window's margin is at least this fraction of the largest tag's extent (fast motion).
_EXTENT_MARGIN = 0.25
#: Corner k's neighbour along the quad.
_NEXT = np.array([1, 2, 3, 0])
#: The whole-image search refines its tags after finding them (see :func:`TagTracker._full`).
_REFINES_AFTER = FULL_SEARCH.refine_edges and FULL_SEARCH.refine_after_search


class TagTracker:
    """Tags of one camera, frame after frame.

    Args:
        family: Tag family (see :func:`~constrained_servo.vision.detect_tags`).
        refinement: Corner refinement of the OpenCV backend.
        backend: 'apriltag', 'opencv' or None (the family's default, see
            :func:`~constrained_servo.vision.default_backend`).
        margin_px: Margin around the last tags' bounding box [px], at least; the margin
            also grows with the tags' size (a quarter of the largest extent), for fast motion.
        full_every: Search the whole image every this many frames (0: only when ids are missing).
        ids: The ids expected in view (default: every id seen since the last :meth:`reset`).
        full_budget_s: Time the whole-image searches for missing expected ids may take, on
            average per frame [s] (``math.inf``: search whenever one is missing; 0: never for
            that reason). The first frame, a frame with no tag known and the periodic search
            are not counted against it.
        window_ids: The ids whose last corners make the window (default: every id seen; e.g.
            the tool's only, when another tracker follows a target's tags elsewhere in the
            image: :class:`~constrained_servo.vision.target.TargetTagTracker`). With them, the
            edge fit the whole-image search uses for the other tags is built (or loaded) here
            (:func:`~constrained_servo.vision.tags.prepare_refine`), not in a frame.

    Settings of the AprilTag library: in the window, by the smallest side of the tags last seen
    (:func:`~constrained_servo.vision.tags.tracked_settings`: quad decimation 3 from 36 px, 2
    from 30 px, else 1), once more one step finer if an expected tag known to be in the window
    was missed; on the whole image :data:`~constrained_servo.vision.FULL_SEARCH` (quads found
    without the edge refinement, each refined afterwards in a crop around it, as
    :func:`~constrained_servo.vision.detect_all` does by default; with ``window_ids``, the tags
    outside them, a target's, are refined by the edge fit at their corners instead,
    :func:`~constrained_servo.vision.tags.refine_quads`: measured on the Panda's frames, 0.24
    ms for a target's 6 tags against 2.1 ms for their crops, corners within 0.039 px of the
    truth (median; 0.061 px the crops'), kept as found where the fit refuses).
    """

    def __init__(
        self,
        family: str = "tag36h11",
        refinement: str = DEFAULT_REFINEMENT,
        backend: str | None = None,
        margin_px: float = 20.0,
        full_every: int = 30,
        ids: Iterable[int] | None = None,
        full_budget_s: float = DEFAULT_FULL_BUDGET_S,
        window_ids: Iterable[int] | None = None,
    ) -> None:
        if not (np.isfinite(margin_px) and margin_px >= 0) or full_every < 0:
            raise InvalidInputError(
                f"margin_px must be >= 0 and full_every >= 0, got {margin_px}, {full_every}"
            )
        if math.isnan(full_budget_s) or full_budget_s < 0:
            raise InvalidInputError(
                "full_budget_s must be >= 0 [s per frame] (math.inf: no bound), got "
                f"{full_budget_s}"
            )
        self.backend = default_backend(family) if backend is None else backend
        self.family, self.refinement = family, refinement
        self.margin_px, self.full_every = float(margin_px), int(full_every)
        self.ids = None if ids is None else frozenset(int(i) for i in ids)
        self.full_budget_s = float(full_budget_s)
        self.window_ids = None if window_ids is None else frozenset(int(i) for i in window_ids)
        self._threshold = min_margin(family)
        self.log = DetectionLog()
        """Ids left out of the last frame (ambiguous, weak) and the warnings of this run."""
        detect_all(np.zeros((8, 8), np.uint8), family, self.backend, refinement=refinement)
        if self.window_ids is not None:
            prepare_refine()  # the edge fit of the other tags (see _full): now, not in a frame
        self.reset()

    def reset(self) -> None:
        """Forget the last detections (a new run): the next frame is searched whole."""
        self._known: dict[int, FloatArray] = {}  # last corners of every id seen in this run
        self._ambiguous: frozenset[int] = frozenset()  # ids seen twice by the last full search
        self._frames = 0
        self._credit = _BUDGET_FRAMES * self.full_budget_s
        self.log.reset()
        self.full_searches = 0
        """Frames searched whole so far."""

    @property
    def ambiguous_ids(self) -> frozenset[int]:
        """Ids left out of the last frame because they were seen more than once."""
        return self.log.ambiguous

    def _search(self, grey: NDArray[np.uint8], settings: AprilTagSettings) -> Selection:
        found = detect_all(
            grey, self.family, self.backend, refinement=self.refinement, settings=settings
        )
        return select_unique(found, self._threshold)

    def __call__(self, image: NDArray[np.uint8]) -> dict[int, FloatArray]:
        """Tag id -> (4, 2) corners [px] in this frame (as :func:`detect_tags`)."""
        self._frames += 1
        self._credit = min(self._credit + self.full_budget_s, _BUDGET_FRAMES * self.full_budget_s)
        periodic = self.full_every > 0 and self._frames % self.full_every == 0
        if self._known and not periodic:
            expected = self.ids if self.ids is not None else frozenset(self._known)
            sel = self._in_window(image, expected)
            if not expected <= sel.tags.keys() and self._credit > 0:
                t0 = time.perf_counter()  # an expected id is missing: look everywhere
                sel = self._full(image)
                self._credit -= time.perf_counter() - t0
        else:
            sel = self._full(image)
        if self.window_ids is None:
            self._known.update(sel.tags)
        else:
            self._known.update((i, c) for i, c in sel.tags.items() if i in self.window_ids)
        self.log.record(sel, self._threshold)
        return sel.tags

    def _full(self, image: NDArray[np.uint8]) -> Selection:
        self.full_searches += 1
        grey = as_grey_image(image)
        if self.window_ids is not None and self.backend == "apriltag" and _REFINES_AFTER:
            # one search for every tag; the window's tags refined as the search refines, the
            # others (a target's) by the edge fit, which is cheaper and as accurate
            found = detect_all(
                grey,
                self.family,
                self.backend,
                refinement=self.refinement,
                settings=FULL_SEARCH._replace(refine_edges=False),
            )
            sel = select_unique(self._refine_split(grey, found), self._threshold)
        else:
            sel = self._search(grey, FULL_SEARCH)
        self._ambiguous = sel.ambiguous
        return sel

    def _refine_split(
        self, grey: NDArray[np.uint8], found: list[TagDetection]
    ) -> list[TagDetection]:
        """Detections found without the edge refinement, refined: those of ``window_ids`` in a
        crop around each (:func:`~constrained_servo.vision.tags.refine_found`), the others by
        the edge fit at their corners (:func:`~constrained_servo.vision.tags.refine_quads`),
        kept as found where it refuses."""
        assert self.window_ids is not None
        own = [k for k, d in enumerate(found) if d.id in self.window_ids]
        other = [k for k, d in enumerate(found) if d.id not in self.window_ids]
        out = list(found)
        for k, d in zip(own, refine_found(grey, [found[k] for k in own], self.family, FULL_SEARCH)):
            out[k] = d
        if other:
            fit = refine_quads(grey, np.stack([found[k].corners for k in other]))
            centres, fine = _quad_centres(fit.corners)
            for j, k in enumerate(other):
                if fit.ok[j] and fine[j]:
                    out[k] = found[k]._replace(corners=fit.corners[j], center=centres[j])
        return out

    def _in_window(self, image: NDArray[np.uint8], expected: frozenset[int]) -> Selection:
        if not (isinstance(image, np.ndarray) and image.ndim in (2, 3)):
            as_grey_image(image)  # raises, naming what an image must be
        corners = list(self._known.values())
        pts = np.concatenate(corners)
        m = max(
            self.margin_px, _EXTENT_MARGIN * max(float(np.ptp(c, axis=0).max()) for c in corners)
        )
        h, w = image.shape[:2]
        x0, y0 = max(int(pts[:, 0].min() - m), 0), max(int(pts[:, 1].min() - m), 0)
        x1 = min(int(np.ceil(pts[:, 0].max() + m)) + 1, w)
        y1 = min(int(np.ceil(pts[:, 1].max() + m)) + 1, h)
        x0, y0 = x0 - x0 % _GRID, y0 - y0 % _GRID
        if x1 - x0 < 8 or y1 - y0 < 8:
            return Selection({}, frozenset(), frozenset())
        side = float(np.sqrt(min(((c[_NEXT] - c) ** 2).sum(axis=1).min() for c in corners)))
        crop = as_grey_image(image[y0:y1, x0:x1])
        chain = tracked_settings(side)
        sel = self._search(crop, chain[0])
        # A tag expected where it was may be too small for the coarse decimation: once finer.
        if (
            self.backend == "apriltag"
            and len(chain) > 1
            and not (expected & self._known.keys()) <= sel.tags.keys()
        ):
            sel = self._search(crop, chain[1])
        # An id the last full search saw twice stays out: the window may show one copy only.
        tags = {i: c + [x0, y0] for i, c in sel.tags.items() if i not in self._ambiguous}
        return Selection(tags, sel.ambiguous | (self._ambiguous & set(sel.tags)), sel.weak)
