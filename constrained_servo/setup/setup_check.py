"""Can a run work with this robot file? The views of both cameras at start and goal, checked.

:func:`check_setup` renders both cameras of the MuJoCo world at the start and goal
configurations, detects the tags and reports, per camera and configuration, the tags seen of
those expected, the smallest margin of a control point to the image border [px], the tags'
image sizes [px] and the points' depths [m]; per configuration, the conditioning of the stereo
and monocular image Jacobians and the joint-limit margins. It writes every frame with the
detections (green) and the expected control points (red) drawn. ``problems`` lists, one line
each, what would stop or degrade a run; no problem means a run can work.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pinocchio as pin

from .._types import FloatArray
from ..exceptions import VisibilityError
from ..geometry.camera import Camera
from ..geometry.stereo import camera_rows
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup

if TYPE_CHECKING:
    from ..runtime.interfaces import World

#: A control point closer than this to an image border [px] is a problem: a small motion,
#: or the tracker's crop, loses it.
MIN_BORDER_PX = 10.0
#: A tag whose image side is below this [px] is a problem: detection becomes unreliable.
MIN_TAG_PX = 16.0
#: A stereo image Jacobian whose condition number exceeds this cannot be servoed on.
MAX_CONDITION = 1e5
#: Configurations checked, in order.
CONFIGURATIONS = ("start", "goal")
CAMERAS = ("left", "right")


@dataclass(frozen=True)
class CameraView:
    """What one camera sees of the tags at one configuration."""

    configuration: str
    """'start' or 'goal'."""
    camera: str
    """'left' or 'right'."""
    expected: tuple[int, ...]
    """Tag ids on the plate (one per control point)."""
    detected: tuple[int, ...]
    """Expected tag ids the detector found in the rendered frame."""
    border_margin_px: float
    """Smallest distance of a projected control point to the image border [px]; negative
    outside the image, -inf behind the camera."""
    tag_sizes_px: tuple[float, ...]
    """Mean projected side of each tag's black square [px], in ``expected`` order."""
    depths_m: tuple[float, ...]
    """Depth of each control point along the optical axis [m]."""
    frame: Path | None = None
    """The annotated frame written, if any."""

    @property
    def missing(self) -> tuple[int, ...]:
        """Expected tags not detected."""
        return tuple(i for i in self.expected if i not in self.detected)


@dataclass(frozen=True)
class ConfigurationCheck:
    """Conditioning and joint margins at one configuration."""

    configuration: str
    """'start' or 'goal'."""
    q: FloatArray
    """Joint angles [rad]."""
    condition: dict[str, float]
    """Condition number (largest / smallest singular value) of the image Jacobian (6
    columns, the tool screw) of 'stereo' (4m rows), 'left' and 'right' (2m rows each)."""
    joint_margin: float
    """Smallest distance of a joint to its position limits [rad] (negative: outside)."""
    joint: str
    """The joint of that margin."""


@dataclass(frozen=True)
class SetupReport:
    """The result of :func:`check_setup`."""

    robot: str
    views: list[CameraView]
    configurations: list[ConfigurationCheck]
    problems: list[str]
    """One line per problem, naming the camera, configuration and tag ids; empty: a run can work."""
    frames: list[Path] = field(default_factory=list)
    """Annotated frames written."""
    elapsed_s: float = 0.0
    """Wall time of the check [s]."""

    @property
    def ok(self) -> bool:
        """No problem: a run can work."""
        return not self.problems

    def table(self) -> str:
        """The report as Markdown tables."""
        lines = [
            (
                "| configuration | camera | tags seen | border margin [px] | tag size [px] | "
                "depth [m] |"
            ),
            "|---|---|---|---|---|---|",
        ]
        for v in self.views:
            seen = f"{len(v.detected)}/{len(v.expected)}"
            if v.missing:
                seen += f" (missing {', '.join(map(str, v.missing))})"
            lines.append(
                f"| {v.configuration} | {v.camera} | {seen} | {v.border_margin_px:.1f} | "
                f"{min(v.tag_sizes_px):.1f} - {max(v.tag_sizes_px):.1f} | "
                f"{min(v.depths_m):.3f} - {max(v.depths_m):.3f} |"
            )
        lines += [
            "",
            (
                "| configuration | cond(J) stereo | cond(J) left | cond(J) right | "
                "joint-limit margin [rad] |"
            ),
            "|---|---|---|---|---|",
        ]
        for c in self.configurations:
            lines.append(
                f"| {c.configuration} | {c.condition['stereo']:.3g} | {c.condition['left']:.3g} | "
                f"{c.condition['right']:.3g} | {c.joint_margin:.3f} ({c.joint}) |"
            )
        return "\n".join(lines)


def _condition(J: FloatArray) -> float:
    sv = np.linalg.svd(J, compute_uv=False)
    return float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")


def _tag_sizes(setup: RobotSetup, cam: Camera, world_T_tool: pin.SE3) -> tuple[float, ...]:
    from ..world.plate import tag_corners

    R, t = world_T_tool.rotation, world_T_tool.translation
    sizes = []
    for corners in tag_corners(setup).values():  # in the order of setup.tags.ids
        px = cam.project(corners @ R.T + t, check=False).pixels
        sizes.append(float(np.linalg.norm(np.roll(px, -1, axis=0) - px, axis=1).mean()))
    return tuple(sizes)


def _border_margin(cam: Camera, points: FloatArray) -> float:
    proj = cam.project(points, check=False)
    if np.any(proj.depths <= 1e-9):
        return float("-inf")
    uv = proj.pixels
    return float(
        np.min(np.concatenate([uv[:, 0], cam.width - uv[:, 0], uv[:, 1], cam.height - uv[:, 1]]))
    )


def render_views(
    setup: RobotSetup,
    world: World,
    configurations: dict[str, FloatArray],
    out: Path | None = None,
    detector: str | None = "opencv",
) -> list[CameraView]:
    """Render and detect both cameras at each configuration; write annotated frames to ``out``.

    Args:
        setup: The robot setup (tags, points, rig).
        world: A :class:`~constrained_servo.world.MujocoWorld` of the setup (reset here).
        configurations: Name -> joint angles [rad].
        out: Folder for ``check_<configuration>_<camera>.png`` (None: no frames).
        detector: Tag detector backend (None: :func:`~constrained_servo.vision.default_backend`).
    """
    from ..vision import detect_tags
    from ..vision.overlay import annotate_frame

    rig = world.rig
    family = setup.tags.family if setup.tags is not None else "tag36h11"
    ids = tuple(int(i) for i in setup.tags.ids) if setup.tags is not None else ()
    kin = KinematicState(setup.model, setup.tool_frame)
    views = []
    for name, q in configurations.items():
        world.reset(q)
        frame = world.render()
        kin.update(q)
        pts = kin.points_world(setup.points_tool)
        s = rig.features(pts, check=False)
        for cam_name in CAMERAS:
            cam = rig.camera(cam_name)
            img = getattr(frame, cam_name)
            found = detect_tags(img, family, backend=detector)
            path = None
            if out is not None:
                import imageio.v2 as imageio

                out.mkdir(parents=True, exist_ok=True)
                path = out / f"check_{name}_{cam_name}.png"
                seen = {i: c for i, c in found.items() if i in ids}
                ann = annotate_frame(
                    img, cam_name, rig.F, s, seen, legend=True, goal_label="expected point"
                )
                imageio.imwrite(path, ann)
            views.append(
                CameraView(
                    configuration=name,
                    camera=cam_name,
                    expected=ids,
                    detected=tuple(i for i in ids if i in found),
                    border_margin_px=_border_margin(cam, pts),
                    tag_sizes_px=_tag_sizes(setup, cam, kin.tool_pose()),
                    depths_m=tuple(float(z) for z in cam.project(pts, check=False).depths),
                    frame=path,
                )
            )
    return views


def view_problems(
    views: list[CameraView], min_border_px: float = MIN_BORDER_PX, min_tag_px: float = MIN_TAG_PX
) -> list[str]:
    """One line per camera view that would stop or degrade a run."""
    problems = []
    for v in views:
        where = f"{v.camera} camera at the {v.configuration} configuration"
        if v.missing:
            problems.append(
                f"{where}: tags {', '.join(map(str, v.missing))} not detected "
                f"(expected {', '.join(map(str, v.expected))})"
            )
        if v.border_margin_px == float("-inf"):
            problems.append(f"{where}: control points behind the camera")
        elif v.border_margin_px < min_border_px:
            problems.append(
                f"{where}: a control point is {v.border_margin_px:.1f} px from the "
                f"image border (want >= {min_border_px:g} px)"
            )
        small = [i for i, size in zip(v.expected, v.tag_sizes_px) if size < min_tag_px]
        if small:
            problems.append(
                f"{where}: tags {', '.join(map(str, small))} are under "
                f"{min_tag_px:g} px wide (smallest "
                f"{min(v.tag_sizes_px):.1f} px): move the camera closer"
            )
    return problems


def check_setup(
    setup: RobotSetup,
    out: Path | None = None,
    q_start: FloatArray | None = None,
    q_goal: FloatArray | None = None,
    world: World | None = None,
    detector: str = "opencv",
) -> SetupReport:
    """Check that a run can work with ``setup``: views, conditioning, joint margins.

    Args:
        setup: The robot setup.
        out: Folder for the annotated frames (None: none written).
        q_start: Start configuration [rad] (default the setup's).
        q_goal: Goal configuration [rad] (default the setup's).
        world: A MuJoCo world of the setup to reuse (built and closed here otherwise).
        detector: Tag detector backend ('opencv' or 'apriltag').

    Raises:
        WorldError, RenderError: the MuJoCo world cannot be built or rendered.
    """
    t0 = time.perf_counter()
    configs = {
        "start": setup.q_start if q_start is None else np.asarray(q_start, float),
        "goal": setup.q_goal if q_goal is None else np.asarray(q_goal, float),
    }
    if world is None:
        from ..world import MujocoWorld

        own = MujocoWorld(setup)
        try:
            views = render_views(setup, own, configs, out, detector)
            rig = own.rig
        finally:
            own.close()
    else:
        views = render_views(setup, world, configs, out, detector)
        rig = world.rig
    problems = view_problems(views)
    checks = []
    kin = KinematicState(setup.model, setup.tool_frame)
    lo, hi = kin.lower, kin.upper  # per velocity index (a continuous joint: ±inf)
    m = len(setup.points_tool)
    names = setup.joint_names
    for name, q in configs.items():
        kin.update(q)
        J = kin.image_jacobian(rig, setup.points_tool).jacobian
        cond = {
            "stereo": _condition(J),
            "left": _condition(J[camera_rows("left", m)]),
            "right": _condition(J[camera_rows("right", m)]),
        }
        qa = kin.coordinates(q)
        margins = np.minimum(qa - lo, hi - qa)
        j = int(np.argmin(margins))
        checks.append(ConfigurationCheck(name, qa.copy(), cond, float(margins[j]), names[j]))
        if not cond["stereo"] <= MAX_CONDITION:
            problems.append(
                f"{name} configuration: the stereo image Jacobian is near singular "
                f"(condition number {cond['stereo']:.3g} > {MAX_CONDITION:g})"
            )
        for i in np.flatnonzero(margins < 0):
            problems.append(
                f"{name} configuration: joint {names[i]} = {q[i]:.4g} rad is outside "
                f"its limits [{lo[i]:.4g}, {hi[i]:.4g}] rad"
            )
    frames = [v.frame for v in views if v.frame is not None]
    return SetupReport(setup.name, views, checks, problems, frames, time.perf_counter() - t0)


def goal_views_error(
    setup: RobotSetup,
    world: World,
    q_goal: FloatArray,
    error: Exception | None = None,
    detector: str | None = "opencv",
) -> VisibilityError:
    """The error of a goal whose images miss tags: which camera misses which tags at which
    configuration, and where the annotated goal frames were written (a new temporary folder).

    Args:
        setup: The robot setup.
        world: Its MuJoCo world (reset to the goal here).
        q_goal: The goal configuration [rad].
        error: The loop's own error, kept when this check finds every tag.
        detector: Tag detector backend (None: :func:`~constrained_servo.vision.default_backend`).
    """
    out = Path(tempfile.mkdtemp(prefix=f"constrained-servo-{setup.name}-goal-"))
    views = render_views(setup, world, {"goal": np.asarray(q_goal, float)}, out, detector)
    missing = [v for v in views if v.missing]
    parts = [f"the {v.camera} camera misses tags {', '.join(map(str, v.missing))}" for v in missing]
    q = ", ".join(f"{x:.3g}" for x in q_goal)
    what = " and ".join(parts) if parts else f"{error}"
    return VisibilityError(
        f"at the goal configuration [{q}] {what}; the goal frames, with the expected points in "
        f"red, are in {out}; choose another goal or move the cameras "
        f"('constrained-servo check-setup' shows the views)"
    )
