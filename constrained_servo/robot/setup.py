"""Robot setups as data: ``robots/NAME.toml`` -> model, tool, points, rig, gains.

URDF files come from an installed distribution (``example-robot-data`` ships its
URDFs and meshes under its install prefix, with no Python module), found through
``importlib.metadata``, or from a path relative to the TOML file.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .. import toml_io
from .._checks import as_array, in_range, non_negative, positive
from .._types import FloatArray
from ..exceptions import CameraError, RobotConfigError, RobotDataNotFoundError
from ..geometry.camera import Camera, look_at
from ..geometry.stereo import StereoRig
from ..toml_io import Table, at, key_line
from .joints import angles_of, configuration_of, middle_angles, velocity_position_limits
from .schema import ROBOT_SCHEMA
from .target import TargetSpec, parse_target

__all__ = [
    "CAMERA_KEYS",
    "FILE_KEYS",
    "ROBOTS_DIRS",
    "RobotSetup",
    "TagSpec",
    "WorldSpec",
    "available_robots",
    "build_urdf_model",
    "check_keys",
    "find_distribution_file",
    "key_line",
    "load_rig",
    "load_robot",
    "resolve_frame",
    "robot_file",
]


def _camera_table() -> Table:
    cameras = ROBOT_SCHEMA.keys["cameras"]
    assert isinstance(cameras, Table)
    left = cameras.keys["left"]
    assert isinstance(left, Table)
    return left


#: Keys of a camera table (``[cameras.left]``, ``[cameras.right]``).
CAMERA_KEYS = tuple(_camera_table().keys)
#: Valid keys of a robot file, per table ("" is the top level), from :data:`ROBOT_SCHEMA`. A rig
#: file takes the same schema (a robot file is a rig file); ``[calibration]`` and ``[target]``
#: are free-form here (written by calibrate; checked by the target's own parser).
FILE_KEYS: dict[str, tuple[str, ...]] = {}


def _file_keys(table: Table, name: str) -> None:
    FILE_KEYS[name] = tuple(table.keys)
    for key, sub in table.keys.items():
        if isinstance(sub, Table) and not sub.free:
            _file_keys(sub, f"{name}.{key}" if name else key)


_file_keys(ROBOT_SCHEMA, "")


def check_keys(raw: dict[str, Any], path: Path, text: str | None = None) -> None:
    """Check a parsed robot or rig file against :data:`ROBOT_SCHEMA` (the keys given: no key
    is required here): an unknown key names the closest valid one, a wrong type or range says
    what was expected.

    Raises:
        RobotConfigError: ``file, line N: table.key: unknown key; did you mean `...`?``, or
            ``file, line N: table.key: expected ..., got ...``.
    """
    toml_io.check(raw, ROBOT_SCHEMA, path, text, error=RobotConfigError, required=False)


#: Folder holding the robot files shipped with the project (also installed as package data).
ROBOTS_DIRS = (
    Path(__file__).resolve().parent.parent / "robots",
    Path(__file__).resolve().parent.parent.parent / "robots",
)


def available_robots() -> list[str]:
    """Names of the robot setups shipped with the project."""
    names: set[str] = set()
    for d in ROBOTS_DIRS:
        if d.is_dir():
            names.update(p.stem for p in d.glob("*.toml"))
    return sorted(names)


def robot_file(name_or_path: str | Path) -> Path:
    """The TOML file of a robot name ('panda') or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise RobotConfigError(f"robot file {p} does not exist")
        return p
    for d in ROBOTS_DIRS:
        cand = d / f"{name_or_path}.toml"
        if cand.is_file():
            return cand
    raise RobotConfigError(
        f"unknown robot {name_or_path!r}; valid choices: {', '.join(available_robots())} "
        "or a path to a .toml file"
    )


def find_distribution_file(distribution: str, relative: str) -> tuple[Path, Path]:
    """Locate ``relative`` inside an installed distribution.

    Returns:
        (file, package_root): the file and the folder that ``package://`` URIs
        resolve against (the file path with ``relative`` removed).
    """
    try:
        dist = metadata.distribution(distribution)
    except metadata.PackageNotFoundError as e:
        raise RobotDataNotFoundError(
            f"distribution {distribution!r} is not installed; install it with "
            f"'pip install {distribution}'"
        ) from e
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith(relative):
            path = Path(str(dist.locate_file(f))).resolve()
            if path.is_file():
                root = Path(str(path)[: -len(relative)])
                return path, root
    suffix = Path(relative).suffix
    names = [str(f).replace("\\", "/") for f in dist.files or () if str(f).endswith(suffix)]
    tails = {n.split("share/", 1)[-1]: n for n in names}
    close = difflib.get_close_matches(relative, list(tails), n=3, cutoff=0.6)
    hint = f"did you mean {' or '.join(repr(c) for c in close)}? " if close else ""
    raise RobotDataNotFoundError(
        f"{relative!r} not found in the installed distribution {distribution!r} "
        f"{dist.version}; {hint}check the path, or reinstall it "
        f"('pip install --force-reinstall {distribution}')"
    )


@dataclass(frozen=True)
class TagSpec:
    """Fiducial markers on the tool, from the TOML's ``[tags]`` section.

    Tag ``ids[i]`` is centred on control point i, in the plane of the points.

    Args:
        family: Marker family (OpenCV AprilTag name), e.g. ``"tag36h11"``.
        ids: One marker id per control point.
        size_m: Side of the black square (the marker's outer black border) [m].
        normal: (3,) unit normal of the tagged face in the tool frame: the tags are printed on
            the face of the plate that this vector points out of (towards the cameras).
        up: (3,) unit in-plane direction of the tool frame that the top edge of each tag image
            points along (from the tag's centre towards its top edge).
        margin_m: Plate border beyond the outermost tags' white quiet zones [m].
    """

    family: str
    ids: tuple[int, ...]
    size_m: float
    normal: FloatArray
    up: FloatArray
    margin_m: float = 0.01


@dataclass(frozen=True)
class WorldSpec:
    """Parameters of the simulated plant, from the TOML's ``[world]`` section.

    Args:
        physics_dt: Physics time step [s].
        kp: Position gain of the velocity-tracking servo, per joint or one for all [N m/rad].
        kv: Velocity gain, per joint or one for all [N m s/rad].
        armature: Reflected rotor inertia added to every joint [kg m^2].
    """

    physics_dt: float = 1e-3
    kp: FloatArray | float = 4000.0
    kv: FloatArray | float = 200.0
    armature: float = 0.1


@dataclass(frozen=True)
class RobotSetup:
    """Everything a servoing experiment needs about one robot, from its TOML file."""

    name: str
    urdf_path: Path
    package_dirs: tuple[Path, ...]
    model: pin.Model
    tool_frame: str
    points_tool: FloatArray
    q_start: FloatArray
    """Start configuration (nq,): Pinocchio's (a continuous joint as (cos, sin))."""
    q_goal: FloatArray
    """Goal configuration (nq,)."""
    q_rest: FloatArray
    """Rest configuration (nq,)."""
    rig: StereoRig
    gain: float
    dt: float
    damping: float
    locked_joints: tuple[str, ...]
    raw: dict[str, Any] = field(repr=False)
    tags: TagSpec | None = None
    world: WorldSpec = field(default_factory=WorldSpec)
    target: TargetSpec | None = None
    """The object to servo to (``[target]``), or None."""

    def angles(self, q: FloatArray) -> FloatArray:
        """The joint angles (nv,) [rad] of a configuration (nq,): what the robot file and the
        command line give (q itself when nq == nv)."""
        return angles_of(self.model, q)

    def configuration(self, angles: FloatArray) -> FloatArray:
        """The configuration (nq,) of joint angles (nv,) [rad] (the inverse of
        :meth:`angles`)."""
        return configuration_of(self.model, angles)

    @property
    def joint_names(self) -> list[str]:
        """Names of the actuated joints."""
        return list(self.model.names)[1:]

    def load_visual_model(self) -> pin.GeometryModel:
        """The visual geometry (meshes resolved) of the reduced model."""
        full, visual = pin.buildModelsFromUrdf(
            str(self.urdf_path),
            package_dirs=[str(d) for d in self.package_dirs],
            geometry_types=pin.GeometryType.VISUAL,
        )
        lock = [full.getJointId(n) for n in self.locked_joints]
        if not lock:
            return visual
        _, visual_reduced = pin.buildReducedModel(full, visual, lock, pin.neutral(full))
        return visual_reduced


def _vector(value: Any, n: int, where: str, what: str) -> FloatArray:
    """A schema-checked list of numbers as a vector of length n, or an error naming the key
    (``where``: ``file, line N: table.key``) and what the n numbers are."""
    if len(value) != n:
        raise RobotConfigError(
            f"{where}: expected {n} {what}, got {len(value)}: {toml_io.show(value)}"
        )
    return np.asarray(value, dtype=np.float64)


def _camera_pose(raw: dict[str, Any], where: str) -> pin.SE3 | FloatArray:
    # Explicit pose (a calibration's output) or look-at (a hand-written rig); the schema has
    # checked the shapes and that every number is finite.
    if "world_T_camera" in raw:
        return as_array(raw["world_T_camera"], f"{where}.world_T_camera", (4, 4))
    if "position" in raw or "rotation" in raw:
        if "position" not in raw or "rotation" not in raw:
            given, other = (
                ("position", "rotation") if "position" in raw else ("rotation", "position")
            )
            raise RobotConfigError(
                f"{where}: give both 'position' and 'rotation' ({given} without {other})"
            )
        T = np.eye(4)
        T[:3, :3] = as_array(raw["rotation"], f"{where}.rotation", (3, 3))
        T[:3, 3] = as_array(raw["position"], f"{where}.position", (3,))
        return T
    if "eye" not in raw or "target" not in raw:
        raise RobotConfigError(
            f"{where}: give the pose as 'eye' + 'target' (+ 'up'), 'position' + 'rotation' "
            "(3x3, columns = camera axes in the world), or 'world_T_camera' (4x4)"
        )
    return look_at(raw["eye"], raw["target"], raw.get("up", (0.0, 0.0, 1.0)))


def _camera(raw: dict[str, Any], where: str) -> Camera:
    """A camera from its schema-checked table (``where``: ``file: cameras.left``)."""
    width = int(raw.get("width", 640))
    height = int(raw.get("height", 480))
    distortion = np.asarray(raw["distortion"], float) if "distortion" in raw else None
    try:
        pose = _camera_pose(raw, where)
        if "K" in raw:
            return Camera(np.asarray(raw["K"], float), pose, width, height, distortion)
        if "fov_deg" in raw:
            return Camera.from_fov(float(raw["fov_deg"]), width, height, pose, distortion)
    except (ValueError, TypeError) as e:
        if isinstance(e, RobotConfigError):
            raise
        raise RobotConfigError(f"{where}: {' '.join(str(e).split())}") from e
    raise RobotConfigError(f"{where}: give either 'K' or 'fov_deg'")


def _plane_normal(points: FloatArray) -> FloatArray:
    """Unit normal of the best-fit plane through the points, signed so that its z is >= 0."""
    if len(points) < 3:
        return np.array([0.0, 0.0, 1.0])
    _, _, vt = np.linalg.svd(points - points.mean(axis=0))
    n = vt[2]
    return -n if n[2] < 0 else n


def _unit(raw: Any, where: str) -> FloatArray:
    v = as_array(raw, where, (3,))
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise RobotConfigError(f"{where}: must be a non-zero vector, got {v.tolist()}")
    return v / n


def _tags(raw: dict[str, Any], points: FloatArray, loc: Callable[[str], str]) -> TagSpec:
    """The ``[tags]`` table (schema-checked) for the control points; ``loc(key)`` says where."""
    m = len(points)
    ids = tuple(int(i) for i in raw.get("ids", range(m)))
    if len(ids) != m:
        raise RobotConfigError(
            f"{loc('ids')}: expected {m} distinct ids >= 0 (one per control point), got "
            f"{len(ids)}: {list(ids)}"
        )
    size = positive(raw.get("size", 0.04), f"{loc('size')} [m]", RobotConfigError)
    margin = non_negative(raw.get("margin", 0.01), f"{loc('margin')} [m]", RobotConfigError)
    normal = _unit(raw["normal"], loc("normal")) if "normal" in raw else _plane_normal(points)
    if m >= 3 and np.abs((points - points.mean(axis=0)) @ normal).max() > 1e-6:
        raise RobotConfigError(
            f"{loc('normal')}: the control points are not in a plane of this normal"
        )
    if "up" in raw:
        up = _unit(raw["up"], loc("up"))
    else:  # the tool axis closest to the plane, for a stable default
        axes = np.eye(3)
        up = axes[int(np.argmin(np.abs(axes @ normal)))]
    up = up - (up @ normal) * normal
    if np.linalg.norm(up) < 1e-6:
        raise RobotConfigError(f"{loc('up')}: must not be parallel to the normal")
    return TagSpec(
        family=str(raw.get("family", "tag36h11")),
        ids=ids,
        size_m=size,
        normal=normal,
        up=up / np.linalg.norm(up),
        margin_m=margin,
    )


def _world(raw: dict[str, Any], nv: int, loc: Callable[[str], str]) -> WorldSpec:
    """The ``[world]`` table (schema-checked: types and ranges) for a model of nv joints."""

    def gain(key: str, default: float) -> FloatArray:
        v = raw.get(key, default)
        if isinstance(v, list):
            return _vector(v, nv, loc(key), "gains (one per joint, or one number for all)")
        return np.full(nv, non_negative(v, loc(key), RobotConfigError))

    return WorldSpec(
        physics_dt=in_range(
            raw.get("physics_dt", 1e-3),
            f"{loc('physics_dt')} [s]",
            0.0,
            0.01,
            low_open=True,
            error=RobotConfigError,
        ),
        kp=gain("kp", 4000.0),
        kv=gain("kv", 200.0),
        armature=non_negative(raw.get("armature", 0.1), loc("armature"), RobotConfigError),
    )


#: At most this many frame names are listed when a tool frame is unknown.
MAX_LISTED_FRAMES = 10


def _unknown_frame(path: Path, name: str, model: pin.Model) -> RobotConfigError:
    """A short error for an unknown tool frame: close matches, else a few frame names."""
    frames = [f.name for f in model.frames]
    close = difflib.get_close_matches(name, frames, n=3, cutoff=0.6)
    if close:
        hint = "did you mean " + " or ".join(repr(c) for c in close) + "?"
    else:
        shown = [f for f in frames if f != "universe"][-MAX_LISTED_FRAMES:]
        hint = f"{len(frames)} frames, the last ones: {', '.join(shown)}"
    return RobotConfigError(f"{path}: model.tool_frame: unknown tool frame {name!r}; {hint}")


def build_urdf_model(urdf_path: Path, where: str) -> pin.Model:
    """The Pinocchio model of a URDF, or one error line (the parser's own output, which it
    prints on the process's stderr, is caught and shortened into the message).

    Raises:
        RobotConfigError: ``{where}: FILE is not a valid URDF: why``.
    """
    import os
    import tempfile
    import xml.etree.ElementTree as ET

    try:
        root = ET.parse(urdf_path).getroot()
    except ET.ParseError as e:
        raise RobotConfigError(
            f"{where}: {urdf_path} is not a valid URDF: invalid XML ({e})"
        ) from e
    if root.tag != "robot":
        raise RobotConfigError(
            f"{where}: {urdf_path} is not a valid URDF: its root element is "
            f"<{root.tag}>, not <robot>"
        )
    with tempfile.TemporaryFile(mode="w+b") as err:
        saved = os.dup(2)
        os.dup2(err.fileno(), 2)
        try:
            return pin.buildModelFromUrdf(str(urdf_path))
        except (ValueError, RuntimeError) as e:
            first = " ".join(str(e).split()).split(" at line ")[0]
            err.seek(0)
            said = " ".join(err.read().decode(errors="replace").split()).split(" at line ")[0]
            raise RobotConfigError(
                f"{where}: {urdf_path} is not a valid URDF: {first}"
                + (f" ({said})" if said else "")
            ) from e
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _urdf_model(
    path: Path, text: str, urdf: dict[str, Any]
) -> tuple[Path, tuple[Path, ...], pin.Model]:
    """The URDF file, its package folders and its full model (``urdf`` schema-checked)."""
    where = at(path, text, "urdf", "path")
    if "distribution" in urdf:
        try:
            urdf_path, root = find_distribution_file(urdf["distribution"], urdf["path"])
        except RobotDataNotFoundError as e:
            raise RobotDataNotFoundError(f"{where}: {e}") from e
        package_dirs: tuple[Path, ...] = (root,)
    else:
        urdf_path = (path.parent / urdf["path"]).resolve()
        if not urdf_path.is_file():
            raise RobotDataNotFoundError(
                f"{where}: URDF file {urdf_path} does not exist (urdf.path = {urdf['path']!r} is "
                f"relative to the robot file's folder {path.parent.resolve()})"
            )
        package_dirs = tuple((path.parent / d).resolve() for d in urdf.get("package_dirs", ["."]))
    return urdf_path, package_dirs, build_urdf_model(urdf_path, where)


def resolve_frame(model: pin.Model, name: str, where: str) -> None:
    """Make ``name`` find the intended frame when several frames of ``model`` share it.

    URDF joints and links make Pinocchio frames of their names; a joint named like a link
    gives two frames of one name. When they coincide (a joint and its own child link) either
    serves. Otherwise the link's (BODY) frame is the tool: the other frames of that name are
    renamed ``NAME@JOINT`` (``@FIXED_JOINT`` ...) in this model, so every lookup by name finds
    the link. Without a link of that name, the error says which frames clash.

    Raises:
        RobotConfigError: several non-coinciding frames of that name and none is a link.
    """
    ids = [i for i, f in enumerate(model.frames) if f.name == name]
    if len(ids) < 2:
        return
    data = model.createData()
    lo, hi = velocity_position_limits(model)  # per velocity index: ±inf on a continuous joint
    q = configuration_of(model, 0.5 * (np.clip(lo, -3.0, 3.0) + np.clip(hi, -3.0, 3.0)) + 0.1)
    pin.framesForwardKinematics(model, data, q)
    first = data.oMf[ids[0]]
    if all(np.allclose(data.oMf[i].homogeneous, first.homogeneous, atol=1e-9) for i in ids[1:]):
        return
    bodies = [i for i in ids if model.frames[i].type == pin.FrameType.BODY]
    kinds = ", ".join(f"{model.frames[i].type.name.lower()} frame" for i in ids)
    if len(bodies) != 1:
        raise RobotConfigError(
            f"{where}: {name!r} names {len(ids)} frames of different poses in the URDF ({kinds}) "
            "and not one link; rename the joint or the link so that the tool frame is unique"
        )
    for i in ids:
        if i != bodies[0]:
            frame = model.frames[i]
            frame.name = f"{name}@{frame.type.name}"
            model.frames[i] = frame


def load_robot(name_or_path: str | Path = "panda") -> RobotSetup:
    """Load a robot setup by name (``robots/NAME.toml``) or TOML path.

    The file is read once and checked against :data:`~constrained_servo.robot.schema.ROBOT_SCHEMA`
    (keys, types, ranges) before anything is built; then what needs the model (lengths per
    joint, joint and frame names, the tags' plane).

    Raises:
        RobotConfigError: an unknown key (with the closest valid one), a missing key, a wrong
            type or range, a missing or invalid URDF, an unknown joint or frame, a vector of the
            wrong length; one line naming the file, the key and, where it can, the line.
        RobotDataNotFoundError: the URDF (or its distribution) does not exist.
    """
    path = robot_file(name_or_path)
    raw, text = toml_io.read(path, ROBOT_SCHEMA, error=RobotConfigError, what="robot file")

    def loc(table: str) -> Callable[[str], str]:
        return lambda key: at(path, text, table, key)

    urdf_path, package_dirs, full = _urdf_model(path, text, raw["urdf"])
    locked = tuple(raw["model"].get("locked_joints", []))
    for n in locked:
        if not full.existJointName(n):
            names = ", ".join(list(full.names)[1:])
            close = difflib.get_close_matches(n, list(full.names)[1:], n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise RobotConfigError(
                f"{at(path, text, 'model', 'locked_joints')}: unknown joint "
                f"{n!r} to lock; {hint}joints: {names}"
            )
    model = (
        pin.buildReducedModel(full, [full.getJointId(n) for n in locked], pin.neutral(full))
        if locked
        else full
    )
    tool_frame = raw["model"]["tool_frame"]
    if not model.existFrame(tool_frame):
        raise _unknown_frame(path, tool_frame, model)
    resolve_frame(model, tool_frame, at(path, text, "model", "tool_frame"))
    points = np.asarray(raw["points"]["tool"], dtype=np.float64)
    cfg = raw["configurations"]
    joints = "joint angles [rad] (one per joint of the model)"
    at_cfg = loc("configurations")
    # angles in the file (nv: one per joint), Pinocchio configurations (nq) here: a
    # continuous joint's angle becomes its (cos, sin)
    q_start = configuration_of(model, _vector(cfg["start"], model.nv, at_cfg("start"), joints))
    q_goal = configuration_of(model, _vector(cfg["goal"], model.nv, at_cfg("goal"), joints))
    q_rest = configuration_of(
        model,
        _vector(cfg["rest"], model.nv, at_cfg("rest"), joints)
        if "rest" in cfg
        else middle_angles(model),
    )
    rig = _rig(raw, path)
    tags = _tags(raw.get("tags", {}), points, loc("tags"))
    world = _world(raw.get("world", {}), model.nv, loc("world"))
    target = (
        parse_target(raw["target"], f"{path}: target", tags.ids if tags is not None else ())
        if "target" in raw
        else None
    )
    control = raw.get("control", {})
    return RobotSetup(
        name=raw.get("name", path.stem),
        urdf_path=urdf_path,
        package_dirs=package_dirs,
        model=model,
        tool_frame=tool_frame,
        points_tool=points,
        q_start=q_start,
        q_goal=q_goal,
        q_rest=q_rest,
        rig=rig,
        gain=float(control.get("gain", 1.0)),
        dt=float(control.get("dt", 0.01)),
        damping=float(control.get("damping", 1e-3)),
        locked_joints=locked,
        raw=raw,
        tags=tags,
        world=world,
        target=target,
    )


def _rig(raw: dict[str, Any], path: Path) -> StereoRig:
    """The ``[cameras.left]`` and ``[cameras.right]`` tables (schema-checked) as a rig."""
    cams = raw.get("cameras", {})
    missing = [n for n in ("left", "right") if n not in cams]
    if missing:
        raise RobotConfigError(
            f"{path}: missing table(s) {', '.join(f'[cameras.{n}]' for n in missing)}"
        )
    try:
        return StereoRig(
            _camera(cams["left"], f"{path}: cameras.left"),
            _camera(cams["right"], f"{path}: cameras.right"),
        )
    except CameraError as e:
        raise RobotConfigError(f"{path}: {e}") from e


def load_rig(path: str | Path) -> StereoRig:
    """A stereo rig from a TOML file with ``[cameras.left]`` and ``[cameras.right]``.

    The camera tables take the robot file's schema (``width``, ``height``, ``K`` or
    ``fov_deg``, and the pose as ``eye``/``target``/``up``, ``position``/``rotation`` or
    ``world_T_camera``), so a robot file is also a rig file; ``constrained-servo
    calibrate`` writes one. The file is read once; what it holds besides the cameras is
    checked against the same schema, without requiring the robot's tables.

    Raises:
        RobotConfigError: a missing file or key, invalid TOML, a wrong type or range, or an
            invalid camera.
    """
    p = Path(path)
    raw, _ = toml_io.read(p, ROBOT_SCHEMA, error=RobotConfigError, required=False, what="rig file")
    return _rig(raw, p)
