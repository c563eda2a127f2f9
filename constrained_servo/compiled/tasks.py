r"""The QP's secondary tasks as CasADi expressions, for the compiled QP step.

Each built-in task of :mod:`constrained_servo.qp.tasks` has its rows (A, b) written here
symbolically from the same definitions; the compiled step needs only their weighted Gram
form

.. math::
    T = \sum_k w_k A_k^\top A_k, \qquad t = \sum_k w_k A_k^\top b_k

(weighted priority: :math:`H \mathrel{+}= T`, :math:`f \mathrel{-}= t`; strict priority:
the second stage's cost, :func:`constrained_servo.qp.priority.secondary_stage`). A task's
numbers (rest posture, bands, centres, target, weight, gain) are parameters of the
library, so one library serves every value; its *kind* and order are part of the cache
key. A task of any other class (a user's subclass included) is not compilable: the
controller then runs the numpy QP.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from ..qp.tasks import ImageCentreTask, JointLimitTask, OrientationTask, PostureTask, SecondaryTask

#: A CasADi expression, SX or MX: its bundled hints keep the two apart, its graphs mix them.
Sym = Any

#: The task classes with a compiled form, by kind.
COMPILED_TASKS: dict[type[SecondaryTask], str] = {
    PostureTask: "posture",
    JointLimitTask: "joint-limits",
    ImageCentreTask: "image-centre",
    OrientationTask: "orientation",
}
#: Below this angle [rad] the log map uses theta / sin(theta) = 1 + theta^2 / 6.
SMALL_ANGLE = 1e-6
#: Within this of pi [rad] the log map takes its axis from the symmetric part (as Pinocchio).
NEAR_PI = 1e-2


def task_kinds(tasks: tuple[SecondaryTask, ...]) -> tuple[str, ...] | None:
    """The kinds of ``tasks`` in order, or None when one has no compiled form."""
    kinds = []
    for t in tasks:
        kind = COMPILED_TASKS.get(type(t))
        if kind is None:
            return None
        kinds.append(kind)
    return tuple(kinds)


def parameter_size(kind: str, n: int) -> int:
    """How many parameters a task of ``kind`` takes on an arm with n joints."""
    return {"posture": 2 + n, "joint-limits": 2 + 3 * n, "image-centre": 6, "orientation": 11}[kind]


def task_parameters(task: SecondaryTask) -> list[float]:
    """A task's parameter block: weight, gain, then its own numbers."""
    head = [float(task.weight), float(task.gain)]
    if isinstance(task, PostureTask):
        return head + task.rest_coordinates.tolist()
    if isinstance(task, JointLimitTask):
        return head + task.low_edge.tolist() + task.high_edge.tolist() + task.width.tolist()
    if isinstance(task, ImageCentreTask):
        return head + task.centres.tolist()
    if isinstance(task, OrientationTask):
        return head + task.target.T.reshape(-1).tolist()  # column-major, as CasADi reads it
    raise TypeError(f"task {task!r} has no compiled form")


def log3(R: Sym) -> Sym:
    r"""The rotation vector of R (3x3): :math:`\theta a` with :math:`R = \exp([\theta a]_\times)`.

    The antisymmetric part gives it away from :math:`\pi`; within :data:`NEAR_PI` of
    :math:`\pi` the axis comes from the diagonal, :math:`a_i^2 = (R_{ii} - \cos\theta) /
    (1 - \cos\theta)`, signed by the antisymmetric part (the same branches as
    ``pin.log3``).
    """
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    c = ca.fmin(ca.fmax((tr - 1.0) / 2.0, -1.0), 1.0)
    theta = ca.acos(c)
    w = ca.vertcat(R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1])
    t = (
        ca.if_else(
            theta > SMALL_ANGLE,
            theta / ca.sin(ca.fmax(theta, SMALL_ANGLE)),
            1.0 + theta * theta / 6.0,
        )
        / 2.0
    )
    regular = t * w
    beta = theta * theta / (1.0 - c)
    near = []
    for i in range(3):
        d = (R[i, i] - c) * beta
        near.append(ca.if_else(w[i] > 0, 1.0, -1.0) * ca.sqrt(ca.fmax(d, 0.0)))
    return ca.if_else(theta >= np.pi - NEAR_PI, ca.vertcat(*near), regular)


class TaskInputs(NamedTuple):
    """What a symbolic task may read in one cycle."""

    q: Sym
    """(n,) joint coordinates [rad] (the configuration when nq == nv; a continuous joint's
    angle otherwise)."""
    rotation: Sym
    """(3, 3) tool rotation world_R_tool."""
    Jt: Sym
    """(6, n) tool Jacobian (LOCAL_WORLD_ALIGNED)."""
    Jq_mean: Sym
    """(4, n) mean over the points of the joint-space image Jacobian (lost points: zero rows)."""
    s_mean: Sym
    """(4,) mean over the points of the features (lost points: their goal) [px]."""
    pixel_weight: Sym
    """1 / sigma, the primary cost's normalisation [rad^2/px^2]."""
    difference: Callable[[Sym, Sym], Sym] | None = None
    """(a, b) -> a - b of joint coordinates with continuous joints wrapped; None: a - b."""


def task_gram(kinds: tuple[str, ...], par: Sym, inputs: TaskInputs) -> tuple[Sym, Sym]:
    """(T, t) of the tasks ``kinds`` whose parameters are ``par`` (concatenated, in order)."""
    n = inputs.q.numel()
    T, t = ca.SX.zeros(n, n), ca.SX.zeros(n, 1)
    off = 0
    for kind in kinds:
        size = parameter_size(kind, n)
        block = par[off : off + size]
        off += size
        w, gain, own = block[0], block[1], block[2:]
        A, b = _rows(kind, gain, own, inputs)
        T += w * (A.T @ A)
        t += w * (A.T @ b)
    return T, t


def _rows(kind: str, gain: Sym, own: Sym, x: TaskInputs) -> tuple[Sym, Sym]:
    """One task's rows A qdot ~ b (as its class in :mod:`constrained_servo.qp.tasks`)."""
    n = x.q.numel()
    if kind == "posture":
        err = own - x.q if x.difference is None else x.difference(own, x.q)
        return ca.SX.eye(n), gain * err
    if kind == "joint-limits":
        low, high, width = own[:n], own[n : 2 * n], own[2 * n :]
        p = ca.fmax(x.q - high, 0.0) - ca.fmax(low - x.q, 0.0)
        a = ca.fabs(p) / width
        return ca.diag(a), -gain * a * p
    if kind == "image-centre":
        w = ca.sqrt(x.pixel_weight)
        return x.Jq_mean * w, (-gain * w) * (x.s_mean - own)
    if kind == "orientation":
        target = ca.reshape(own, 3, 3)
        return x.Jt[3:, :], -gain * log3(x.rotation @ target.T)
    raise ValueError(f"unknown task kind {kind!r}")
