"""The meshcat scene: robot, stereo rig as frusta, control points, paths, image-plane views.

Node layout (under meshcat's ``/meshcat``)::

    constrained_servo/robot/visuals/<geometry>     robot meshes (one law drives them)
    constrained_servo/cameras/<cam>                world_T_camera; children in the optical frame
        frustum, image_plane, border                the viewing pyramid cut at the image depth
        goal                                        '+' marks at the goal pixels
        epipolar                                    epipolar lines of the selected goal point
        image/<law>/trajectory                     image trajectories of the law's points
        image/<law>/points/<i>                     current image of point i (animated)
    constrained_servo/goal/points/<i>              goal positions of the control points
    constrained_servo/laws/<law>/tool_path         3D path of the tool origin
    constrained_servo/laws/<law>/point_paths       3D paths of the control points
    constrained_servo/laws/<law>/points/<i>        current control point i (animated)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from ..camera import Camera
from ..exceptions import InvalidInputError
from ..kinematics import KinematicState
from ..robot import RobotSetup
from ..stereo import CAMERA_NAMES
from . import geometry as geo
from ._meshcat import meshcat, mg, mtf

FloatArray = NDArray[np.float64]
Transforms = dict[str, FloatArray]

ROOT = "constrained_servo"
ROBOT = f"{ROOT}/robot"
#: Colours (0xRRGGBB) of the laws; other names get :data:`EXTRA_COLORS` in turn.
LAW_COLORS: dict[str, int] = {
    "left": 0x1F77B4,
    "right": 0xFF7F0E,
    "stereo": 0x2CA02C,
    "constrained": 0xD62728,
    "qp": 0x9467BD,
}
EXTRA_COLORS = (0x8C564B, 0xE377C2, 0x17BECF, 0xBCBD22, 0x7F7F7F)
GOAL_COLOR = 0x111111
CAMERA_COLORS: dict[str, int] = {"left": 0x0B3D91, "right": 0x7A1F9E}
IMAGE_PLANE_COLOR = 0xF4F4F0


def camera_path(camera: str) -> str:
    """Node of a camera (its transform is ``world_T_camera``)."""
    return f"{ROOT}/cameras/{camera}"


def law_path(law: str) -> str:
    """Node of a law's 3D drawings."""
    return f"{ROOT}/laws/{law}"


def image_law_path(camera: str, law: str) -> str:
    """Node of a law's drawings on a camera's image plane."""
    return f"{camera_path(camera)}/image/{law}"


def law_colors(laws: Sequence[str]) -> dict[str, int]:
    """A distinct colour (0xRRGGBB) for each law name."""
    out: dict[str, int] = {}
    extra = iter(EXTRA_COLORS * (1 + len(laws) // len(EXTRA_COLORS)))
    for name in laws:
        out[name] = LAW_COLORS.get(name) or next(extra)
    return out


def css_color(color: int) -> str:
    """'#rrggbb' of a 0xRRGGBB colour."""
    return f"#{color:06x}"


def _points(p: ArrayLike) -> mg.PointsGeometry:
    return mg.PointsGeometry(np.asarray(p, dtype=np.float32).reshape(-1, 3).T)


def _translation(p: ArrayLike) -> FloatArray:
    return np.asarray(mtf.translation_matrix(np.asarray(p, dtype=np.float64)), dtype=np.float64)


class SceneBuilder:
    """Draws one robot setup into a meshcat visualizer (live window or recording).

    Args:
        vis: A ``meshcat.Visualizer``.
        setup: The robot setup (model, tool, points, rig).
        image_depth: Distance of the drawn image planes from the optical centres [m].
        marker_radius: Radius of the control-point spheres [m].
    """

    def __init__(
        self,
        vis: meshcat.Visualizer,
        setup: RobotSetup,
        image_depth: float = 0.3,
        marker_radius: float = 0.008,
    ) -> None:
        self.vis = vis
        self.setup = setup
        self.image_depth = geo.check_depth(image_depth)
        self.marker_radius = float(marker_radius)
        self.kin = KinematicState(setup.model, setup.tool_frame)
        self._visual: pin.GeometryModel | None = None
        self._visual_data: pin.GeometryData | None = None
        self._data = setup.model.createData()
        # Image markers sit slightly in front of the plane so they are not hidden by it.
        self._mark_depth = self.image_depth * 0.995
        self._line_depth = self.image_depth * 0.997

    @property
    def cameras(self) -> dict[str, Camera]:
        """The rig's cameras by name."""
        return {name: self.setup.rig.camera(name) for name in CAMERA_NAMES}

    # -- robot ------------------------------------------------------------------------
    def add_robot(self, visual_model: pin.GeometryModel | None = None) -> None:
        """Load the robot's visual meshes under :data:`ROBOT` (via pinocchio's MeshcatVisualizer)."""
        from pinocchio.visualize import MeshcatVisualizer

        visual = self.setup.load_visual_model() if visual_model is None else visual_model
        viz = MeshcatVisualizer(self.setup.model, None, visual)
        viz.initViewer(viewer=self.vis)
        viz.loadViewerModel(rootNodeName=ROBOT)
        self._visual = visual
        self._visual_data = pin.GeometryData(visual)

    def robot_transforms(self, q: ArrayLike) -> Transforms:
        """Node transforms (4x4) placing the robot meshes at configuration ``q`` [rad]."""
        if self._visual is None or self._visual_data is None:
            return {}
        qa = self.kin.check_configuration(q)
        pin.forwardKinematics(self.setup.model, self._data, qa)
        pin.updateGeometryPlacements(self.setup.model, self._data, self._visual, self._visual_data)
        out: Transforms = {}
        for i, obj in enumerate(self._visual.geometryObjects):
            T = self._visual_data.oMg[i].homogeneous @ np.diag([*obj.meshScale, 1.0])
            out[f"{ROBOT}/visuals/{obj.name}"] = T
        return out

    # -- cameras ----------------------------------------------------------------------
    def add_cameras(self) -> None:
        """Both cameras: frustum, translucent image plane and its border, in the optical frame."""
        for name, cam in self.cameras.items():
            node = self.vis[camera_path(name)]
            node.set_transform(cam.world_T_camera)
            color = CAMERA_COLORS.get(name, 0x333333)
            segs = geo.frustum_segments(cam, self.image_depth)
            node["frustum"].set_object(
                mg.LineSegments(_points(segs), mg.LineBasicMaterial(color=color))
            )
            verts, faces = geo.image_plane_triangles(cam, self.image_depth)
            node["image_plane"].set_object(
                mg.TriangularMeshGeometry(verts, faces),
                mg.MeshBasicMaterial(color=IMAGE_PLANE_COLOR, opacity=0.55, transparent=True,
                                     side=2),
            )

    # -- goal -------------------------------------------------------------------------
    def add_goal(
        self,
        goal_points_world: ArrayLike,
        goal_features: ArrayLike,
        epipolar_point: int | None = 0,
    ) -> None:
        """Goal positions (black cubes), goal pixels ('+' on each image plane), epipolar lines.

        Args:
            goal_points_world: (m, 3) goal positions of the control points [m].
            goal_features: (4m,) goal features [px].
            epipolar_point: Draw the epipolar lines of this goal point (None: none).
        """
        gp = np.asarray(goal_points_world, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(goal_features, dtype=np.float64).reshape(-1, 2, 2)  # (m, cam, uv)
        if len(s) != len(gp):
            raise InvalidInputError(f"{len(gp)} goal points but {len(s)} goal feature blocks")
        size = 1.6 * self.marker_radius
        for i, p in enumerate(gp):
            n = self.vis[f"{ROOT}/goal/points/{i}"]
            n.set_object(mg.Box([size, size, size]), mg.MeshLambertMaterial(color=GOAL_COLOR))
            n.set_transform(_translation(p))
        for c, (name, cam) in enumerate(self.cameras.items()):
            node = self.vis[camera_path(name)]
            crosses = geo.cross_segments(cam, s[:, c], self._mark_depth, half_px=9.0)
            node["goal"].set_object(
                mg.LineSegments(_points(crosses), mg.LineBasicMaterial(color=GOAL_COLOR))
            )
        if epipolar_point is not None:
            self.add_epipolar_lines(s[int(epipolar_point), 0], s[int(epipolar_point), 1])

    def add_epipolar_lines(self, left_px: ArrayLike, right_px: ArrayLike) -> None:
        """On each image plane, the epipolar line of the other camera's pixel [px]."""
        lines = geo.epipolar_lines(self.setup.rig.F, left_px, right_px)
        for (name, cam), line in zip(self.cameras.items(), lines):
            ends = geo.clip_line_to_image(line, cam.width, cam.height)
            if ends is None:
                continue
            pts = geo.back_project(cam, ends, self._line_depth)
            self.vis[camera_path(name)]["epipolar"].set_object(
                mg.LineSegments(_points(pts), mg.LineBasicMaterial(color=0x888888))
            )

    # -- a law's run ------------------------------------------------------------------
    def add_law(
        self,
        law: str,
        color: int,
        points_world: ArrayLike,
        tool_position: ArrayLike,
        features: ArrayLike,
    ) -> None:
        """Static paths of one run plus its (movable) current markers.

        Args:
            law: Law name (node name).
            color: 0xRRGGBB.
            points_world: (n, m, 3) control points over time [m].
            tool_position: (n, 3) tool origin over time [m].
            features: (n, 4m) features over time [px].
        """
        pw = np.asarray(points_world, dtype=np.float64)
        n, m = pw.shape[:2]
        s = np.asarray(features, dtype=np.float64).reshape(n, m, 2, 2)
        line = mg.LineBasicMaterial(color=color)
        node = self.vis[law_path(law)]
        node["tool_path"].set_object(mg.Line(_points(tool_position), line))
        segs = np.concatenate([geo.polyline_segments(pw[:, i]) for i in range(m)])
        node["point_paths"].set_object(mg.LineSegments(_points(segs), line))
        sphere = mg.Sphere(self.marker_radius)
        for i in range(m):
            node[f"points/{i}"].set_object(sphere, mg.MeshLambertMaterial(color=color))
        for c, (name, cam) in enumerate(self.cameras.items()):
            inode = self.vis[image_law_path(name, law)]
            traj = [geo.back_project(cam, s[:, i, c], self._line_depth) for i in range(m)]
            segs = np.concatenate([geo.polyline_segments(t) for t in traj])
            inode["trajectory"].set_object(mg.LineSegments(_points(segs), line))
            r = self._image_marker_radius(cam)
            for i in range(m):
                inode[f"points/{i}"].set_object(mg.Sphere(r), mg.MeshBasicMaterial(color=color))
        self.set_transforms(self.law_transforms(law, pw[0], s[0].reshape(-1)))

    def _image_marker_radius(self, cam: Camera) -> float:
        """About 4 px on the image plane [m]."""
        return 4.0 * self.image_depth / float(cam.K[0, 0])

    def law_transforms(self, law: str, points_world: ArrayLike, features: ArrayLike) -> Transforms:
        """Transforms of a law's current markers: 3D points and their images [m]."""
        pw = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(features, dtype=np.float64).reshape(-1, 2, 2)
        out: Transforms = {}
        for i, p in enumerate(pw):
            out[f"{law_path(law)}/points/{i}"] = _translation(p)
        for c, (name, cam) in enumerate(self.cameras.items()):
            pc = geo.back_project(cam, s[:, c], self._mark_depth)
            for i, p in enumerate(pc):
                out[f"{image_law_path(name, law)}/points/{i}"] = _translation(p)
        return out

    def set_transforms(self, transforms: Transforms) -> None:
        """Apply node transforms now."""
        for path, T in transforms.items():
            self.vis[path].set_transform(T)

    # -- view -------------------------------------------------------------------------
    def set_view(self, target: ArrayLike | None = None, eye: ArrayLike | None = None) -> None:
        """Place meshcat's orbit camera at ``eye`` [m] looking at ``target`` [m] (world).

        Defaults: between the robot base and the rig, from the side, so that the robot, both
        frusta and their image planes are in view.
        """
        cams = list(self.cameras.values())
        rig_center = np.mean([c.center for c in cams], axis=0)
        if target is None:
            target = 0.5 * rig_center + 0.5 * np.array([0.25, 0.0, 0.45])
        t = np.asarray(target, dtype=np.float64)
        if eye is None:
            forward = rig_center - np.array([0.0, 0.0, rig_center[2]])
            side = np.cross([0.0, 0.0, 1.0], forward)
            side /= max(np.linalg.norm(side), 1e-9)
            eye = t + 1.9 * side + np.array([0.35, 0.0, 0.55])
        e = np.asarray(eye, dtype=np.float64) - t
        self.vis["/Cameras/default"].set_transform(_translation(t))
        # meshcat's camera node is rotated +90 deg about x (three.js is y-up): world (x, y, z)
        # is (x, z, -y) in the camera's parent frame.
        self.vis["/Cameras/default/rotated/<object>"].set_property(
            "position", [float(e[0]), float(e[2]), float(-e[1])]
        )

    def hide_grid(self) -> None:
        """Hide meshcat's default ground grid (keeps the screenshot uncluttered)."""
        self.vis["/Grid"].set_property("visible", False)
