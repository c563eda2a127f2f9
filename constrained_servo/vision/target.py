r"""The target's pose from one stereo frame's tag detections.

The target's tags come from the same detector call as the tool's (pass the per-camera
``{id: corners}`` of :func:`~constrained_servo.vision.detect_tags` or
:class:`~constrained_servo.vision.TagTracker`, or the list of
:func:`~constrained_servo.vision.detect_all`). For every target tag seen in both images:

1. the corners are undistorted to pinhole pixels (cameras with a lens only);
2. each corner pair is corrected onto the epipolar constraint :math:`\tilde s_l^\top F \tilde
   s_r = 0` (the optimal, Hartley-Sturm correction): ``correction="opencv"`` calls
   ``cv2.correctMatches`` (OpenCV's F is the transpose of the project's), ``"fast"`` is
   Lindstrom's two-iteration solution of the same problem (*Triangulation made easy*, CVPR
   2010), vectorised, which agrees with OpenCV to below 1e-6 px (tested) at a small fraction of
   its time; ``"none"`` skips it;
3. the corrected rays are intersected (midpoint of the closest points: exact for corrected
   pairs);
4. a rigid fit (Kabsch) to the corners' known positions in the object frame gives
   world_T_target.

Fewer than three tags seen in both images (a pose from one tag's four coplanar corners would be
ill-conditioned), points that triangulate behind a camera, or a fit whose RMS residual exceeds
``max_rms_m`` (the corners do not have the target's shape) give the "not seen" result.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..exceptions import InvalidInputError, UnknownNameError
from ..geometry.stereo import StereoRig
from ..robot.target import TargetSpec
from .features import undistort_corners
from .tags import TagDetection

Correction = Literal["fast", "opencv", "none"]
CORRECTIONS: tuple[Correction, ...] = ("fast", "opencv", "none")
#: Fewest of the target's tags, seen in both images, that give a pose.
MIN_TAGS = 3
#: Default bound on the rigid fit's RMS residual [m] (0.2 px of noise gives about 0.2 mm).
DEFAULT_MAX_RMS_M = 0.005

Detections = Mapping[int, ArrayLike] | Sequence[TagDetection]


class TargetPose(NamedTuple):
    """The target's pose from one stereo frame."""

    seen: bool
    """True when a pose was estimated."""
    world_T_target: FloatArray
    """(4, 4) pose of the object frame in the world [m]; NaN when not seen."""
    tags_used: int
    """Target tags seen in both images (and used when ``seen``)."""
    rms_m: float
    """RMS distance of the triangulated corners to the fitted model [m]; NaN when there was no
    fit (too few tags, points behind a camera), the residual when it exceeded the bound."""


def _not_seen(tags: int) -> TargetPose:
    return TargetPose(False, np.full((4, 4), np.nan), tags, float("nan"))


def _as_mapping(detections: Detections) -> Mapping[int, ArrayLike]:
    """``{id: corners}``; from a list of detections, the ids seen exactly once."""
    if isinstance(detections, Mapping):
        return detections
    counts: dict[int, int] = {}
    for d in detections:
        counts[d.id] = counts.get(d.id, 0) + 1
    return {d.id: d.corners for d in detections if counts[d.id] == 1}


def correct_matches_fast(
    F: FloatArray, left: FloatArray, right: FloatArray
) -> tuple[FloatArray, FloatArray]:
    r"""Optimal correction of pixel pairs onto :math:`\tilde l^\top F \tilde r = 0` (project
    convention), Lindstrom's ``niter2``; (n, 2) [px] in, (n, 2) [px] out."""
    E2 = F[:2, :2]
    Fr = right @ F[:, :2].T + F[:, 2]  # F x_r, (n, 3)
    n = Fr[:, :2]  # S F x_r
    nr = left @ E2 + F[2, :2]  # S F^T x_l
    c = (left * n).sum(axis=1) + Fr[:, 2]  # x_l^T F x_r
    a = (n * (nr @ E2.T)).sum(axis=1)
    b = 0.5 * ((n * n).sum(axis=1) + (nr * nr).sum(axis=1))
    d = np.sqrt(np.maximum(b * b - a * c, 0.0))
    lam = c / (b + d)
    n2 = n - (lam[:, None] * nr) @ E2.T
    nr2 = nr - (lam[:, None] * n) @ E2
    lam2 = (lam * 2.0 * d / ((n2 * n2).sum(axis=1) + (nr2 * nr2).sum(axis=1)))[:, None]
    return left - lam2 * n2, right - lam2 * nr2


class TargetEstimator:
    """world_T_target from stereo tag detections, frame after frame.

    Args:
        spec: The target (its ids, tag size and tag poses in the object frame).
        rig: The believed rig (its cameras' K, lenses and poses, and F).
        correction: ``"fast"`` (default), ``"opencv"`` or ``"none"`` (see the module).
        max_rms_m: A fit whose RMS residual exceeds this [m] is "not seen" (mismatched tags, a
            wrong rig): the corners are not the target's shape.
    """

    def __init__(
        self,
        spec: TargetSpec,
        rig: StereoRig,
        correction: Correction = "fast",
        max_rms_m: float = DEFAULT_MAX_RMS_M,
    ) -> None:
        if correction not in CORRECTIONS:
            raise UnknownNameError(
                f"unknown epipolar correction {correction!r}; valid choices: "
                f"{', '.join(CORRECTIONS)}"
            )
        self.spec, self.rig, self.correction = spec, rig, correction
        self.max_rms_m = float(max_rms_m)
        self.ids = tuple(int(i) for i in spec.ids)
        corners = spec.tag_corners()
        self._model = {i: corners[i] for i in self.ids}
        self._all = np.concatenate([corners[i] for i in self.ids])
        self._F = np.ascontiguousarray(rig.F)
        self._F_cv = np.ascontiguousarray(rig.F.T)  # OpenCV: x_r^T F_cv x_l = 0
        cams = (rig.left, rig.right)
        # Ray direction of a pixel (u, v, 1) in the world: R K^-1 (u, v, 1).
        self._ray = [c.rotation @ c.K_inv for c in cams]
        self._centres = [c.center for c in cams]
        self._baseline = cams[1].center - cams[0].center
        self._centre_sum = cams[0].center + cams[1].center
        self._distorted = rig.left.has_distortion or rig.right.has_distortion

    def __call__(self, tags_left: Detections, tags_right: Detections) -> TargetPose:
        """The target's pose from the left and right detections of one frame."""
        left, right = _as_mapping(tags_left), _as_mapping(tags_right)
        both = [i for i in self.ids if i in left and i in right]
        if len(both) < MIN_TAGS:
            return _not_seen(len(both))
        try:
            ql = np.concatenate([left[i] for i in both], dtype=np.float64)
            qr = np.concatenate([right[i] for i in both], dtype=np.float64)
        except (TypeError, ValueError):
            return _not_seen(len(both))
        if ql.shape != (4 * len(both), 2) or qr.shape != ql.shape:
            return _not_seen(len(both))
        if not np.isfinite(np.add.reduce(ql, axis=None) + np.add.reduce(qr, axis=None)):
            return _not_seen(len(both))
        cl: FloatArray = ql
        cr: FloatArray = qr
        if self._distorted:
            cl = undistort_corners(ql.reshape(-1, 4, 2), self.rig.left).reshape(-1, 2)
            cr = undistort_corners(qr.reshape(-1, 4, 2), self.rig.right).reshape(-1, 2)
        if self.correction == "fast":
            cl, cr = correct_matches_fast(self._F, cl, cr)
        elif self.correction == "opencv":
            nl, nr = cv2.correctMatches(self._F_cv, cl[None], cr[None])
            cl, cr = (
                np.asarray(nl, np.float64).reshape(-1, 2),
                np.asarray(nr, np.float64).reshape(-1, 2),
            )
        pts, ok = self.triangulate(cl, cr)
        if not ok:
            return _not_seen(len(both))
        model = (
            self._all
            if len(both) == len(self.ids)
            else np.concatenate([self._model[i] for i in both])
        )
        T, rms = kabsch(pts, model)
        if not rms <= self.max_rms_m:
            return TargetPose(False, np.full((4, 4), np.nan), len(both), rms)
        return TargetPose(True, T, len(both), rms)

    def triangulate(self, left: FloatArray, right: FloatArray) -> tuple[FloatArray, bool]:
        """Midpoints of the closest points of the rays of pixel pairs (n, 2) [px]: (n, 3) [m]
        and whether every point is in front of both cameras."""
        Ml, Mr = self._ray
        dl = Ml[:, :2] @ left.T + Ml[:, 2:3]  # (3, n) ray directions
        dr = Mr[:, :2] @ right.T + Mr[:, 2:3]
        w = self._baseline
        a = (dl * dl).sum(axis=0)
        b = (dl * dr).sum(axis=0)
        c = (dr * dr).sum(axis=0)
        e, f = w @ dl, w @ dr
        den = a * c - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            ll = (c * e - b * f) / den
            lr = (b * e - a * f) / den
        # Depth along the optical axis is the ray parameter (the ray's z in the camera is 1).
        ok = bool(ll.min() > MIN_DEPTH and lr.min() > MIN_DEPTH)  # False for NaN too
        pts = 0.5 * ((dl * ll + dr * lr).T + self._centre_sum)
        return pts, ok


def kabsch(points_world: FloatArray, points_model: FloatArray) -> tuple[FloatArray, float]:
    """world_T_model (4, 4) minimising the squared distances, and the RMS residual [m]."""
    n = len(points_world)
    ca, cb = points_world.sum(axis=0) / n, points_model.sum(axis=0) / n
    A, B = points_world - ca, points_model - cb
    U, _, Vt = np.linalg.svd(B.T @ A)
    R = Vt.T @ U.T
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0.0:
        Vt[2] = -Vt[2]  # a reflection: flip the weakest axis
        R = Vt.T @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = ca - R @ cb
    r = B @ R.T - A
    return T, math.sqrt(float((r * r).sum()) / n)


def estimate_target_pose(
    spec: TargetSpec,
    rig: StereoRig,
    tags_left: Detections,
    tags_right: Detections,
    correction: Correction = "fast",
) -> TargetPose:
    """One-shot :class:`TargetEstimator` (build the estimator once in a loop)."""
    return TargetEstimator(spec, rig, correction)(tags_left, tags_right)


#: Default time budget of :class:`TargetTagTracker`'s detections of lost tags [s per frame,
#: averaged; at most 30 frames of it saved up].
DEFAULT_DETECT_BUDGET_S = 0.002
_DETECT_BUDGET_FRAMES = 30
#: Margin of the window a lost target tag is detected in, around the target's last corners
#: [px], at least (and a quarter of the tags' largest extent).
DETECT_MARGIN_PX = 20.0

TagDict = dict[int, FloatArray]


class TargetTagTracker:
    r"""The target's tags in both images, frame after frame, at a fraction of a detection's cost.

    A target's tags are small and sit away from the tool's, so detecting them costs a
    fine-grained search over a second region of each image. They also barely move between
    frames, and their identity is known once they have been decoded. So, per camera:

    1. the target's tags that the frame's shared detector call found (``found``: the tool's
       tracker, which sees them whenever its window or its periodic whole-image search covers
       them) are taken as they are;
    2. every other tag seen before is found again by an edge fit at its predicted corners (the
       last ones, moved at the last frame-to-frame velocity):
       :func:`~constrained_servo.vision.tags.refine_quads_in`, one pass over both images;
    3. tags still missing (never seen, lost, occluded) are detected in a window around the
       target's last corners (the whole image when none is known), within a time budget.

    The corners are in the detector's order and pixel convention. Measured against the true
    corners on rendered frames: the edge fit's within 0.017 px median, 0.15 px at most, the
    AprilTag library's 0.038 / 0.23 px (docs/target.md).

    Args:
        ids: The target's tag ids.
        family: Their tag family.
        backend: The detection backend for step 3 (None: the family's default).
        search_px: How far the edges may be from the predicted corners [px] (step 2).
        detect_budget_s: Time step 3 may take on average per frame [s] (``math.inf``: every
            frame a tag is missing, so the result depends on the images only).
    """

    def __init__(
        self,
        ids: Sequence[int],
        family: str = "tag36h11",
        backend: str | None = None,
        search_px: float = 2.0,
        detect_budget_s: float = DEFAULT_DETECT_BUDGET_S,
    ) -> None:
        from .tags import default_backend

        if not (math.isfinite(search_px) and search_px > 0):
            raise InvalidInputError(f"search_px must be finite and > 0 [px], got {search_px}")
        if math.isnan(detect_budget_s) or detect_budget_s < 0:
            raise InvalidInputError(
                f"detect_budget_s must be >= 0 [s per frame] (math.inf: no bound), got "
                f"{detect_budget_s}"
            )
        self.ids = tuple(int(i) for i in ids)
        self.family = family
        self.backend = default_backend(family) if backend is None else backend
        self.search_px = float(search_px)
        self.detect_budget_s = float(detect_budget_s)
        self.reset()

    def reset(self) -> None:
        """Forget the tags (a new run)."""
        self._last: tuple[TagDict, TagDict] = ({}, {})  # last corners of every tag seen
        self._prev: tuple[TagDict, TagDict] = ({}, {})  # the frame before, where seen in both
        self._credit = _DETECT_BUDGET_FRAMES * self.detect_budget_s
        self.refined = 0
        """Tags found by the edge fit so far (both images)."""
        self.detections = 0
        """Detector calls of step 3 so far."""
        self._seen: tuple[frozenset[int], frozenset[int]] = (frozenset(), frozenset())

    def __call__(
        self,
        left: NDArray[np.uint8],
        right: NDArray[np.uint8],
        found: tuple[Mapping[int, FloatArray], Mapping[int, FloatArray]] | None = None,
    ) -> tuple[TagDict, TagDict]:
        """The target's ``{id: (4, 2) corners [px]}`` in the left and right images."""
        from .tags import refine_quads_in

        images = (left, right)
        budget = _DETECT_BUDGET_FRAMES * self.detect_budget_s
        self._credit = min(self._credit + self.detect_budget_s, budget)
        out: tuple[TagDict, TagDict] = ({}, {})
        tracked: list[list[int]] = [[], []]
        preds: list[list[FloatArray]] = [[], []]
        for c in (0, 1):
            given = found[c] if found is not None else {}
            last, prev = self._last[c], self._prev[c]
            for i in self.ids:
                if i in given:
                    out[c][i] = np.asarray(given[i], dtype=np.float64)
                elif i in last:
                    q = last[i]
                    p = prev.get(i)
                    tracked[c].append(i)
                    preds[c].append(q if p is None else 2.0 * q - p)
        if tracked[0] or tracked[1]:
            res = refine_quads_in(
                images, [np.asarray(p).reshape(-1, 4, 2) for p in preds], self.search_px
            )
            for c in (0, 1):
                for i, q, ok in zip(tracked[c], res[c].corners, res[c].ok):
                    if ok:
                        out[c][i] = q
                        self.refined += 1
        for c in (0, 1):
            missing = [i for i in self.ids if i not in out[c]]
            if missing and self._credit > 0:
                t0 = time.perf_counter()
                out[c].update(self._detect(images[c], self._last[c], missing))
                self._credit -= time.perf_counter() - t0
            seen = out[c]
            last, prev = self._last[c], self._prev[c]
            for i in self.ids:
                if i in seen:
                    if i in last and i in self._seen[c]:
                        prev[i] = last[i]
                    else:
                        prev.pop(i, None)
                    last[i] = seen[i]
                else:
                    prev.pop(i, None)  # lost: predicted where it was last, at rest
        self._seen = (frozenset(out[0]), frozenset(out[1]))
        return out

    def _detect(self, image: NDArray[np.uint8], last: TagDict, missing: list[int]) -> TagDict:
        """The missing tags detected in the window around the target's last corners (the
        whole image when none is known)."""
        from .tags import (
            FULL_SEARCH,
            as_grey_image,
            detect_all,
            min_margin,
            select_unique,
            tracked_settings,
        )

        self.detections += 1
        h, w = image.shape[:2]
        x0 = y0 = 0
        crop = image
        settings = FULL_SEARCH
        if last:
            pts = np.concatenate(list(last.values()))
            extent = max(float(np.ptp(c, axis=0).max()) for c in last.values())
            m = max(DETECT_MARGIN_PX, 0.25 * extent)
            x0, y0 = max(int(pts[:, 0].min() - m), 0), max(int(pts[:, 1].min() - m), 0)
            x0, y0 = x0 - x0 % 12, y0 - y0 % 12  # the decimated pixel grid of the whole image
            x1 = min(int(np.ceil(pts[:, 0].max() + m)) + 1, w)
            y1 = min(int(np.ceil(pts[:, 1].max() + m)) + 1, h)
            if x1 - x0 < 8 or y1 - y0 < 8:
                return {}
            crop = image[y0:y1, x0:x1]
            side = min(
                float(np.sqrt(((c[[1, 2, 3, 0]] - c) ** 2).sum(axis=1).min()))
                for c in last.values()
            )
            settings = tracked_settings(side)[0] if self.backend == "apriltag" else FULL_SEARCH
        found = detect_all(as_grey_image(crop), self.family, self.backend, settings=settings)
        tags = select_unique(found, min_margin(self.family)).tags
        off = np.array([x0, y0], dtype=np.float64)
        return {i: tags[i] + off for i in missing if i in tags}
