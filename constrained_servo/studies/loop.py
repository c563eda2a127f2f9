"""The closed loop as the studies run it: :func:`constrained_servo.simulate` with an
early stop, and helpers on the servoed image rows."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .._types import FloatArray
from ..controller.controller import StereoServoController
from ..geometry.stereo import StereoRig
from ..loops.simulation import GoalTransform, Scenario, Trace, simulate
from ..robot.setup import RobotSetup


def servo(
    setup: RobotSetup,
    controller: StereoServoController,
    steps: int,
    *,
    q_start: FloatArray | None = None,
    q_goal: FloatArray | None = None,
    true_rig: StereoRig | None = None,
    goal_noise_px: float = 0.0,
    noise_px: float = 0.0,
    seed: int = 0,
    goal_transform: GoalTransform | None = None,
    stop_joint_step: float | None = 1e-7,
    record_measured: bool = False,
) -> Trace:
    """:func:`~constrained_servo.simulate` with the studies' defaults (early stop on).

    Args:
        setup: Robot, control points, start and goal (``setup.rig`` is the true rig
            unless ``true_rig`` is given).
        controller: The controller (built with its own, possibly wrong, rig).
        steps: Maximum number of cycles.
        q_start: Start configuration [rad] (default ``setup.q_start``).
        q_goal: Goal configuration [rad] (default ``setup.q_goal``).
        true_rig: The rig that really projects the points (default ``setup.rig``).
        goal_noise_px: Standard deviation of the Gaussian error on s* [px].
        noise_px: Standard deviation of the measurement noise on s [px].
        seed: Seed of both noises.
        goal_transform: Applied to s* once, before the loop.
        stop_joint_step: Stop once max |q_{k+1} - q_k| stays below this [rad] for
            three cycles; None runs all ``steps``.
        record_measured: Keep the measured features in ``extra["measured"]``.
    """
    scenario = Scenario(
        setup,
        setup.q_start if q_start is None else np.asarray(q_start, dtype=float),
        setup.q_goal if q_goal is None else np.asarray(q_goal, dtype=float),
        float(goal_noise_px),
        float(noise_px),
        int(seed),
        true_rig,
    )
    return simulate(
        scenario,
        controller,
        steps,
        goal_transform=goal_transform,
        stop_joint_step=stop_joint_step,
        record_measured=record_measured,
    )


def servoed_rows(law: str, m: int) -> NDArray[np.intp]:
    """Indices of the features a law servoes (its registered rows: one camera's 2m for
    'left'/'right'), else all 4m."""
    from ..laws.registry import rows_of

    rows = rows_of(law, m)
    return np.arange(4 * m) if rows is None else rows


def final_image_residual(trace: Trace, law: str | None = None) -> FloatArray:
    """(k, 2) per-point, per-image residuals s - s* at the end [px], in the servoed images."""
    m = trace.points_world.shape[1]
    e = trace.features[-1] - trace.goal_features
    return e[servoed_rows(law or trace.law, m)].reshape(-1, 2)
