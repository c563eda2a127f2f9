"""The meshcat scene: robot, stereo rig as frusta, control points, paths, image-plane views.

Node layout (under meshcat's ``/meshcat``; the root ``constrained_servo`` is the world frame
shifted by minus the view target, see :meth:`SceneBuilder.set_view`)::

    constrained_servo/robot/visuals/<geometry>     robot meshes (one law drives them)
    constrained_servo/cameras/<cam>                world_T_camera; children in the optical frame
        frustum, image_plane, border                the viewing pyramid cut at the image depth
        goal                                        '+' marks at the goal pixels
        epipolar                                    epipolar lines of the selected goal point
        image/<law>/trajectory                     image trajectories of the law's points
        image/<law>/points/<i>                     current image of point i (animated)
    constrained_servo/world/floor, world/axes/<x|y|z>  floor grid (z = 0) and world axes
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

from ..exceptions import InvalidInputError
from ..geometry.camera import Camera
from ..geometry.stereo import CAMERA_NAMES
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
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
#: A target's part in the replay, and its node (its transform: the target's pose).
TARGET_COLOR = 0xD08A2E
TARGET_NODE = f"{ROOT}/target"
CAMERA_COLORS: dict[str, int] = {"left": 0x0B3D91, "right": 0x7A1F9E}
IMAGE_PLANE_COLOR = 0xF4F4F0
#: Vertical field of view of meshcat's default view camera [deg].
VIEW_FOV_DEG = 75.0
#: Default view direction from the target: (toward the rig, sideways, up), normalised.
VIEW_DIRECTION = (0.8, 1.0, 0.5)
#: The default view's distance: this times the distance that just fits the framed points.
VIEW_MARGIN = 1.0
#: Radius around the tool's workspace that the default replay view frames at least [m].
WORKSPACE_RADIUS = 0.4
#: Floor grid spacing [m] and colour, world axes length [m].
FLOOR_SPACING = 0.1
FLOOR_COLOR = 0x8A93A3
AXIS_LENGTH = 0.25
BACKGROUND_TOP = (0.66, 0.71, 0.79)
BACKGROUND_BOTTOM = (0.36, 0.41, 0.50)
#: How robot meshes are embedded, see :meth:`SceneBuilder.add_robot`.
MESH_MODES = ("compact", "dae")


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


def _triangle_mesh(obj: pin.GeometryObject) -> mg.TriangularMeshGeometry | None:
    """The triangles of a geometry object's loaded mesh (coal BVH), or None if it has none."""
    geom = obj.geometry
    if not hasattr(geom, "tri_indices") or not hasattr(geom, "vertices"):
        return None
    vertices = np.asarray(geom.vertices(), dtype=np.float32)
    faces = np.array(
        [[t[0], t[1], t[2]] for t in (geom.tri_indices(i) for i in range(geom.num_tris))],
        dtype=np.uint32,
    )
    if len(vertices) == 0 or len(faces) == 0:
        return None
    return mg.TriangularMeshGeometry(vertices, faces)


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
        # Every frustum at one scale: the image planes all as wide as the left camera's at
        # image_depth, whatever each camera's focal length and image width.
        ref = self.setup.rig.left
        width_m = self.image_depth * ref.width / float(ref.K[0, 0])
        self.depths: dict[str, float] = {
            name: width_m * float(cam.K[0, 0]) / cam.width for name, cam in self.cameras.items()
        }
        self.marker_radius = float(marker_radius)
        self.kin = KinematicState(setup.model, setup.tool_frame)
        self._visual: pin.GeometryModel | None = None
        self._visual_data: pin.GeometryData | None = None
        self._data = setup.model.createData()
        self.view: tuple[FloatArray, FloatArray] | None = None

    @property
    def cameras(self) -> dict[str, Camera]:
        """The rig's cameras by name."""
        return {name: self.setup.rig.camera(name) for name in CAMERA_NAMES}

    # -- robot ------------------------------------------------------------------------
    def add_robot(
        self, meshes: str = "compact", visual_model: pin.GeometryModel | None = None
    ) -> None:
        """Load the robot's visual meshes under :data:`ROBOT`.

        Args:
            meshes: ``"compact"``: the visual meshes as binary triangle lists (small file, fast
                to load, one colour per link); ``"dae"``: the original Collada files through
                pinocchio's MeshcatVisualizer (their own colours; about 5x larger and slower).
            visual_model: The visual geometry; default ``setup.load_visual_model()``.
        """
        if meshes not in MESH_MODES:
            raise InvalidInputError(
                f"unknown meshes {meshes!r}; valid choices: {', '.join(MESH_MODES)}"
            )
        visual = self.setup.load_visual_model() if visual_model is None else visual_model
        if meshes == "dae":
            from pinocchio.visualize import MeshcatVisualizer

            viz = MeshcatVisualizer(self.setup.model, None, visual)
            viz.initViewer(viewer=self.vis)
            viz.loadViewerModel(rootNodeName=ROBOT)
        else:
            for obj in visual.geometryObjects:
                mesh = _triangle_mesh(obj)
                if mesh is None:
                    continue
                rgba = np.clip(np.asarray(obj.meshColor, dtype=np.float64), 0.0, 1.0)
                color = int(rgba[0] * 255) << 16 | int(rgba[1] * 255) << 8 | int(rgba[2] * 255)
                self.vis[f"{ROBOT}/visuals/{obj.name}"].set_object(
                    mesh, mg.MeshPhongMaterial(color=color, shininess=30.0)
                )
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
            segs = geo.frustum_segments(cam, self.depths[name])
            node["frustum"].set_object(
                mg.LineSegments(_points(segs), mg.LineBasicMaterial(color=color))
            )
            verts, faces = geo.image_plane_triangles(cam, self.depths[name])
            node["image_plane"].set_object(
                mg.TriangularMeshGeometry(verts, faces),
                mg.MeshBasicMaterial(
                    color=IMAGE_PLANE_COLOR, opacity=0.55, transparent=True, side=2
                ),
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
            crosses = geo.cross_segments(cam, s[:, c], self._mark_depth(name), half_px=9.0)
            node["goal"].set_object(
                mg.LineSegments(_points(crosses), mg.LineBasicMaterial(color=GOAL_COLOR))
            )
        if epipolar_point is not None:
            self.add_epipolar_lines(s[int(epipolar_point), 0], s[int(epipolar_point), 1])

    def add_target(self, size: ArrayLike, center: ArrayLike) -> str:
        """A target's part: a box of ``size`` [m] centred at ``center`` [m] of its frame, under
        the node :data:`TARGET_NODE` (whose transform is the target's pose); returns it."""
        node = self.vis[TARGET_NODE]
        box = node["part"]
        box.set_object(
            mg.Box(np.asarray(size, dtype=np.float64).tolist()),
            mg.MeshLambertMaterial(color=TARGET_COLOR),
        )
        box.set_transform(_translation(center))
        return TARGET_NODE

    def add_epipolar_lines(self, left_px: ArrayLike, right_px: ArrayLike) -> None:
        """On each image plane, the epipolar line of the other camera's pixel [px]."""
        lines = geo.epipolar_lines(self.setup.rig.F, left_px, right_px)
        for (name, cam), line in zip(self.cameras.items(), lines):
            ends = geo.clip_line_to_image(line, cam.width, cam.height)
            if ends is None:
                continue
            pts = geo.back_project(cam, ends, self._line_depth(name))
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
        """Static paths of one run plus its current markers, placed at the run's start.

        Args:
            law: Law name (node name).
            color: 0xRRGGBB.
            points_world: (n, m, 3) control points over time [m].
            tool_position: (n, 3) tool origin over time [m].
            features: (n, 4m) features over time [px].
        """
        pw = np.asarray(points_world, dtype=np.float64)
        self.add_law_markers(law, color, pw.shape[1])
        self.draw_law_paths(law, color, pw, tool_position, features)
        self.set_transforms(self.law_transforms(law, pw[0], np.asarray(features)[0]))

    def add_law_markers(self, law: str, color: int, m: int) -> None:
        """Spheres for the current control points of a law, in 3D and on both image planes."""
        sphere = mg.Sphere(self.marker_radius)
        node = self.vis[law_path(law)]
        for i in range(m):
            node[f"points/{i}"].set_object(sphere, mg.MeshLambertMaterial(color=color))
        for name, cam in self.cameras.items():
            inode = self.vis[image_law_path(name, law)]
            r = self._image_marker_radius(name, cam)
            for i in range(m):
                inode[f"points/{i}"].set_object(mg.Sphere(r), mg.MeshBasicMaterial(color=color))

    def draw_law_paths(
        self,
        law: str,
        color: int,
        points_world: ArrayLike,
        tool_position: ArrayLike,
        features: ArrayLike,
    ) -> None:
        """(Re)draw a law's tool and point paths in 3D and its image trajectories.

        Args:
            law: Law name (node name).
            color: 0xRRGGBB.
            points_world: (n, m, 3) control points over time [m], n >= 2.
            tool_position: (n, 3) tool origin over time [m].
            features: (n, 4m) features over time [px].
        """
        pw = np.asarray(points_world, dtype=np.float64)
        n, m = pw.shape[:2]
        if n < 2:
            return
        s = np.asarray(features, dtype=np.float64).reshape(n, m, 2, 2)
        line = mg.LineBasicMaterial(color=color)
        node = self.vis[law_path(law)]
        node["tool_path"].set_object(mg.Line(_points(tool_position), line))
        # Segments in time order (step, then point): the replay reveals them step by step.
        segs = geo.tracks_segments(pw)
        node["point_paths"].set_object(mg.LineSegments(_points(segs), line))
        for c, (name, cam) in enumerate(self.cameras.items()):
            traj = geo.back_project(cam, s[:, :, c].reshape(-1, 2), self._line_depth(name))
            segs = geo.tracks_segments(traj.reshape(n, m, 3))
            self.vis[image_law_path(name, law)]["trajectory"].set_object(
                mg.LineSegments(_points(segs), line)
            )

    def _image_marker_radius(self, name: str, cam: Camera) -> float:
        """About 4 px on the image plane [m]."""
        return 4.0 * self.depths[name] / float(cam.K[0, 0])

    def _mark_depth(self, name: str) -> float:
        """Depth of image markers [m]: slightly in front of the plane so it does not hide them."""
        return self.depths[name] * 0.995

    def _line_depth(self, name: str) -> float:
        """Depth of image lines (trajectories, epipolar lines) [m]."""
        return self.depths[name] * 0.997

    def law_transforms(self, law: str, points_world: ArrayLike, features: ArrayLike) -> Transforms:
        """Transforms of a law's current markers: 3D points and their images [m]."""
        pw = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
        s = np.asarray(features, dtype=np.float64).reshape(-1, 2, 2)
        out: Transforms = {}
        for i, p in enumerate(pw):
            out[f"{law_path(law)}/points/{i}"] = _translation(p)
        for c, (name, cam) in enumerate(self.cameras.items()):
            pc = geo.back_project(cam, s[:, c], self._mark_depth(name))
            for i, p in enumerate(pc):
                out[f"{image_law_path(name, law)}/points/{i}"] = _translation(p)
        return out

    def set_transforms(self, transforms: Transforms) -> None:
        """Apply node transforms now."""
        for path, T in transforms.items():
            self.vis[path].set_transform(T)

    # -- view -------------------------------------------------------------------------
    def set_view(
        self,
        target: ArrayLike | None = None,
        eye: ArrayLike | None = None,
        workspace: ArrayLike | None = None,
    ) -> tuple[FloatArray, FloatArray]:
        """Place meshcat's orbit camera at ``eye`` [m] looking at ``target`` [m] (world).

        With ``workspace`` (the tool's points over the runs, (k, 3) [m]) the default target is
        the centre of the workspace and the view frames it and the robot (at its start
        configuration); without it, the robot and both frusta. The eye is beside and above
        the rig, just far enough for those points to fit the view.

        Returns:
            (eye, target) [m], world. meshcat's view camera has a vertical field of view of
            :data:`VIEW_FOV_DEG` and world z up.
        """
        robot = self._robot_points()
        if workspace is not None:
            ws = np.asarray(workspace, dtype=np.float64).reshape(-1, 3)
            centre = 0.5 * (ws.min(axis=0) + ws.max(axis=0))
            # The workspace and the robot's joints near it (wrist, hand), at least a sphere of
            # WORKSPACE_RADIUS: the points and paths fill the view, the arm gives context.
            near = robot[np.linalg.norm(robot - centre, axis=1) < WORKSPACE_RADIUS]
            ring = centre + WORKSPACE_RADIUS * np.vstack([np.eye(3), -np.eye(3)])
            pts = np.vstack([ws, near, ring])
        else:
            pts = np.vstack([robot, self._frusta_points()])
            centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        t = centre if target is None else np.asarray(target, dtype=np.float64)
        if eye is None:
            rig = np.mean([c.center for c in self.cameras.values()], axis=0)
            forward = np.array([rig[0], rig[1], 0.0])
            forward /= max(float(np.linalg.norm(forward)), 1e-9)
            side = np.cross([0.0, 0.0, 1.0], forward)
            direction = VIEW_DIRECTION[0] * forward + VIEW_DIRECTION[1] * side
            direction = direction + np.array([0.0, 0.0, VIEW_DIRECTION[2]])
            direction /= np.linalg.norm(direction)
            radius = float(np.linalg.norm(pts - t, axis=1).max())
            distance = VIEW_MARGIN * radius / np.sin(np.radians(0.5 * VIEW_FOV_DEG))
            eye = t + distance * direction
        e = np.asarray(eye, dtype=np.float64) - t
        # meshcat 0.3's orbit controls always look at the scene origin, so the scene root is
        # shifted by -target instead of moving the orbit target.
        self.vis[ROOT].set_transform(_translation(-t))
        # meshcat's camera node is rotated +90 deg about x (three.js is y-up): world (x, y, z)
        # is (x, z, -y) in the camera's parent frame.
        self.vis["/Cameras/default/rotated/<object>"].set_property(
            "position", [float(e[0]), float(e[2]), float(-e[1])]
        )
        self.view = (t + e, t)
        return t + e, t

    def _robot_points(self) -> FloatArray:
        """Joint origins and tool of the robot at its start configuration [m], world."""
        self.kin.update(self.setup.q_start)
        pts = [self.kin.data.oMi[j].translation.copy() for j in range(self.setup.model.njoints)]
        pts.append(self.kin.tool_position.copy())
        return np.array(pts)

    def _frusta_points(self) -> FloatArray:
        """End points of both frusta [m], world."""
        return np.vstack(
            [
                geo.to_world(cam, geo.frustum_segments(cam, self.depths[name]))
                for name, cam in self.cameras.items()
            ]
        )

    def _framing_points(self) -> FloatArray:
        """World points the default view without a workspace must show [m]: robot, frusta."""
        return np.vstack([self._robot_points(), self._frusta_points()])

    def add_floor(self, spacing: float = FLOOR_SPACING, axis_length: float = AXIS_LENGTH) -> None:
        """A grid on the floor (z = 0) under the robot and the rig, and the world axes at the
        origin (x red, y green, z blue), in world coordinates (meshcat's own grid and axes
        sit at the view target, see :meth:`hide_grid`)."""
        pts = np.vstack([self._robot_points(), self._frusta_points()])
        lo = np.minimum(pts.min(axis=0), 0.0) - 2 * spacing
        hi = np.maximum(pts.max(axis=0), 0.0) + 2 * spacing
        self.vis[f"{ROOT}/world/floor"].set_object(
            mg.LineSegments(
                _points(geo.grid_segments(lo, hi, spacing)), mg.LineBasicMaterial(color=FLOOR_COLOR)
            )
        )
        for k, (name, color) in enumerate((("x", 0xD62728), ("y", 0x2CA02C), ("z", 0x1F4FD6))):
            end = np.zeros(3)
            end[k] = axis_length
            self.vis[f"{ROOT}/world/axes/{name}"].set_object(
                mg.LineSegments(
                    _points(np.array([np.zeros(3), end])),
                    mg.LineBasicMaterial(color=color, linewidth=3),
                )
            )

    def set_background(
        self, top: Sequence[float] = BACKGROUND_TOP, bottom: Sequence[float] = BACKGROUND_BOTTOM
    ) -> None:
        """Background gradient, RGB in [0, 1] (the robot's light grey must stand out)."""
        self.vis["/Background"].set_property("top_color", [float(x) for x in top])
        self.vis["/Background"].set_property("bottom_color", [float(x) for x in bottom])

    def hide_grid(self) -> None:
        """Hide meshcat's default grid and axes (they sit at the view target, not the world
        origin)."""
        self.vis["/Grid"].set_property("visible", False)
        self.vis["/Axes"].set_property("visible", False)
