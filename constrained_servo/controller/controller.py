"""The stereo servo controller: plugs into an existing Pinocchio stack.

Build it once from a ``pin.Model``, a tool frame, a :class:`StereoRig` and the
control points; call :meth:`StereoServoController.compute` each cycle with q,
the measured features and the goal features.
"""

from __future__ import annotations

import math
import time
from typing import Any, Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, fast_vector
from .._types import FloatArray
from ..constants import ABSURD_PX
from ..exceptions import (
    CompiledSolveFailed,
    InvalidInputError,
    NonFiniteError,
    ShapeError,
    SolverError,
    UnknownNameError,
)
from ..geometry.stereo import StereoRig
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.reference import AdaptiveGain, Law
from ..robot.joint_mapping import exactly_within, limit_joint_velocity
from ..robot.kinematics import KinematicState
from .config import JACOBIAN_MODES, LawConfig
from .gating import MeasurementGate
from .jacobians import ImageJacobian
from .law_steps import ACCELERATIONS, ClosedFormScrew, LawStep, make_law_step
from .stall import STALL_FLOOR_PX, StallMonitor

JacobianMode = Literal["current", "desired", "estimated", "mean", "broyden"]
#: A feature this far from any image [px] is garbage, not a measurement: treated as lost.
__all__ = [
    "ACCELERATIONS",
    "JACOBIAN_MODES",
    "ControlOutput",
    "ControlStatus",
    "StereoServoController",
]


class StereoServoController:
    """Image-based servoing of a tool seen by a fixed stereo rig.

    Args:
        model: Pinocchio model of the arm (the controller owns its own ``pin.Data``).
        tool_frame: Name of the tool frame carrying the points.
        rig: The calibrated stereo rig.
        points_tool: (m, 3) control points in the tool frame [m].
        law: 'left', 'right', 'stereo', 'constrained' or 'qp'.
        gain: Task gain g [1/s], or an :class:`AdaptiveGain` of the error norm.
        dt: Control period [s], used to keep q inside its limits over one cycle.
        jacobian: 'current' (true depth and pose from the kinematics), 'desired' (at
            the goal, estimated once per goal from the goal images by triangulation),
            'estimated' (re-estimated every cycle from the measured images alone:
            triangulation for stereo laws, planar PnP in the law's camera for monocular
            ones), 'mean' ((J(s) + J(s*)) / 2) or 'broyden' (estimated online from the
            measured motion by Broyden's rank-one update, from a rough start: see
            :class:`~.jacobians.ImageJacobian`).
        damping: Damping lambda of the screw-to-joint least squares [-].
        q_rest: Rest posture [rad] pulled toward in the null space (redundant arms).
        posture_gain: Gain of that null-space pull [1/s]; 0 disables it.
        qp: Options of the QP law (see :mod:`constrained_servo.qp`), for law='qp'.
        accelerate: 'auto' (the default: compiled where possible, numpy otherwise; a
            missing C compiler gives one warning here), 'numpy' (the readable reference) or
            'compiled' (the whole step from q, kinematics included, generated as C by CasADi
            and compiled once, see :mod:`constrained_servo.compiled.closed_form`; needs a C
            compiler and the 'current' Jacobian; for law 'qp' backend 'daqp' and the built-in
            secondary tasks, visibility rows included). The compiled step runs its own
            kinematics in C; ``self.kin`` is brought to the last q only when read.
        gate: A :class:`~constrained_servo.controller.gating.MeasurementGate` flagging implausible
            features (outside the image, epipolar outliers, unexplained jumps) before the
            law sees them; True for one with default thresholds; None (default): off, since
            its thresholds depend on the tracker's noise and on the calibration, which the
            controller cannot know (a gate tuned for one rig drops every point of a
            miscalibrated one). Flagged points are dropped like lost ones (``status``
            'reduced', ``info["dropped"]``, reasons in ``info["gate"]``); with too few left
            the command is a safe stop. On a cycle the gate cut, |qdot| never exceeds the
            previous cycle's (``info["gate_hold"]``: the factor applied). Features beyond
            :data:`ABSURD_PX` are always treated as lost.
        max_feature_age: Oldest features [s] the controller obeys: a cycle whose
            ``features_stamp`` is older than this at ``now`` is the defined stop
            (``status`` 'stopped-stale'). None (default): no age check. The image loops and
            the runtime set it (a few camera periods plus the latency).
        acceleration_limit: Per-joint acceleration limit [rad/s^2] (scalar or (nv,)), as
            |qdot_k - qdot_{k-1}| <= a_max dt for every law (QP: as bounds); None: off. An
            episode starts at rest (:meth:`reset`); position and velocity limits take
            precedence where they conflict.
        stall_floor_px: RMS error per coordinate of the law's features [px] at or below which
            a law is at its goal; above it, a commanded screw whose image motion stays below
            1 % of g times the error for 3 cycles is reported ``status`` 'stalled' (a
            stationary point of the law, see :mod:`~constrained_servo.controller.stall`),
            the command unchanged. None: no stall report. With a noisy goal the stereo laws
            end at a residual of the noise level: set the floor above it.
        broyden_depth_factor: For jacobian='broyden': the factor on every depth of its rough
            starting model, the Jacobian at the goal [-] (1: the goal Jacobian itself).
    """

    def __init__(
        self,
        model: pin.Model,
        tool_frame: str,
        rig: StereoRig,
        points_tool: ArrayLike,
        law: str | Law = Law.CONSTRAINED,
        gain: float | AdaptiveGain = 1.0,
        dt: float = 0.01,
        jacobian: JacobianMode | str = "current",
        damping: float = 1e-3,
        q_rest: ArrayLike | None = None,
        posture_gain: float = 0.0,
        qp: Any = None,
        accelerate: Literal["auto", "numpy", "compiled"] = "auto",
        gate: MeasurementGate | bool | None = None,
        acceleration_limit: float | ArrayLike | None = None,
        max_feature_age: float | None = None,
        stall_floor_px: float | None = STALL_FLOOR_PX,
        broyden_depth_factor: float = 1.5,
    ) -> None:
        self._kin = KinematicState(model, tool_frame)
        self._kin_stale = False
        self.rig = rig
        self.points_tool = as_array(points_tool, "points_tool", (None, 3))
        self.m = self.points_tool.shape[0]
        if self.m == 0:
            raise ShapeError("points_tool must hold at least one point")
        self._n_features = 4 * self.m
        self.law = Law.parse(law)
        if jacobian not in JACOBIAN_MODES:
            raise UnknownNameError(
                f"unknown jacobian mode {jacobian!r}; valid choices: {', '.join(JACOBIAN_MODES)}"
            )
        self.jacobian_mode = jacobian
        self.gain_schedule = gain if isinstance(gain, AdaptiveGain) else None
        nominal = gain.at_infinity if isinstance(gain, AdaptiveGain) else float(gain)
        for name, val in (("gain [1/s]", nominal), ("dt [s]", dt)):
            if not np.isfinite(val) or val <= 0:
                raise InvalidInputError(f"{name} must be finite and positive, got {val}")
        if (
            not np.isfinite(damping)
            or damping < 0
            or not np.isfinite(posture_gain)
            or posture_gain < 0
        ):
            raise InvalidInputError("damping and posture_gain must be finite and non-negative")
        if not (math.isfinite(broyden_depth_factor) and broyden_depth_factor > 0):
            raise InvalidInputError(
                f"broyden_depth_factor must be finite and positive, got {broyden_depth_factor}"
            )
        self.gain = nominal
        """Nominal gain [1/s] (for an adaptive gain, its value for large errors)."""
        self.dt = float(dt)
        self.damping = float(damping)
        self.posture_gain = float(posture_gain)
        self.q_rest = self.kin.check_configuration(q_rest, "q_rest") if q_rest is not None else None
        self.F = rig.F
        self.acceleration_limit: FloatArray | None = None
        """Per-joint acceleration limit [rad/s^2], or None."""
        if acceleration_limit is not None:
            a = np.broadcast_to(np.asarray(acceleration_limit, float), (self.kin.nv,)).copy()
            if not np.all(np.isfinite(a)) or not np.all(a > 0):
                raise InvalidInputError(
                    "acceleration_limit [rad/s^2] must be positive (scalar or per joint), "
                    f"got {acceleration_limit}"
                )
            self.acceleration_limit = a
        if gate is True:
            gate = MeasurementGate(rig, velocity_limit=self.kin.velocity_limit)
        elif gate is False:
            gate = None
        if gate is not None and not isinstance(gate, MeasurementGate):
            raise InvalidInputError(
                f"gate must be a MeasurementGate, True, False or None, got {gate!r}"
            )
        self.gate: MeasurementGate | None = gate
        if max_feature_age is not None and not (
            math.isfinite(max_feature_age) and max_feature_age > 0
        ):
            raise InvalidInputError(
                f"max_feature_age [s] must be finite and positive (or None), got {max_feature_age}"
            )
        self.max_feature_age = None if max_feature_age is None else float(max_feature_age)
        """Oldest features obeyed [s], or None (no age check)."""
        self.previous_qdot: FloatArray | None = None
        """The last command [rad/s] (acceleration limit, jump gate); at the start of an episode
        zero with an acceleration limit (at rest), None without."""
        self._gate_Jq: FloatArray | None = None
        self.config = LawConfig(
            law=self.law,
            rig=rig,
            points_tool=self.points_tool,
            gain=self.gain,
            gain_schedule=self.gain_schedule,
            dt=self.dt,
            damping=self.damping,
            q_rest=self.q_rest,
            posture_gain=self.posture_gain,
            jacobian_mode=jacobian,
            acceleration_limit=self.acceleration_limit,
            broyden_depth_factor=float(broyden_depth_factor),
        )
        """The law's frozen configuration (what its step was built from)."""
        if stall_floor_px is not None and not (
            math.isfinite(stall_floor_px) and stall_floor_px >= 0
        ):
            raise InvalidInputError(
                f"stall_floor_px [px] must be finite and >= 0 (or None), got {stall_floor_px}"
            )
        self.stall = StallMonitor(self.config, stall_floor_px)
        """Counts the cycles at a stationary point of the law (the 'stalled' report)."""
        self._jacobian = ImageJacobian(self.config)
        self._screw = ClosedFormScrew(self.config)
        steps = make_law_step(self.config, self._kin, accelerate, qp)
        self._law_step: LawStep = steps.step
        self._numpy_step: LawStep = steps.numpy
        # A compiled law checks the raw inputs itself and needs no Pinocchio update.
        self._raw_step = self._law_step.step if self._law_step.checks_inputs else None
        self.reset()

    @property
    def kin(self) -> KinematicState:
        """The arm's kinematics at the last cycle's q (updated lazily after a compiled cycle)."""
        if self._kin_stale:
            self._kin_stale = False
            self._kin.update(self._law_step.last_q.copy())  # type: ignore[attr-defined]
        return self._kin

    def reset(self) -> None:
        """Start a new episode: at rest, no gate history, warnings given again."""
        self.previous_qdot = None if self.acceleration_limit is None else np.zeros(self._kin.nv)
        self._gate_Jq = None
        self.stall.reset()
        if self.gate is not None:
            self.gate.reset()
        self._law_step.reset()
        if self._numpy_step is not self._law_step:
            self._numpy_step.reset()

    @property
    def implementation(self) -> str:
        """'numpy' or 'compiled': what runs the law (chosen once, at construction)."""
        return self._law_step.implementation

    @property
    def law_step(self) -> LawStep:
        """The law object every cycle dispatches to (see
        :mod:`constrained_servo.controller.law_steps`)."""
        return self._law_step

    # -- Jacobians ---------------------------------------------------------------
    def image_jacobian(
        self, s: FloatArray, s_goal: FloatArray, visible: NDArray[np.bool_] | None = None
    ) -> FloatArray:
        """Image Jacobian (4m, 6) for this cycle (after :meth:`KinematicState.update`), in
        the controller's Jacobian mode (see :class:`~.jacobians.ImageJacobian`)."""
        return self._jacobian(self.kin, s, s_goal, visible)

    # -- the cycle ----------------------------------------------------------------
    def compute(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: ArrayLike | None = None,
        *,
        features_stamp: float | None = None,
        now: float | None = None,
    ) -> ControlOutput:
        """One control cycle.

        Args:
            q: (nq,) joint configuration [rad].
            s: (4m,) measured features [px], layout (u_l, v_l, u_r, v_r) per point. A lost
                point (not detected in one image or both) has NaN entries.
            s_goal: (4m,) goal features [px].
            visible: Optional (m,) boolean mask of the points measured this cycle, combined
                with the NaN entries of ``s``.
            features_stamp: Capture time of the images ``s`` comes from [s], on the clock of
                ``now``; None: not stamped (no age check).
            now: The cycle's time [s]; None: ``time.monotonic()``.

        Returns:
            The joint velocities and the screw, inside the joint limits. With lost points
            the law runs on the others (``status`` 'reduced'); when they no longer constrain
            the 6 DOF of the tool, or none is left, the command is zero and ``status`` says
            why. Never NaN.

        Raises:
            ShapeError, NonFiniteError: a wrong length, an infinite feature or a NaN in q or s*.
        """
        if self.max_feature_age is not None and features_stamp is not None:
            age = (time.monotonic() if now is None else float(now)) - float(features_stamp)
            if not age <= self.max_feature_age:  # a NaN age is stale too
                return self.stale_stop(q, s_goal, age)
        if self._raw_step is not None and self.gate is None:
            # the compiled fast path: the generated step checks the inputs (lost and absurd
            # points included), runs the kinematics, the law and the limits, and flags a
            # command the exact limit test of :meth:`_strictly_limited` must see
            try:
                out = self._raw_step(q, s, s_goal, visible, self.previous_qdot)
            except CompiledSolveFailed:
                return self.compute_with(self._numpy_step, q, s, s_goal, visible)
            self._kin_stale = True
            if self._law_step.needs_strict_pass():
                out = self._strictly_limited(out)
            self.previous_qdot = out.qdot
            return self.stall.check(out, self._kin_now)
        try:
            return self.compute_with(self._law_step, q, s, s_goal, visible)
        except CompiledSolveFailed:
            return self.compute_with(self._numpy_step, q, s, s_goal, visible)

    def compute_with(
        self,
        law_step: LawStep,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: ArrayLike | None = None,
    ) -> ControlOutput:
        """:meth:`compute` with a given law object taking checked inputs (the numpy path)."""
        s_goal = fast_vector(s_goal, self._n_features, "s_goal")
        s, mask = self._measured(s, visible, s_goal)
        self.kin.update(q)
        gated: dict[int, str] = {}
        if self.gate is not None:
            s, mask, gated = self._gated(s, mask, s_goal)
        if mask is not None and not mask.any():
            info = CycleInfo(dropped=list(range(self.m)), stop_reason="no point measured")
            if gated:
                info = info.replace(gate=gated, stop_reason="the gate dropped every measured point")
            out = ControlOutput(
                qdot=np.zeros(self.kin.nv),
                screw=np.zeros(6),
                error=np.zeros(self._n_features),
                at_limit=np.zeros(0, dtype=np.intp),
                info=info,
                status=ControlStatus.STOPPED_NO_POINTS,
            )
        else:
            out = law_step.step(self.kin.q, s, s_goal, mask, self.previous_qdot)
            if gated:
                info = CycleInfo(gate=gated) if out.info is None else out.info.replace(gate=gated)
                out = self._held(out._replace(info=info))
        if not math.isfinite(np.add.reduce(out.qdot)):
            raise SolverError(f"law {self.law.value!r} produced a non-finite velocity: {out.qdot}")
        out = self._strictly_limited(out)
        self.previous_qdot = out.qdot
        return self.stall.check(out, self._kin_now)

    def _kin_now(self) -> KinematicState:
        return self.kin

    def stale_stop(self, q: ArrayLike, s_goal: ArrayLike, age: float) -> ControlOutput:
        """The defined stop for features too old to obey: zero velocity, or under an
        acceleration limit the fastest stop it allows; ``status`` 'stopped-stale'."""
        s_goal = fast_vector(s_goal, self._n_features, "s_goal")
        kin = self.kin
        kin.update(q)
        qdot = np.zeros(kin.nv)
        prev, a = self.previous_qdot, self.acceleration_limit
        if a is not None and prev is not None:  # each joint slows as fast as allowed
            qdot = np.sign(prev) * np.maximum(np.abs(prev) - a * self.dt, 0.0)
            qdot = limit_joint_velocity(
                kin.q, qdot, self.dt, kin.lower, kin.upper, kin.velocity_limit
            ).qdot
        info = CycleInfo(
            feature_age_s=float(age),
            stop_reason=(
                f"features are {age:.3f} s old, older than max_feature_age {self.max_feature_age} s"
            ),
        )
        out = ControlOutput(
            qdot=qdot,
            screw=kin.tool_jacobian @ qdot,
            error=np.zeros(self._n_features),
            at_limit=np.zeros(0, dtype=np.intp),
            info=info,
            status=ControlStatus.STOPPED_STALE,
        )
        out = self._strictly_limited(out)
        self.previous_qdot = out.qdot
        self.stall.reset()  # an interrupted episode starts its count again
        return out

    def _gated(
        self, s: FloatArray, mask: NDArray[np.bool_] | None, s_goal: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_] | None, dict[int, str]]:
        """Run the gate on the measured points; flagged points join the lost ones."""
        kin = self.kin
        raw = s if mask is None else np.where(np.repeat(mask, 4), s, np.nan)
        gate = self.gate
        if gate is None:  # only called with a gate
            raise InvalidInputError("no measurement gate to run")
        res = gate.filter(raw, self.previous_qdot, self._gate_Jq, self.dt)
        self._gate_Jq = kin.joint_image_jacobian(self.rig, self.points_tool)  # next jump bound
        lost = set() if mask is None else set(np.flatnonzero(~mask).tolist())
        gated = {i: why for i, why in res.reasons.items() if i not in lost}
        if not gated:
            return s, mask, {}
        keep = res.valid if mask is None else (mask & res.valid)
        return np.where(np.repeat(keep, 4), s, s_goal), keep, gated

    def _held(self, out: ControlOutput) -> ControlOutput:
        """On a cycle the gate cut, |qdot| may not exceed the previous cycle's: a glitch, or the
        changed balance of a reduced point set, cannot speed the arm up (scaled, direction kept)."""
        prev = self.previous_qdot
        if prev is None:
            return out
        n, n_prev = float(np.linalg.norm(out.qdot)), float(np.linalg.norm(prev))
        if not n > n_prev:
            return out
        qdot = out.qdot * (n_prev / n)
        return out._replace(
            qdot=qdot,
            screw=self.kin.tool_jacobian @ qdot,
            info=(out.info or CycleInfo()).replace(gate_hold=n_prev / n),
        )

    def _strictly_limited(self, out: ControlOutput) -> ControlOutput:
        """The command inside every limit exactly (ulps of a compiled step, a stop under an
        acceleration limit); a no-op for a command the law already limited."""
        kin = self.kin
        if self._exactly_within(kin.q, out.qdot):
            return out
        lim = limit_joint_velocity(
            kin.q,
            out.qdot,
            self.dt,
            kin.lower,
            kin.upper,
            kin.velocity_limit,
            self.previous_qdot,
            self.acceleration_limit,
        )
        if np.array_equal(lim.qdot, out.qdot):
            return out
        return out._replace(qdot=lim.qdot, screw=kin.tool_jacobian @ lim.qdot)

    def _exactly_within(self, q: FloatArray, qdot: FloatArray) -> bool:
        """Whether qdot keeps every limit in floating point as :func:`strict_velocity_box`
        defines them (|qdot|, q + qdot dt as ``pin.integrate`` sums it, the acceleration)."""
        kin = self._kin
        if not exactly_within(q, qdot, self.dt, kin.lower, kin.upper, kin.velocity_limit):
            return False
        if self.acceleration_limit is None or self.previous_qdot is None:
            return True
        return bool(
            np.logical_and.reduce(
                np.abs(qdot - self.previous_qdot) <= self.acceleration_limit * self.dt
            )
        )

    def _measured(
        self, s: ArrayLike, visible: ArrayLike | None, s_goal: FloatArray
    ) -> tuple[FloatArray, NDArray[np.bool_] | None]:
        """Finite features and the mask of measured points (None: all of them)."""
        if visible is None and (
            type(s) is np.ndarray
            and s.dtype == np.float64
            and s.shape == (self._n_features,)
            and math.isfinite(np.add.reduce(s))
            and np.maximum.reduce(np.abs(s)) < ABSURD_PX
        ):
            return s, None  # the fast path of a full measurement
        arr = np.asarray(s, dtype=float)
        if arr.shape != (self._n_features,):
            raise ShapeError(
                f"s must be a vector of length {self._n_features}, got shape {arr.shape}"
            )
        if np.isinf(arr).any():
            raise NonFiniteError(
                f"s has infinite entries {np.flatnonzero(np.isinf(arr)).tolist()}: a lost point "
                "is marked by NaN (or visible=False), an infinite pixel is garbage"
            )
        with np.errstate(invalid="ignore"):
            absurd = np.abs(arr) >= ABSURD_PX  # garbage from a tracker: treated as lost
        arr = np.where(absurd, np.nan, arr)
        mask = ~np.isnan(arr).reshape(self.m, 4).any(axis=1)
        if visible is not None:
            vis = np.asarray(visible)
            if vis.shape != (self.m,) or vis.dtype != np.bool_:
                raise ShapeError(
                    f"visible must be a boolean vector of length {self.m}, "
                    f"got {vis.dtype} of shape {vis.shape}"
                )
            mask &= vis
        if mask.all():
            return arr, None
        filled = np.where(np.repeat(mask, 4), arr, s_goal)
        return filled, mask

    def closed_form_screw(self, J: FloatArray, e: FloatArray, s: FloatArray) -> FloatArray:
        """Screw of the closed-form law for image Jacobian J, error e, measured features s."""
        return self._screw(J, e, s)
