"""The default tracker of a servo cycle: tag detection, tag ids to control points."""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.stereo import StereoRig
from ..robot.setup import RobotSetup

if TYPE_CHECKING:
    from ..vision.target import TargetTagTracker


class Measurement:
    """Frames to features: the tracker of the loop (detection, tag ids to control points).

    Corners are undistorted with the lenses of ``rig`` (default ``setup.rig``) before the
    features are formed, so the laws get pinhole pixels; ``undistort=False`` uses them as
    detected. Pinhole cameras cost nothing.

    Args:
        setup: The robot setup (its ``[tags]`` section: family and ids).
        detector: Detection backend, one of :data:`~constrained_servo.vision.BACKENDS`, or None
            for the family's default (:func:`~constrained_servo.vision.default_backend`).
        rig: The rig whose lenses undistort the corners (default ``setup.rig``).
        undistort: Undistort the corners before forming the features.
        full_budget_s: Time budget of a tracker's whole-image search [s per frame] (None: the
            tracker's default; ``math.inf``: no bound, so the detections depend on the images
            only and not on the machine's load, as a study's reproducibility needs).
        target_ids: The ids of a target's tags, found in the same detector call as the tool's
            (:attr:`last_tags` keeps them per camera for the target's pose).
        target_family: The target's tag family, when it is not the tool's (then the target
            needs detector calls of its own when its tags are lost).
    """

    def __init__(
        self,
        setup: RobotSetup,
        detector: str | None = None,
        rig: StereoRig | None = None,
        undistort: bool = True,
        full_budget_s: float | None = None,
        target_ids: Iterable[int] = (),
        target_family: str | None = None,
    ) -> None:
        from ..vision import BACKENDS, TagTracker, default_backend, stereo_features
        from ..vision.target import DEFAULT_DETECT_BUDGET_S, TargetTagTracker
        from ..vision.tracker import DEFAULT_FULL_BUDGET_S

        if detector is not None and detector not in BACKENDS:
            raise InvalidInputError(
                f"unknown detector {detector!r}; valid choices: {', '.join(BACKENDS)}"
            )
        self._assemble = stereo_features
        tags = setup.tags
        if tags is None:
            raise InvalidInputError(
                f"robot {setup.name!r} has no [tags] section: the image loop needs to know "
                "which tag id is which control point"
            )
        lens_rig = setup.rig if rig is None else rig
        self.cameras = (
            (lens_rig.left, lens_rig.right)
            if undistort and (lens_rig.left.has_distortion or lens_rig.right.has_distortion)
            else None
        )
        """(left, right) cameras whose lenses are undone, or None."""
        self.family = tags.family
        self.detector = default_backend(self.family) if detector is None else detector
        self.ids = list(tags.ids)
        budget = DEFAULT_FULL_BUDGET_S if full_budget_s is None else full_budget_s
        self.target_ids = [int(i) for i in target_ids]
        """The target's tag ids (none without a target)."""
        same = target_family is None or target_family == self.family
        self._target_same_family = same
        self.trackers = tuple(
            TagTracker(
                self.family,
                backend=self.detector,
                ids=self.ids,
                full_budget_s=budget,
                window_ids=self.ids if self.target_ids else None,
            )
            for _ in range(2)
        )
        """One :class:`~constrained_servo.vision.TagTracker` per camera (left, right): the
        tool's tags, in a window around them (a target's tags when the detector call sees
        them)."""
        self.target_tracker: TargetTagTracker | None = None
        """The target's tags in both images (None without a target): those the trackers'
        detector call found, the others found again by an edge fit at their predicted places,
        detected only when lost (:class:`~constrained_servo.vision.target.TargetTagTracker`)."""
        if self.target_ids:
            fam = self.family if same else str(target_family)
            self.target_tracker = TargetTagTracker(
                self.target_ids,
                fam,
                backend=self.detector if same else default_backend(fam),
                detect_budget_s=(
                    DEFAULT_DETECT_BUDGET_S if full_budget_s is None else full_budget_s
                ),
            )
        self.last_tags: tuple[dict[int, FloatArray], dict[int, FloatArray]] | None = None
        """The last frame's detections per camera (left, right), ``{id: (4, 2) corners [px]}``,
        the target's included; None before a frame."""
        self.ambiguous_ids: list[int] = []
        """Ids left out of the last stereo frame because one image showed them twice."""

    def reset(self) -> None:
        """Forget the last frames' tags (a new run, or a jump of the scene)."""
        for t in self.trackers:
            t.reset()
        if self.target_tracker is not None:
            self.target_tracker.reset()
        self.last_tags = None

    def __call__(self, frame: Any) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Features (4m,) [px] (NaN where lost) and the (m,) mask of points seen in both images."""
        left, right = self.trackers[0](frame.left), self.trackers[1](frame.right)
        self.ambiguous_ids = sorted(self.trackers[0].ambiguous_ids | self.trackers[1].ambiguous_ids)
        if self.target_tracker is not None:
            found = (left, right) if self._target_same_family else None
            tl, tr = self.target_tracker(frame.left, frame.right, found)
            left, right = {**left, **tl}, {**right, **tr}
        self.last_tags = (left, right)
        res = self._assemble(left, right, self.ids, cameras=self.cameras)
        return res.s, res.valid
