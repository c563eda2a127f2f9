"""The epipolar-constrained task as a QP over joint velocities.

Limits (joint positions over one period, velocities, visibility) are hard
constraints; secondary tasks (posture, joint-limit avoidance, image centring, tool
orientation) fill the redundant DOF, weighted or in strict priority. Problems are
built (:class:`QPBuilder` -> :class:`QPProblem`) separately from being solved by a
backend (:func:`make_backend`): qpsolvers, OSQP, CasADi, DAQP, ProxSuite.
"""

from __future__ import annotations

from .backends import QPBackend, QPSolution, available_backends, backend_names, make_backend
from .builder import CycleQP, QPBuilder
from .law import QPLaw, QPStep
from .limits import JointBounds, JointLimits, VisibilityLimit
from .options import QPOptions
from .priority import line_stage, null_space_basis, secondary_stage
from .problem import QPProblem
from .tasks import (
    ImageCentreTask,
    JointLimitTask,
    OrientationTask,
    PostureTask,
    SecondaryTask,
    TaskContext,
    TaskRows,
    make_task,
    task_names,
)

__all__ = [
    "CycleQP",
    "ImageCentreTask",
    "JointBounds",
    "JointLimitTask",
    "JointLimits",
    "OrientationTask",
    "PostureTask",
    "QPBackend",
    "QPBuilder",
    "QPLaw",
    "QPOptions",
    "QPProblem",
    "QPSolution",
    "QPStep",
    "SecondaryTask",
    "TaskContext",
    "TaskRows",
    "VisibilityLimit",
    "available_backends",
    "backend_names",
    "make_backend",
    "make_task",
    "null_space_basis",
    "line_stage",
    "secondary_stage",
    "task_names",
]
