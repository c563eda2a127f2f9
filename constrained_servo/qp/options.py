"""Options of the QP law, from a :class:`QPOptions`, a dict (the CLI's) or None."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from typing import Any, Literal

import numpy as np

from .._checks import non_negative, positive, positive_int
from ..exceptions import InvalidInputError, UnknownNameError
from .tasks import SecondaryTask

OBJECTIVES: tuple[str, ...] = ("constrained", "stacked")
PRIORITIES: tuple[str, ...] = ("strict", "weighted")
ON_FAILURE: tuple[str, ...] = ("zero", "raise")


@dataclass(frozen=True)
class QPOptions:
    """How the QP law is posed and solved.

    Attributes:
        backend: ``daqp`` (the default), ``qpsolvers[:SOLVER]``, ``osqp``, ``casadi[:PLUGIN]``
            or ``proxsuite``.
        objective: 'constrained' (P = epipolar projector, eq. 9) or 'stacked' (P = I, eq. 4).
        secondary: Secondary tasks, names ('posture', 'joint-limits', 'image-centre',
            'orientation') or :class:`SecondaryTask` objects.
        priority: 'strict' (secondary tasks only in the primary task's null space,
            two stages) or 'weighted' (their costs added to the primary one).
        visibility_margin: Keep every point this far inside both images [px]; None: off.
        limit_margin: Distance kept from the joint position limits [rad].
        velocity_scale: Fraction of the URDF velocity limits allowed [-], in (0, 1].
        recovery: Fraction of an existing limit violation recovered per period [-].
        damping: Damping of qdot, relative to the normalised primary cost [-]; keeps the
            QP strictly convex (redundant arms, under-constrained tasks). It shifts the
            screw by about damping / (smallest task eigenvalue), 1e-7 relative by default.
        weights: Weight per task name, overriding the tasks' defaults [-].
        on_failure: 'zero' (fall back: the stage-1 result, else the closed form clipped to
            the limits when the controller supplies it, else zero; one warning per episode
            and cause) or 'raise' (strict mode: :class:`SolverError` /
            :class:`InfeasibleProblemError`).
        settings: Solver settings passed to the backend (they override the budget's).
        time_budget: Wall-clock budget of one cycle's solve [s] (both stages together);
            None: :data:`~constrained_servo.constants.TIME_BUDGET_FRACTION` of the control
            period. Solvers with a time limit get it; every solver gets an iteration cap. A
            solve that fails or runs out falls back (see :class:`~constrained_servo.qp.QPLaw`).
        max_iter: Iteration cap of one solve; None: the backend's own finite default.
        acceleration_limit: Per-joint acceleration limit [rad/s^2] (scalar or one per
            joint), as bounds ``|qdot - qdot_prev| <= a_max dt``; None: off. Position and
            velocity bounds take precedence where they conflict.
    """

    backend: str = "daqp"
    objective: Literal["constrained", "stacked"] = "constrained"
    secondary: tuple[str | SecondaryTask, ...] = ()
    priority: Literal["strict", "weighted"] = "strict"
    visibility_margin: float | None = None
    limit_margin: float = 1e-3
    velocity_scale: float = 1.0
    recovery: float = 0.2
    damping: float = 1e-10
    weights: Mapping[str, float] = field(default_factory=dict)
    on_failure: Literal["zero", "raise"] = "zero"
    settings: Mapping[str, Any] = field(default_factory=dict)
    time_budget: float | None = None
    max_iter: int | None = None
    acceleration_limit: float | tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        for name, value, choices in (
            ("objective", self.objective, OBJECTIVES),
            ("priority", self.priority, PRIORITIES),
            ("on_failure", self.on_failure, ON_FAILURE),
        ):
            if value not in choices:
                raise UnknownNameError(
                    f"unknown QP {name} {value!r}; valid choices: {', '.join(choices)}"
                )
        sec = self.secondary
        if isinstance(sec, (str, SecondaryTask)):
            sec = (sec,)
        flat: list[str | SecondaryTask] = []
        for item in sec:
            if isinstance(item, str):
                flat.extend(x.strip() for x in item.split(",") if x.strip())
            else:
                flat.append(item)
        object.__setattr__(self, "secondary", tuple(flat))
        if self.visibility_margin is not None:
            non_negative(self.visibility_margin, "visibility_margin [px] (or None)")
        if self.time_budget is not None:
            positive(self.time_budget, "time_budget [s] (or None)")
        if self.max_iter is not None:
            positive_int(self.max_iter, "max_iter (or None)")
        if self.acceleration_limit is not None:
            a = np.asarray(self.acceleration_limit, float)
            if a.ndim > 1 or not np.all(np.isfinite(a)) or not np.all(a > 0):
                raise InvalidInputError(
                    f"acceleration_limit [rad/s^2] must be positive (scalar or per joint) or None, "
                    f"got {self.acceleration_limit}"
                )
            object.__setattr__(
                self, "acceleration_limit", float(a) if a.ndim == 0 else tuple(a.tolist())
            )
        non_negative(self.damping, "damping [-]")

    @classmethod
    def parse(cls, value: QPOptions | Mapping[str, Any] | None) -> QPOptions:
        """Options from a QPOptions (returned as is), a mapping of its fields, or None."""
        if value is None:
            return cls()
        if isinstance(value, QPOptions):
            return value
        if not isinstance(value, Mapping):
            raise InvalidInputError(
                f"QP options must be QPOptions, a dict or None, got {type(value).__name__}"
            )
        valid = [f.name for f in fields(cls)]
        unknown = [k for k in value if k not in valid]
        if unknown:
            raise UnknownNameError(
                f"unknown QP option(s) {unknown}; valid choices: {', '.join(valid)}"
            )
        given = {k: v for k, v in value.items() if v is not None or k == "visibility_margin"}
        if given.get("secondary") is None:
            given.pop("secondary", None)
        return cls(**given)

    def with_(self, **changes: Any) -> QPOptions:
        """A copy with some fields changed."""
        return replace(self, **changes)
