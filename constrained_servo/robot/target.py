r"""A tagged target as data: its tags, where it stands, and where the tool goes relative to it.

A ``[target]`` table (in a robot file or a file of its own)::

    [target]
    family = "tag36h11"
    ids = [10, 11, 12, 13]           # distinct from the tool's [tags].ids
    size = 0.04                      # side of each tag's black square [m]
    tags = [                         # each tag's pose in the object frame: [x, y, z, rx, ry, rz]
      [-0.05, 0.05, 0.0, 0.0, 0.0, 0.0],   # [m] and rotation vector [rad] (or a 4x4)
      ...
    ]
    pose = [0.45, -0.2, 0.2, 0.0, 0.0, 0.0]   # default world_T_target (world frame)
    tool_in_target = [x, y, z, rx, ry, rz]     # the goal: target_T_tool (or a 4x4)
    # taught = "goal.toml"                     # ... or a taught goal (a path)

Tag frame: origin at the tag's centre, :math:`+z` out of the printed face (towards the
cameras), :math:`+y` towards the top edge of the tag image, :math:`x = y \times z`: seen from
:math:`+z` the tag image is upright, as on the tool's plate (:mod:`constrained_servo.world.plate`).
Corners come in OpenCV's marker order: top-left, top-right, bottom-right, bottom-left.

Motions (``--target-motion``): ``line:VX,VY,VZ`` [m/s] and ``circle:RADIUS,PERIOD`` [m, s] (a
translation on a horizontal circle of the world that starts at the start pose, counter-clockwise
seen from above, orientation fixed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .. import toml_io as tomllib
from .._types import FloatArray
from ..exceptions import InvalidInputError, RobotConfigError
from .schema import TAG_FAMILIES

#: Keys of a ``[target]`` table.
TARGET_KEYS = ("family", "ids", "size", "tags", "pose", "tool_in_target", "taught")
#: Smallest area of the triangle of three tag centres that counts as non-collinear [m^2].
MIN_TRIANGLE_AREA = 1e-6
#: Tolerance of ``R^T R = I`` and ``det R = 1`` for a 4x4 given as a rigid transform [-].
RIGID_TOL = 1e-6


def pose_matrix(pose6: ArrayLike) -> FloatArray:
    """4x4 transform of ``[x, y, z, rx, ry, rz]`` (translation [m], rotation vector [rad])."""
    v = np.asarray(pose6, float)
    T = np.eye(4)
    T[:3, :3] = pin.exp3(v[3:6])
    T[:3, 3] = v[:3]
    return T


def pose_vector(T: ArrayLike) -> FloatArray:
    """``[x, y, z, rx, ry, rz]`` of a 4x4 transform (the inverse of :func:`pose_matrix`)."""
    M = np.asarray(T, float)
    return np.concatenate([M[:3, 3], pin.log3(M[:3, :3])])


def _finite_numbers(value: Any) -> bool:
    return isinstance(value, (list, tuple)) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value
    )


def _pose(value: Any, where: str) -> FloatArray:
    """A pose given as 6 numbers or a 4x4 rigid transform (rows), as a 4x4 array."""
    if _finite_numbers(value) and len(value) == 6:
        return pose_matrix(value)
    if (
        isinstance(value, (list, tuple))
        and len(value) == 4
        and all(_finite_numbers(r) and len(r) == 4 for r in value)
    ):
        T = np.asarray(value, float)
        R = T[:3, :3]
        rigid = (
            np.allclose(T[3], [0, 0, 0, 1], atol=RIGID_TOL)
            and np.allclose(R.T @ R, np.eye(3), atol=RIGID_TOL)
            and abs(np.linalg.det(R) - 1.0) < RIGID_TOL
        )
        if not rigid:
            raise RobotConfigError(
                f"{where}: not a rigid transform (need R^T R = I, det R = 1, last row "
                f"[0, 0, 0, 1] within {RIGID_TOL:g}), got {T.tolist()}"
            )
        return T
    raise RobotConfigError(
        f"{where}: expected a pose [x, y, z, rx, ry, rz] ([m], rotation vector [rad]) or a "
        f"4x4 rigid transform, of finite numbers, got {value!r}"
    )


@dataclass(frozen=True)
class TargetSpec:
    """A tagged object the cameras see, and the tool's goal relative to it.

    Args:
        family: Tag family, e.g. ``"tag36h11"``.
        ids: Tag ids, distinct from the tool's.
        size_m: Side of each tag's black square [m].
        tag_poses: (n, 4, 4) pose of each tag in the object frame (``target_T_tag``) [m].
        world_T_target: (4, 4) default placement of the object in the world [m].
        tool_in_target: (4, 4) goal pose of the tool frame in the object frame
            (``target_T_tool``) [m], or None with a taught goal.
        taught: Path of a taught goal file, or None.
        source: Where the spec came from (for messages).
    """

    family: str
    ids: tuple[int, ...]
    size_m: float
    tag_poses: FloatArray
    world_T_target: FloatArray
    tool_in_target: FloatArray | None = None
    taught: Path | None = None
    source: str = field(default="", compare=False)

    def tag_corners(self) -> dict[int, FloatArray]:
        """Tag id -> (4, 3) corners of its black square in the object frame [m], OpenCV order
        (the tag image's top-left, top-right, bottom-right, bottom-left)."""
        h = 0.5 * self.size_m
        local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
        return {
            i: local @ T[:3, :3].T + T[:3, 3] for i, T in zip(self.ids, self.tag_poses, strict=True)
        }

    def corner_points(self) -> FloatArray:
        """(4n, 3) every tag's corners in the object frame [m], tags in ``ids`` order."""
        return np.concatenate(list(self.tag_corners().values()))

    def at(self, world_T_target: ArrayLike) -> TargetSpec:
        """The same target placed elsewhere (``--target-pose``)."""
        T = np.asarray(world_T_target, float)
        if T.shape == (6,):
            T = pose_matrix(T)
        return replace(self, world_T_target=_pose(T.tolist(), "world_T_target"))


def parse_target(raw: dict[str, Any], where: str, tool_ids: ArrayLike = ()) -> TargetSpec:
    """A :class:`TargetSpec` from a ``[target]`` table.

    Args:
        raw: The table's contents.
        where: ``"FILE: target"``, prefixing every error.
        tool_ids: The tool's tag ids, which the target's must not reuse.

    Raises:
        RobotConfigError: one line naming the file and field: an unknown key, ids that overlap
            the tool's or repeat, fewer than three tags, collinear tag centres, a pose that is not
            6 finite numbers or a 4x4 rigid transform, both or neither goal encodings.
    """
    if not isinstance(raw, dict):
        raise RobotConfigError(f"{where}: expected a table, got {raw!r}")
    for key in raw:
        if key not in TARGET_KEYS:
            raise RobotConfigError(
                f"{where}.{key}: unknown key; valid keys: {', '.join(TARGET_KEYS)}"
            )
    ids_raw = raw.get("ids")
    if not (
        isinstance(ids_raw, list)
        and all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in ids_raw)
    ):
        raise RobotConfigError(
            f"{where}.ids: expected a list of non-negative integers, got {ids_raw!r}"
        )
    ids = tuple(ids_raw)
    if len(set(ids)) != len(ids):
        raise RobotConfigError(f"{where}.ids: ids must be distinct, got {list(ids)}")
    if len(ids) < 3:
        raise RobotConfigError(
            f"{where}.ids: a target needs at least three tags for a pose, got {len(ids)}"
        )
    tool = {int(i) for i in np.asarray(tool_ids, int).ravel()}
    overlap = sorted(tool & set(ids))
    if overlap:
        raise RobotConfigError(
            f"{where}.ids: ids {overlap} are the tool's (tool ids {sorted(tool)}); use others"
        )
    size = raw.get("size")
    if isinstance(size, bool) or not isinstance(size, (int, float)) or not 0 < size <= 1.0:
        raise RobotConfigError(f"{where}.size: expected a tag side in (0, 1] [m], got {size!r}")
    family = raw.get("family", "tag36h11")
    if family not in TAG_FAMILIES:
        raise RobotConfigError(
            f"{where}.family: expected one of {', '.join(TAG_FAMILIES)}, got {family!r}"
        )
    tags = raw.get("tags")
    if not isinstance(tags, list) or len(tags) != len(ids):
        n = len(tags) if isinstance(tags, list) else repr(tags)
        raise RobotConfigError(f"{where}.tags: expected {len(ids)} tag poses (one per id), got {n}")
    tag_poses = np.stack([_pose(t, f"{where}.tags[{k}]") for k, t in enumerate(tags)])
    centres = tag_poses[:, :3, 3]
    c = centres - centres.mean(axis=0)
    # Largest triangle area spanned: half the product of the two largest singular values.
    sv = np.linalg.svd(c, compute_uv=False)
    if 0.5 * sv[0] * sv[1] < MIN_TRIANGLE_AREA:
        raise RobotConfigError(
            f"{where}.tags: the tag centres are collinear (no rotation about their line can be "
            f"measured); place at least three off one line, got {centres.tolist()}"
        )
    if "pose" not in raw:
        raise RobotConfigError(f"{where}.pose: missing key (the default [x, y, z, rx, ry, rz])")
    world_T_target = _pose(raw["pose"], f"{where}.pose")
    has_points, has_taught = "tool_in_target" in raw, "taught" in raw
    if has_points == has_taught:
        raise RobotConfigError(
            f"{where}: give the goal as exactly one of `tool_in_target` (a pose) or `taught` "
            f"(a file), got {'both' if has_points else 'neither'}"
        )
    tool_in_target = _pose(raw["tool_in_target"], f"{where}.tool_in_target") if has_points else None
    taught = None
    if has_taught:
        if not isinstance(raw["taught"], str) or not raw["taught"]:
            raise RobotConfigError(f"{where}.taught: expected a file path, got {raw['taught']!r}")
        taught = Path(raw["taught"])
    return TargetSpec(
        family=str(family),
        ids=ids,
        size_m=float(size),
        tag_poses=tag_poses,
        world_T_target=world_T_target,
        tool_in_target=tool_in_target,
        taught=taught,
        source=where,
    )


def load_target(path: str | Path, tool_ids: ArrayLike = ()) -> TargetSpec:
    """The ``[target]`` table of a TOML file (a robot file or a target file of its own).

    A relative ``taught`` path is resolved against the file's folder.

    Raises:
        RobotConfigError: a missing file or table, invalid TOML, or an invalid table (see
            :func:`parse_target`).
    """
    p = Path(path)
    if not p.is_file():
        raise RobotConfigError(f"target file {p} does not exist")
    try:
        raw = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RobotConfigError(f"{p}: invalid TOML: {e}") from e
    if "target" not in raw:
        raise RobotConfigError(f"{p}: no [target] table")
    spec = parse_target(raw["target"], f"{p}: target", tool_ids)
    if spec.taught is not None and not spec.taught.is_absolute():
        spec = replace(spec, taught=(p.parent / spec.taught).resolve())
    return spec


def _numbers(text: str, n: int, what: str, forms: str, spec: str | None = None) -> list[float]:
    """``n`` finite comma-separated numbers of ``text``, or an error naming ``spec`` (default
    ``text``) and the valid forms."""
    try:
        values = [float(x) for x in text.split(",")]
    except ValueError:
        values = []
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise InvalidInputError(
            f"{what} {text if spec is None else spec!r} does not parse; valid forms: {forms}"
        )
    return values


def parse_pose(text: str) -> FloatArray:
    """``"X,Y,Z,RX,RY,RZ"`` (world frame [m], rotation vector [rad]) -> 4x4 transform.

    Raises:
        InvalidInputError: not six finite comma-separated numbers.
    """
    return pose_matrix(_numbers(text, 6, "pose", "X,Y,Z,RX,RY,RZ ([m], rotation vector [rad])"))


@dataclass(frozen=True)
class TargetMotion:
    """A prescribed motion of the target from ``start``.

    Args:
        kind: ``"static"``, ``"line"`` or ``"circle"``.
        velocity: (3,) constant velocity of a line [m/s] (zeros otherwise).
        radius_m: Radius of a circle [m] (0 otherwise).
        period_s: Period of a circle [s] (inf otherwise).
        start: (4, 4) world_T_target at t = 0 [m].
    """

    kind: str
    velocity: FloatArray = field(default_factory=lambda: np.zeros(3))
    radius_m: float = 0.0
    period_s: float = math.inf
    start: FloatArray = field(default_factory=lambda: np.eye(4))

    def starting_at(self, world_T_target: ArrayLike) -> TargetMotion:
        """The same motion from another start pose (4x4)."""
        return replace(self, start=np.array(world_T_target, float))

    def _offset(self, t: float) -> tuple[FloatArray, FloatArray]:
        """Displacement [m] and velocity [m/s] of the origin at time t [s]."""
        if self.kind == "line":
            return self.velocity * t, self.velocity.copy()
        if self.kind == "circle":
            w = 2.0 * math.pi / self.period_s
            r = self.radius_m
            ca, sa = math.cos(w * t), math.sin(w * t)
            return np.array([r * (ca - 1.0), r * sa, 0.0]), np.array([-r * w * sa, r * w * ca, 0.0])
        return np.zeros(3), np.zeros(3)

    def pose_at(self, t: float) -> FloatArray:
        """world_T_target(t) (4, 4) [m] at time t [s]."""
        T = self.start.copy()
        T[:3, 3] += self._offset(t)[0]
        return T

    def twist_at(self, t: float) -> FloatArray:
        """(6,) twist (v [m/s], w [rad/s]) of the target at t, world-aligned at its origin."""
        return np.concatenate([self._offset(t)[1], np.zeros(3)])


#: The valid forms of a motion spec, for messages.
MOTION_FORMS = "line:VX,VY,VZ [m/s] or circle:RADIUS,PERIOD [m, s]"


def parse_motion(text: str, start: ArrayLike | None = None) -> TargetMotion:
    """``"line:VX,VY,VZ"`` [m/s] or ``"circle:RADIUS,PERIOD"`` [m, s] -> a :class:`TargetMotion`.

    Args:
        text: The spec.
        start: world_T_target at t = 0 (default identity; see :meth:`TargetMotion.starting_at`).

    Raises:
        InvalidInputError: an unknown kind, the wrong count of numbers, a non-finite number, a
            radius <= 0 or a period <= 0; the message names the spec and the valid forms.
    """
    T0 = np.eye(4) if start is None else np.array(start, float)
    kind, sep, rest = text.partition(":")
    if not sep or kind not in ("line", "circle"):
        raise InvalidInputError(
            f"target motion {text!r} does not parse; valid forms: {MOTION_FORMS}"
        )
    if kind == "line":
        v = _numbers(rest, 3, "target motion", MOTION_FORMS, text)
        return TargetMotion("line", velocity=np.array(v), start=T0)
    r, period = _numbers(rest, 2, "target motion", MOTION_FORMS, text)
    if not (r > 0 and period > 0):
        raise InvalidInputError(
            f"target motion {text!r}: radius and period must be > 0; valid forms: {MOTION_FORMS}"
        )
    return TargetMotion("circle", radius_m=r, period_s=period, start=T0)


def static_motion(start: ArrayLike) -> TargetMotion:
    """A target that stays at ``start`` (4x4)."""
    return TargetMotion("static", start=np.array(start, float))
