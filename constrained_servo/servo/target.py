r"""Goals from a target the cameras see: the servo cycle's goal source.

A :class:`TargetGoalSource` turns each new stereo frame's detections of the target's tags (the
same detector call as the tool's: :attr:`Measurement.last_tags
<constrained_servo.servo.Measurement.last_tags>`, or a kinematic frame's ``target_tags``) into
the target's pose (:class:`~constrained_servo.vision.target.TargetEstimator`) and the goal s*
with its image velocity (:class:`~constrained_servo.geometry.target_goal.TargetGoal`): ``live``
every frame, ``once`` from the first frame it is seen, then fixed.

Each update returns a :class:`GoalState`, a snapshot published with the frame's features, so
that the command which uses those features uses the goal of the same frame, extrapolated to the
command time when the cycle predicts (:meth:`GoalState.at`, the filter's
:meth:`~constrained_servo.geometry.target_goal.TargetGoal.goal_at`), whatever frames the
intake took since.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.perturb import RigError
from ..geometry.stereo import StereoRig
from ..geometry.target_goal import GoalMode, GoalPredictor, TargetGoal
from ..robot.target import TargetSpec
from ..vision.target import DEFAULT_MAX_RMS_M, TargetEstimator, TargetPose

TagPair = tuple[Any, Any]


class GoalState(NamedTuple):
    """The goal as one frame left it (published with that frame's features)."""

    s_goal: FloatArray
    """(4m,) s* at the frame's capture time [px]; NaN until the target was seen."""
    s_goal_rate: FloatArray
    """(4m,) its rate [px/s] (zeros in ``once`` mode)."""
    seen: bool
    """The target gave a pose in this frame."""
    stamp: float
    """The frame's capture time [s]."""
    last_seen: float
    """Capture time of the last frame that gave a pose [s] (-inf: never; ``once`` with a
    fixed goal: the frame's stamp, the goal never ages)."""
    pose: TargetPose | None
    """This frame's pose estimate (None: no detections of the target in the frame)."""
    predictor: GoalPredictor | None
    """A snapshot of the goal's filter after this frame (for :meth:`at`;
    :meth:`TargetGoal.snapshot <constrained_servo.geometry.target_goal.TargetGoal.snapshot>`)."""
    feedforward: bool = True
    """The rate is fed forward (else :attr:`s_goal_rate` is zeros, extrapolated or not)."""

    @property
    def valid(self) -> bool:
        """s* is known (the target was seen at least once)."""
        return bool(math.isfinite(self.last_seen))

    def at(self, time_s: float) -> tuple[FloatArray, FloatArray]:
        """s* [px] and its rate [px/s] extrapolated to ``time_s`` [s] at constant velocity."""
        if self.predictor is None or time_s == self.stamp:
            return self.s_goal, self.s_goal_rate
        g = self.predictor.goal_at(time_s)
        return g.s_goal, (g.s_goal_rate if self.feedforward else self.s_goal_rate)


def frame_target_tags(frame: Any, measure: Any) -> TagPair | None:
    """The target's per-camera detections of the frame just measured: the tracker's
    ``last_tags`` (one detector call for all tags), else the frame's ``target_tags`` (a
    kinematic world's projected corners); None when neither has them."""
    tags = getattr(measure, "last_tags", None)
    if tags is not None:
        return tags  # type: ignore[no-any-return]
    tags = getattr(frame, "target_tags", None)
    return None if tags is None else (tags[0], tags[1])


#: The rigid fit's residual bound grows with a believed rig's error: [m per deg], [m per mm].
#: Measured (the shipped targets at their start views, 3 seeds): 2-6 mm of residual per degree
#: with 10 mm per degree of shift; the bound keeps a factor of about 2.5 over that.
FIT_BOUND_PER_DEG = 0.008
FIT_BOUND_PER_MM = 0.0004


def fit_bound(rig_error: RigError | None) -> float:
    """The target's fit-residual bound [m] for a believed rig off by ``rig_error``: the
    estimator's default (:data:`~constrained_servo.vision.target.DEFAULT_MAX_RMS_M`) plus what
    the miscalibration alone leaves (a wrong rig distorts the triangulated corners)."""
    if rig_error is None:
        return DEFAULT_MAX_RMS_M
    return (
        DEFAULT_MAX_RMS_M
        + FIT_BOUND_PER_DEG * rig_error.rotation_deg
        + FIT_BOUND_PER_MM * rig_error.translation_mm
    )


def _make_goal(
    rig: StereoRig,
    points_tool: ArrayLike,
    placement: ArrayLike,
    mode: GoalMode,
    compiled: bool | None,
) -> TargetGoal:
    """The goal's filter and projection: compiled where it can be (see
    :class:`TargetGoalSource`'s ``compiled``), else numpy; numpy for ``once`` (one
    projection per run)."""
    from ..compiled.target_goal import CompiledTargetGoal
    from ..exceptions import BackendNotInstalledError, SolverError

    if compiled is not False and mode == "live":
        try:
            return CompiledTargetGoal(rig, points_tool, placement, mode)
        except (BackendNotInstalledError, SolverError, OSError):
            # no compiler, a build that failed, a cache folder that cannot be written
            if compiled:
                raise
    return TargetGoal(rig, points_tool, placement, mode)


class TargetGoalSource:
    """s* from the target's pose, frame after frame (see the module).

    Args:
        spec: The target (ids, tags, and ``tool_in_target`` unless given).
        rig: The believed rig (the controller's).
        points_tool: (m, 3) the tool's control points in the tool frame [m].
        tool_in_target: (4, 4) goal placement target_T_tool [m]; None: ``spec.tool_in_target``.
        mode: ``"live"`` or ``"once"``.
        feedforward: Feed the goal's image velocity forward (``live`` only).
        max_rms_m: The pose fit's residual bound [m] (:func:`fit_bound` for a rig known to be
            off).
        compiled: The live goal's filter update, projection and rate as one generated C call
            (:class:`~constrained_servo.compiled.target_goal.CompiledTargetGoal`, the same
            numbers) and the pose's C path (:class:`~constrained_servo.vision.target.
            TargetEstimator`'s ``compiled``): None (default) where they can be built (a build
            that fails leaves numpy), True: required, False: numpy.

    Raises:
        InvalidInputError: the target has no ``tool_in_target`` (a taught goal needs its
            teach file), or ``mode`` is unknown.
        BackendNotInstalledError: ``compiled=True`` without a C compiler or a built library.
        InvalidInputError: ``compiled=True`` for a target whose corners are not in one plane
            (the pose's C path needs a flat target).
    """

    def __init__(
        self,
        spec: TargetSpec,
        rig: StereoRig,
        points_tool: ArrayLike,
        tool_in_target: ArrayLike | None = None,
        mode: GoalMode = "live",
        feedforward: bool = True,
        max_rms_m: float = DEFAULT_MAX_RMS_M,
        compiled: bool | None = None,
    ) -> None:
        placement = spec.tool_in_target if tool_in_target is None else tool_in_target
        if placement is None:
            raise InvalidInputError(
                f"{spec.source or 'target'}: the goal is a taught file ({spec.taught}); "
                "servoing to it needs tool_in_target (a pose) in this version"
            )
        self.spec = spec
        self.estimator = TargetEstimator(spec, rig, max_rms_m=max_rms_m, compiled=compiled)
        self.goal = _make_goal(rig, points_tool, placement, mode, compiled)
        self.mode = mode
        self.feedforward = bool(feedforward) and mode == "live"
        self.last: GoalState | None = None
        """The last frame's state."""
        self._last_seen = -math.inf

    def reset(self) -> None:
        """A new run: forget the target."""
        self.goal.reset()
        self.last = None
        self._last_seen = -math.inf

    def observe(self, tags: TagPair | None, stamp: float) -> GoalState:
        """The goal after the frame captured at ``stamp`` [s] with target detections ``tags``
        ((left, right), None: not detected)."""
        pose = None if tags is None else self.estimator(tags[0], tags[1])
        seen = pose is not None and pose.seen
        if seen and not stamp > self._last_seen:
            seen = False  # a capture time that does not advance: not a new measurement
        if seen and pose is not None:
            up = self.goal.update_pose(pose.world_T_target, stamp)  # seen: finite
        else:
            up = self.goal.update(None, stamp)
        if seen:
            self._last_seen = float(stamp)
        fixed = self.mode == "once" and up.seen
        last_seen = float(stamp) if fixed else self._last_seen
        predictor = self.goal.snapshot() if self.mode == "live" else None
        rate = up.s_goal_rate if self.feedforward else np.zeros_like(up.s_goal_rate)
        self.last = GoalState(
            up.s_goal, rate, bool(seen), float(stamp), last_seen, pose, predictor, self.feedforward
        )
        return self.last

    def observe_frame(self, frame: Any, measure: Any, stamp: float) -> GoalState:
        """:meth:`observe` with the detections of the frame just measured
        (:func:`frame_target_tags`)."""
        return self.observe(frame_target_tags(frame, measure), stamp)
