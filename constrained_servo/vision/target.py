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
from typing import TYPE_CHECKING, Literal, NamedTuple

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..exceptions import InvalidInputError, UnknownNameError
from ..geometry.stereo import StereoRig
from ..robot.target import TargetSpec
from .features import undistort_corners
from .tags import TagDetection, prepare_refine

if TYPE_CHECKING:
    from .target_compiled import CompiledPose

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
        compiled: A frame that sees every tag of a flat target with the ``"fast"`` correction
            is done by one generated C call (:mod:`~constrained_servo.vision.target_compiled`:
            the same numbers, tested): None (default) where it can be (a C compiler or a library
            built before; a build that fails leaves numpy), else numpy; True: required;
            False: numpy.

    Raises:
        UnknownNameError: an unknown correction.
        BackendNotInstalledError: ``compiled=True`` without a C compiler or a built library
            (SolverError, OSError: its build failed).
        InvalidInputError: ``compiled=True`` for a target whose corners are not in one plane,
            or with another correction.
    """

    def __init__(
        self,
        spec: TargetSpec,
        rig: StereoRig,
        correction: Correction = "fast",
        max_rms_m: float = DEFAULT_MAX_RMS_M,
        compiled: bool | None = None,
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
        # The fused hot path (:meth:`_pose`): rows [x_l, y_l, x_r, y_r] of corner pairs times
        # _lin plus _off give the correction's vectors S F x_r, S F^T x_l and (F x_r)_3 ...
        F = self._F
        lin = np.zeros((4, 5))
        lin[2:, 0:2] = F[:2, :2].T  # S F x_r
        lin[:2, 2:4] = F[:2, :2]  # S F^T x_l
        lin[2:, 4] = F[2, :2]  # (F x_r)_3
        self._lin = lin
        self._off = np.concatenate([F[:2, 2], F[2, :2], F[2, 2:3]])
        # ... and the block map [n, n'] -> [E n', E^T n] of Lindstrom's iteration
        G = np.zeros((4, 4))
        G[2:, :2] = F[:2, :2].T
        G[:2, 2:] = F[:2, :2]
        self._G = G
        # the rays of both pixels at once: [x_l, y_l, x_r, y_r] @ _ray_lin + _ray_off
        ray_lin = np.zeros((4, 6))
        ray_lin[:2, :3] = self._ray[0][:, :2].T
        ray_lin[2:, 3:] = self._ray[1][:, :2].T
        self._ray_lin = ray_lin
        self._ray_off = np.concatenate([self._ray[0][:, 2], self._ray[1][:, 2]])
        # the model centred, for frames that see every tag
        self._all_mean = self._all.mean(axis=0)
        self._all_centred = self._all - self._all_mean
        self._compiled = self._compile(compiled)
        # a frame that sees every tag through pinhole cameras: the corners go straight in
        self._direct = None if self._distorted else self._compiled

    def _compile(self, compiled: bool | None) -> CompiledPose | None:
        """The C path of a frame that sees every tag, or None (see ``compiled``)."""
        from ..exceptions import BackendNotInstalledError, SolverError
        from .target_compiled import CompiledPose

        if compiled is False:
            return None
        if self.correction != "fast":
            if compiled:
                raise InvalidInputError(
                    f"compiled=True needs the 'fast' correction, got {self.correction!r}"
                )
            return None
        try:
            return CompiledPose(
                self._lin,
                self._off,
                self._G,
                self._ray_lin,
                self._ray_off,
                self._baseline,
                self._centre_sum,
                self._all,
            )
        except ValueError as e:  # not flat
            if compiled:
                raise InvalidInputError(
                    f"{self.spec.source or 'target'}: compiled=True: {e}"
                ) from e
            return None
        except (BackendNotInstalledError, SolverError, OSError):
            # no compiler, a build that failed, a cache folder that cannot be written
            if compiled:
                raise
            return None

    @property
    def implementation(self) -> str:
        """``"compiled"`` or ``"numpy"`` (for a frame that sees every tag)."""
        return "numpy" if self._compiled is None else "compiled"

    def __call__(self, tags_left: Detections, tags_right: Detections) -> TargetPose:
        """The target's pose from the left and right detections of one frame."""
        left = tags_left if type(tags_left) is dict else _as_mapping(tags_left)
        right = tags_right if type(tags_right) is dict else _as_mapping(tags_right)
        both = [i for i in self.ids if i in left and i in right]
        if len(both) < MIN_TAGS:
            return _not_seen(len(both))
        if self._direct is not None and len(both) == len(self.ids):
            return self._compiled_pose(self._direct, left, right)
        try:
            q = np.array([left[i] for i in both] + [right[i] for i in both], dtype=np.float64)
        except (TypeError, ValueError):
            return _not_seen(len(both))
        if q.shape != (2 * len(both), 4, 2) or not math.isfinite(np.add.reduce(q, axis=None)):
            return _not_seen(len(both))
        n = 4 * len(both)
        q = q.reshape(2, n, 2)
        if self._distorted:
            q = np.stack(
                [
                    undistort_corners(q[0].reshape(-1, 4, 2), self.rig.left).reshape(-1, 2),
                    undistort_corners(q[1].reshape(-1, 4, 2), self.rig.right).reshape(-1, 2),
                ]
            )
        if self.correction == "opencv":
            nl, nr = cv2.correctMatches(self._F_cv, q[0][None], q[1][None])
            q = np.stack(
                [
                    np.asarray(nl, np.float64).reshape(-1, 2),
                    np.asarray(nr, np.float64).reshape(-1, 2),
                ]
            )
        X = np.concatenate([q[0], q[1]], axis=1)  # (n, 4) rows [x_l, y_l, x_r, y_r]
        if self._compiled is not None and len(both) == len(self.ids):
            T, rms, depth = self._compiled(X)
            if not depth > MIN_DEPTH:  # behind a camera, or NaN
                return _not_seen(len(both))
            if not rms <= self.max_rms_m:
                return TargetPose(False, np.full((4, 4), np.nan), len(both), rms)
            return TargetPose(True, T, len(both), rms)
        if self.correction == "fast":
            X = self._correct(X)
        pts, ok = self._triangulate(X)
        if not ok:
            return _not_seen(len(both))
        if len(both) == len(self.ids):
            T, rms = _kabsch_centred(pts, self._all_centred, self._all_mean)
        else:
            T, rms = kabsch(pts, np.concatenate([self._model[i] for i in both]))
        if not rms <= self.max_rms_m:
            return TargetPose(False, np.full((4, 4), np.nan), len(both), rms)
        return TargetPose(True, T, len(both), rms)

    def _compiled_pose(
        self, c: CompiledPose, left: Mapping[int, ArrayLike], right: Mapping[int, ArrayLike]
    ) -> TargetPose:
        """The C path of a frame that sees every tag, the corners written straight into its
        buffer (pinhole cameras)."""
        k = len(self.ids)
        try:
            q = np.array([left[i] for i in self.ids] + [right[i] for i in self.ids], np.float64)
        except (TypeError, ValueError):
            return _not_seen(k)
        if q.shape != (2 * k, 4, 2):
            return _not_seen(k)
        np.copyto(c.corners, q.reshape(2, k, 4, 2))
        T, rms, depth = c.run()
        if not depth > MIN_DEPTH:  # behind a camera, a corner not finite, or NaN
            return _not_seen(k)
        if not rms <= self.max_rms_m:
            return TargetPose(False, np.full((4, 4), np.nan), k, rms)
        return TargetPose(True, T, k, rms)

    def _correct(self, X: FloatArray) -> FloatArray:
        """:func:`correct_matches_fast` on rows [x_l, y_l, x_r, y_r] (the same numbers, fused:
        the two 2-vectors of Lindstrom's iteration side by side)."""
        Y = X @ self._lin + self._off
        N = Y[:, :4]  # [S F x_r, S F^T x_l]
        c = (X[:, :2] * N[:, :2]).sum(axis=1) + Y[:, 4]  # x_l^T F x_r
        NG = N @ self._G  # [E n', E^T n]
        a = 0.5 * (N * NG).sum(axis=1)
        b = 0.5 * (N * N).sum(axis=1)
        d = np.sqrt(np.maximum(b * b - a * c, 0.0))
        lam = c / (b + d)
        N2 = N - lam[:, None] * NG
        lam2 = lam * 2.0 * d / (N2 * N2).sum(axis=1)
        out: FloatArray = X - lam2[:, None] * N2
        return out

    def _triangulate(self, X: FloatArray) -> tuple[FloatArray, bool]:
        """:meth:`triangulate` on rows [x_l, y_l, x_r, y_r] (both rays from one product)."""
        D = X @ self._ray_lin + self._ray_off
        dl, dr = D[:, :3], D[:, 3:]
        a = (dl * dl).sum(axis=1)
        b = (dl * dr).sum(axis=1)
        c = (dr * dr).sum(axis=1)
        e, f = dl @ self._baseline, dr @ self._baseline
        den = a * c - b * b
        with np.errstate(divide="ignore", invalid="ignore"):
            ll = (c * e - b * f) / den
            lr = (b * e - a * f) / den
        ok = bool(ll.min() > MIN_DEPTH and lr.min() > MIN_DEPTH)  # False for NaN too
        pts = 0.5 * (dl * ll[:, None] + dr * lr[:, None] + self._centre_sum)
        return pts, ok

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
    cb = points_model.sum(axis=0) / len(points_model)
    return _kabsch_centred(points_world, points_model - cb, cb)


def _kabsch_centred(
    points_world: FloatArray, B: FloatArray, cb: FloatArray
) -> tuple[FloatArray, float]:
    """:func:`kabsch` with the model given centred (``B``, summing to zero) and its mean
    ``cb`` (the cross-covariance is then B^T P, without centring P)."""
    n = len(points_world)
    ca = points_world.sum(axis=0) / n
    U, _, Vt = np.linalg.svd(B.T @ points_world)
    R = Vt.T @ U.T
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0.0:
        Vt[2] = -Vt[2]  # a reflection: flip the weakest axis
        R = Vt.T @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    t = ca - R @ cb
    T[:3, 3] = t
    # the residual exactly (a formula from the singular values cancels to 1e-8 m)
    r = B @ R.T - (points_world - ca)
    return T, math.sqrt(float(np.vdot(r, r)) / n)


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
        prepare_refine(self.search_px)  # built now, so that no frame waits for the compiler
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
