r"""A kinematic servo loop with a camera rate and a latency (the latency study's plant).

The arm integrates the commanded joint velocities exactly every control period ``dt``.
Frames are taken every :math:`1/f_c` [s] (the true rig's projection of the control
points, plus optional pixel noise) and reach the controller ``latency`` [s] later; between
frames the newest one is held. With ``predict`` the held features are advanced by the image
motion the commands sent since capture should have caused (the controller's own model:
:math:`\hat s = s_{t_c} + \sum_k J(q_k) J_{tool}(q_k) \dot q_k\, dt`), as
:func:`constrained_servo.loops.image_loop.simulate_images` does over a rendered world.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np

from .._types import FloatArray
from ..controller.controller import StereoServoController
from ..exceptions import InvalidInputError
from ..geometry.stereo import StereoRig
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup


class DelayedRun(NamedTuple):
    """What a delayed run did."""

    time_s: FloatArray
    """(k,) time of each control cycle [s]."""
    error_px: FloatArray
    """(k,) norm of the true image error |s - s*| [px]."""
    error_3d_m: FloatArray
    """(k,) mean distance of the control points to their goal positions [m]."""
    along_start_px: FloatArray
    """(k,) true image error projected on the initial error's direction [px] (< 0: overshoot)."""

    @property
    def final_error_3d_m(self) -> float:
        """3-D error at the end [m]."""
        return float(self.error_3d_m[-1])

    @property
    def overshoot(self) -> float:
        """Largest excursion past the goal along the initial error, over its initial size [-]."""
        return float(max(0.0, -np.min(self.along_start_px)) / max(self.along_start_px[0], 1e-12))

    def settling_time(self, fraction: float = 0.02) -> float:
        """First time after which the 3-D error stays below ``fraction`` of its start [s]
        (inf if never)."""
        above = np.flatnonzero(self.error_3d_m > fraction * self.error_3d_m[0])
        if len(above) == 0:
            return 0.0
        k = above[-1] + 1
        return float(self.time_s[k]) if k < len(self.time_s) else math.inf

    def stable(self) -> bool:
        """Finite, never beyond 3x its start, and its envelope shrinking: the largest error
        over the last quarter of the run below 0.9 times that over the second quarter and
        below a quarter of the initial error (slow but decaying runs count as stable; growing
        oscillations and limit cycles, which velocity saturation makes, do not)."""
        e = self.error_px
        n = len(e)
        if n < 8 or not np.all(np.isfinite(e)) or e.max() > 3 * e[0]:
            return False
        last = e[3 * n // 4 :].max()
        return bool(
            last < 1e-6 * e[0] or (last < 0.9 * e[n // 4 : n // 2].max() and last < 0.25 * e[0])
        )


def delayed_servo(
    setup: RobotSetup,
    controller: StereoServoController,
    true_rig: StereoRig,
    duration_s: float,
    rate_hz: float,
    latency_s: float,
    predict: bool = False,
    noise_px: float = 0.0,
    seed: int = 0,
) -> DelayedRun:
    """Servo from ``setup.q_start`` to the images at ``setup.q_goal`` through a late camera.

    Args:
        setup: Robot, control points, start and goal.
        controller: The controller (its ``dt`` is the control period).
        true_rig: The rig that projects the points.
        duration_s: Simulated time [s].
        rate_hz: Camera rate [Hz].
        latency_s: Capture-to-controller delay [s].
        predict: Advance held features by the commanded image motion since capture.
        noise_px: Pixel noise of each frame [px].
        seed: Seed of that noise.
    """
    if not (rate_hz > 0 and latency_s >= 0 and duration_s > 0):
        raise InvalidInputError(
            f"rate [Hz] must be > 0, latency [s] >= 0 and duration [s] > 0, got "
            f"{rate_hz}, {latency_s}, {duration_s}"
        )
    rng = np.random.default_rng(seed)
    dt = controller.dt
    steps = int(round(duration_s / dt))
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    goal_pts = kin.points_world(setup.points_tool)
    s_goal = true_rig.features(goal_pts, check=False)
    q = setup.q_start.copy()
    e0: FloatArray | None = None
    pending: deque[tuple[float, float, FloatArray]] = deque()
    increments: deque[tuple[float, FloatArray]] = deque()
    held: FloatArray | None = None
    held_capture = -math.inf
    next_frame = 0.0
    period = 1.0 / rate_hz
    t_hist, e_hist, e3_hist, along = [], [], [], []
    for k in range(steps + 1):
        t = k * dt
        kin.update(q)
        pts = kin.points_world(setup.points_tool)
        s_true = true_rig.features(pts, check=False)
        e = s_true - s_goal
        if e0 is None:
            e0 = e / max(float(np.linalg.norm(e)), 1e-12)
        t_hist.append(t)
        e_hist.append(np.linalg.norm(e))
        e3_hist.append(np.linalg.norm(pts - goal_pts, axis=1).mean())
        along.append(float(e @ e0))
        if k == steps or not np.all(np.isfinite(q)):
            break
        while next_frame <= t + 1e-12:
            noisy = s_true + (rng.normal(0.0, noise_px, s_true.shape) if noise_px > 0 else 0.0)
            pending.append((t + latency_s, t, noisy))
            next_frame += period
        while pending and pending[0][0] <= t + 1e-12:
            _, held_capture, held = pending.popleft()
        if held is None:  # nothing seen yet: the arm waits
            continue
        s_meas = held
        if predict:
            while increments and increments[0][0] < held_capture - 1e-12:
                increments.popleft()
            if increments:
                s_meas = held + np.sum([inc for _, inc in increments], axis=0)
        out = controller.compute(q, s_meas, s_goal)
        if predict:
            ds = controller.kin.image_motion(controller.rig, controller.points_tool, out.qdot)
            increments.append((t, ds * dt))
        q = q + out.qdot * dt
        if np.linalg.norm(e) > 1e5:  # diverged far out of the images: stop early
            break
    return DelayedRun(np.array(t_hist), np.array(e_hist), np.array(e3_hist), np.array(along))
