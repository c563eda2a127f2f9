"""The frames of a URDF, for choosing a tool frame: ``constrained-servo frames URDF``.

Pinocchio makes one frame per link (``link``), per moving joint (``joint``, with its kind:
revolute, continuous, prismatic ...), per fixed joint (``fixed``) and per extra frame; each
has a parent frame (a link's parent is the joint that carries it, a joint's the link it is
attached to).
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass
from pathlib import Path

import pinocchio as pin

__all__ = [
    "FrameRow",
    "closest_frames",
    "end_frames",
    "format_frames",
    "model_frames",
    "urdf_frames",
]

_KINDS = {
    pin.FrameType.BODY: "link",
    pin.FrameType.JOINT: "joint",
    pin.FrameType.FIXED_JOINT: "fixed",
    pin.FrameType.OP_FRAME: "frame",
    pin.FrameType.SENSOR: "sensor",
}


@dataclass(frozen=True)
class FrameRow:
    """One frame of a model."""

    name: str
    kind: str
    """'link', 'joint', 'fixed', 'frame' or 'sensor'."""
    joint_type: str
    """A moving joint's kind ('revolute', 'continuous', 'prismatic', ...); '' otherwise."""
    parent: str
    """The parent frame's name ('' for the universe)."""


def _joint_type(model: pin.Model, joint: int) -> str:
    jm = model.joints[joint]
    short = jm.shortname()
    if jm.nq == 2 and jm.nv == 1:
        return "continuous"
    if short.startswith("JointModelP"):
        return "prismatic"
    if short.startswith("JointModelR"):
        return "revolute"
    return short.removeprefix("JointModel").lower()


def model_frames(model: pin.Model) -> list[FrameRow]:
    """Every frame of ``model`` but the universe, in the model's order."""
    rows = []
    for i, f in enumerate(model.frames):
        if i == 0:
            continue
        kind = _KINDS.get(f.type, str(f.type.name).lower())
        jt = _joint_type(model, f.parentJoint) if f.type == pin.FrameType.JOINT else ""
        parent = model.frames[f.parentFrame].name if f.parentFrame != i else ""
        rows.append(FrameRow(str(f.name), kind, jt, str(parent)))
    return rows


def urdf_frames(path: Path | str) -> list[FrameRow]:
    """The frames of a URDF file.

    Raises:
        RobotDataNotFoundError: no such file.
        RobotConfigError: not a valid URDF (one line naming the file).
    """
    from ..exceptions import RobotDataNotFoundError
    from ..robot.setup import build_urdf_model

    p = Path(path).expanduser()
    if not p.is_file():
        raise RobotDataNotFoundError(f"frames: no such file: {p}")
    return model_frames(build_urdf_model(p, "frames"))


def format_frames(rows: list[FrameRow]) -> str:
    """A plain table: name, kind (with a joint's type), parent."""
    kinds = [r.kind + (f" ({r.joint_type})" if r.joint_type else "") for r in rows]
    w1 = max([len("name")] + [len(r.name) for r in rows])
    w2 = max([len("kind")] + [len(k) for k in kinds])
    lines = [f"{'name':<{w1}}  {'kind':<{w2}}  parent"]
    lines += [f"{r.name:<{w1}}  {k:<{w2}}  {r.parent}" for r, k in zip(rows, kinds, strict=True)]
    return "\n".join(lines)


def closest_frames(name: str, model: pin.Model, n: int = 6) -> list[str]:
    """The ``n`` frame names of ``model`` closest to ``name`` (links, joints and frames alike,
    the universe aside), closest first; names containing ``name`` (or contained in it) first."""
    frames = list(dict.fromkeys(str(f.name) for f in model.frames[1:]))
    low = name.lower()

    def score(f: str) -> tuple[bool, float]:
        fl = f.lower()
        return (low in fl or fl in low, difflib.SequenceMatcher(None, low, fl).ratio())

    return sorted(frames, key=score, reverse=True)[:n]


def end_frames(model: pin.Model) -> list[str]:
    """The frames no other frame hangs from: the ends of the chains (tool candidates)."""
    parents = {f.parentFrame for i, f in enumerate(model.frames) if i}
    return [str(f.name) for i, f in enumerate(model.frames) if i and i not in parents]
