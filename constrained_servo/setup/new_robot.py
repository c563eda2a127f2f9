"""A starter robot file for any URDF arm: tag plate on the tool, cameras placed, start and goal.

:func:`new_robot` reads a URDF (a path, or an example-robot-data robot by name), picks a
reachable start and goal when none are given, puts a four-tag plate on the tool facing the
cameras and places the two cameras by a search over candidate poses: every tag seen at start
and goal with a margin to the image border, tag images of a useful size, the plate facing both
cameras, and a baseline that triangulates well (the angle between the two lines of sight near
30 deg). The best candidates are then rendered in the MuJoCo world and checked with
:func:`~constrained_servo.setup.setup_check.check_setup`; the first that passes is written.
"""

from __future__ import annotations

import difflib
import os
import re
import time
import warnings
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .. import toml_io
from .._types import FloatArray
from ..exceptions import (
    DegenerateRigError,
    InvalidInputError,
    NonFiniteError,
    RobotConfigError,
    RobotDataNotFoundError,
)
from ..geometry.camera import Camera, look_at
from ..geometry.stereo import StereoRig
from ..robot.joints import configuration_of, velocity_position_limits
from ..toml_io import Section

ERD = "example-robot-data"
#: Image size [px] and horizontal field of view [deg] of the placed cameras.
WIDTH, HEIGHT, FOV_DEG = 640, 480, 45.0
#: Wanted margin of every tag corner (quiet zone included) to the image border [px].
WANT_MARGIN_PX = 40.0
#: Useful range of a tag's image side [px].
TAG_PX = (24.0, 90.0)
#: Wanted angle between the two cameras' lines of sight to the plate [deg].
WANT_VERGENCE_DEG = 30.0
#: At most this many camera pairs are rendered and checked.
MAX_VERIFIED = 6


@dataclass(frozen=True)
class UrdfSource:
    """Where the URDF comes from, as the robot file's ``[urdf]`` section says it."""

    path: Path
    """The URDF file."""
    distribution: str | None
    """The installed distribution that holds the URDF (``example-robot-data`` for a robot
    by name, or the one a ``--urdf`` file lies in), else None."""
    relative: str
    """``urdf.path``: inside the distribution, or relative to the robot file's folder."""
    package_dirs: tuple[str, ...]
    """``urdf.package_dirs`` relative to the robot file's folder (``package://`` roots)."""


@dataclass(frozen=True)
class NewRobot:
    """The result of :func:`new_robot`."""

    path: Path
    """The robot file written."""
    text: str
    """Its TOML text."""
    q_start: FloatArray
    """Start configuration [rad]."""
    q_goal: FloatArray
    """Goal configuration [rad]."""
    rig: StereoRig
    """The placed cameras."""
    candidates: int
    """Camera pairs that met the geometric requirements."""
    verified: int
    """Pairs rendered and checked before one passed."""
    elapsed_s: float
    """Wall time [s]."""


# -- URDF ---------------------------------------------------------------------------------
def erd_urdfs() -> dict[str, str]:
    """example-robot-data's robots by name: ``ur10`` -> its path inside the distribution."""
    try:
        dist = metadata.distribution(ERD)
    except metadata.PackageNotFoundError as e:
        raise RobotDataNotFoundError(
            f"--erd needs {ERD!r}; install it with 'pip install {ERD}'"
        ) from e
    out: dict[str, str] = {}
    for f in dist.files or ():
        s = str(f).replace("\\", "/")
        if s.endswith(".urdf") and "/robots/" in s:
            rel = "example-robot-data/robots/" + s.split("/robots/", 1)[1]
            stem = Path(s).stem
            out.setdefault(stem, rel)
            if stem.endswith("_robot"):
                out.setdefault(stem[: -len("_robot")], rel)
    return out


def urdf_source(urdf: str | Path | None, erd: str | None, out: Path) -> UrdfSource:
    """The URDF of ``--urdf PATH`` or ``--erd NAME``, as the robot file at ``out`` refers to it.

    Raises:
        InvalidInputError: neither or both given.
        RobotDataNotFoundError: no such file, or no such example-robot-data robot (close names).
    """
    if (urdf is None) == (erd is None):
        raise InvalidInputError("give exactly one of --urdf PATH and --erd NAME")
    if urdf is None:
        erd = str(erd)
        names = erd_urdfs()
        if erd not in names:
            close = difflib.get_close_matches(erd, list(names), n=4, cutoff=0.5)
            hint = f"did you mean {', '.join(close)}? " if close else ""
            raise RobotDataNotFoundError(
                f"--erd: no robot {erd!r} in {ERD}; {hint}{len(names)} URDFs, e.g. "
                f"{', '.join(sorted(n for n in names if not n.endswith('_robot'))[:12])}"
            )
        from ..robot.setup import find_distribution_file

        rel = names[erd]
        path, _ = find_distribution_file(ERD, rel)
        return UrdfSource(path, ERD, rel, ())
    p = Path(urdf).expanduser()
    if not p.is_file():
        raise RobotDataNotFoundError(f"--urdf: no such file: {p}")
    p = p.resolve()
    folder = out.parent.resolve()
    roots: list[str] = []
    absolute_roots: list[Path] = []
    for pkg in sorted(set(re.findall(r"package://([^/\"']+)/", p.read_text(errors="replace")))):
        for parent in p.parents:
            if (parent / pkg).is_dir():
                rel_root = os.path.relpath(parent, folder)
                if rel_root not in roots:
                    roots.append(rel_root)
                    absolute_roots.append(parent)
                break
    installed = installed_source(p, absolute_roots[0] if len(absolute_roots) == 1 else None)
    if installed is not None:
        return installed
    return UrdfSource(p, None, os.path.relpath(p, folder), tuple(roots) or (".",))


def installed_source(path: Path, package_root: Path | None) -> UrdfSource | None:
    """The URDF at ``path`` as a file of the installed distribution that holds it (its name
    and the path inside it, from ``package_root`` when its ``package://`` URIs have one), or
    None when no installed distribution lists it: a robot file then names the distribution,
    never a path into a virtual environment."""
    import sys

    from ..robot.setup import find_distribution_file

    for entry in sys.path:
        try:
            site = Path(entry).resolve()
            inside = path.relative_to(site).as_posix()
        except (OSError, ValueError):
            continue
        for dist in metadata.distributions(path=[str(site)]):
            files = {str(f).replace("\\", "/") for f in dist.files or ()}
            if inside not in files:
                continue
            name = dist.metadata["Name"]
            rel = path.relative_to(package_root).as_posix() if package_root else inside
            try:
                found, _ = find_distribution_file(name, rel)
            except RobotDataNotFoundError:
                continue
            if found == path:
                return UrdfSource(path, name, rel, ())
    return None


def load_urdf(src: UrdfSource, flag: str) -> pin.Model:
    """The URDF's Pinocchio model, or a one-line error naming the flag."""
    from ..robot.setup import build_urdf_model

    return build_urdf_model(src.path, flag)


def reduced_model(full: pin.Model, locked: tuple[str, ...]) -> pin.Model:
    """The model with ``locked`` joints fixed at 0, or an error listing the joints."""
    joints = list(full.names)[1:]
    for n in locked:
        if not full.existJointName(n):
            close = difflib.get_close_matches(n, joints, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise RobotConfigError(
                f"--locked: unknown joint {n!r}; {hint}joints: {', '.join(joints)}"
            )
    if not locked:
        return full
    return pin.buildReducedModel(full, [full.getJointId(n) for n in locked], pin.neutral(full))


def check_tool_frame(model: pin.Model, name: str) -> None:
    """Raise unless ``name`` is a frame of ``model``, listing close names."""
    if model.existFrame(name):
        return
    from .frames import closest_frames, end_frames

    close = closest_frames(name, model)
    ends = end_frames(model)
    raise RobotConfigError(
        f"--tool: no frame {name!r} in the URDF; the closest of its {model.nframes - 1} "
        f"links, joints and frames: {', '.join(close)}; the ends of its chains: "
        f"{', '.join(ends)} ('constrained-servo frames URDF' lists them all)"
    )


# -- start and goal -------------------------------------------------------------------------
class _Kin:
    """Forward kinematics of the tool frame at joint angles (nv,) [rad] (a continuous joint's
    angle turned into its (cos, sin) configuration)."""

    def __init__(self, model: pin.Model, tool: str) -> None:
        self.model, self.data = model, model.createData()
        self.fid = model.getFrameId(tool)

    def pose(self, q: FloatArray) -> pin.SE3:
        pin.framesForwardKinematics(self.model, self.data, configuration_of(self.model, q))
        return self.data.oMf[self.fid].copy()

    def sigma_min(self, q: FloatArray) -> float:
        J = pin.computeFrameJacobian(
            self.model,
            self.data,
            configuration_of(self.model, q),
            self.fid,
            pin.LOCAL_WORLD_ALIGNED,
        )
        J = J[:, : self.model.nv].copy()
        J[3:] *= 0.2  # rotation [rad] weighed like 0.2 m
        return float(np.linalg.svd(J, compute_uv=False)[min(5, J.shape[1] - 1)])


def _limits(model: pin.Model) -> tuple[FloatArray, FloatArray]:
    lo, hi = velocity_position_limits(model)  # ±inf on a continuous joint
    return np.maximum(lo, -np.pi), np.minimum(hi, np.pi)


def check_configuration(
    model: pin.Model, q: FloatArray | None, flag: str, limits: bool = True
) -> None:
    """Raise unless the joint angles q have nv finite entries (inside the joint limits with
    ``limits``; a continuous joint has none)."""
    if q is None:
        return
    names = list(model.names)[1:]
    if not np.all(np.isfinite(q)):
        raise NonFiniteError(f"{flag}: joint angles [rad] must be finite, got {q.tolist()}")
    if q.shape != (model.nv,):
        raise InvalidInputError(
            f"{flag}: expected {model.nv} comma-separated joint angles [rad] "
            f"({', '.join(names)}), got {q.size}"
        )
    lo, hi = velocity_position_limits(model)
    bad = np.flatnonzero((q < lo) | (q > hi))
    if limits and bad.size:
        i = int(bad[0])
        raise InvalidInputError(
            f"{flag}: joint {names[i]} = {q[i]:.4g} rad is outside its limits "
            f"[{lo[i]:.4g}, {hi[i]:.4g}] rad"
        )


def _outward_axis(model: pin.Model, tool: str) -> FloatArray:
    """The tool-frame axis pointing away from the arm: from the parent joint to the tool."""
    frame = model.frames[model.getFrameId(tool)]
    t = np.asarray(frame.placement.translation)
    if np.linalg.norm(t) < 1e-3:
        return np.array([0.0, 0.0, 1.0])
    a = frame.placement.rotation.T @ (t / np.linalg.norm(t))
    axis = np.zeros(3)
    k = int(np.argmax(np.abs(a)))
    axis[k] = np.sign(a[k])
    return axis


def _view_direction(p: FloatArray) -> FloatArray:
    """From a tool position, where cameras look from: outwards from the base and above."""
    radial = np.array([p[0], p[1], 0.0])
    n = np.linalg.norm(radial)
    radial = radial / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
    d = radial + np.array([0.0, 0.0, 0.9])
    return d / np.linalg.norm(d)


def pick_start(
    model: pin.Model, tool: str, rng: np.random.Generator, reach: float, samples: int = 3000
) -> FloatArray:
    """A start with the tool in front of the base at mid height, looking out and up, well
    conditioned and away from the joint limits."""
    kin = _Kin(model, tool)
    lo, hi = _limits(model)
    axis = _outward_axis(model, tool)
    span = hi - lo
    best, best_score = None, -np.inf
    for _ in range(samples):
        q = lo + span * rng.uniform(0.15, 0.85, size=model.nv)
        T = kin.pose(q)
        p = T.translation
        r = float(np.hypot(p[0], p[1]))
        if not (0.15 * reach < p[2] < 0.8 * reach and 0.35 * reach < r < 0.8 * reach):
            continue
        facing = float((T.rotation @ axis) @ _view_direction(p))
        if facing < 0.6:
            continue
        score = kin.sigma_min(q) / reach + 0.2 * facing
        if score > best_score:
            best, best_score = q, score
    if best is None:
        raise RobotConfigError(
            "no start configuration with the tool in front of the base, facing out and up, was "
            "found; give one with --start"
        )
    return best


def pick_goal(
    model: pin.Model,
    tool: str,
    q_start: FloatArray,
    rng: np.random.Generator,
    reach: float,
    tries: int = 400,
) -> FloatArray:
    """A goal near the start: the tool moved by about 0.1 reach and turned by under 20 deg,
    well conditioned, inside the limits with a margin."""
    kin = _Kin(model, tool)
    lo, hi = velocity_position_limits(model)
    lo, hi = lo + 0.1, hi - 0.1
    Ts = kin.pose(q_start)
    s0 = kin.sigma_min(q_start)
    want = 0.1 * reach
    best, best_cost = None, np.inf
    for _ in range(tries):
        q = q_start + rng.uniform(-0.3, 0.3, size=model.nv)
        if np.any(q < lo) or np.any(q > hi):
            continue
        Tg = kin.pose(q)
        d = float(np.linalg.norm(Tg.translation - Ts.translation))
        angle = float(np.degrees(np.linalg.norm(pin.log3(Ts.rotation.T @ Tg.rotation))))
        if angle > 20.0 or kin.sigma_min(q) < 0.6 * s0 or not 0.5 * want < d < 1.6 * want:
            continue
        cost = abs(d - want) / want + angle / 40.0
        if cost < best_cost:
            best, best_cost = q, cost
    if best is None:
        raise RobotConfigError("no goal near the start was found; give one with --goal")
    return best


def estimate_reach(
    model: pin.Model, tool: str, rng: np.random.Generator, samples: int = 400
) -> float:
    """The largest distance of the tool from the base over random configurations [m]."""
    kin = _Kin(model, tool)
    lo, hi = _limits(model)
    return max(
        float(np.linalg.norm(kin.pose(lo + (hi - lo) * rng.uniform(size=model.nv)).translation))
        for _ in range(samples)
    )


# -- plate ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlateLayout:
    """Four tags on a square, in the tool frame."""

    points: FloatArray
    """(4, 3) control points = tag centres [m]."""
    normal: FloatArray
    """(3,) tagged face's normal."""
    up: FloatArray
    """(3,) top edge direction of each tag image."""
    size: float
    """Tag side [m]."""


def plate_layout(
    model: pin.Model, tool: str, q_start: FloatArray, q_goal: FloatArray, reach: float
) -> PlateLayout:
    """A plate facing the cameras' side at the start and goal, in front of the tool."""
    kin = _Kin(model, tool)
    Ts, Tg = kin.pose(q_start), kin.pose(q_goal)
    d = _view_direction(0.5 * (Ts.translation + Tg.translation))
    # the tool-frame normal that faces d best at both ends: the mean of the two
    n = Ts.rotation.T @ d + Tg.rotation.T @ d
    n = np.round(n / np.linalg.norm(n), 6)  # as the file prints it: the points lie in its plane
    n /= np.linalg.norm(n)
    up = Ts.rotation.T @ np.array([0.0, 0.0, 1.0])
    up = up - (up @ n) * n
    if np.linalg.norm(up) < 0.2:
        up = _outward_axis(model, tool) - (_outward_axis(model, tool) @ n) * n
    up /= np.linalg.norm(up)
    x = np.cross(up, n)
    spacing = float(np.clip(0.1 * reach, 0.08, 0.14))
    size = round(spacing / 1.6, 4)
    axis = _outward_axis(model, tool)
    half = 0.5 * (spacing + 1.5 * size)
    tilt = float(np.sqrt(max(0.0, 1.0 - (axis @ n) ** 2)))
    centre = axis * (0.03 + half * tilt) + 0.02 * n
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    pts = np.array([centre + 0.5 * spacing * (a * x + b * up) for a, b in corners])
    return PlateLayout(pts, n, up, size)


# -- cameras --------------------------------------------------------------------------------
def _tag_corners_world(layout: PlateLayout, T: pin.SE3) -> FloatArray:
    """(4 tags, 4, 3) corners of each tag with its quiet zone, in the world [m]."""
    x = np.cross(layout.up, layout.normal)
    h = 0.75 * layout.size  # half the side with the 2-cell quiet zones (12 of 8 cells)
    offs = np.array([-x + layout.up, x + layout.up, x - layout.up, -x - layout.up]) * h
    c = layout.points[:, None, :] + offs[None]
    return c @ T.rotation.T + T.translation


def _camera_view_score(
    cam: Camera, corners: FloatArray, normal_w: FloatArray, size: float
) -> tuple[float, float]:
    """(margin [px], tag side [px]) of one camera at one configuration; -inf when unseen."""
    pts = corners.reshape(-1, 3)
    proj = cam.project(pts, check=False)
    if np.any(proj.depths <= 0.05):
        return -np.inf, 0.0
    to_cam = cam.center - pts.mean(axis=0)
    if normal_w @ (to_cam / np.linalg.norm(to_cam)) < np.cos(np.radians(55.0)):
        return -np.inf, 0.0
    uv = proj.pixels
    margin = float(
        np.min(
            [
                uv[:, 0].min(),
                cam.width - uv[:, 0].max(),
                uv[:, 1].min(),
                cam.height - uv[:, 1].max(),
            ]
        )
    )
    side = float(cam.K[0, 0] * size / proj.depths.max())
    return margin, side


def camera_candidates(
    model: pin.Model,
    tool: str,
    layout: PlateLayout,
    configs: list[FloatArray],
    rng: np.random.Generator,
    reach: float,
    n: int = 600,
) -> list[tuple[float, Camera]]:
    """Single cameras that see every tag at every configuration, scored (higher is better)."""
    kin = _Kin(model, tool)
    poses = [kin.pose(q) for q in configs]
    corners = [_tag_corners_world(layout, T) for T in poses]
    normals = [T.rotation @ layout.normal for T in poses]
    target = np.mean([c.reshape(-1, 3).mean(axis=0) for c in corners], axis=0)
    d0 = np.mean(normals, axis=0)
    d0 /= np.linalg.norm(d0)
    f = 0.5 * WIDTH / np.tan(0.5 * np.radians(FOV_DEG))
    # distance at which the tag side is about 45 px
    z_mid = f * layout.size / 45.0
    out = []
    for _ in range(n):
        v = d0 + rng.normal(scale=0.45, size=3)
        v /= np.linalg.norm(v)
        dist = z_mid * rng.uniform(0.7, 1.4)
        eye = target + dist * v
        if eye[2] < 0.2 or np.hypot(eye[0], eye[1]) < 0.3 * reach:
            continue
        aim = target + rng.normal(scale=0.03, size=3)
        if abs(((aim - eye) / np.linalg.norm(aim - eye))[2]) > 0.97:
            continue  # look_at's up would be degenerate
        cam = Camera.from_fov(FOV_DEG, WIDTH, HEIGHT, look_at(eye, aim, (0.0, 0.0, 1.0)))
        scores = [_camera_view_score(cam, c, nw, layout.size) for c, nw in zip(corners, normals)]
        margin = min(s[0] for s in scores)
        sides = [s[1] for s in scores]
        if margin < WANT_MARGIN_PX or min(sides) < TAG_PX[0] or max(sides) > TAG_PX[1]:
            continue
        score = min(margin, 120.0) / 120.0 - abs(float(np.mean(sides)) - 45.0) / 45.0
        out.append((score, cam))
    out.sort(key=lambda t: -t[0])
    return out


def camera_pairs(
    cands: list[tuple[float, Camera]], target: FloatArray, limit: int = 60
) -> list[tuple[float, StereoRig]]:
    """Pairs of candidates with a vergence that triangulates well, best first; the left camera
    is the one whose image x axis points toward the other."""
    top = cands[:limit]
    pairs = []
    for i in range(len(top)):
        for j in range(i + 1, len(top)):
            (si, a), (sj, b) = top[i], top[j]
            va, vb = a.center - target, b.center - target
            ang = np.degrees(
                np.arccos(np.clip(va @ vb / np.linalg.norm(va) / np.linalg.norm(vb), -1, 1))
            )
            if not 15.0 <= ang <= 50.0:
                continue
            score = si + sj - abs(ang - WANT_VERGENCE_DEG) / WANT_VERGENCE_DEG
            left, right = (a, b) if (b.center - a.center) @ a.rotation[:, 0] > 0 else (b, a)
            try:
                pairs.append((score, StereoRig(left, right)))
            except (DegenerateRigError, InvalidInputError):  # a degenerate pair: no candidate
                pass
    pairs.sort(key=lambda t: -t[0])
    return pairs


# -- the file -------------------------------------------------------------------------------
def _rounded(v: Any, digits: int) -> list[Any]:
    """A vector or matrix rounded to ``digits`` decimals, for a file a person reads."""
    return list(np.round(np.asarray(v, dtype=float), digits).tolist())


def robot_toml(
    name: str,
    src: UrdfSource,
    tool: str,
    locked: tuple[str, ...],
    layout: PlateLayout,
    q_start: FloatArray,
    q_goal: FloatArray,
    rig: StereoRig,
    joint_names: list[str],
) -> str:
    """The robot file's text, each section commented (written by :func:`toml_io.dumps`)."""
    urdf: dict[str, Any] = (
        {"distribution": src.distribution, "path": src.relative}
        if src.distribution
        else {"path": src.relative, "package_dirs": list(src.package_dirs)}
    )
    sections = [
        Section("", {"name": name}),
        Section(
            "urdf",
            urdf,
            "The arm's URDF: inside an installed distribution (found through importlib.metadata),"
            " or a\npath relative to this file with the folders that package:// URIs resolve "
            "against.",
        ),
        Section(
            "model",
            {"locked_joints": list(locked), "tool_frame": tool},
            "Joints frozen at 0 (grippers, fingers) and the frame the plate is fixed to.",
        ),
        Section(
            "points",
            {"tool": _rounded(layout.points, 9)},
            "Four coplanar control points [m] in the tool frame: the centres of the plate's "
            "tags, on a\nsquare in front of the tool, facing the cameras at the start and goal.",
        ),
        Section(
            "tags",
            {
                "family": "tag36h11",
                "ids": [0, 1, 2, 3],
                "size": layout.size,
                "normal": _rounded(layout.normal, 6),
                "up": _rounded(layout.up, 6),
                "margin": 0.01,
            },
            "One AprilTag per control point (tag ids[i] centred on point i), printed on the "
            "plate the\nsimulated world renders and the tracker reads back by id.",
            {
                "size": "side of the black square [m]",
                "normal": "tool-frame normal of the tagged face (towards the cameras)",
                "up": "tool-frame direction of each tag image's top edge",
                "margin": "plate border beyond the tags' white quiet zones [m]",
            },
        ),
        Section(
            "configurations",
            {
                "start": _rounded(q_start, 6),
                "goal": _rounded(q_goal, 6),
                "rest": _rounded(q_start, 6),
            },
            f"Joint angles [rad], in the order of the URDF's joints:\n{', '.join(joint_names)}.",
        ),
        Section(
            "control",
            {"gain": 1.0, "dt": 0.02, "damping": 1e-3},
            notes={
                "gain": "task gain [1/s]",
                "dt": "control period of the kinematic world [s]",
                "damping": "damped least squares, tool screw -> joints",
            },
        ),
        Section(
            "world",
            {"physics_dt": 0.001, "kp": 4000.0, "kv": 200.0, "armature": 0.1},
            "The simulated plant: physics step and the joint servo\n"
            "tau = kp (q_ref - q) + kv (qdot_cmd - qdot), q_ref the integrated velocity command.",
            {
                "physics_dt": "[s]",
                "kp": "[N m/rad]",
                "kv": "[N m s/rad]",
                "armature": "rotor inertia added to each joint [kg m^2]",
            },
        ),
    ]
    for cam_name, cam in (("left", rig.left), ("right", rig.right)):
        eye = cam.center
        rig_note = (
            "The fixed stereo rig, placed by new-robot: both cameras see every tag at the start "
            f"and goal\nwith a margin, the tags {TAG_PX[0]:g}-{TAG_PX[1]:g} px wide, the lines "
            f"of sight about {WANT_VERGENCE_DEG:g} deg apart.\n"
            if cam_name == "left"
            else ""
        )
        sections.append(
            Section(
                f"cameras.{cam_name}",
                {
                    "width": cam.width,
                    "height": cam.height,
                    "fov_deg": FOV_DEG,
                    "eye": _rounded(eye, 4),
                    "target": _rounded(eye + cam.rotation[:, 2], 4),
                    "up": [0.0, 0.0, 1.0],
                },
                f"{rig_note}The {cam_name} camera: image size [px], horizontal field of view "
                "[deg], optical centre\n(eye) and a point on its axis (target) in the robot's "
                "base frame [m], world up.",
            )
        )
    header = (
        f"{name}: a starter robot file written by 'constrained-servo new-robot'.\n"
        f"Check it with 'constrained-servo check-setup {name}.toml'; edit any section, then "
        "check again."
    )
    return toml_io.dumps(sections, header)


def new_robot(
    out: Path,
    tool: str,
    urdf: str | Path | None = None,
    erd: str | None = None,
    q_start: FloatArray | None = None,
    q_goal: FloatArray | None = None,
    locked: tuple[str, ...] = (),
    seed: int = 0,
    verify: bool = True,
    allow_unreachable: bool = False,
) -> NewRobot:
    """Write a starter robot file for a URDF arm at ``out`` (see the module's docstring).

    Args:
        out: The robot file to write (``.toml``).
        tool: The tool frame (a URDF link or joint name).
        urdf: The URDF file (or ``erd``).
        erd: An example-robot-data robot by name (``ur10``, ``z1``, ...).
        q_start: Start configuration [rad] (default: picked).
        q_goal: Goal configuration [rad] (default: picked near the start).
        locked: Joints frozen at 0.
        seed: Seed of the searches.
        verify: Render and check the candidates (:func:`check_setup`); False writes the
            geometrically best pair unchecked.
        allow_unreachable: Keep a ``q_goal`` outside the joint limits, with a warning
            (:func:`~constrained_servo.setup.reachable.check_goal_reachable`).

    Raises:
        RobotConfigError: an invalid URDF, an unknown tool frame or joint, no camera placement
            that sees the plate at start and goal.
        InvalidInputError: a start or goal of the wrong length or outside the limits
            (:class:`~constrained_servo.exceptions.UnreachableGoalError` for the goal).
    """
    t0 = time.perf_counter()
    out = Path(out)
    src = urdf_source(urdf, erd, out)
    full = load_urdf(src, "--erd" if erd else "--urdf")
    model = reduced_model(full, tuple(locked))
    odd = [
        model.names[j]
        for j in range(1, model.njoints)
        if (model.joints[j].nq, model.joints[j].nv) not in ((1, 1), (2, 1))
    ]
    if odd:  # a continuous joint is (2, 1); a free or spherical joint is no arm's
        raise RobotConfigError(
            f"{'--erd' if erd else '--urdf'}: joints {', '.join(odd)} are free, planar or "
            "spherical; new-robot takes revolute, continuous and prismatic joints: lock them "
            "with --locked"
        )
    check_tool_frame(model, tool)
    check_configuration(model, q_start, "--start")
    check_configuration(model, q_goal, "--goal", limits=False)
    if q_goal is not None:
        from .reachable import check_goal_reachable

        for line in check_goal_reachable(model, q_goal, allow=allow_unreachable):
            warnings.warn(line, stacklevel=2)
    rng = np.random.default_rng(seed)
    reach = estimate_reach(model, tool, rng)
    qs = pick_start(model, tool, rng, reach) if q_start is None else np.asarray(q_start, float)
    qg = pick_goal(model, tool, qs, rng, reach) if q_goal is None else np.asarray(q_goal, float)
    layout = plate_layout(model, tool, qs, qg, reach)
    configs = [qs, qg, 0.5 * (qs + qg)]
    cands = camera_candidates(model, tool, layout, configs, rng, reach)
    kin = _Kin(model, tool)
    target = np.mean(
        [
            (layout.points @ kin.pose(q).rotation.T + kin.pose(q).translation).mean(axis=0)
            for q in configs
        ],
        axis=0,
    )
    pairs = camera_pairs(cands, target)
    if not pairs:
        what = (
            "no camera position sees every tag at both"
            if not cands
            else f"{len(cands)} camera positions see every tag at both, but no pair of them "
            "triangulates well at"
        )
        raise RobotConfigError(
            f"no camera placement sees the plate: {what} the start and the goal; bring start "
            "and goal closer together, or turn the tool less between them"
        )
    name = out.stem
    joint_names = list(model.names)[1:]
    verified = 0
    chosen = None
    for _, rig in pairs[: MAX_VERIFIED if verify else 1]:
        text = robot_toml(name, src, tool, tuple(locked), layout, qs, qg, rig, joint_names)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        if not verify:
            chosen = (rig, text)
            break
        verified += 1
        if _passes(out):
            chosen = (rig, text)
            break
    if chosen is None:
        out.unlink(missing_ok=True)
        raise RobotConfigError(
            f"no camera placement sees every tag in the rendered images at start and goal "
            f"({verified} placements rendered; the arm may hide the plate): choose another "
            "--start/--goal or tool frame"
        )
    return NewRobot(
        out, chosen[1], qs, qg, chosen[0], len(pairs), verified, time.perf_counter() - t0
    )


def _passes(path: Path) -> bool:
    """Whether the written file passes check-setup."""
    from ..robot.setup import load_robot
    from .setup_check import check_setup

    return check_setup(load_robot(path)).ok
