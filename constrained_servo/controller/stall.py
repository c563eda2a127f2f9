r"""Stationary points of a law, named: the commanded screw has vanished relative to the error.

A law :math:`T = -g\,\hat J^+ e` (or eq. 4, eq. 9, the QP) stops wherever its least-squares
step vanishes, not only at the goal: a monocular law on four coplanar points has such local
minima (the error lies in the left null space of its Jacobian). Every cycle the
:class:`StallMonitor` compares the image motion the commanded screw produces,
:math:`\|J T\|` with J the true image Jacobian at the current pose (the law's camera rows
for a monocular law), against :math:`g\,\|e\|`, what the law would command at the goal
side of the error: a converging law has a ratio of order 1, a stalled one about 0. The law
is *stalled* once the ratio stays below :data:`STALL_RATIO` for :data:`STALL_CYCLES`
cycles in a row while the error is above a pixel-level floor (at the goal the screw
vanishes too, and nothing is stalled) and no joint bound clipped the command (a joint
limit stops an arm without a stationary point of the law).

It is a report only: the command is unchanged (the arm is at rest already). The cost is kept
off the fast path: the ratio is first estimated with the Jacobian of an earlier cycle (one
small product); only when that estimate is within a factor :data:`STALL_SCREEN` of the
threshold, or every :data:`STALL_REFRESH` cycles, is the Jacobian formed at the current
pose. The Jacobian changes little over a few cycles, so the screen only skips cycles whose
ratio is far above the threshold; after such a cycle the next few are not tested
(:data:`STALL_STRIDE`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from .._types import FloatArray
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.registry import rows_of
from ..robot.kinematics import KinematicState
from .config import LawConfig

#: ||J T|| / (g ||e||) below which a cycle counts toward a stall [-].
STALL_RATIO = 1e-2
#: Consecutive such cycles before the law is reported stalled.
STALL_CYCLES = 3
#: Default RMS error per image coordinate of the law's features [px] at or below which the
#: law is at its goal, not stalled.
STALL_FLOOR_PX = 0.25
#: A cycle whose ratio, estimated with an earlier cycle's Jacobian, exceeds this times
#: :data:`STALL_RATIO` is not stalled (no fresh Jacobian formed).
STALL_SCREEN = 10.0
#: After a cycle clearly not stalled (far above the ratio, at the goal, or not running), the
#: next ``STALL_STRIDE - 1`` cycles are not tested: a stall is reported a few cycles later at
#: most, and the fast path pays the test on one cycle in this many.
STALL_STRIDE = 4
#: Cycles after which the screen's Jacobian is formed again at the current pose.
STALL_REFRESH = 100

_RUNNING = (ControlStatus.OK, ControlStatus.REDUCED)


class StallMonitor:
    """Counts the cycles whose commanded screw has vanished relative to the error.

    Args:
        config: The law's configuration (law, rig, points, gain).
        floor_px: RMS error per coordinate of the law's features [px] at or below which
            nothing is stalled; None disables the monitor. With a noisy goal the stereo laws
            end at a least-squares residual of the goal's noise level: set it above that.
    """

    def __init__(self, config: LawConfig, floor_px: float | None = STALL_FLOOR_PX) -> None:
        self.config = config
        self._rows = rows_of(config.law, config.m)  # the law's features (None: all)
        self.floor_px = floor_px
        self._J: FloatArray | None = None
        self._age = 0
        self._skip = 0
        self.count = 0
        """Consecutive cycles below the ratio so far."""
        self.last_ratio = math.nan
        """The last ||J T|| / (g ||e||) (NaN before any): exact where the Jacobian was
        formed this cycle, else the screen's estimate."""

    def reset(self) -> None:
        """A new episode."""
        self.count = 0
        self.last_ratio = math.nan
        self._J = None
        self._skip = 0

    def check(
        self,
        out: ControlOutput,
        kin: Callable[[], KinematicState],
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        r"""``out``, with status 'stalled' and ``info["stall_error_px"]`` once stalled.

        Args:
            out: The cycle's output (its screw and error are what is tested).
            kin: Returns the kinematics at this cycle's q (called only to form the Jacobian).
            s_goal_rate: The goal's rate [px/s] the law fed forward with the fixed gain g, or
                None: the error tested is then the one the law acted on,
                :math:`e - \dot s^*/g` (zero for the dropped points), consistently with the
                command (see :mod:`~constrained_servo.controller.feedforward`).
        """
        if self.floor_px is None:
            return out
        if self._skip:  # a cycle after a clear "not stalled": screened every few cycles only
            self._skip -= 1
            return out
        if out.status not in _RUNNING or out.at_limit.size:
            self.count, self._skip = 0, STALL_STRIDE - 1
            return out
        e = out.error if self._rows is None else out.error[self._rows]
        e2 = float(e.dot(e))
        if s_goal_rate is not None:
            e2 = self._law_error2(out, e2, s_goal_rate)
        if e2 <= self.floor_px * self.floor_px * e.size:
            self.count, self._skip = 0, STALL_STRIDE - 1
            return out
        cfg = self.config
        e_norm = math.sqrt(e2)
        g = cfg.gain if cfg.gain_schedule is None else cfg.gain_schedule(e_norm)
        dropped = out.info.dropped if out.info is not None else None
        self._age += 1
        if self._J is not None and self._age < STALL_REFRESH and not dropped:
            w = self._J.dot(out.screw)
            ratio = math.sqrt(w.dot(w)) / (g * e_norm)
            if ratio > STALL_SCREEN * STALL_RATIO:
                self.count, self._skip = 0, STALL_STRIDE - 1
                self.last_ratio = ratio
                return out
        k = kin()
        J = cfg.rig.features_and_jacobian(
            k.points_world(cfg.points_tool), k.tool_position, check=False
        ).jacobian
        if dropped:
            J = J.copy()
            J.reshape(cfg.m, 4, 6)[dropped] = 0.0
        if self._rows is not None:
            J = J[self._rows]
        if not dropped:
            self._J, self._age = J, 0
        self.last_ratio = float(np.linalg.norm(J @ out.screw)) / (g * e_norm)
        if not self.last_ratio < STALL_RATIO:
            self.count = 0
            return out
        self.count += 1
        if self.count < STALL_CYCLES:
            return out
        rms = math.sqrt(e2 / e.size)
        info = (
            CycleInfo(stall_error_px=rms)
            if out.info is None
            else out.info.replace(stall_error_px=rms)
        )
        return out._replace(status=ControlStatus.STALLED, info=info)

    def _law_error2(self, out: ControlOutput, e2: float, s_goal_rate: ArrayLike) -> float:
        r"""The squared norm of the error the law acted on, :math:`e - \dot s^*/g` (zero for
        the dropped points), of its features, from ``e2`` = :math:`\|e\|^2` of them."""
        r = np.asarray(s_goal_rate, dtype=float)
        k = 1.0 / self.config.gain
        dropped = out.info.dropped if out.info is not None else None
        if dropped or self._rows is not None:
            e = out.error - r * k
            if dropped:
                e.reshape(-1, 4)[dropped] = 0.0
            if self._rows is not None:
                e = e[self._rows]
            return float(e.dot(e))
        # every point kept: |e - k r|^2 from dot products (no array formed)
        return max(e2 - 2.0 * k * float(out.error.dot(r)) + k * k * float(r.dot(r)), 0.0)
