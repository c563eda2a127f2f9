"""The closed loop the studies run: like :func:`constrained_servo.simulate`, plus

- a *true* rig that projects the points, separate from the rig the controller was
  built with (a miscalibrated controller sees the world through the true rig);
- an optional transform of the goal features before the controller sees them
  (e.g. :func:`constrained_servo.correct_goal`);
- an early stop once the joints have stopped moving (noiseless runs);
- the wall-clock time of every control cycle.

The random draws are those of :func:`constrained_servo.simulate` (goal noise first,
then one measurement-noise vector per cycle), so a run that does not stop early
reproduces it exactly for the same seed.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..controller import StereoServoController
from ..kinematics import KinematicState
from ..robot import RobotSetup
from ..simulation import Trace
from ..stereo import StereoRig

FloatArray = NDArray[np.float64]
GoalTransform = Callable[[FloatArray], FloatArray]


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
    """Run the loop for at most ``steps`` cycles.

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
        goal_transform: Applied to s* once, before the loop (the trace keeps the
            transformed goal).
        stop_joint_step: Stop once max |q_{k+1} - q_k| stays below this [rad] for
            three cycles; None runs all ``steps``.
        record_measured: Keep the measured (noisy) features of every cycle in
            ``extra["measured"]``.

    Returns:
        The trace; ``extra["step_time_s"]`` holds the time of each cycle [s].
    """
    rig = true_rig if true_rig is not None else setup.rig
    rng = np.random.default_rng(seed)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal if q_goal is None else q_goal)
    goal_points = kin.points_world(setup.points_tool)
    goal_tool = kin.tool_position.copy()
    s_goal = rig.features(goal_points)
    if goal_noise_px > 0:
        s_goal = s_goal + rng.normal(0.0, goal_noise_px, s_goal.shape)
    if goal_transform is not None:
        s_goal = goal_transform(s_goal)

    q = (setup.q_start if q_start is None else q_start).copy()
    qs, qds, screws, feats, tools, pts_h, times = [], [], [], [], [], [], []
    extra: dict[str, list[Any]] = {}
    quiet = 0
    for k in range(steps + 1):
        kin.update(q)
        pts = kin.points_world(setup.points_tool)
        s_true = rig.features(pts)
        qs.append(q)
        feats.append(s_true)
        tools.append(kin.tool_position.copy())
        pts_h.append(pts)
        if k == steps:
            break
        s_meas = s_true + rng.normal(0.0, noise_px, s_true.size) if noise_px > 0 else s_true
        if record_measured:
            extra.setdefault("measured", []).append(s_meas)
        t0 = time.perf_counter()
        out = controller.compute(q, s_meas, s_goal)
        times.append(time.perf_counter() - t0)
        qds.append(out.qdot)
        screws.append(out.screw)
        extra.setdefault("at_limit", []).append(out.at_limit.tolist())
        for key, val in (out.info or {}).items():
            extra.setdefault(key, []).append(val)
        q_next = kin.integrate(q, out.qdot, controller.dt)
        if stop_joint_step is not None:
            quiet = quiet + 1 if np.max(np.abs(q_next - q)) < stop_joint_step else 0
        q = q_next
        if quiet >= 3:
            kin.update(q)
            pts = kin.points_world(setup.points_tool)
            qs.append(q)
            feats.append(rig.features(pts))
            tools.append(kin.tool_position.copy())
            pts_h.append(pts)
            break
    extra["step_time_s"] = times
    return Trace(
        robot=setup.name,
        law=controller.law.value,
        dt=controller.dt,
        gain=controller.gain,
        q=np.array(qs),
        qdot=np.array(qds).reshape(-1, setup.model.nv),
        screw=np.array(screws).reshape(-1, 6),
        features=np.array(feats),
        goal_features=s_goal,
        tool_position=np.array(tools),
        goal_tool_position=goal_tool,
        points_world=np.array(pts_h),
        goal_points_world=goal_points,
        joint_lower=setup.model.lowerPositionLimit.copy(),
        joint_upper=setup.model.upperPositionLimit.copy(),
        extra=extra,
    )


def servoed_rows(law: str, m: int) -> NDArray[np.intp]:
    """Indices of the features a law servoes: one camera's 2m for 'left'/'right', else all 4m."""
    from ..stereo import camera_rows

    if law in ("left", "right"):
        return camera_rows(law, m)
    return np.arange(4 * m)


def final_image_residual(trace: Trace, law: str | None = None) -> FloatArray:
    """(k, 2) per-point, per-image residuals s - s* at the end [px], in the servoed images."""
    m = trace.points_world.shape[1]
    e = trace.features[-1] - trace.goal_features
    return e[servoed_rows(law or trace.law, m)].reshape(-1, 2)
