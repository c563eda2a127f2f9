r"""Goal images from a target's pose: s* and its image velocity, for a still or moving target.

The goal is a placement of the tool relative to the target, ``tool_in_target`` =
:math:`{}^{t}T_{tool}`. With the target at :math:`{}^{w}T_{t}` the tool's control points
:math:`p_i` (tool frame) must be at :math:`P_i = {}^{w}T_{t}\,{}^{t}T_{tool}\,p_i`, and

* s* is their projection through the believed rig, layout :math:`(u_l, v_l, u_r, v_r)` per point;
* if the target moves with twist :math:`(v, \omega)` (world-aligned at its origin :math:`o`),
  :math:`\dot P_i = v + \omega \times (P_i - o)` and, to first order,
  :math:`\dot s^*_i = A_i \dot P_i` with :math:`A_i` the pixel rates of
  :meth:`~constrained_servo.geometry.stereo.StereoRig.project_with_rates` [px/m].

The twist comes from :class:`PoseFilter`, a constant-velocity (alpha-beta) filter on the
measured pose (chosen over a filter on the features: 6 states instead of 4m, and the rate then
follows from the rig's Jacobian). For measurement noise :math:`\sigma` on a pose coordinate and
frame period :math:`T`, its steady-state velocity noise is (Kalata 1984)

.. math:: \sigma_v = \frac{\sigma}{T}\sqrt{\frac{2\beta^2}{\alpha(4 - 2\alpha - \beta)}},

and, s* being locally linear in the pose, the same factor maps the noise :math:`\sigma_{s^*}`
of s* computed from single frames to the noise of the rate [px/s]. Its error dynamics
:math:`[[1-\alpha, (1-\alpha)T], [-\beta/T, 1-\beta]]` have complex poles of modulus
:math:`\sqrt{1-\alpha}` (critically damped, :math:`\beta = \alpha^2/(2-\alpha)`), so the
two-point start's error (about :math:`\sqrt2\,\sigma_{s^*}/T`) decays as
:math:`(1-\alpha)^{k/2}` after k frames.

Tuning, measured (``tests/geometry/test_target_goal.py``: the Panda's default target on a line at
30 mm/s, 0.2 px corner noise, 50 Hz; true rate 16.9 px/s RMS, single-frame s* noise 0.22 px):
RMS rate error after 0.5 s of 0.77 / 0.31 / 0.46 / 0.94 / 1.59 / 2.37 px/s for alpha = 0.1 /
0.15 / 0.2 / 0.3 / 0.4 / 0.5 (predicted steady state 0.13 / 0.25 / 0.41 / 0.82 / 1.40 / 2.18:
below 0.2 the start has not settled in 0.5 s). :data:`DEFAULT_ALPHA` = 0.2 settles in 18
frames and filters s* to 0.09 px.

:class:`TargetGoal` is the numpy reference; :class:`~constrained_servo.compiled.target_goal.
CompiledTargetGoal` (a layer up) does a live frame's filter update, projection and rate as one
generated C call, the same numbers to 1e-9 px (tested), and is what
:class:`~constrained_servo.servo.TargetGoalSource` uses where a C compiler is found.
"""

from __future__ import annotations

import copy
import math
from typing import Any, Literal, NamedTuple, Protocol

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..exceptions import InvalidInputError, UnknownNameError
from .pose import estimate_tool_pose
from .stereo import StereoRig

GoalMode = Literal["live", "once"]
GOAL_MODES: tuple[GoalMode, ...] = ("live", "once")
#: Position gain of the pose filter [-] (by measurement, see the module docstring).
DEFAULT_ALPHA = 0.2


def critical_beta(alpha: float) -> float:
    """The velocity gain of a critically damped alpha-beta filter, alpha^2 / (2 - alpha)."""
    return alpha * alpha / (2.0 - alpha)


def velocity_noise_gain(alpha: float, beta: float) -> float:
    """sigma_v T / sigma of an alpha-beta filter in steady state [-] (see the module)."""
    return math.sqrt(2.0 * beta * beta / (alpha * (4.0 - 2.0 * alpha - beta)))


def goal_points(
    world_T_target: FloatArray, tool_in_target: FloatArray, points_tool: FloatArray
) -> FloatArray:
    """(m, 3) world positions [m] of the tool's control points at the goal placement."""
    T = world_T_target @ tool_in_target
    return points_tool @ T[:3, :3].T + T[:3, 3]


def goal_features(
    rig: StereoRig, world_T_target: FloatArray, tool_in_target: FloatArray, points_tool: FloatArray
) -> FloatArray:
    """s* (4m,) [px]: the goal points projected through ``rig`` (unchecked depths)."""
    return rig.features(goal_points(world_T_target, tool_in_target, points_tool), check=False)


def goal_features_and_rate(
    rig: StereoRig,
    world_T_target: FloatArray,
    tool_in_target: FloatArray,
    points_tool: FloatArray,
    twist: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """s* (4m,) [px] and its rate (4m,) [px/s] for a target of twist ``(v, w)`` [m/s, rad/s]
    (world-aligned at the target's origin)."""
    P = goal_points(world_T_target, tool_in_target, points_tool)
    pix, _, A = rig.project_with_rates(P, check=False)
    wx, wy, wz = twist[3:].tolist()
    skew_t = np.array([[0.0, wz, -wy], [-wz, 0.0, wx], [wy, -wx, 0.0]])  # [w]x^T
    Pdot = (P - world_T_target[:3, 3]) @ skew_t + twist[:3]  # v + w x (P - o)
    rate = np.einsum("mcrk,mk->mcr", A, Pdot)
    return pix.reshape(-1), rate.reshape(-1)


def taught_tool_in_target(
    rig: StereoRig, s_tool: ArrayLike, points_tool: ArrayLike, world_T_target: ArrayLike
) -> FloatArray:
    """The goal placement target_T_tool (4, 4) [m] as the rig sees it when taught by showing:
    the tool's pose from its stereo features ``s_tool`` (4m,) [px] (triangulation and a rigid
    fit) relative to the target's measured pose.

    Raises:
        PoseEstimationError: the tool's features do not give a pose (see
            :func:`~constrained_servo.geometry.pose.estimate_tool_pose`).
    """
    world_T_tool = estimate_tool_pose(rig, s_tool, points_tool).homogeneous
    W = np.asarray(world_T_target, float)
    inv = np.eye(4)
    inv[:3, :3] = W[:3, :3].T
    inv[:3, 3] = -W[:3, :3].T @ W[:3, 3]
    out: FloatArray = inv @ world_T_tool
    return out


class FilteredPose(NamedTuple):
    """The pose filter's estimate."""

    world_T_target: FloatArray
    """(4, 4) filtered pose [m]."""
    twist: FloatArray
    """(6,) velocity (v [m/s], w [rad/s]), world-aligned at the target's origin."""


class PoseFilter:
    """A constant-velocity (alpha-beta) filter on a rigid pose.

    Position and orientation are filtered separately (the orientation's innovation is
    ``log3(R_meas R_pred^T)``, a world-frame rotation vector). The velocity is initialised from
    the first two measurements.

    Args:
        alpha: Position gain, in (0, 1].
        beta: Velocity gain, in (0, 2); default :func:`critical_beta` of alpha.
    """

    def __init__(self, alpha: float = DEFAULT_ALPHA, beta: float | None = None) -> None:
        b = critical_beta(alpha) if beta is None else beta
        if not (0.0 < alpha <= 1.0 and 0.0 < b < 2.0):
            raise InvalidInputError(f"need 0 < alpha <= 1 and 0 < beta < 2, got {alpha}, {b}")
        self.alpha, self.beta = float(alpha), float(b)
        self.reset()

    def reset(self) -> None:
        """Forget every measurement."""
        self.count = 0
        self.time_s = -math.inf
        self._p = np.zeros(3)
        self._R = np.eye(3)
        self._v = np.zeros(3)
        self._w = np.zeros(3)

    def predict(self, time_s: float) -> FilteredPose:
        """The pose extrapolated at constant velocity to ``time_s`` [s] (no update)."""
        if self.count == 0:
            raise InvalidInputError("the pose filter has no measurement yet")
        dt = time_s - self.time_s
        T = np.eye(4)
        T[:3, :3] = pin.exp3(self._w * dt) @ self._R
        T[:3, 3] = self._p + self._v * dt
        return FilteredPose(T, np.concatenate([self._v, self._w]))

    def update(self, world_T_target: FloatArray, time_s: float) -> FilteredPose:
        """Take a measured pose (4, 4) [m] at ``time_s`` [s]; returns the filtered pose then.

        Raises:
            InvalidInputError: a time not after the last measurement's.
        """
        p, R = world_T_target[:3, 3], world_T_target[:3, :3]
        if self.count == 0:
            self._p, self._R = p.copy(), R.copy()
        else:
            dt = time_s - self.time_s
            if not dt > 0.0:
                raise InvalidInputError(
                    f"measurement times must increase, got {time_s} after {self.time_s} [s]"
                )
            if self.count == 1:  # two-point initialisation of the velocity
                self._v = (p - self._p) / dt
                self._w = pin.log3(R @ self._R.T) / dt
                self._p, self._R = p.copy(), R.copy()
            else:
                p_pred = self._p + self._v * dt
                R_pred = pin.exp3(self._w * dt) @ self._R
                r_p = p - p_pred
                r_R = pin.log3(R @ R_pred.T)
                self._p = p_pred + self.alpha * r_p
                self._R = pin.exp3(self.alpha * r_R) @ R_pred
                self._v = self._v + (self.beta / dt) * r_p
                self._w = self._w + (self.beta / dt) * r_R
        self.count += 1
        self.time_s = float(time_s)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self._R, self._p
        return FilteredPose(T, np.concatenate([self._v, self._w]))


class GoalUpdate(NamedTuple):
    """The goal of one frame (unpacks as ``s_goal, s_goal_rate, seen, age_s``)."""

    s_goal: FloatArray
    """(4m,) goal features [px]; NaN until the target was seen once."""
    s_goal_rate: FloatArray
    """(4m,) their velocity [px/s] (zeros in ``once`` mode and before two measurements)."""
    seen: bool
    """This frame's measurement was used (``once``: the goal is fixed and valid)."""
    age_s: float
    """Time since the last measurement used [s]; inf until the target was seen."""


def as_pose(measurement: Any) -> FloatArray | None:
    """A 4x4 pose from an array, a ``pin.SE3`` or a result with ``seen``/``world_T_target``;
    None for "not seen"."""
    if measurement is None:
        return None
    pose = getattr(measurement, "world_T_target", None)
    if pose is not None:
        if not getattr(measurement, "seen", True):
            return None
        measurement = pose
    elif isinstance(measurement, pin.SE3):
        return np.asarray(measurement.homogeneous)
    T = np.asarray(measurement, float)
    if T.shape != (4, 4) or not math.isfinite(np.add.reduce(T, axis=None)):
        return None
    return T


class GoalPredictor(Protocol):
    """What a frame's goal state extrapolates with (:meth:`TargetGoal.snapshot`)."""

    def goal_at(self, time_s: float) -> GoalUpdate:
        """The goal extrapolated to ``time_s`` [s]."""
        ...


class TargetGoal:
    """s* and s*'s rate, frame after frame, from the target's measured pose.

    Args:
        rig: The believed rig (the one the controller uses).
        points_tool: (m, 3) the tool's control points in the tool frame [m].
        tool_in_target: (4, 4) the goal placement target_T_tool [m].
        mode: ``"live"`` (recomputed from every frame, filtered, with the rate) or ``"once"``
            (from the first frame the target is seen, then fixed, rate zero).
        alpha: Gain of the :class:`PoseFilter` (live mode).
        filtered: Live mode: s* from the filtered pose (True) or the raw one of the frame.
    """

    def __init__(
        self,
        rig: StereoRig,
        points_tool: ArrayLike,
        tool_in_target: ArrayLike,
        mode: GoalMode = "live",
        alpha: float = DEFAULT_ALPHA,
        filtered: bool = True,
    ) -> None:
        if mode not in GOAL_MODES:
            raise UnknownNameError(
                f"unknown target goal mode {mode!r}; valid choices: {', '.join(GOAL_MODES)}"
            )
        self.rig, self.mode, self.filtered = rig, mode, bool(filtered)
        self.points_tool = np.array(points_tool, float)
        self.tool_in_target = np.array(tool_in_target, float)
        self.filter = PoseFilter(alpha)
        self._m4 = 4 * len(self.points_tool)
        # the hot path (:meth:`_features`): the control points in the target frame, and the
        # rig's projection rows
        T = self.tool_in_target
        self._in_target = self.points_tool @ T[:3, :3].T + T[:3, 3]
        self._rows = np.ascontiguousarray(rig.projection_rows)
        self._offsets = np.ascontiguousarray(rig.projection_offsets)
        self.reset()

    #: Where the live frame's work runs (:class:`~constrained_servo.compiled.target_goal.
    #: CompiledTargetGoal`: ``"compiled"``).
    implementation = "numpy"

    def reset(self) -> None:
        """A new run: forget the target."""
        self.filter.reset()
        self._fixed: FloatArray | None = None

    def snapshot(self) -> GoalPredictor | None:
        """The goal's filter after this frame, for a later :meth:`goal_at` (a copy: frames
        taken since do not change it); None before the first measurement."""
        if self.filter.count == 0:
            return None
        out = copy.copy(self)  # the filter's arrays are replaced, not mutated
        out.filter = copy.copy(self.filter)
        return out

    def _features(self, T: FloatArray, twist: FloatArray) -> tuple[FloatArray, FloatArray]:
        """:func:`goal_features_and_rate` with what does not change precomputed (the same
        numbers, tested): the goal points' offsets from the target's origin, their pixels and
        the pixel rates of the points' velocities v + w x r through the projection rows."""
        rel = self._in_target @ T[:3, :3].T  # (m, 3) goal points from the target's origin
        H = ((rel + T[:3, 3]) @ self._rows + self._offsets).reshape(-1, 2, 3)
        inv_z = 1.0 / H[:, :, 2:3]
        pix = H[:, :, :2] * inv_z
        wx, wy, wz = twist[3:].tolist()
        skew_t = np.array([[0.0, wz, -wy], [-wz, 0.0, wx], [wy, -wx, 0.0]])  # [w]x^T
        Hdot = ((rel @ skew_t + twist[:3]) @ self._rows).reshape(-1, 2, 3)
        rate = (Hdot[:, :, :2] - pix * Hdot[:, :, 2:3]) * inv_z
        return pix.reshape(-1), rate.reshape(-1)

    def goal_at(self, time_s: float) -> GoalUpdate:
        """The goal extrapolated to ``time_s`` [s] at constant velocity (e.g. to the command
        time, or while the target is not seen)."""
        if self._fixed is not None:
            return GoalUpdate(self._fixed, np.zeros(self._m4), True, 0.0)
        if self.filter.count == 0:
            nan = np.full(self._m4, np.nan)
            return GoalUpdate(nan, np.zeros(self._m4), False, math.inf)
        T, twist = self.filter.predict(time_s)
        s, rate = self._features(T, twist)
        return GoalUpdate(s, rate, False, time_s - self.filter.time_s)

    def update(self, measurement: Any, time_s: float) -> GoalUpdate:
        """The goal at ``time_s`` [s] from this frame's measurement of the target.

        Args:
            measurement: world_T_target as a (4, 4) array or ``pin.SE3``, a
                :class:`~constrained_servo.vision.target.TargetPose` (or anything with
                ``seen`` and ``world_T_target``), or None when the target is not seen.
            time_s: The frame's capture time [s].
        """
        T = as_pose(measurement)
        if self._fixed is not None or T is None:
            return self.goal_at(time_s)
        return self.update_pose(T, time_s)

    def update_pose(self, world_T_target: FloatArray, time_s: float) -> GoalUpdate:
        """:meth:`update` with a measured pose known to be a finite (4, 4) array [m] (a seen
        :class:`~constrained_servo.vision.target.TargetPose`'s: the checks skipped)."""
        T = world_T_target
        if self._fixed is not None:
            return self.goal_at(time_s)
        if self.mode == "once":
            self._fixed = goal_features(self.rig, T, self.tool_in_target, self.points_tool)
            return self.goal_at(time_s)
        est = self.filter.update(T, time_s)
        s, rate = self._features(est.world_T_target if self.filtered else T, est.twist)
        return GoalUpdate(s, rate, True, 0.0)
