r"""Forward kinematics and the tool Jacobian of a ``pin.Model`` as CasADi ``SX`` expressions.

The PyPI ``pin`` wheel has no ``pinocchio.casadi`` (and ``casadi-kin-dyn`` is not on the
index this project installs from), so the joint chain is written here from the model
itself: each joint's placement in its parent (``model.jointPlacements``), its type
(``model.joints[i].shortname()``) and axis, then the tool frame's placement in its
parent joint. Per joint, with :math:`{}^oM_i = {}^oM_{\lambda(i)}\, {}^{\lambda(i)}X_i\,
M_J(q_i)`:

- revolute about a unit axis a (RX, RY, RZ, RevoluteUnaligned; the unbounded RUBX, RUBY,
  RUBZ take (cos, sin) as their two q entries):
  :math:`M_J = (I + \sin\theta [a]_\times + (1 - \cos\theta) [a]_\times^2, 0)`;
- prismatic along a (PX, PY, PZ, PrismaticUnaligned): :math:`M_J = (I, a\, q_i)`.

The Jacobian is Pinocchio's ``LOCAL_WORLD_ALIGNED`` one of the tool frame (the frame of
the screw): for a revolute joint j, :math:`\omega_j = R_j a_j` and
:math:`v_j = \omega_j \times (p_{tool} - p_j)`; for a prismatic one, :math:`v_j = R_j a_j`.
"""

from __future__ import annotations

import hashlib
from typing import Any, NamedTuple

import casadi as ca
import numpy as np
import pinocchio as pin

from ..exceptions import RobotConfigError, UnknownNameError

_AXES = {"X": (1.0, 0.0, 0.0), "Y": (0.0, 1.0, 0.0), "Z": (0.0, 0.0, 1.0)}
REVOLUTE = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned")
# RevoluteUnboundedUnaligned is left out: its Python binding does not expose its axis.
UNBOUNDED = ("JointModelRUBX", "JointModelRUBY", "JointModelRUBZ")
PRISMATIC = ("JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")
SUPPORTED_JOINTS: tuple[str, ...] = REVOLUTE + UNBOUNDED + PRISMATIC

#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any


class ToolKinematics(NamedTuple):
    """Symbolic tool pose and Jacobian."""

    rotation: Sym
    """(3, 3) world_R_tool."""
    position: Sym
    """(3, 1) tool origin in the world [m]."""
    jacobian: Sym
    """(6, nv) LOCAL_WORLD_ALIGNED frame Jacobian, rows (v, omega)."""


def _joint_axis(joint: pin.JointModel, kind: str) -> np.ndarray:
    letter = kind[-1]
    if kind.endswith("Unaligned"):
        axis = np.asarray(joint.extract().axis, dtype=float).reshape(3)
        return axis / np.linalg.norm(axis)
    return np.array(_AXES[letter])


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def _rotation(axis: np.ndarray, c: Sym, s: Sym) -> Sym:
    K = _skew(axis)
    K2 = K @ K
    return ca.SX(np.eye(3)) + s * ca.SX(K) + (1 - c) * ca.SX(K2)


def _frame_id(model: pin.Model, frame: str | int) -> int:
    if isinstance(frame, str):
        if not model.existFrame(frame):
            names = ", ".join(f.name for f in model.frames)
            raise RobotConfigError(f"unknown frame {frame!r}; the model's frames are: {names}")
        return int(model.getFrameId(frame))
    return int(frame)


def _chain(model: pin.Model, frame_id: int) -> list[int]:
    parent = int(model.frames[frame_id].parentJoint)
    chain = [int(j) for j in model.supports[parent] if int(j) != 0]
    for j in chain:
        kind = model.joints[j].shortname()
        if kind not in SUPPORTED_JOINTS:
            raise UnknownNameError(
                f"joint {model.names[j]!r} has type {kind!r}, which symbolic kinematics does "
                f"not support; valid choices: {', '.join(SUPPORTED_JOINTS)}"
            )
    return chain


def tool_kinematics(model: pin.Model, frame: str | int, q: Sym) -> ToolKinematics:
    """Tool pose and Jacobian at the symbolic configuration q (nq,).

    Raises:
        UnknownNameError: a joint on the tool's chain has an unsupported type.
    """
    fid = _frame_id(model, frame)
    chain = _chain(model, fid)
    R, p = ca.SX.eye(3), ca.SX.zeros(3, 1)
    columns: dict[int, tuple[Sym, Sym, bool]] = {}  # idx_v -> (world axis, origin, revolute)
    for j in chain:
        joint, kind = model.joints[j], model.joints[j].shortname()
        X = model.jointPlacements[j]
        p = p + R @ ca.SX(X.translation)
        R = R @ ca.SX(X.rotation)
        axis = _joint_axis(joint, kind)
        qi = q[joint.idx_q]
        if kind in PRISMATIC:
            p = p + R @ ca.SX(axis) * qi
            columns[joint.idx_v] = (R @ ca.SX(axis), p, False)
            continue
        c, s = (ca.cos(qi), ca.sin(qi)) if kind in REVOLUTE else (qi, q[joint.idx_q + 1])
        R = R @ _rotation(axis, c, s)
        columns[joint.idx_v] = (R @ ca.SX(axis), p, True)
    Xf = model.frames[fid].placement
    p_tool = p + R @ ca.SX(Xf.translation)
    R_tool = R @ ca.SX(Xf.rotation)
    J = ca.SX.zeros(6, model.nv)
    for col, (a, origin, revolute) in columns.items():
        if revolute:
            J[0:3, col] = ca.cross(a, p_tool - origin)
            J[3:6, col] = a
        else:
            J[0:3, col] = a
    return ToolKinematics(R_tool, p_tool, J)


def joint_coordinates(model: pin.Model, q: Sym) -> Sym:
    """The joint coordinates (nv,) the position limits bound, of the symbolic configuration q
    (nq,): q itself when nq == nv; else a one-dof joint's q and a continuous joint's angle
    ``atan2(sin, cos)`` (the angle :func:`~constrained_servo.robot.joints.angles_of` gives).

    Raises:
        UnknownNameError: a joint with nq != nv that is not continuous (RUBX, RUBY, RUBZ).
    """
    if model.nq == model.nv:
        return q
    parts: list[Sym] = []
    for j in range(1, model.njoints):
        joint = model.joints[j]
        if joint.nq == joint.nv:
            parts.extend(q[joint.idx_q + k] for k in range(joint.nq))
        elif joint.shortname() in UNBOUNDED:
            parts.append(ca.atan2(q[joint.idx_q + 1], q[joint.idx_q]))
        else:
            raise UnknownNameError(
                f"joint {model.names[j]!r} has type {joint.shortname()!r} (nq={joint.nq}, "
                f"nv={joint.nv}); compiled limits take one-dof and continuous joints: "
                f"{', '.join(SUPPORTED_JOINTS)}"
            )
    return ca.vertcat(*parts)


def wrapped_difference(model: pin.Model, a: Sym, b: Sym) -> Sym:
    """``a - b`` per velocity index (joint coordinates), a continuous joint's entry wrapped
    into [-pi, pi] (the shortest way round, as ``pin.difference``); ``a - b`` when nq == nv."""
    d = a - b
    if model.nq == model.nv:
        return d
    entries = [d[k] for k in range(model.nv)]
    for j in range(1, model.njoints):
        joint = model.joints[j]
        if joint.nq != joint.nv:
            k = joint.idx_v
            entries[k] = ca.atan2(ca.sin(entries[k]), ca.cos(entries[k]))
    return ca.vertcat(*entries)


def kinematics_function(model: pin.Model, frame: str | int) -> ca.Function:
    """``fk(q) -> (R (3x3), p (3), J (6 x nv))`` as a CasADi function."""
    q = ca.SX.sym("q", model.nq)
    k = tool_kinematics(model, frame, q)
    return ca.Function(
        "tool_kinematics",
        [q],
        [k.rotation, k.position, k.jacobian],
        ["q"],
        ["rotation", "position", "jacobian"],
    )


def model_digest(model: pin.Model, frame: str | int) -> str:
    """A hash of everything the tool kinematics depend on (chain, joint types, placements)."""
    fid = _frame_id(model, frame)
    h = hashlib.sha256()
    h.update(f"{model.nq} {model.nv} {fid}".encode())
    for j in _chain(model, fid):
        joint = model.joints[j]
        kind = joint.shortname()
        h.update(f"{j} {kind} {joint.idx_q} {joint.idx_v}".encode())
        h.update(_joint_axis(joint, kind).tobytes())
        h.update(np.asarray(model.jointPlacements[j].homogeneous, dtype=float).tobytes())
    h.update(np.asarray(model.frames[fid].placement.homogeneous, dtype=float).tobytes())
    return h.hexdigest()[:16]
