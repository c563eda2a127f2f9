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
import tomllib
from numpy.typing import NDArray

from ._checks import as_array
from .camera import Camera, look_at
from .exceptions import RobotConfigError, RobotDataNotFoundError
from .stereo import StereoRig

FloatArray = NDArray[np.float64]

#: Folder holding the robot files shipped with the project (also installed as package data).
ROBOTS_DIRS = (
    Path(__file__).resolve().parent / "robots",
    Path(__file__).resolve().parent.parent / "robots",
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
    raise RobotDataNotFoundError(
        f"{relative!r} not found in the installed distribution {distribution!r} "
        f"{dist.version}; reinstall it ('pip install --force-reinstall {distribution}')"
    )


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


def _camera(raw: dict[str, Any], where: str) -> Camera:
    for key in ("eye", "target"):
        if key not in raw:
            raise RobotConfigError(f"{where}: missing key {key!r}")
    width = int(_number(raw, "width", 640, where))
    height = int(_number(raw, "height", 480, where))
    try:
        pose = look_at(raw["eye"], raw["target"], raw.get("up", (0.0, 0.0, 1.0)))
        if "K" in raw:
            return Camera(np.asarray(raw["K"], float), pose, width, height)
        if "fov_deg" in raw:
            return Camera.from_fov(_number(raw, "fov_deg", 0.0, where), width, height, pose)
    except (ValueError, TypeError) as e:
        if isinstance(e, RobotConfigError):
            raise
        raise RobotConfigError(f"{where}: {' '.join(str(e).split())}") from e
    raise RobotConfigError(f"{where}: give either 'K' or 'fov_deg'")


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


def load_robot(name_or_path: str | Path = "panda") -> RobotSetup:
    """Load a robot setup by name (``robots/NAME.toml``) or TOML path."""
    path = robot_file(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RobotConfigError(f"{path}: invalid TOML: {e}") from e
    try:
        urdf = raw["urdf"]
        if "distribution" in urdf:
            urdf_path, root = find_distribution_file(urdf["distribution"], urdf["path"])
            package_dirs: tuple[Path, ...] = (root,)
        else:
            urdf_path = (path.parent / urdf["path"]).resolve()
            if not urdf_path.is_file():
                raise RobotDataNotFoundError(f"{path}: URDF {urdf_path} does not exist")
            package_dirs = tuple((path.parent / d).resolve() for d in urdf.get("package_dirs", ["."]))
        full = pin.buildModelFromUrdf(str(urdf_path))
        locked = tuple(raw.get("model", {}).get("locked_joints", []))
        for n in locked:
            if not full.existJointName(n):
                names = ", ".join(list(full.names)[1:])
                raise RobotConfigError(f"{path}: unknown joint {n!r} to lock; joints: {names}")
        model = (
            pin.buildReducedModel(full, [full.getJointId(n) for n in locked], pin.neutral(full))
            if locked
            else full
        )
        tool_frame = raw["model"]["tool_frame"]
        if not model.existFrame(tool_frame):
            raise _unknown_frame(path, tool_frame, model)
        try:
            points = as_array(raw["points"]["tool"], f"{path}: points.tool", (None, 3))
        except ValueError as e:
            raise RobotConfigError(str(e)) from e
        cfg = raw["configurations"]
        q_start = _vector(cfg, "start", model.nq, f"{path}: configurations")
        q_goal = _vector(cfg, "goal", model.nq, f"{path}: configurations")
        q_rest = _vector(cfg, "rest", model.nq, f"{path}: configurations") if "rest" in cfg else (
            0.5 * (model.lowerPositionLimit + model.upperPositionLimit)
        )
        cams = raw["cameras"]
        rig = StereoRig(_camera(cams["left"], f"{path}: cameras.left"),
                        _camera(cams["right"], f"{path}: cameras.right"))
        control = raw.get("control", {})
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
    )
