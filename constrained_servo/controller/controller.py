"""The stereo servo controller: plugs into an existing Pinocchio stack.

Build it once from a ``pin.Model``, a tool frame, a :class:`StereoRig` and the
control points; call :meth:`StereoServoController.compute` each cycle with q,
the measured features and the goal features.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from typing import Any, Literal

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, fast_vector
from .._types import FloatArray
from ..exceptions import InvalidInputError, ShapeError
from ..geometry.stereo import StereoRig
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.reference import AdaptiveGain, Law
from ..robot.joint_mapping import strictly_limited
from ..robot.kinematics import KinematicState
from .config import JACOBIAN_MODES, ControllerConfig, LawConfig
from .fallback import RawInputs
from .feedforward import check_rate, feedforward_goal, with_true_error
from .gating import GATE_IN_C_MAX_POINTS, GateFilter, MeasurementGate
from .jacobians import ImageJacobian
from .law_steps import ACCELERATIONS, ClosedFormScrew, LawStep, make_law_step
from .stall import STALL_FLOOR_PX, StallMonitor

_OK = ControlStatus.OK
JacobianMode = Literal["current", "desired", "estimated", "mean", "broyden"]
#: A feature this far from any image [px] is garbage, not a measurement: treated as lost.
__all__ = [
    "ACCELERATIONS",
    "JACOBIAN_MODES",
    "ControlOutput",
    "ControllerConfig",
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
            the command is a safe stop. On a cycle the gate cut, ``|qdot|`` never exceeds the
            previous cycle's (``info["gate_hold"]``: the factor applied). Features beyond
            :data:`~constrained_servo.constants.ABSURD_PX` are always treated as lost. With
            a compiled step (closed form, or QP of weighted priority) and at most
            :data:`~.gating.GATE_IN_C_MAX_POINTS` points, a :class:`MeasurementGate` runs its
            pre-test in the step's C call (:mod:`constrained_servo.compiled.gate`): a cycle
            every point passes is one C call; one with a flagged point decides in Python.
        max_feature_age: Oldest features [s] the controller obeys: a cycle whose
            ``features_stamp`` is older than this at ``now`` is the defined stop
            (``status`` 'stopped-stale'). None (default): no age check. The image loops and
            the runtime set it (a few camera periods plus the latency).
        acceleration_limit: Per-joint acceleration limit [rad/s^2] (scalar or (nv,)), as
            ``|qdot_k - qdot_{k-1}| <= a_max dt`` for every law (QP: as bounds); None: off. An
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
        config: All of the above tuning values as one :class:`ControllerConfig` (frozen,
            validated when built), instead of the keyword arguments; the controller builds
            one from them when not given (``self.settings``). A keyword passed beside it is
            rejected.

    Raises:
        InvalidInputError: a bad tuning value, naming the :class:`ControllerConfig` field and
            what was expected (:class:`UnknownNameError` for a name).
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
        *,
        config: ControllerConfig | None = None,
    ) -> None:
        given = dict(
            law=law,
            gain=gain,
            dt=dt,
            jacobian=jacobian,
            damping=damping,
            q_rest=q_rest,
            posture_gain=posture_gain,
            qp=qp,
            accelerate=accelerate,
            gate=gate,
            acceleration_limit=acceleration_limit,
            max_feature_age=max_feature_age,
            stall_floor_px=stall_floor_px,
            broyden_depth_factor=broyden_depth_factor,
        )
        if config is None:
            config = ControllerConfig(**given)  # type: ignore[arg-type]
        elif not isinstance(config, ControllerConfig):
            raise InvalidInputError(f"config must be a ControllerConfig, got {config!r}")
        else:
            _no_keywords_beside(config, given)
        self.settings: ControllerConfig = config
        """The controller's frozen, validated configuration."""
        self._kin = KinematicState(model, tool_frame)
        self._kin_stale = False
        self.rig = rig
        self.points_tool = as_array(points_tool, "points_tool", (None, 3))
        self.m = self.points_tool.shape[0]
        if self.m == 0:
            raise ShapeError("points_tool must hold at least one point")
        self._n_features = 4 * self.m
        nv = self._kin.nv
        self.law: Law = config.law  # type: ignore[assignment]
        self.jacobian_mode = config.jacobian
        self.gain_schedule = config.gain if isinstance(config.gain, AdaptiveGain) else None
        self.gain = (
            config.gain.at_infinity if isinstance(config.gain, AdaptiveGain) else config.gain
        )
        """Nominal gain [1/s] (for an adaptive gain, its value for large errors)."""
        self.dt, self.damping, self.posture_gain = config.dt, config.damping, config.posture_gain
        self.q_rest = (
            None
            if config.q_rest is None
            else self._kin.check_configuration(config.q_rest, "q_rest")
        )
        self.F = rig.F
        self.acceleration_limit: FloatArray | None = None
        """Per-joint acceleration limit [rad/s^2], or None."""
        if config.acceleration_limit is not None:
            a = np.asarray(config.acceleration_limit)
            if a.ndim and a.shape != (nv,):
                raise ShapeError(
                    f"acceleration_limit [rad/s^2] must be a scalar or a vector of length {nv}, "
                    f"got shape {a.shape}"
                )
            self.acceleration_limit = np.broadcast_to(a, (nv,)).copy()
        self.max_feature_age = config.max_feature_age
        """Oldest features obeyed [s], or None (no age check)."""
        gate_ = config.gate
        if gate_ is True:
            gate_ = MeasurementGate(rig, velocity_limit=self._kin.velocity_limit)
        self.gate: MeasurementGate | None = gate_ or None
        self._gate = None if self.gate is None else GateFilter(self.gate, self.m, self.dt)
        self._gate_kin = None if self.gate is None else KinematicState(model, tool_frame)
        self.previous_qdot: FloatArray | None = None
        """The last command [rad/s] (acceleration limit, jump gate); at the start of an episode
        zero with an acceleration limit (at rest), None without."""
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
            jacobian_mode=config.jacobian,
            acceleration_limit=self.acceleration_limit,
            broyden_depth_factor=config.broyden_depth_factor,
        )
        """The law's frozen configuration (what its step was built from)."""
        self.stall = StallMonitor(self.config, config.stall_floor_px)
        """Counts the cycles at a stationary point of the law (the 'stalled' report)."""
        in_c = (
            type(self.gate) is MeasurementGate
            and config.accelerate != "numpy"
            and self.m <= GATE_IN_C_MAX_POINTS
        )
        steps = make_law_step(self.config, self._kin, config.accelerate, config.qp, in_c)
        self._law_step: LawStep = steps.step
        self._numpy_step: LawStep = steps.numpy
        # the one step every cycle runs: raw inputs, its own checks (and fallback to numpy)
        step: Any = steps.step if steps.step.checks_inputs else RawInputs(steps.step)
        self._step: Any = step
        # a compiled step built with the gate's block runs the gate's pre-test in its C call
        self._gate_io: Any = getattr(self._step, "gate_io", None) if in_c else None
        self._gated_step: Any = None
        self._gate_reasons: dict[int, str] = {}
        if self._gate is not None and self._gate_io is not None:
            self._gate.attach(self._gate_io)
            self._gated_step = step.gated_step
        self._lazy_kin = steps.step.implementation == "compiled"
        self._jacobian: ImageJacobian | None = None
        self._screw: ClosedFormScrew | None = None
        self.reset()

    @property
    def kin(self) -> KinematicState:
        """The arm's kinematics at the last cycle's q (updated lazily after a compiled cycle)."""
        if self._kin_stale:
            self._kin_stale = False
            self._kin.update(self._step.last_q.copy())
        return self._kin

    def reset(self) -> None:
        """Start a new episode: at rest, no gate history, warnings given again."""
        self.previous_qdot = None if self.acceleration_limit is None else np.zeros(self._kin.nv)
        self._gate_q: FloatArray | None = None
        self._gate_Jq: tuple[FloatArray, FloatArray] | None = None
        self.stall.reset()
        if self._gate is not None:
            self._gate.reset()
        self._step.reset()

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
        the controller's Jacobian mode (see :class:`~.jacobians.ImageJacobian`; its own
        instance, so an online estimate of the law is not disturbed)."""
        if self._jacobian is None:
            self._jacobian = ImageJacobian(self.config)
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
        s_goal_rate: ArrayLike | None = None,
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
            now: The cycle's time [s]; None: ``time.monotonic()`` (for outside callers: the
                project's loops always pass it).
            s_goal_rate: (4m,) the goal's image velocity [px/s], fed forward (added to
                g (s* - s) before the projector, the QP's reference rate; see
                :mod:`~constrained_servo.controller.feedforward`): with a fixed gain inside
                the law's step (a compiled step's one C call), with a gain schedule here;
                ``error`` stays s - s*.

        Returns:
            The joint velocities and the screw, inside the joint limits. With lost points
            the law runs on the others (``status`` 'reduced'); when they no longer constrain
            the 6 DOF of the tool, or none is left, the command is zero and ``status`` says
            why. Never NaN.

        Raises:
            ShapeError, NonFiniteError: a wrong length, an infinite feature or a NaN in q or s*.
        """
        if s_goal_rate is None or self.gain_schedule is None:
            # a fixed gain: the step feeds the rate forward itself (in C when compiled: one
            # call, as without a rate), its output's error s - s*
            return self._compute(q, s, s_goal, visible, features_stamp, now, s_goal_rate)
        # a gain schedule: the law sees s* + rate / g(|e|), the output s - s*
        # (a bad rate is refused there, by name)
        shifted, shift = feedforward_goal(self, s, s_goal, visible, s_goal_rate)
        out = self._compute(q, s, shifted, visible, features_stamp, now)
        return with_true_error(out, s, shift, visible)

    def _compute(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        visible: ArrayLike | None,
        features_stamp: float | None,
        now: float | None,
        s_goal_rate: ArrayLike | None = None,
    ) -> ControlOutput:
        """The cycle; ``s_goal_rate`` (a fixed gain only) is fed forward by the step."""
        if self.max_feature_age is not None and features_stamp is not None:
            age = (time.monotonic() if now is None else float(now)) - float(features_stamp)
            if not age <= self.max_feature_age:  # a NaN age is stale too
                return self.stale_stop(q, s_goal, age, s_goal_rate)
        prev, gate = self.previous_qdot, self._gate
        in_c = gate is not None and gate.in_c and visible is None and prev is not None
        # law and gate: one call
        out = self._gated_step(q, s, s_goal, prev, s_goal_rate) if in_c else None
        if out is None:  # the law checks raw inputs, redoes a failed compiled cycle in numpy
            if gate is not None:  # the gate in Python: its flagged points join the lost ones
                s, visible = self._gate_in_python(s, visible, prev)
            out = self._step.step(q, s, s_goal, visible, prev, s_goal_rate)
            if gate is not None:
                out = self._gate_stepped(q, out, prev)
        self._kin_stale = self._lazy_kin
        out = self._within_limits(out, self._step.needs_strict_pass())
        return self.stall.check(out, self._kin_now, s_goal_rate)

    def _gate_in_python(
        self, s: ArrayLike, visible: ArrayLike | None, previous_qdot: FloatArray | None
    ) -> tuple[ArrayLike, ArrayLike | None]:
        """The gate's cycle in Python (with a gated compiled step: on the state it holds, when
        its C call flagged a point, a point is lost or there is no previous command): the
        features and the mask for the law, the flagged points masked."""
        gate = self._gate
        assert gate is not None
        if self._gate_io is None:
            J = self._gate_jacobian()
            s, visible, self._gate_reasons = gate(s, visible, previous_qdot, J)
        else:
            J = None if self._gate_q is None else self._gate_io.abs_jq_in  # last cycle's q
            s, visible, self._gate_reasons = gate.in_python(s, visible, previous_qdot, J)
        return s, visible

    def _gate_stepped(
        self, q: ArrayLike, out: ControlOutput, previous_qdot: FloatArray | None
    ) -> ControlOutput:
        """After the step on a cycle the gate decided in Python: the next cycle's jump bound
        is formed at q; the output held when the gate cut (:meth:`GateFilter.hold`)."""
        gate = self._gate
        assert gate is not None
        if self._gate_io is None:
            self._gate_q = np.array(q, dtype=float)
        else:
            self._gate_q = _GATED  # (the step keeps its |J_q|)
            gate.stepped()
        reasons, self._gate_reasons = self._gate_reasons, {}
        return gate.hold(out, previous_qdot, reasons)

    def _kin_now(self) -> KinematicState:
        return self.kin

    def stale_stop(
        self, q: ArrayLike, s_goal: ArrayLike, age: float, s_goal_rate: ArrayLike | None = None
    ) -> ControlOutput:
        """The defined stop for features too old to obey: zero velocity, or under an
        acceleration limit the fastest stop it allows; ``status`` 'stopped-stale' (the goal
        and its rate, when given, checked as a cycle checks them)."""
        fast_vector(s_goal, self._n_features, "s_goal")
        if s_goal_rate is not None:
            check_rate(self, s_goal_rate)
        kin = self.kin
        kin.update(q)
        qdot = np.zeros(kin.nv)
        prev, a = self.previous_qdot, self.acceleration_limit
        if a is not None and prev is not None:  # each joint slows as fast as allowed
            qdot = np.sign(prev) * np.maximum(np.abs(prev) - a * self.dt, 0.0)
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
        self.stall.reset()  # an interrupted episode starts its count again
        return self._within_limits(out, True, cycle=False)

    def _within_limits(self, out: ControlOutput, strict: bool, cycle: bool = True) -> ControlOutput:
        """The command inside every limit exactly (:func:`strictly_limited`: the ulps of a
        compiled step, a held or stopping command), remembered as the previous one (also in
        a gated compiled step's buffer, unless it is the step's own command, as after a
        cycle its C call decided)."""
        changed = False
        if strict:
            kin = self.kin
            qdot = strictly_limited(
                kin.coordinates(kin.q),
                out.qdot,
                self.dt,
                kin.lower,
                kin.upper,
                kin.velocity_limit,
                self.previous_qdot,
                self.acceleration_limit,
            )
            if qdot is not out.qdot:
                out = out._replace(qdot=qdot, screw=kin.tool_jacobian @ qdot)
                changed = True
        self.previous_qdot = out.qdot
        if self._gate_io is not None:  # the gate in the compiled step
            gate = self._gate
            assert gate is not None
            in_c = cycle and not gate.in_python_now  # its C call passed every point
            gate.in_python_now = False
            if in_c and gate._dirty:
                gate.passed()
            if changed or not in_c or out.status is not _OK or self._step._fell_back:
                np.copyto(self._gate_io.previous_qdot, out.qdot)  # (else the step's own)
        return out

    def _gate_jacobian(self) -> Callable[[], FloatArray] | None:
        """J_image J_tool (4m, n) [px/rad] at the last gated cycle's q, for the jump bound, as
        a callable the gate calls only when it needs it (None at the start of an episode)."""
        q = self._gate_q
        return None if q is None else partial(self._jacobian_at, q)

    def _jacobian_at(self, q: FloatArray) -> FloatArray:
        """J_image J_tool at q (read-only; the last one is kept for an arm at rest)."""
        cached, kin = self._gate_Jq, self._gate_kin
        if cached is not None and np.logical_and.reduce(cached[0] == q):
            return cached[1]
        if kin is None:  # only called with a gate
            raise InvalidInputError("no measurement gate to form the jump bound for")
        kin.update(q)
        Jq = kin.joint_image_jacobian(self.rig, self.points_tool)
        Jq.flags.writeable = False  # the gate may keep |Jq| while this one is reused
        self._gate_Jq = (q, Jq)
        return Jq

    def closed_form_screw(self, J: FloatArray, e: FloatArray, s: FloatArray) -> FloatArray:
        """Screw of the closed-form law for image Jacobian J, error e, measured features s."""
        if self._screw is None:
            self._screw = ClosedFormScrew(self.config)
        return self._screw(J, e, s)


#: ``_gate_q`` of a controller whose compiled step keeps the gate's |J_q| (a gated cycle ran).
_GATED = np.zeros(0)


def _no_keywords_beside(config: ControllerConfig, given: dict[str, Any]) -> None:
    """Raise if a tuning keyword was passed beside ``config=`` (one source of truth)."""
    defaults = ControllerConfig()
    for name, value in given.items():
        default = getattr(defaults, name)
        if name == "law":
            default = Law.CONSTRAINED
        same = value is default or (
            isinstance(value, (str, float, int, Law))
            and type(value) is type(default)
            and value == default
        )
        if not same:
            raise InvalidInputError(
                f"pass the controller's settings either as config= or as keyword arguments, "
                f"not both: got config= and {name}={value!r}"
            )
