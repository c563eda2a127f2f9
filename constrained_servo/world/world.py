"""The simulated world: a MuJoCo arm that tracks commanded joint velocities, and two cameras.

The world is what a real robot and real cameras would be: a controller reads only its joint
encoders (:attr:`MujocoWorld.q`) and its images (:meth:`MujocoWorld.render`).
:meth:`MujocoWorld.tool_pose` and :meth:`MujocoWorld.points_world` give the true state, for
metrics only.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import non_negative, positive, positive_int
from .._types import FloatArray
from ..exceptions import NonFiniteError, ShapeError, WorldError
from ..geometry.stereo import StereoRig
from ..robot.joints import angles_of, configuration_of
from ..robot.setup import RobotSetup
from ..robot.target import TargetMotion, TargetSpec, static_motion
from ._gl import make_renderer, mujoco
from .lens import LensRemap, lens_remap
from .model import CAMERA_NAMES, build_spec, tool_parent
from .plate import Plate, tag_plate
from .target import TARGET_BODY, add_target, mocap_pose


class StereoFrame(NamedTuple):
    """One stereo image pair."""

    left: NDArray[np.uint8]
    """(H, W, 3) RGB image of the left camera."""
    right: NDArray[np.uint8]
    """(H, W, 3) RGB image of the right camera."""
    time_s: float
    """Simulated time at the middle of the exposure [s]."""


@dataclass(frozen=True)
class WorldOptions:
    """How the world renders.

    Args:
        noise_std: Standard deviation of the additive Gaussian sensor noise [grey levels,
            0..255], the same for the three channels, then rounded and clipped to uint8.
            0 renders noise-free images.
        seed: Seed of the noise generator.
        exposure_s: Exposure time [s]; > 0 averages ``blur_samples`` sub-frames rendered at
            evenly spaced instants over the exposure, integrating the dynamics (motion blur).
            The exposure ends at the time of the call (rendering advances no time): the world
            keeps the states of the last exposure, one per physics step.
        blur_samples: Sub-frames per exposure (used when ``exposure_s > 0``).
        floor: Render a floor (visual only, never in contact).
        light: Brightness of the scene's lights, a factor of the default (1): below 1 a dim
            scene (lower contrast, so the sensor noise weighs more), above 1 a bright one
            (saturation).
    """

    noise_std: float = 0.0
    seed: int = 0
    exposure_s: float = 0.0
    blur_samples: int = 4
    floor: bool = True
    light: float = 1.0

    def __post_init__(self) -> None:
        positive(self.light, "light [-] (a brightness factor)")
        non_negative(self.noise_std, "noise_std [grey levels]")
        non_negative(self.exposure_s, "exposure_s [s]")
        positive_int(self.blur_samples, "blur_samples")


class MujocoWorld:
    """A MuJoCo arm tracking commanded joint velocities, seen by a stereo rig.

    Args:
        setup: The robot setup (URDF, tool frame, points, ``[world]`` parameters).
        rig: The true rig the world renders with (default ``setup.rig``). A camera with lens
            distortion is rendered through its lens (:mod:`constrained_servo.world.lens`).
        options: Rendering options.
        plate: The plate on the tool (default :func:`tag_plate` of the setup).
        target: A tagged target to place in the scene (a mocap body, see
            :mod:`constrained_servo.world.target`), or None.
        motion: How the target moves (default: it stays at ``target.world_T_target``); its
            ``start`` is the pose at time 0.

    Raises:
        WorldError: If MuJoCo cannot build the model.
        RobotDataNotFoundError: If a mesh of the URDF does not exist.
        RenderError: If no offscreen OpenGL context can be created.
    """

    def __init__(
        self,
        setup: RobotSetup,
        rig: StereoRig | None = None,
        options: WorldOptions | None = None,
        plate: Plate | None = None,
        target: TargetSpec | None = None,
        motion: TargetMotion | None = None,
    ) -> None:
        self.setup = setup
        self.rig = setup.rig if rig is None else rig
        self.options = WorldOptions() if options is None else options
        self.plate = tag_plate(setup) if plate is None else plate
        self.target = target
        self.motion: TargetMotion | None = None
        if target is not None:
            self.motion = static_motion(target.world_T_target) if motion is None else motion
        # Distorting cameras: MuJoCo renders a padded pinhole image, remapped through the lens.
        self._lenses: list[LensRemap | None] = [
            lens_remap(c) for c in (self.rig.left, self.rig.right)
        ]
        self._render_cams = [
            c if lens is None else lens.render_camera
            for c, lens in zip((self.rig.left, self.rig.right), self._lenses)
        ]
        render_rig = self.rig if not any(self._lenses) else StereoRig(*self._render_cams)
        spec = build_spec(
            setup, render_rig, self.plate, floor=self.options.floor, light=self.options.light
        )
        if target is not None:
            add_target(spec, target)
        try:
            self.model = spec.compile()
        except Exception as e:  # noqa: BLE001 -- MuJoCo reports mesh and model errors alike
            raise WorldError(f"MuJoCo cannot compile the model of {setup.name!r}: {e}") from e
        self.data = mujoco.MjData(self.model)
        self._mocap = (
            -1 if target is None else int(self.model.body_mocapid[self.model.body(TARGET_BODY).id])
        )
        self.nq, self.nv = setup.model.nq, setup.model.nv
        self._check_joints()
        self._qadr = np.array(
            [self.model.jnt_qposadr[self.model.joint(n).id] for n in setup.joint_names]
        )
        self._dadr = np.array(
            [self.model.jnt_dofadr[self.model.joint(n).id] for n in setup.joint_names]
        )
        joint_name, joint_T_tool = tool_parent(setup)
        self._tool_body = (
            0 if joint_name is None else int(self.model.jnt_bodyid[self.model.joint(joint_name).id])
        )
        self._body_T_tool = joint_T_tool
        self._points_tool = np.array(setup.points_tool, float)
        self._rng = np.random.default_rng(self.options.seed)
        self._cam_ids = [self.model.camera(n).id for n in CAMERA_NAMES]
        sizes = {(c.width, c.height) for c in self._render_cams}
        self._renderers: dict[tuple[int, int], Any] = {
            (w, h): make_renderer(self.model, h, w) for w, h in sorted(sizes)
        }
        self._qdot_cmd = np.zeros(self.nv)
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self._history: deque[FloatArray] | None = None
        if self.options.exposure_s > 0 and self.options.blur_samples > 1:
            self._history = deque(
                maxlen=int(np.ceil(self.options.exposure_s / self.physics_dt)) + 1
            )
        self.reset(setup.q_start)

    # -- state ------------------------------------------------------------------------------
    def _check_joints(self) -> None:
        names = self.setup.joint_names
        mj_names = [self.model.joint(j).name for j in range(self.model.njnt)]
        # MuJoCo's hinge holds a continuous joint's angle (nq = 1), Pinocchio its (cos, sin)
        if mj_names != names or self.model.nv != self.nv or self.model.nq != self.nv:
            raise WorldError(
                f"MuJoCo joints {mj_names} (nq={self.model.nq}) differ from Pinocchio's {names} "
                f"(nq={self.nq})"
            )

    def reset(self, q: ArrayLike) -> None:
        """Joint positions ``q`` [rad], zero velocities, servo references at q, time 0."""
        q = angles_of(self.setup.model, self._vector(q, self.nq, "q"))
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._qadr] = q
        # The integrated-velocity actuators' activations are the position references.
        self.data.act[:] = q
        self._qdot_cmd = np.zeros(self.nv)
        self.data.ctrl[:] = 0.0
        self._place_target()
        mujoco.mj_forward(self.model, self.data)
        if self._history is not None:
            self._history.clear()
            self._history.append(self._get_state())

    def command(self, qdot: ArrayLike) -> None:
        """Command joint velocities ``qdot`` (nv,) [rad/s], held until the next command."""
        qdot = self._vector(qdot, self.nv, "qdot")
        self._qdot_cmd = qdot
        self.data.ctrl[0::2] = qdot
        self.data.ctrl[1::2] = qdot

    def advance(self, duration: float) -> None:
        """Advance the physics by ``duration`` [s], rounded to whole physics steps."""
        duration = non_negative(float(duration), "duration [s]")
        n = int(round(duration / self.model.opt.timestep))
        if self._history is None:
            if n:
                mujoco.mj_step(self.model, self.data, nstep=n)
        else:  # motion blur needs the states of the last exposure
            for _ in range(n):
                mujoco.mj_step(self.model, self.data)
                self._place_target()
                self._history.append(self._get_state())
        self._place_target()
        # mj_step leaves poses of the step's start: bring them to the new joint positions.
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        if not np.all(np.isfinite(self.data.qpos)):
            raise WorldError("the simulation diverged (non-finite joint positions)")

    @property
    def q(self) -> FloatArray:
        """Joint encoder readings (nq,) [rad] (a copy; a continuous joint's hinge angle as
        Pinocchio's (cos, sin))."""
        return configuration_of(self.setup.model, self.data.qpos[self._qadr].copy())

    @property
    def qdot(self) -> FloatArray:
        """Joint velocities (nv,) [rad/s] (a copy; a tachometer reading)."""
        return self.data.qvel[self._dadr].copy()

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    @property
    def physics_dt(self) -> float:
        """Physics time step [s]."""
        return float(self.model.opt.timestep)

    def tool_pose(self) -> pin.SE3:
        """The true world_T_tool from MuJoCo's state (metrics only)."""
        b = self._tool_body
        world_T_body = pin.SE3(self.data.xmat[b].reshape(3, 3).copy(), self.data.xpos[b].copy())
        return world_T_body * self._body_T_tool

    def points_world(self) -> FloatArray:
        """The true control points in the world (m, 3) [m] (metrics only)."""
        T = self.tool_pose()
        return self._points_tool @ T.rotation.T + T.translation

    def target_pose(self, time_s: float | None = None) -> FloatArray:
        """The true world_T_target (4, 4) [m] now (or at ``time_s`` [s]); metrics only.

        Raises:
            WorldError: the world has no target.
        """
        if self.motion is None:
            raise WorldError("this world has no target (pass target= to MujocoWorld)")
        return self.motion.pose_at(self.time if time_s is None else float(time_s))

    def _place_target(self) -> None:
        """Move the target's mocap body to its pose at the world's time."""
        if self._mocap < 0 or self.motion is None:
            return
        pos, quat = mocap_pose(self.motion.pose_at(self.time))
        self.data.mocap_pos[self._mocap] = pos
        self.data.mocap_quat[self._mocap] = quat

    # -- images -----------------------------------------------------------------------------
    def _render_now(self) -> list[FloatArray | NDArray[np.uint8]]:
        images = []
        for cam_id, cam in zip(self._cam_ids, self._render_cams):
            r = self._renderers[(cam.width, cam.height)]
            r.update_scene(self.data, camera=cam_id)
            images.append(r.render())
        return images

    def render(self) -> StereoFrame:
        """Render both cameras: (H, W, 3) uint8 RGB images and the time of the frame."""
        opts = self.options
        if opts.exposure_s > 0 and opts.blur_samples > 1:
            images, t_mid = self._render_exposure()
        else:
            images, t_mid = self._render_now(), self.time
        out = []
        for img, lens in zip(images, self._lenses):
            if lens is not None:
                img = lens.apply(img)
            if opts.noise_std > 0:
                noisy = (
                    img.astype(np.float32)
                    + self._rng.normal(0.0, opts.noise_std, img.shape[:2])[:, :, None]
                )
                img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
            elif img.dtype != np.uint8:
                img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            out.append(img)
        return StereoFrame(out[0], out[1], t_mid)

    def _render_exposure(self) -> tuple[list[Any], float]:
        """Average sub-frames at evenly spaced instants of the exposure that ends now."""
        opts = self.options
        n = int(opts.blur_samples)
        if self._history is None:
            raise WorldError("motion blur needs the state history, which the world did not keep")
        history = list(self._history)
        dt = self.physics_dt
        now = self._get_state()
        acc: list[Any] = []
        try:
            for k in range(n):
                # Sub-frame k shows the instant (k + 1/2)/n of the exposure.
                back = int(round(opts.exposure_s * (n - k - 0.5) / n / dt))
                state = history[max(len(history) - 1 - back, 0)]
                mujoco.mj_setState(self.model, self.data, state, self._state_spec)
                self._place_target()
                mujoco.mj_kinematics(self.model, self.data)
                mujoco.mj_camlight(self.model, self.data)
                imgs = self._render_now()
                acc = (
                    [i.astype(np.float32) for i in imgs]
                    if not acc
                    else [a + i for a, i in zip(acc, imgs)]
                )
        finally:
            mujoco.mj_setState(self.model, self.data, now, self._state_spec)
            self._place_target()
            mujoco.mj_forward(self.model, self.data)
        return [a / n for a in acc], self.time - 0.5 * opts.exposure_s

    def _get_state(self) -> FloatArray:
        state = np.empty(mujoco.mj_stateSize(self.model, self._state_spec))
        mujoco.mj_getState(self.model, self.data, state, self._state_spec)
        return state

    # -- helpers ----------------------------------------------------------------------------
    @staticmethod
    def _vector(v: ArrayLike, n: int, name: str) -> FloatArray:
        arr = np.asarray(v, dtype=float)
        if arr.shape != (n,):
            raise ShapeError(f"{name} must have shape ({n},), got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise NonFiniteError(f"{name} must be finite, got {arr.tolist()}")
        return arr.copy()

    def close(self) -> None:
        """Free the OpenGL contexts."""
        for r in self._renderers.values():
            r.close()
        self._renderers = {}

    def __enter__(self) -> MujocoWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
