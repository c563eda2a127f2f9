r"""Secondary tasks for the redundant DOF, each a least-squares velocity task.

A task returns rows (A, b) with cost :math:`\tfrac{w}{2} \|A \dot q - b\|^2`. In the
weighted mode the costs are added to the primary one; in the strict mode they are
minimised in the primary task's null space (:mod:`constrained_servo.qp.priority`).
Weights are relative to the primary cost, normalised to a unit mean joint-space
stiffness (see :mod:`constrained_servo.qp.builder`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike

from .._checks import as_array, positive
from .._types import FloatArray
from ..exceptions import InvalidInputError, UnknownNameError
from ..robot.joints import configuration_of, middle_angles
from ..robot.kinematics import KinematicState


class TaskRows(NamedTuple):
    """Rows of a least-squares velocity task: A qdot ~ b."""

    A: FloatArray
    """(r, n) task Jacobian."""
    b: FloatArray
    """(r,) desired task velocity."""


class TaskGram(NamedTuple):
    r"""The weighted Gram form of a set of tasks: :math:`\sum_k \tfrac{w_k}{2}
    \|A_k \dot q - b_k\|^2 = \tfrac12 \dot q^\top H \dot q - g^\top \dot q + c`."""

    H: FloatArray
    """(n, n) sum of w A^T A."""
    g: FloatArray
    """(n,) sum of w A^T b."""


def task_gram(rows: tuple[tuple[float, TaskRows], ...], n: int) -> TaskGram:
    """The Gram form of (weight, rows) pairs over n joints."""
    H, g = np.zeros((n, n)), np.zeros(n)
    for w, (A, b) in rows:
        H += w * (A.T @ A)
        g += w * (A.T @ b)
    return TaskGram(H, g)


@dataclass
class TaskContext:
    """What a task may read in one cycle (filled by the builder, arrays not to be modified)."""

    kin: KinematicState
    """Kinematics updated at the current q."""
    s: FloatArray
    """(4m,) measured features [px]."""
    Jq: FloatArray | None
    """(4m, n) joint-space image Jacobian [px/rad], if some task or limit needs it."""
    pixel_weight: float
    """Normalisation of pixel costs, the same as the primary task's [rad^2/px^2]."""


class SecondaryTask(ABC):
    """A secondary task: a name, a weight and its rows at each cycle."""

    name: ClassVar[str]
    needs_image_jacobian: ClassVar[bool] = False

    def __init__(self, weight: float = 1e-2, gain: float = 1.0) -> None:
        self.weight = positive(weight, "task weight [-]")
        self.gain = positive(gain, "task gain [1/s]")

    @abstractmethod
    def rows(self, ctx: TaskContext) -> TaskRows:
        """The task rows at this cycle."""

    @classmethod
    @abstractmethod
    def for_controller(cls, controller: Any, **kwargs: Any) -> SecondaryTask:
        """The task with defaults taken from a :class:`StereoServoController`."""

    def error(self, ctx: TaskContext) -> float:
        """Norm of the task's desired velocity over its gain: how far it is from done."""
        return float(np.linalg.norm(self.rows(ctx).b) / self.gain)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weight={self.weight}, gain={self.gain})"


class PostureTask(SecondaryTask):
    r"""Pull toward a rest configuration: :math:`\dot q = -k (q - q_{rest})`.

    Args:
        q_rest: (nq,) rest configuration [rad].
        weight: Weight [-].
        gain: k [1/s].
        nv: Number of velocities when it differs from q_rest's length (continuous joints:
            the error is ``pin.difference``); None: nq == nv.
    """

    name = "posture"

    def __init__(
        self, q_rest: ArrayLike, weight: float = 1e-2, gain: float = 1.0, nv: int | None = None
    ) -> None:
        super().__init__(weight, gain)
        self.q_rest = as_array(q_rest, "q_rest", (None,))
        n = self.q_rest.size if nv is None else int(nv)
        self.rest_coordinates: FloatArray = self.q_rest
        """The rest posture per velocity index [rad] (q_rest itself when nq == nv; a
        continuous joint's angle otherwise: what the compiled task reads)."""
        self._A = np.eye(n)
        self._b = np.empty(n)

    def rows(self, ctx: TaskContext) -> TaskRows:
        kin = ctx.kin
        if kin.continuous:  # the shortest way round a continuous joint, nv entries
            self._b[:] = kin.difference(kin.q, self.q_rest)
        else:
            np.subtract(self.q_rest, kin.q, out=self._b)
        self._b *= self.gain
        return TaskRows(self._A, self._b)

    @classmethod
    def for_controller(cls, controller: Any, **kwargs: Any) -> PostureTask:
        kin = controller.kin
        q_rest = controller.q_rest
        if q_rest is None:
            q_rest = configuration_of(kin.model, middle_angles(kin.model))
        if not kin.continuous:
            return cls(q_rest, **kwargs)
        task = cls(q_rest, nv=kin.nv, **kwargs)
        task.rest_coordinates = kin.coordinates(task.q_rest)
        return task


class JointLimitTask(SecondaryTask):
    r"""Joint-limit avoidance: a smooth cost that grows inside a band near each limit.

    With :math:`p_i` the signed penetration into the band of width :math:`\beta r_i`
    (:math:`r_i` the joint range, positive near the upper limit) and
    :math:`a_i = |p_i| / (\beta r_i)`, the rows are :math:`a_i \dot q_i = -k a_i p_i`:
    zero cost away from the limits, a weight that grows quadratically toward them.

    Args:
        lower: (n,) lower limits [rad] (-inf with +inf: a continuous joint, no band).
        upper: (n,) upper limits [rad].
        band: Band width as a fraction of the range [-], in (0, 0.5).
        weight: Weight [-].
        gain: k [1/s].
    """

    name = "joint-limits"

    def __init__(
        self,
        lower: ArrayLike,
        upper: ArrayLike,
        band: float = 0.1,
        weight: float = 1e-2,
        gain: float = 1.0,
    ) -> None:
        super().__init__(weight, gain)
        # a continuous joint's limits are -inf and +inf: finite, or that pair
        lo_in, hi_in = np.asarray(lower, float), np.asarray(upper, float)
        unlimited = (lo_in == -np.inf) & (hi_in == np.inf) if lo_in.shape == hi_in.shape else 0
        lo = as_array(np.where(unlimited, 0.0, lo_in), "lower", (None,))
        hi = as_array(np.where(unlimited, 1.0, hi_in), "upper", (lo.size,))
        lo, hi = np.where(unlimited, -np.inf, lo), np.where(unlimited, np.inf, hi)
        if not 0.0 < band < 0.5 or np.any(hi <= lo):
            raise InvalidInputError(f"band [-] must be in (0, 0.5) and lower < upper, got {band}")
        limited = np.isfinite(hi - lo)  # a continuous joint (±inf) has no band
        self.width = np.where(limited, band * (hi - lo), 1.0)
        self.low_edge = np.where(limited, lo + self.width, -np.inf)
        self.high_edge = np.where(limited, hi - self.width, np.inf)
        self._A = np.zeros((lo.size, lo.size))
        self._diag = self._A.reshape(-1)[:: lo.size + 1]

    def penetration(self, q: FloatArray) -> FloatArray:
        """Signed penetration into the bands [rad] (0 outside them)."""
        return np.maximum(q - self.high_edge, 0.0) - np.maximum(self.low_edge - q, 0.0)

    def rows(self, ctx: TaskContext) -> TaskRows:
        p = self.penetration(ctx.kin.coordinates(ctx.kin.q))
        a = np.abs(p) / self.width
        self._diag[:] = a
        return TaskRows(self._A, -self.gain * a * p)

    def error(self, ctx: TaskContext) -> float:
        return float(np.linalg.norm(self.penetration(ctx.kin.coordinates(ctx.kin.q))))

    @classmethod
    def for_controller(cls, controller: Any, **kwargs: Any) -> JointLimitTask:
        return cls(controller.kin.lower, controller.kin.upper, **kwargs)


class ImageCentreTask(SecondaryTask):
    r"""Keep the points' centroid near the centre of both images:
    :math:`\dot{\bar s} = -k (\bar s - c)` in each camera.

    Args:
        centres: (4,) image centres (u_l, v_l, u_r, v_r) [px].
        m: Number of control points.
        weight: Weight [-].
        gain: k [1/s].
    """

    name = "image-centre"
    needs_image_jacobian = True

    def __init__(self, centres: ArrayLike, m: int, weight: float = 1e-2, gain: float = 1.0) -> None:
        super().__init__(weight, gain)
        self.centres = as_array(centres, "centres", (4,))
        self.m = int(m)

    def rows(self, ctx: TaskContext) -> TaskRows:
        if ctx.Jq is None:
            raise InvalidInputError("image-centre task needs the joint-space image Jacobian")
        n = ctx.Jq.shape[1]
        w = np.sqrt(ctx.pixel_weight)
        A = ctx.Jq.reshape(self.m, 4, n).mean(axis=0) * w
        b = (-self.gain * w) * (ctx.s.reshape(self.m, 4).mean(axis=0) - self.centres)
        return TaskRows(A, b)

    def error(self, ctx: TaskContext) -> float:
        return float(np.linalg.norm(ctx.s.reshape(self.m, 4).mean(axis=0) - self.centres))

    @classmethod
    def for_controller(cls, controller: Any, **kwargs: Any) -> ImageCentreTask:
        left, right = controller.rig.left, controller.rig.right
        centres = 0.5 * np.array([left.width, left.height, right.width, right.height], float)
        return cls(centres, controller.m, **kwargs)


class OrientationTask(SecondaryTask):
    r"""Turn the tool toward a target orientation:
    :math:`\omega = -k \log(R R^{*\top})` (world axes, as the tool Jacobian's).

    Args:
        target: (3, 3) target rotation world_R_tool.
        weight: Weight [-].
        gain: k [1/s].
    """

    name = "orientation"

    def __init__(self, target: ArrayLike, weight: float = 1e-2, gain: float = 1.0) -> None:
        super().__init__(weight, gain)
        R = as_array(target, "target", (3, 3))
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise InvalidInputError("orientation target must be a rotation matrix")
        self.target = R

    def rotation_error(self, kin: KinematicState) -> FloatArray:
        """log(R R*^T) [rad], world axes."""
        return pin.log3(kin.tool_rotation @ self.target.T)

    def rows(self, ctx: TaskContext) -> TaskRows:
        return TaskRows(ctx.kin.tool_jacobian[3:], -self.gain * self.rotation_error(ctx.kin))

    def error(self, ctx: TaskContext) -> float:
        return float(np.linalg.norm(self.rotation_error(ctx.kin)))

    @classmethod
    def for_controller(
        cls, controller: Any, target: ArrayLike | None = None, **kwargs: Any
    ) -> OrientationTask:
        """Default target: the tool orientation at the controller's rest posture."""
        if target is None:
            kin = KinematicState(controller.kin.model, controller.kin.tool_frame)
            q_rest = controller.q_rest if controller.q_rest is not None else controller.kin.q
            kin.update(q_rest)
            target = kin.tool_rotation.copy()
        return cls(target, **kwargs)


TASKS: dict[str, type[SecondaryTask]] = {
    t.name: t for t in (PostureTask, JointLimitTask, ImageCentreTask, OrientationTask)
}
_ALIASES = {"image-center": "image-centre", "joint-limit": "joint-limits"}


def task_names() -> tuple[str, ...]:
    """Names accepted by :func:`make_task`."""
    return tuple(TASKS)


def make_task(spec: str | SecondaryTask, controller: Any, **kwargs: Any) -> SecondaryTask:
    """A task from its name (defaults from ``controller``) or a ready task object.

    ``controller`` is a :class:`~constrained_servo.StereoServoController` or anything with
    its ``kin``, ``rig``, ``m`` and ``q_rest`` (e.g.
    :class:`~constrained_servo.controller.law_steps.TaskSetup`).
    """
    if isinstance(spec, SecondaryTask):
        return spec
    key = _ALIASES.get(str(spec).strip().lower(), str(spec).strip().lower())
    if key not in TASKS:
        raise UnknownNameError(
            f"unknown secondary task {spec!r}; valid choices: {', '.join(TASKS)}"
        )
    return TASKS[key].for_controller(controller, **kwargs)
