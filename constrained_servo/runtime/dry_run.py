"""Cameras without an arm: ``serve --dry-run`` (alias ``--no-robot``).

:class:`HeldRobot` stands in for the robot: it holds one configuration (the robot file's
start, or ``--start``), and takes every command the law computes without sending it anywhere.
:class:`DryRunReporter` prints, about twice a second, what the run sees and would do: the tags
each camera sees, the features, the command the law would send and the measurement gate's
verdict on the features (its image and epipolar tests,
:class:`~constrained_servo.controller.gating.MeasurementGate`; the jump test needs motion,
and the held arm makes none). With ``--log`` the bag records the same frames and cycles.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, TextIO

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..controller.gating import MeasurementGate
from ..geometry.stereo import StereoRig
from .interfaces import JointReading

FloatArray = NDArray[np.float64]


class HeldRobot:
    """A stand-in robot that holds ``q`` and commands nothing.

    Args:
        q: (nq,) the configuration it reports [rad].
        clock: Monotonic clock [s] of its readings.
    """

    def __init__(self, q: ArrayLike, clock: Callable[[], float] = time.monotonic) -> None:
        self.q = np.array(q, dtype=float)
        self.clock = clock
        self.commands = 0
        """Commands the law computed (none was sent)."""
        self.last_command: FloatArray | None = None
        """The last of them [rad/s]."""
        self.largest_speed = 0.0
        """Largest |qdot| of them [rad/s] (2-norm)."""
        self.stopped = 0

    def read(self) -> JointReading:
        """The held configuration, now."""
        return JointReading(self.q.copy(), self.clock())

    def command(self, qdot: ArrayLike) -> None:
        """Keep the command the law would send; send nothing."""
        v = np.asarray(qdot, dtype=float)
        self.last_command = v.copy()
        self.commands += 1
        self.largest_speed = max(self.largest_speed, float(np.linalg.norm(v)))

    def stop(self) -> None:
        """Nothing to stop."""
        self.stopped += 1


def hold_still(runner: Any) -> None:
    """Tell ``runner``'s servo cycle that the arm never moves (a dry run's is held).

    An unchanged image is then a still scene, not a frozen camera
    (:attr:`~constrained_servo.servo.cycle.ServoCycle.arm_ignores_commands`).
    """
    runner.cycle.arm_ignores_commands = True


def gate_verdict(gate: MeasurementGate, s: FloatArray) -> str:
    """The gate's image and epipolar tests on features ``s`` (4m,) [px], in words."""
    m = s.size // 4
    seen: NDArray[np.bool_] = np.asarray(np.isfinite(s.reshape(m, 4)).all(axis=1))
    if not seen.any():
        return "no point to test"
    result = gate.check(s)
    flagged = {i: r for i, r in result.reasons.items() if seen[i]}
    if not flagged:
        return f"passes all {int(seen.sum())} points"
    return "drops " + "; ".join(f"point {i} ({r})" for i, r in sorted(flagged.items()))


class DryRunReporter:
    """Prints what a dry run sees and would command, every ``period_s`` [s], in its own thread.

    Args:
        runner: The :class:`~constrained_servo.runtime.runner.ServoRunner` (read only).
        robot: Its :class:`HeldRobot`.
        rig: The believed rig (the gate's F and image sizes).
        ids: Tag id per control point.
        period_s: Time between lines [s] (0.5: about 2 Hz).
        out: Where the lines go (default stdout).
    """

    def __init__(
        self,
        runner: Any,
        robot: HeldRobot,
        rig: StereoRig,
        ids: tuple[int, ...],
        period_s: float = 0.5,
        out: TextIO | None = None,
    ) -> None:
        self.runner, self.robot, self.ids = runner, robot, ids
        self.gate = MeasurementGate(rig)
        self.period_s = float(period_s)
        self.out = out
        self.lines: list[str] = []
        """Every line printed."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._t0 = time.monotonic()

    def line(self) -> str:
        """One line: tags per camera, features, the command that would be sent, the gate."""
        t = time.monotonic() - self._t0
        feats = self.runner.last_features
        out = self.runner.last_output
        if feats is None:
            return f"dry run {t:5.1f} s | no features yet (waiting for tags) | commanded: nothing"
        s = np.asarray(feats.s, dtype=float)
        m = s.size // 4
        pts = s.reshape(m, 4)
        tags = []
        for name, cols in (("left", slice(0, 2)), ("right", slice(2, 4))):
            gone = [str(self.ids[i]) for i in range(m) if not np.isfinite(pts[i, cols]).all()]
            tags.append(
                f"{name} {m - len(gone)}/{m}" + (f" (missing {', '.join(gone)})" if gone else "")
            )
        e = s - np.asarray(self.runner.s_goal, dtype=float)
        e = e[np.isfinite(e)]
        err = f"{float(np.sqrt(np.mean(e**2))):.2f} px RMS to the goal" if e.size else "-"
        cmd = "-"
        status = "-"
        if out is not None:
            qdot = np.asarray(out.qdot, dtype=float)
            j = int(np.argmax(np.abs(qdot))) if qdot.size else 0
            cmd = (
                f"|qdot| {float(np.linalg.norm(qdot)):.4f} rad/s (largest joint {j + 1}: "
                f"{qdot[j]:+.4f} rad/s)"
            )
            status = str(getattr(out.status, "value", out.status))
        both = np.isfinite(pts).all(axis=1)
        if both.any():
            c = pts[both].mean(axis=0)
            centre = f"L ({c[0]:.1f}, {c[1]:.1f}) R ({c[2]:.1f}, {c[3]:.1f}) px"
        else:
            centre = "-"
        return (
            f"dry run {t:5.1f} s | tags {', '.join(tags)} | features centre {centre} | "
            f"error {err} | would command {cmd} | status {status} | gate "
            f"{gate_verdict(self.gate, s)} | commanded: nothing"
        )

    def _loop(self) -> None:
        import sys

        while not self._stop.wait(self.period_s):
            text = self.line()
            self.lines.append(text)
            print(text, file=self.out or sys.stdout, flush=True)

    def start(self) -> None:
        """Start printing."""
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._loop, name="dry-run-report", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop printing (after the current line)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
