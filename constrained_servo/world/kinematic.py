"""A kinematic stand-in for the world: exact integration, projected features, no pixels.

It has the interface of :class:`~constrained_servo.world.MujocoWorld` that
:func:`~constrained_servo.loops.image_loop.simulate_images` uses, and its "frames" carry the
true rig's projection of the control points plus Gaussian pixel noise; a point behind a
camera or outside its image is lost (NaN), as in a rendered frame. With a target, a frame also
carries the target's tag corners per camera, as a detector returns them (``{id: (4, 2)}``: the
true rig's projection plus the same noise, a tag left out of a camera that does not see all its
corners), so the target's pose is estimated from them exactly as from images. Camera rate,
latency, hold and prediction can then be studied without rendering (fast sweeps), and
the loop's timing logic tested on its own.
"""

from __future__ import annotations

from typing import NamedTuple, cast

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import fast_vector, non_negative
from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.stereo import StereoRig
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from ..robot.target import TargetMotion, TargetSpec, static_motion


class FeatureFrame(NamedTuple):
    """A "frame" of the kinematic world: features instead of pixels."""

    features: FloatArray
    """(4m,) projected features plus noise [px], NaN for hidden points."""
    time_s: float
    """Capture time [s]."""
    target_tags: tuple[dict[int, FloatArray], dict[int, FloatArray]] | None = None
    """The target's tags as (left, right) ``{id: (4, 2) corners [px]}``, or None without one."""


class KinematicWorld:
    """q integrates the command exactly; frames are projections plus noise.

    Args:
        setup: The robot setup (model, tool frame, points).
        rig: The true rig (default the setup's).
        noise_px: Standard deviation of the pixel noise [px].
        seed: Seed of the noise (the target's corners draw from their own stream).
        target: A tagged target in the scene, or None.
        motion: How the target moves (default: it stays at ``target.world_T_target``).
    """

    name = "kinematic"

    def __init__(
        self,
        setup: RobotSetup,
        rig: StereoRig | None = None,
        noise_px: float = 0.0,
        seed: int = 0,
        target: TargetSpec | None = None,
        motion: TargetMotion | None = None,
    ) -> None:
        non_negative(noise_px, "noise [px]")
        self.setup = setup
        self.rig = rig if rig is not None else setup.rig
        self.noise_px = float(noise_px)
        self._rng = np.random.default_rng(seed)
        self._target_rng = np.random.default_rng([seed, 1])
        self.target = target
        self.motion: TargetMotion | None = None
        if target is not None:
            self.motion = static_motion(target.world_T_target) if motion is None else motion
            self._target_ids = tuple(int(i) for i in target.ids)
            self._target_corners = target.corner_points()
        self._kin = KinematicState(setup.model, setup.tool_frame)
        self._q = setup.q_start.copy()
        self._qdot = np.zeros(setup.model.nv)
        self._time = 0.0
        self.hidden: NDArray[np.bool_] = np.zeros(len(setup.points_tool), bool)
        """Points the cameras cannot see (set it to occlude)."""

    def reset(self, q: ArrayLike) -> None:
        """Joint positions [rad], zero command, time 0."""
        self._q = fast_vector(np.asarray(q, float), self._kin.nq, "q").copy()
        self._qdot[:] = 0.0
        self._time = 0.0

    def command(self, qdot: ArrayLike) -> None:
        """Joint velocities [rad/s] held until the next command."""
        self._qdot = fast_vector(np.asarray(qdot, float), self._kin.nv, "qdot").copy()

    def advance(self, duration: float) -> None:
        """q <- q + qdot duration on the configuration manifold."""
        self._q = pin.integrate(self.setup.model, self._q, self._qdot * duration)
        self._time += duration

    @property
    def q(self) -> FloatArray:
        """Joint encoders [rad]."""
        return self._q.copy()

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self._time

    def tool_pose(self) -> pin.SE3:
        """True world_T_tool."""
        self._kin.update(self._q)
        return self._kin.tool_pose()

    def points_world(self) -> FloatArray:
        """True control points in the world [m]."""
        self._kin.update(self._q)
        return self._kin.points_world(self.setup.points_tool)

    def render(self) -> FeatureFrame:
        """The frame of now: projected features plus noise, NaN for hidden points and for
        points a camera cannot see (behind it or outside its image), as a rendered frame
        loses them."""
        pts = self.points_world()
        s = self.rig.features(pts, check=False)
        if self.noise_px > 0:
            s = s + self._rng.normal(0.0, self.noise_px, s.shape)
        lost = self.hidden | ~self.rig.in_view(pts).all(axis=1)
        s[np.repeat(lost, 4)] = np.nan
        return FeatureFrame(s, self._time, self.target_tags())

    def target_pose(self, time_s: float | None = None) -> FloatArray:
        """The true world_T_target (4, 4) [m] now (or at ``time_s`` [s]); metrics only.

        Raises:
            InvalidInputError: the world has no target.
        """
        if self.motion is None:
            raise InvalidInputError("this world has no target (pass target= to KinematicWorld)")
        return self.motion.pose_at(self._time if time_s is None else float(time_s))

    def target_tags(self) -> tuple[dict[int, FloatArray], dict[int, FloatArray]] | None:
        """The target's tag corners now, per camera, projected plus noise (None: no target)."""
        if self.motion is None:
            return None
        T = self.motion.pose_at(self._time)
        P = self._target_corners @ T[:3, :3].T + T[:3, 3]
        s = self.rig.features(P, check=False)
        if self.noise_px > 0:
            s = s + self._target_rng.normal(0.0, self.noise_px, s.shape)
        uv = s.reshape(-1, 4, 2, 2)  # (tag, corner, camera, (u, v))
        seen: NDArray[np.bool_] = np.asarray(self.rig.in_view(P).reshape(-1, 4, 2).all(axis=1))
        left = {i: uv[k, :, 0].copy() for k, i in enumerate(self._target_ids) if seen[k, 0]}
        right = {i: uv[k, :, 1].copy() for k, i in enumerate(self._target_ids) if seen[k, 1]}
        return left, right

    def measure(self, frame: FeatureFrame) -> tuple[FloatArray, NDArray[np.bool_]]:
        """The features of a frame and their (m,) validity mask."""
        s = frame.features
        valid = ~np.isnan(s).reshape(-1, 4).any(axis=1)
        return s, cast(NDArray[np.bool_], valid)  # an (m,) array: any over axis 1 of (m, 4)

    def close(self) -> None:
        """Nothing to free."""
