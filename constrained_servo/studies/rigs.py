"""Stereo rig placements around the robot, generated deterministically from a seed.

A rig looks at the workspace centre (the centroid of the control points at the start
and goal) from a viewpoint at ``distance`` along a direction of azimuth/elevation drawn
uniformly; its two cameras sit ``baseline`` apart along the rig's horizontal axis and
both verge on the target. Placements where a control point leaves an image, or where
the tool plate is seen nearly edge-on, are rejected and redrawn.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial.transform import Rotation

from .._types import FloatArray
from ..exceptions import InvalidInputError
from ..geometry.camera import Camera, look_at
from ..geometry.stereo import StereoRig
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup


@dataclass(frozen=True)
class RigGeometry:
    """How rigs are placed around the robot.

    Attributes:
        distance_m: Distance from the rig centre to the workspace centre [m].
        baseline_m: Distance between the two optical centres [m].
        azimuth_deg: Range of the viewing azimuth about the base z axis, 0 = in front (+x) [deg].
        elevation_deg: Range of the viewing elevation above the horizontal [deg].
        fov_deg: Horizontal field of view of both cameras [deg].
        width: Image width [px].
        height: Image height [px].
        target_jitter_m: Half-range of a uniform jitter of the aim point [m].
        margin_px: Every control point must stay this far inside both images [px].
        min_plate_cos: Minimum |cos| between the plate normal and each line of sight [-].
    """

    distance_m: float = 1.0
    baseline_m: float = 0.5
    azimuth_deg: tuple[float, float] = (-90.0, 90.0)
    elevation_deg: tuple[float, float] = (20.0, 65.0)
    fov_deg: float = 45.0
    width: int = 640
    height: int = 480
    target_jitter_m: float = 0.03
    margin_px: float = 20.0
    min_plate_cos: float = 0.3

    def describe(self) -> str:
        """One line for reports."""
        return (
            f"distance {self.distance_m:g} m, baseline {self.baseline_m:g} m, azimuth "
            f"{self.azimuth_deg[0]:g}..{self.azimuth_deg[1]:g} deg, elevation "
            f"{self.elevation_deg[0]:g}..{self.elevation_deg[1]:g} deg, {self.width}x{self.height} "
            "px, "
            f"hfov {self.fov_deg:g} deg (f = "
            f"{0.5 * self.width / np.tan(np.radians(self.fov_deg) / 2):.0f} px)"
        )


class RigPlacement(NamedTuple):
    """One rig position P_i."""

    rig: StereoRig
    azimuth_deg: float
    """Viewing azimuth [deg]."""
    elevation_deg: float
    """Viewing elevation [deg]."""
    target: FloatArray
    """(3,) aim point of both cameras [m]."""


class WorkspaceView(NamedTuple):
    """The control points at the start and goal, and the plate normals there."""

    points: FloatArray
    """(k m, 3) control points at the k configurations [m]."""
    normals: FloatArray
    """(k, 3) unit normal of the tool plate (tool z axis) at each configuration."""
    centre: FloatArray
    """(3,) centroid of ``points`` [m]."""


def workspace_view(
    setup: RobotSetup,
    q_start: FloatArray | None = None,
    q_goal: FloatArray | None = None,
    configurations: Sequence[FloatArray] = (),
) -> WorkspaceView:
    """Control points and plate normals at the start, the goal and ``configurations`` [rad]."""
    kin = KinematicState(setup.model, setup.tool_frame)
    pts, normals = [], []
    for q in (
        setup.q_start if q_start is None else q_start,
        setup.q_goal if q_goal is None else q_goal,
        *configurations,
    ):
        kin.update(q)
        pts.append(kin.points_world(setup.points_tool))
        normals.append(kin.tool_rotation[:, 2].copy())
    p = np.vstack(pts)
    return WorkspaceView(p, np.array(normals), p.mean(axis=0))


def rig_at(
    target: FloatArray,
    distance_m: float,
    baseline_m: float,
    azimuth_deg: float,
    elevation_deg: float,
    geometry: RigGeometry,
) -> StereoRig:
    """A verging rig centred ``distance_m`` from ``target`` in the given direction.

    The left camera is the one on the image-left side of the rig (its x axis points
    toward the right camera).
    """
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    centre = target + distance_m * direction
    forward = -direction
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    cams = []
    for sign in (-0.5, 0.5):
        eye = centre + sign * baseline_m * right
        cams.append(
            Camera.from_fov(
                geometry.fov_deg,
                geometry.width,
                geometry.height,
                look_at(eye, target, (0.0, 0.0, 1.0)),
            )
        )
    return StereoRig(cams[0], cams[1])


def placement_ok(rig: StereoRig, view: WorkspaceView, geometry: RigGeometry) -> bool:
    """Whether every point is well inside both images and the plate is not seen edge-on."""
    for cam in (rig.left, rig.right):
        if not np.all(cam.visible(view.points, geometry.margin_px)):
            return False
        for k, n in enumerate(view.normals):
            m = len(view.points) // len(view.normals)
            sight = view.points[k * m : (k + 1) * m].mean(axis=0) - cam.center
            if abs(n @ sight) / np.linalg.norm(sight) < geometry.min_plate_cos:
                return False
    return True


def generate_rigs(
    setup: RobotSetup,
    n: int,
    seed: int,
    geometry: RigGeometry | None = None,
    max_tries: int = 200,
    configurations: Sequence[FloatArray] = (),
) -> list[RigPlacement]:
    """``n`` rig positions around ``setup``'s robot, the same for the same ``seed``.

    The points must be visible at the start, the goal and any extra ``configurations``
    [rad]; the aim point is the centroid of the start and goal points either way.

    Raises:
        InvalidInputError: if ``n`` < 1, or if no valid placement is found in
            ``max_tries`` draws for some position (geometry too tight).
    """
    if n < 1:
        raise InvalidInputError(f"the number of rig positions must be >= 1, got {n}")
    geo = geometry or RigGeometry()
    view = workspace_view(setup, configurations=configurations)
    centre = workspace_view(setup).centre
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x51A6]))
    out: list[RigPlacement] = []
    for i in range(n):
        for _ in range(max_tries):
            az = rng.uniform(*geo.azimuth_deg)
            el = rng.uniform(*geo.elevation_deg)
            target = centre + rng.uniform(-1.0, 1.0, 3) * geo.target_jitter_m
            rig = rig_at(target, geo.distance_m, geo.baseline_m, az, el, geo)
            if placement_ok(rig, view, geo):
                out.append(RigPlacement(rig, float(az), float(el), target))
                break
        else:
            raise InvalidInputError(
                f"no valid rig placement for position {i} in {max_tries} draws with "
                f"{geo.describe()}"
            )
    return out


def with_rig(setup: RobotSetup, rig: StereoRig) -> RobotSetup:
    """``setup`` with its stereo rig replaced."""
    return dataclasses.replace(setup, rig=rig)


def perturb_rig(
    rig: StereoRig, rotation_deg: float, translation_m: float, rng: np.random.Generator
) -> StereoRig:
    """The rig as a miscalibrated controller believes it: the right camera's extrinsics
    off by a random rotation of ``rotation_deg`` [deg] and a random shift of
    ``translation_m`` [m] (directions uniform); the left camera exact."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    shift = rng.normal(size=3)
    shift /= np.linalg.norm(shift)
    cam = rig.right
    T = cam.world_T_camera.copy()
    T[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.radians(rotation_deg) * axis).as_matrix()
    T[:3, 3] = T[:3, 3] + translation_m * shift
    return StereoRig(rig.left, Camera(cam.K, T, cam.width, cam.height))
