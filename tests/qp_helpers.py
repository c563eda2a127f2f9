"""Shared helpers of the QP tests."""

from __future__ import annotations

import warnings

import numpy as np

from constrained_servo import KinematicState
from constrained_servo.qp import available_backends

with warnings.catch_warnings():
    warnings.simplefilter("ignore")
    BACKENDS = available_backends()
#: Backends with a persistent solver object or a fast direct call: used by the closed-loop tests.
FAST_BACKENDS = [b for b in ("daqp", "osqp", "proxsuite") if b in BACKENDS]


def goal_features(setup, q_goal=None) -> np.ndarray:
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal if q_goal is None else q_goal)
    return setup.rig.features(kin.points_world(setup.points_tool))


def features(setup, q, points=None) -> np.ndarray:
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q)
    return setup.rig.features(kin.points_world(setup.points_tool if points is None else points))
