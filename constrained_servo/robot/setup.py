"""Robot setups as data: ``robots/NAME.toml`` -> model, tool, points, rig, gains.

URDF files come from an installed distribution (``example-robot-data`` ships its
URDFs and meshes under its install prefix, with no Python module), found through
``importlib.metadata``, or from a path relative to the TOML file.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from .. import toml_io as tomllib
from .._checks import as_array
from ..exceptions import CameraError, RobotConfigError, RobotDataNotFoundError
from ..geometry.camera import Camera, look_at
from ..geometry.stereo import StereoRig

FloatArray = NDArray[np.float64]

#: Keys of a camera table (``[cameras.left]``, ``[cameras.right]``).
CAMERA_KEYS = (
    "width",
    "height",
    "K",
    "fov_deg",
    "distortion",
    "eye",
    "target",
    "up",
    "position",
    "rotation",
    "world_T_camera",
)
#: Valid keys of a robot file, per table ("" is the top level). A rig file takes the same
#: schema (a robot file is a rig file); ``[calibration]`` is free-form (written by calibrate).
FILE_KEYS: dict[str, tuple[str, ...]] = {
    "": (
        "name",
        "urdf",
        "model",
        "points",
        "tags",
        "configurations",
        "control",
        "world",
        "cameras",
        "fundamental",
        "calibration",
    ),
    "urdf": ("distribution", "path", "package_dirs"),
    "model": ("tool_frame", "locked_joints"),
    "points": ("tool",),
    "tags": ("family", "ids", "size", "normal", "up", "margin"),
    "configurations": ("start", "goal", "rest"),
    "control": ("gain", "dt", "damping"),
    "world": ("physics_dt", "kp", "kv", "armature"),
    "cameras": ("left", "right"),
    "cameras.left": CAMERA_KEYS,
    "cameras.right": CAMERA_KEYS,
    "fundamental": ("F", "F_estimated"),
}


def key_line(text: str, table: str, key: str) -> int | None:
    """The 1-based line of ``key = ...`` in ``[table]`` of a TOML text ("" the top level),
    or of the header ``[table.key]``; None when not found (e.g. an inline table)."""
    current = ""
    header = f"{table}.{key}" if table else key
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith("["):
            current = stripped.strip("[]").split("#")[0].strip().replace(" ", "")
            if current == header:
                return n
            continue
        name = stripped.split("=", 1)[0].strip().strip('"').strip("'")
        if "=" in stripped and current == table and name == key:
            return n
    return None


def _at(path: Path, text: str | None, table: str, key: str) -> str:
    """``file, line N: table.key`` (the line when it can be found) for error messages."""
    line = key_line(text, table, key) if text is not None else None
    dotted = f"{table}.{key}" if table else key
    return f"{path}, line {line}: {dotted}" if line is not None else f"{path}: {dotted}"


def check_keys(raw: dict[str, Any], path: Path, text: str | None = None) -> None:
    """Raise on a key that no table of :data:`FILE_KEYS` knows, naming the closest valid key.

    Raises:
        RobotConfigError: ``file, line N: table.key: unknown key; did you mean `...`?``.
    """

    def walk(table: dict[str, Any], name: str) -> None:
        valid = FILE_KEYS.get(name)
        if valid is None:
            return
        for key, value in table.items():
            if key not in valid:
                close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
                hint = f"did you mean `{close[0]}`? " if close else ""
                where = f"[{name}]" if name else "the top level"
                raise RobotConfigError(
                    f"{_at(path, text, name, key)}: unknown key `{key}` in {where}; {hint}"
                    f"valid keys: {', '.join(valid)}"
                )
            sub = f"{name}.{key}" if name else key
            if isinstance(value, dict):
                walk(value, sub)

    walk(raw, "")


def _rows(value: Any, where: str, width: int, what: str, count: int | None = None) -> FloatArray:
    """A list of rows of ``width`` numbers (``count`` of them, if given), or an error naming
    the key, the row and the expected length."""
    if not isinstance(value, (list, tuple)) or not value:
        raise RobotConfigError(f"{where}: expected a list of rows of {width} {what}, got {value!r}")
    if count is not None and len(value) != count:
        raise RobotConfigError(
            f"{where}: expected {count} rows of {width} {what}, got {len(value)}"
        )
    for i, row in enumerate(value):
        if not isinstance(row, (list, tuple)) or len(row) != width:
            got = f"{len(row)} numbers" if isinstance(row, (list, tuple)) else repr(row)
            raise RobotConfigError(
                f"{where}: row {i + 1} ({row!r}) has {got}, expected {width} {what}"
            )
    try:
        return as_array(value, where, (len(value), width))
    except ValueError as e:
        raise RobotConfigError(str(e)) from e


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
    q_goal: FloatArray
    q_rest: FloatArray
    rig: StereoRig
    gain: float
    dt: float
    damping: float
    locked_joints: tuple[str, ...]
    raw: dict[str, Any] = field(repr=False)
    tags: TagSpec | None = None
    world: WorldSpec = field(default_factory=WorldSpec)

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


def _vector(raw: dict[str, Any], key: str, n: int, where: str) -> FloatArray:
    """``raw[key]`` as a vector of length n; ``where`` ("file: table") prefixes errors once."""
    if key not in raw:
        raise RobotConfigError(f"{where}: missing key {key!r}")
    try:
        return as_array(raw[key], f"{where}.{key}", (n,))
    except ValueError as e:
        raise RobotConfigError(str(e)) from e


def _number(raw: dict[str, Any], key: str, default: float, where: str) -> float:
    """``raw[key]`` (or ``default``) as a float, or an error naming the file and key."""
    v = raw.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise RobotConfigError(f"{where}.{key}: expected a number, got {v!r}")
    return float(v)


def _camera_pose(raw: dict[str, Any], where: str) -> pin.SE3 | FloatArray:
    # Explicit pose (a calibration's output) or look-at (a hand-written rig).
    if "world_T_camera" in raw:
        try:
            return as_array(raw["world_T_camera"], f"{where}.world_T_camera", (4, 4))
        except ValueError as e:
            raise RobotConfigError(f"{where}.world_T_camera: {e}") from e
    if "position" in raw or "rotation" in raw:
        try:
            T = np.eye(4)
            T[:3, :3] = as_array(raw["rotation"], f"{where}.rotation", (3, 3))
            T[:3, 3] = as_array(raw["position"], f"{where}.position", (3,))
        except (KeyError, ValueError) as e:
            raise RobotConfigError(f"{where}: give both 'position' and 'rotation' ({e})") from e
        return T
    if "eye" not in raw or "target" not in raw:
        raise RobotConfigError(
            f"{where}: give the pose as 'eye' + 'target' (+ 'up'), 'position' + 'rotation' "
            "(3x3, columns = camera axes in the world), or 'world_T_camera' (4x4)"
        )
    return look_at(raw["eye"], raw["target"], raw.get("up", (0.0, 0.0, 1.0)))


def _distortion(raw: dict[str, Any], where: str) -> FloatArray | None:
    """The optional ``distortion = [k1, k2, p1, p2, k3]`` of a camera table (OpenCV's order)."""
    if "distortion" not in raw:
        return None
    v = raw["distortion"]
    ok = isinstance(v, list) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in v
    )
    if not ok or len(v) != 5 or not np.all(np.isfinite(np.asarray(v, float))):
        got = f"{len(v)} values" if isinstance(v, list) else repr(v)
        raise RobotConfigError(
            f"{where}.distortion: expected 5 finite numbers [k1, k2, p1, p2, k3] "
            f"(OpenCV's order), got {got}"
        )
    return np.asarray(v, float)


def _camera(raw: dict[str, Any], where: str) -> Camera:
    width = int(_number(raw, "width", 640, where))
    height = int(_number(raw, "height", 480, where))
    distortion = _distortion(raw, where)
    try:
        pose = _camera_pose(raw, where)
        if "K" in raw:
            return Camera(np.asarray(raw["K"], float), pose, width, height, distortion)
        if "fov_deg" in raw:
            return Camera.from_fov(
                _number(raw, "fov_deg", 0.0, where), width, height, pose, distortion
            )
    except (ValueError, TypeError) as e:
        if isinstance(e, RobotConfigError):
            raise
        raise RobotConfigError(f"{where}: {' '.join(str(e).split())}") from e
    raise RobotConfigError(f"{where}: give either 'K' or 'fov_deg'")


#: Matrix-valued camera keys: (rows, numbers per row, what a row holds).
_CAMERA_MATRICES = {
    "K": (3, 3, "numbers (3x3 intrinsics [px])"),
    "rotation": (3, 3, "numbers (3x3, columns = camera axes)"),
    "world_T_camera": (4, 4, "numbers (4x4 pose [m])"),
}


def _check_camera_rows(raw: dict[str, Any], where: str) -> None:
    """Malformed rows of the camera's matrices: an error naming the key, row and length."""
    for key, (count, width, what) in _CAMERA_MATRICES.items():
        if key in raw:
            _rows(raw[key], f"{where}.{key}", width, what, count)


def _plane_normal(points: FloatArray) -> FloatArray:
    """Unit normal of the best-fit plane through the points, signed so that its z is >= 0."""
    if len(points) < 3:
        return np.array([0.0, 0.0, 1.0])
    _, _, vt = np.linalg.svd(points - points.mean(axis=0))
    n = vt[2]
    return -n if n[2] < 0 else n


def _unit(raw: Any, where: str) -> FloatArray:
    try:
        v = as_array(raw, where, (3,))
    except ValueError as e:
        raise RobotConfigError(f"{where}: {e}") from e
    n = np.linalg.norm(v)
    if n < 1e-9:
        raise RobotConfigError(f"{where}: must be a non-zero vector, got {v.tolist()}")
    return v / n


def _tags(raw: dict[str, Any], points: FloatArray, where: str) -> TagSpec:
    m = len(points)
    ids = tuple(int(i) for i in raw.get("ids", range(m)))
    if len(ids) != m or len(set(ids)) != m or min(ids, default=0) < 0:
        raise RobotConfigError(f"{where}.ids: need {m} distinct non-negative ids, got {list(ids)}")
    size = float(raw.get("size", 0.04))
    margin = float(raw.get("margin", 0.01))
    if not (size > 0.0 and np.isfinite(size)) or not (margin >= 0.0 and np.isfinite(margin)):
        raise RobotConfigError(f"{where}: size must be > 0 and margin >= 0, got {size}, {margin}")
    normal = _unit(raw["normal"], f"{where}.normal") if "normal" in raw else _plane_normal(points)
    if m >= 3 and np.abs((points - points.mean(axis=0)) @ normal).max() > 1e-6:
        raise RobotConfigError(
            f"{where}.normal: the control points are not in a plane of this normal"
        )
    if "up" in raw:
        up = _unit(raw["up"], f"{where}.up")
    else:  # the tool axis closest to the plane, for a stable default
        axes = np.eye(3)
        up = axes[int(np.argmin(np.abs(axes @ normal)))]
    up = up - (up @ normal) * normal
    if np.linalg.norm(up) < 1e-6:
        raise RobotConfigError(f"{where}.up: must not be parallel to the normal")
    return TagSpec(
        family=str(raw.get("family", "tag36h11")),
        ids=ids,
        size_m=size,
        normal=normal,
        up=up / np.linalg.norm(up),
        margin_m=margin,
    )


def _world(raw: dict[str, Any], nv: int, where: str) -> WorldSpec:
    def gain(key: str, default: float) -> FloatArray | float:
        v = raw.get(key, default)
        arr = np.asarray(v, dtype=float)
        if arr.ndim == 0:
            arr = np.full(nv, float(arr))
        if arr.shape != (nv,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise RobotConfigError(
                f"{where}.{key}: need a non-negative number or {nv} of them, got {v}"
            )
        return arr

    dt = float(raw.get("physics_dt", 1e-3))
    if not 0.0 < dt <= 0.01:
        raise RobotConfigError(f"{where}.physics_dt: must be in (0, 0.01] s, got {dt}")
    return WorldSpec(
        physics_dt=dt,
        kp=gain("kp", 4000.0),
        kv=gain("kv", 200.0),
        armature=float(raw.get("armature", 0.1)),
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
    """The URDF file, its package folders and its full model, or an error naming the key."""
    if "path" not in urdf:
        raise RobotConfigError(
            f"{path}: urdf.path: missing key (the URDF file, relative to the "
            "robot file or inside urdf.distribution)"
        )
    where = _at(path, text, "urdf", "path")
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
    q = (
        0.5
        * (
            np.clip(model.lowerPositionLimit, -3.0, 3.0)
            + np.clip(model.upperPositionLimit, -3.0, 3.0)
        )
        + 0.1
    )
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

    Raises:
        RobotConfigError: an unknown key (with the closest valid one), a missing or invalid
            URDF, an unknown joint or frame, a malformed row or vector; the message names the
            file, the key and, where it can, the line.
        RobotDataNotFoundError: the URDF (or its distribution) does not exist.
    """
    path = robot_file(name_or_path)
    text = path.read_text()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise RobotConfigError(f"{path}: invalid TOML: {e}") from e
    check_keys(raw, path, text)
    try:
        urdf_path, package_dirs, full = _urdf_model(path, text, raw["urdf"])
        locked = tuple(raw.get("model", {}).get("locked_joints", []))
        for n in locked:
            if not full.existJointName(n):
                names = ", ".join(list(full.names)[1:])
                close = difflib.get_close_matches(n, list(full.names)[1:], n=1)
                hint = f"did you mean {close[0]!r}? " if close else ""
                raise RobotConfigError(
                    f"{_at(path, text, 'model', 'locked_joints')}: unknown joint "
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
        resolve_frame(model, tool_frame, _at(path, text, "model", "tool_frame"))
        points = _rows(
            raw["points"]["tool"],
            _at(path, text, "points", "tool"),
            3,
            "coordinates [m] (x, y, z in the tool frame)",
        )
        cfg = raw["configurations"]
        q_start = _vector(cfg, "start", model.nq, f"{path}: configurations")
        q_goal = _vector(cfg, "goal", model.nq, f"{path}: configurations")
        q_rest = (
            _vector(cfg, "rest", model.nq, f"{path}: configurations")
            if "rest" in cfg
            else (0.5 * (model.lowerPositionLimit + model.upperPositionLimit))
        )
        rig = _rig(raw, path)
        control = raw.get("control", {})
        tags = _tags(raw.get("tags", {}), points, f"{path}: tags")
        world = _world(raw.get("world", {}), model.nv, f"{path}: world")
        where = f"{path}: control"
        gain = _number(control, "gain", 1.0, where)
        dt = _number(control, "dt", 0.01, where)
        damping = _number(control, "damping", 1e-3, where)
    except KeyError as e:
        raise RobotConfigError(f"{path}: missing key {e}") from e
    return RobotSetup(
        name=str(raw.get("name", path.stem)),
        urdf_path=urdf_path,
        package_dirs=package_dirs,
        model=model,
        tool_frame=tool_frame,
        points_tool=points,
        q_start=q_start,
        q_goal=q_goal,
        q_rest=q_rest,
        rig=rig,
        gain=gain,
        dt=dt,
        damping=damping,
        locked_joints=locked,
        raw=raw,
        tags=tags,
        world=world,
    )


def _rig(raw: dict[str, Any], path: Path) -> StereoRig:
    """The ``[cameras.left]`` and ``[cameras.right]`` tables as a rig."""
    cams = raw["cameras"]
    missing = [n for n in ("left", "right") if n not in cams]
    if missing:
        raise RobotConfigError(
            f"{path}: missing table(s) {', '.join(f'[cameras.{n}]' for n in missing)}"
        )
    for name in ("left", "right"):
        _check_camera_rows(cams[name], f"{path}: cameras.{name}")
    return StereoRig(
        _camera(cams["left"], f"{path}: cameras.left"),
        _camera(cams["right"], f"{path}: cameras.right"),
    )


def load_rig(path: str | Path) -> StereoRig:
    """A stereo rig from a TOML file with ``[cameras.left]`` and ``[cameras.right]``.

    The camera tables take the robot file's schema (``width``, ``height``, ``K`` or
    ``fov_deg``, and the pose as ``eye``/``target``/``up``, ``position``/``rotation`` or
    ``world_T_camera``), so a robot file is also a rig file; ``constrained-servo
    calibrate`` writes one.

    Raises:
        RobotConfigError: a missing file or key, invalid TOML or an invalid camera.
    """
    p = Path(path)
    if not p.is_file():
        raise RobotConfigError(f"rig file {p} does not exist")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RobotConfigError(f"{p}: invalid TOML: {e}") from e
    check_keys(raw, p, p.read_text())
    try:
        return _rig({"cameras": raw.get("cameras", {})}, p)
    except CameraError as e:
        raise RobotConfigError(f"{p}: {e}") from e
