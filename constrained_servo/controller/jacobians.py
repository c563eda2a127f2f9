"""The image Jacobian a law uses each cycle: at the true pose, at the goal, or estimated."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..exceptions import PoseEstimationError, ShapeError
from ..geometry.pose import estimate_tool_pose, estimate_tool_pose_monocular
from ..geometry.stereo import camera_rows, check_depths
from ..laws.registry import camera_of
from ..robot.kinematics import KinematicState
from .broyden import MIN_STEP_M, RLSBroyden
from .config import LawConfig

#: Broyden: a period whose commanded motion (its rotation scaled by the points' RMS distance
#: from the tool origin) is below this [m] does not update (its feature change is the
#: measurement noise's, not the motion's).
BROYDEN_MIN_STEP = MIN_STEP_M


class ImageJacobian:
    r"""The (4m, 6) image Jacobian of a law's cycle, in the mode its configuration names.

    'current': true depths and pose from the kinematics; 'desired': at the goal pose,
    estimated once per goal from the goal images by triangulation; 'estimated': at a pose
    re-estimated every cycle from the measured images alone (triangulation for stereo laws,
    planar PnP in the law's camera for monocular ones); 'mean': (J(s) + J(s*)) / 2, the
    mean of the 'current' and 'desired' ones (ViSP's MEAN interaction matrix); 'broyden':
    estimated online from the motion, the paper's weak-calibration premise: started from a
    rough model (the 'desired' Jacobian with every depth multiplied by
    ``config.broyden_depth_factor``, i.e. divided by it, since each point's rows scale as
    1/Z) and corrected every cycle by Hosoda and Asada's recursive-least-squares Broyden
    update (:class:`~constrained_servo.controller.broyden.RLSBroyden`, forgetting factor
    :data:`~constrained_servo.controller.broyden.FORGETTING`) from the measured feature
    change over the last period and the screw commanded then (:meth:`commanded`),
    :math:`\Delta x = T_{k-1}\, dt`, its rotation weighed by the control points' RMS
    distance from the tool origin (consistent units). A cycle with lost points, or after a
    motion below :data:`BROYDEN_MIN_STEP` [m, scaled], does not update.
    """

    def __init__(self, config: LawConfig) -> None:
        self.config = config
        self._camera = camera_of(config.law)  # a monocular law's pose: in its camera
        self._desired_key: bytes | None = None
        self._desired_J: FloatArray | None = None
        self._rls: RLSBroyden | None = None
        self._last_s: FloatArray | None = None
        self._last_dx: FloatArray | None = None
        self.broyden_updates = 0
        """Recursive-least-squares updates applied since the last :meth:`reset`."""

    def reset(self) -> None:
        """A new episode: the online estimate starts again from its rough model."""
        self._rls = None
        self._last_s = self._last_dx = None
        self.broyden_updates = 0

    @property
    def _broyden_J(self) -> FloatArray | None:
        """The online estimate (None before the first cycle of an episode)."""
        return None if self._rls is None else self._rls.J

    def commanded(self, screw: FloatArray, visible: NDArray[np.bool_] | None = None) -> None:
        """The screw [m/s, rad/s] this cycle commanded (held for one period): what the next
        cycle's Broyden update divides the feature change by. A no-op in the other modes."""
        if self.config.jacobian_mode == "broyden":
            self._last_dx = None if visible is not None else screw * self.config.dt

    def __call__(
        self,
        kin: KinematicState,
        s: FloatArray,
        s_goal: FloatArray,
        visible: NDArray[np.bool_] | None = None,
    ) -> FloatArray:
        """The Jacobian at this cycle (``kin`` updated at q).

        Args:
            kin: The arm's kinematics at this cycle's q.
            s: (4m,) measured features [px] (finite; lost points filled with any finite value).
            s_goal: (4m,) goal features [px].
            visible: (m,) mask of the measured points, or None for all of them. The pose of
                the 'estimated' mode comes from the visible points only; depths are checked
                for the visible points only.
        """
        cfg = self.config
        mode = cfg.jacobian_mode
        if mode != "current":
            # the Jacobian comes from elsewhere, but a point behind a camera must still stop
            # the law: its mirrored features would be obeyed at full speed
            p = kin.points_world(cfg.points_tool)
            cfg.rig.features(p if visible is None else p[visible], check=True)
        if mode == "desired":
            return self._desired(s_goal)
        if mode == "estimated":
            return self.at_pose(self._estimate_pose(s, visible))
        if mode == "broyden":
            return self._broyden(s, s_goal, visible)
        if mode == "mean":
            return 0.5 * (self._current(kin, visible) + self._desired(s_goal))
        return self._current(kin, visible)

    def _current(self, kin: KinematicState, visible: NDArray[np.bool_] | None) -> FloatArray:
        cfg = self.config
        p = kin.points_world(cfg.points_tool)
        fj = cfg.rig.features_and_jacobian(p, kin.tool_position, check=visible is None)
        if visible is not None and not np.min(fj.depths[:, visible], initial=np.inf) > MIN_DEPTH:
            check_depths(np.where(visible, fj.depths, 1.0))
        return fj.jacobian

    def at_pose(self, world_T_tool: pin.SE3) -> FloatArray:
        """The Jacobian with the tool at ``world_T_tool``."""
        p = self.config.points_tool @ world_T_tool.rotation.T + world_T_tool.translation
        return self.config.rig.features_and_jacobian(p, world_T_tool.translation).jacobian

    def _estimate_pose(self, s: FloatArray, visible: NDArray[np.bool_] | None) -> pin.SE3:
        pts, rig = self.config.points_tool, self.config.rig
        if visible is not None:
            s = s.reshape(-1, 4)[visible].reshape(-1)
            pts = pts[visible]
        try:
            if self._camera is None:
                return estimate_tool_pose(rig, s, pts)
            uv = s[camera_rows(self._camera, len(pts))].reshape(-1, 2)
            return estimate_tool_pose_monocular(rig.camera(self._camera), uv, pts)
        except ShapeError as e:  # too few points for the estimator
            raise PoseEstimationError(f"tool pose not estimable from the images: {e}") from e

    def _desired(self, s_goal: FloatArray) -> FloatArray:
        key = s_goal.tobytes()
        if key != self._desired_key or self._desired_J is None:
            cfg = self.config
            self._desired_J = self.at_pose(estimate_tool_pose(cfg.rig, s_goal, cfg.points_tool))
            self._desired_key = key
        return self._desired_J

    def _broyden(
        self, s: FloatArray, s_goal: FloatArray, visible: NDArray[np.bool_] | None
    ) -> FloatArray:
        rls = self._rls
        if rls is None:
            pts = self.config.points_tool
            length = float(np.sqrt(np.mean(np.sum(pts * pts, axis=1))))
            rls = self._rls = RLSBroyden(
                self._desired(s_goal) / self.config.broyden_depth_factor,
                length if length > 1e-3 else 1e-3,
                min_step_m=BROYDEN_MIN_STEP,
            )
        elif visible is None and self._last_s is not None and self._last_dx is not None:
            if rls.update(self._last_dx, s - self._last_s):
                self.broyden_updates += 1
        self._last_s = None if visible is not None else s.copy()
        self._last_dx = None
        J = rls.J
        return J
