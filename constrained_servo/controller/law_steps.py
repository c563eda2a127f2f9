r"""The law behind :class:`~constrained_servo.StereoServoController`: one object per implementation.

A law step is built from a frozen :class:`~constrained_servo.controller.config.LawConfig` and
a :class:`~constrained_servo.robot.KinematicState`; it never holds or reads the controller,
so each can be built and tested alone. Every cycle the caller calls

.. code-block:: python

    step(q, s, s_goal, visible, previous_qdot) -> ControlOutput

A step with ``checks_inputs = False`` (numpy) takes checked inputs: the caller has updated
its ``KinematicState`` at ``q``, ``s`` and ``s_goal`` are finite (4m,) feature vectors [px]
and ``visible`` is None (every point measured) or an (m,) boolean mask with at least one
False, the lost points' features filled with the goal's. A step with ``checks_inputs =
True`` (compiled) takes the raw inputs, checks them and runs its own kinematics; when its
check fails it raises :class:`~constrained_servo.exceptions.CompiledSolveFailed` and the
caller runs the numpy step on the same inputs, whose exception carries the details. A
compiled step also takes the goal's rate, ``step(q, s, s_goal, visible, previous_qdot,
s_goal_rate)`` [px/s] (None: zero), fed forward in its C call with the fixed gain
(:mod:`constrained_servo.controller.feedforward`); the numpy steps are handed the shifted
goal by :class:`~constrained_servo.controller.fallback.RawInputs`.
``needs_strict_pass()`` says whether the last command needs the caller's exact limit pass.

A lost point weighs zero: its rows of the image Jacobian and of the error are zeroed, which
for the constrained law also removes its projector term (:math:`n_i = J_i^\top g_i = 0`).

The closed-form steps take their law from :mod:`constrained_servo.laws.registry` (a new
law is one module there, no class here); :func:`make_law_step` is the one place that
tells the QP law from the closed forms.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol

import numpy as np

from .._types import BoolArray, FloatArray
from ..constants import SINGULAR_RATIO
from ..exceptions import (
    CompiledSolveFailed,
    InvalidInputError,
    PoseEstimationError,
    SingularTaskError,
    UnknownNameError,
)
from ..geometry.epipolar import gradient_operator
from ..laws.base import screw_from_normal_matrix
from ..laws.output import ControlOutput, ControlStatus, CycleInfo
from ..laws.reference import Law
from ..laws.registry import get_law
from ..robot.joint_mapping import (
    limit_joint_velocity,
    limit_with_secondary,
    screw_to_joint_velocity,
    screw_to_joint_velocity_parts,
)
from ..robot.joints import configuration_of
from ..robot.kinematics import KinematicState
from .config import LawConfig
from .fallback import WithFallback
from .jacobians import ImageJacobian

#: Values of the controller's ``accelerate`` argument.
ACCELERATIONS: tuple[str, ...] = ("numpy", "compiled", "auto")
_NONE = np.zeros(0, dtype=np.intp)


class LawStep(Protocol):
    """One implementation of one law: what the controller dispatches to every cycle."""

    implementation: str
    """'numpy' or 'compiled'."""
    checks_inputs: bool
    """True: ``step`` takes the raw inputs and runs its own kinematics (see the module)."""

    def step(
        self, q: Any, s: Any, s_goal: Any, visible: Any, previous_qdot: FloatArray | None
    ) -> ControlOutput:
        """Joint velocities for this cycle (see the module docstring for the arguments)."""
        ...

    def needs_strict_pass(self) -> bool:
        """Whether the last command needs the caller's exact limit pass."""
        ...

    def reset(self) -> None:
        """Start a new episode (warm starts, one-time notices)."""
        ...


class LawSteps(NamedTuple):
    """The step a controller runs, and the numpy step behind it (the same object when numpy
    runs): the readable reference, and where a failed compiled cycle is redone."""

    step: LawStep
    numpy: LawStep


def stopped(
    nv: int, e: FloatArray, status: ControlStatus, why: str, visible: BoolArray | None
) -> ControlOutput:
    """The defined safe command: zero joint velocity, with the reason in the output."""
    dropped = None if visible is None else np.flatnonzero(~visible).tolist()
    info = CycleInfo(stop_reason=why, dropped=dropped)
    return ControlOutput(
        qdot=np.zeros(nv), screw=np.zeros(6), error=e, at_limit=_NONE, info=info, status=status
    )


def masked_rows(J: FloatArray, e: FloatArray, visible: BoolArray) -> tuple[FloatArray, FloatArray]:
    """J and e with the rows of lost points zeroed (copies)."""
    lost = np.repeat(~visible, 4)
    J, e = J.copy(), e.copy()
    J[lost] = 0.0
    e[lost] = 0.0
    return J, e


def task_rows(
    jacobian: ImageJacobian,
    kin: KinematicState,
    s: FloatArray,
    s_goal: FloatArray,
    visible: BoolArray | None,
) -> tuple[FloatArray, FloatArray] | ControlOutput:
    """The cycle's image Jacobian and error (lost points' rows zeroed), or the safe stop
    when the pose the Jacobian needs cannot be estimated from the visible points."""
    e = s - s_goal
    try:
        J = jacobian(kin, s, s_goal, visible)
    except PoseEstimationError as err:
        if visible is None:
            raise
        return stopped(kin.nv, e, ControlStatus.STOPPED_UNDERCONSTRAINED, str(err), visible)
    if visible is not None:
        J, e = masked_rows(J, e, visible)
    return J, e


def constrains_six_dof(J: FloatArray) -> bool:
    """Whether the image Jacobian J (rows of lost points zeroed) has rank 6 (Hadamard ratio)."""
    A = J.T @ J
    d = A.diagonal()
    if not np.all(d > 0.0):
        return False
    return bool(np.linalg.det(A) / np.prod(d) > SINGULAR_RATIO)


def _reduced_info(
    visible: BoolArray | None, info: CycleInfo | None
) -> tuple[ControlStatus, CycleInfo | None]:
    status = ControlStatus.OK if info is None or info.status is None else info.status
    if visible is None:
        return status, info
    dropped = np.flatnonzero(~visible).tolist()
    out = CycleInfo(dropped=dropped) if info is None else info.replace(dropped=dropped)
    return (ControlStatus.REDUCED if status is ControlStatus.OK else status), out


class ClosedFormScrew:
    """The screw of a closed-form law (eq. 2, 4, 9 or a registered one) from its fused
    normal matrix (:meth:`~constrained_servo.laws.base.ClosedFormLaw.normal_matrix`); for
    a law with no closed form (the QP law), the stacked one's (eq. 4)."""

    def __init__(self, config: LawConfig) -> None:
        self.config = config
        self.law = get_law(config.law, default="stereo")
        self._grad_B, self._grad_b0 = gradient_operator(config.F)
        self._Je = np.empty((4 * config.m, 7))  # [J | e], reused every cycle
        self._rows = self.law.rows(config.m)
        self._what = f"law {self.law.name!r}"

    def __call__(self, J: FloatArray, e: FloatArray, s: FloatArray) -> FloatArray:
        """Screw for image Jacobian J, error e [px], measured features s [px]."""
        cfg, Je = self.config, self._Je
        Je[:, :6] = J
        Je[:, 6] = e
        rows = self._rows
        M = self.law.normal_matrix(Je if rows is None else Je[rows], s, self._grad_B, self._grad_b0)
        gain = cfg.gain
        if cfg.gain_schedule is not None:
            gain = cfg.gain_schedule(float(np.sqrt(M[6, 6])))  # M[6, 6] = |W^1/2 e|^2
        return screw_from_normal_matrix(M, gain, self._what)


def qp_closed_form_fallback(
    config: LawConfig,
    kin: KinematicState,
    qp: Any,
    J: FloatArray,
    e: FloatArray,
    s: FloatArray,
    q: FloatArray,
    previous_qdot: FloatArray | None,
) -> Callable[[], FloatArray]:
    """The QP law's stand-in when its solve fails: the closed form of its objective (eq. 9 or
    eq. 4) at this cycle's data, mapped to the joints and limited strictly."""

    def closed_form() -> FloatArray:
        M = qp.builder.normal_matrix(J, e, s)
        gain = config.gain
        if config.gain_schedule is not None:
            gain = config.gain_schedule(float(np.sqrt(max(M[6, 6], 0.0))))
        screw = screw_from_normal_matrix(M, gain, "QP fallback (closed form)")
        qdot = screw_to_joint_velocity(kin.tool_jacobian, screw, config.damping)
        return limit_joint_velocity(
            kin.coordinates(q),
            qdot,
            config.dt,
            kin.lower,
            kin.upper,
            kin.velocity_limit,
            previous_qdot,
            config.acceleration_limit,
        ).qdot

    return closed_form


class NumpyClosedForm:
    """The closed-form laws (monocular eq. 2, stacked eq. 4, constrained eq. 9) in numpy."""

    implementation = "numpy"
    checks_inputs = False

    def __init__(self, config: LawConfig, kin: KinematicState) -> None:
        self.config, self.kin = config, kin
        self.jacobian = ImageJacobian(config)
        self.screw = ClosedFormScrew(config)

    def step(
        self,
        q: FloatArray,
        s: FloatArray,
        s_goal: FloatArray,
        visible: BoolArray | None,
        previous_qdot: FloatArray | None,
    ) -> ControlOutput:
        """One cycle of the closed-form law, damped least squares to the joints, limits."""
        cfg, kin = self.config, self.kin
        task = task_rows(self.jacobian, kin, s, s_goal, visible)
        if isinstance(task, ControlOutput):
            return task
        J, e = task
        try:
            screw = self.screw(J, e, s)
        except SingularTaskError as err:
            if visible is None:
                raise
            return stopped(kin.nv, e, ControlStatus.STOPPED_UNDERCONSTRAINED, str(err), visible)
        accel = cfg.acceleration_limit
        if cfg.q_rest is not None and cfg.posture_gain > 0.0:
            z = cfg.posture_gain * kin.difference(q, cfg.q_rest)
            task_q, null = screw_to_joint_velocity_parts(kin.tool_jacobian, screw, cfg.damping, z)
            # the posture is scaled to fit, never clipped per joint: no leak into the task
            qdot, at_limit, _ = limit_with_secondary(
                kin.coordinates(q),
                task_q,
                null,
                cfg.dt,
                kin.lower,
                kin.upper,
                kin.velocity_limit,
                previous_qdot,
                accel,
            )
        else:
            qdot = screw_to_joint_velocity(kin.tool_jacobian, screw, cfg.damping)
            qdot, at_limit, _ = limit_joint_velocity(
                kin.coordinates(q),
                qdot,
                cfg.dt,
                kin.lower,
                kin.upper,
                kin.velocity_limit,
                previous_qdot,
                accel,
            )
        status, info = _reduced_info(visible, None)
        commanded = kin.tool_jacobian @ qdot
        self.jacobian.commanded(commanded, visible)
        return ControlOutput(
            qdot=qdot, screw=commanded, error=e, at_limit=at_limit, info=info, status=status
        )

    def needs_strict_pass(self) -> bool:
        """Always: the exact check is cheap next to a numpy cycle."""
        return True

    def reset(self) -> None:
        """A new episode (an online Jacobian estimate starts again)."""
        self.jacobian.reset()


class TaskSetup(NamedTuple):
    """What the QP's secondary tasks are built from (:func:`~constrained_servo.qp.make_task`)."""

    kin: KinematicState
    rig: Any
    m: int
    q_rest: FloatArray | None


class NumpyQP:
    """The QP law (:mod:`constrained_servo.qp`) with the cost built in numpy."""

    implementation = "numpy"
    checks_inputs = False

    def __init__(self, config: LawConfig, kin: KinematicState, options: Any) -> None:
        from ..qp import QPLaw  # optional dependency tree, imported only when asked

        self.config, self.kin = config, kin
        self.jacobian = ImageJacobian(config)
        setup = TaskSetup(kin, config.rig, config.m, config.q_rest)
        self.qp = QPLaw.for_config(config, setup, options)

    def step(
        self,
        q: FloatArray,
        s: FloatArray,
        s_goal: FloatArray,
        visible: BoolArray | None,
        previous_qdot: FloatArray | None,
    ) -> ControlOutput:
        """One cycle of the QP law."""
        kin = self.kin
        task = task_rows(self.jacobian, kin, s, s_goal, visible)
        if isinstance(task, ControlOutput):
            return task
        J, e = task
        if visible is not None and not constrains_six_dof(J):
            return stopped(
                kin.nv,
                e,
                ControlStatus.STOPPED_UNDERCONSTRAINED,
                "the visible points constrain fewer than 6 DOF of the tool",
                visible,
            )
        self.qp.previous_qdot = previous_qdot
        fallback = qp_closed_form_fallback(self.config, kin, self.qp, J, e, s, q, previous_qdot)
        res = self.qp.compute(kin, J, e, s, fallback)
        status, info = _reduced_info(visible, res.info)
        commanded = kin.tool_jacobian @ res.qdot
        self.jacobian.commanded(commanded, visible)
        return ControlOutput(
            qdot=res.qdot, screw=commanded, error=e, at_limit=res.at_limit, info=info, status=status
        )

    def needs_strict_pass(self) -> bool:
        """Always: the exact check is cheap next to a numpy cycle."""
        return True

    def reset(self) -> None:
        """A new episode for the QP law (warm start, notices, an online Jacobian estimate)."""
        self.qp.reset()
        self.jacobian.reset()


def _defer(q: object, s: object, s_goal: object, visible: object) -> None:
    """A compiled check failed: the caller redoes the cycle in numpy, which raises with the
    details (or, for a QP, decides the fallback)."""
    raise CompiledSolveFailed("the compiled step's checks failed; the numpy step has details")


class _Compiled:
    """Shared parts of the compiled steps (the generated function is ``fn``)."""

    implementation = "compiled"
    checks_inputs = True
    fn: Any
    step: Callable[..., ControlOutput]
    """The generated step itself (see :meth:`_bind`)."""

    def _bind(self) -> None:
        # the generated step is called directly: no Python layer between controller and C
        # (it takes previous_qdot and ignores it: no acceleration limit is compiled)
        self.step = self.fn.step
        self.gate_io = self.fn.gate_io
        """Views of the gate block in the buffer (a step built ``gated``), else None."""
        if self.gate_io is not None:
            self.gated_step = self.fn.gated_step

    def needs_strict_pass(self) -> bool:
        """Only when the generated step flagged its command (a zero limit margin, relaxed rows)."""
        return bool(self.fn.strict_flag[0])

    @property
    def last_q(self) -> FloatArray:
        """The q of the last cycle (the generated step's kinematics ran at it)."""
        q: FloatArray = self.fn.last_q
        return q

    def reset(self) -> None:
        """A new episode."""
        qp = getattr(self, "qp", None)
        if qp is not None:
            qp.reset()


class CompiledClosedForm(_Compiled):
    """The closed-form step generated as C (:mod:`constrained_servo.compiled.closed_form`),
    masks included; takes the cycle's raw inputs."""

    def __init__(self, config: LawConfig, kin: KinematicState, gated: bool = False) -> None:
        from ..compiled.closed_form import CompiledClosedFormStep

        q_rest = config.q_rest
        self.fn = CompiledClosedFormStep(
            get_law(config.law),
            kin.model,
            kin.tool_frame,
            config.rig,
            config.points_tool,
            config.gain,
            config.damping,
            config.dt,
            config.posture_gain if q_rest is not None else 0.0,
            q_rest if q_rest is not None else configuration_of(kin.model, np.zeros(kin.nv)),
            kin.lower,
            kin.upper,
            kin.velocity_limit,
            config.gain_schedule,
            _defer,
            gated,
        )
        self._bind()


class CompiledQP(_Compiled):
    """The QP law generated as C around daqp (:mod:`constrained_servo.compiled.qp`): the
    cycle's data (cost, bounds, visibility rows, secondary tasks) in one C call, lost-point
    masks included. Weighted priority solves with daqp's workspace directly; strict priority
    runs the numpy law's two stages on the compiled data. Takes raw inputs.
    """

    def __init__(
        self, config: LawConfig, kin: KinematicState, numpy_qp: NumpyQP, gated: bool = False
    ) -> None:
        from ..compiled.qp import CompiledQPStep, CompiledStrictQPStep

        qp = numpy_qp.qp
        self.qp = qp  # the numpy QP law: options, and the cycle redone when the solve fails
        kind = CompiledStrictQPStep if qp.strict else CompiledQPStep
        gated = gated and not qp.strict  # (strict priority: the gate runs in Python)
        self.fn = kind(
            qp,
            kin.model,
            kin.tool_frame,
            config.rig,
            config.points_tool,
            config.gain,
            config.gain_schedule,
            _defer,
            gated,
        )
        self._bind()

    def reset(self) -> None:
        """Nothing of its own: the numpy QP law it shares is reset with the numpy step."""


def make_law_step(
    config: LawConfig, kin: KinematicState, accelerate: str, qp_options: Any, gated: bool = False
) -> LawSteps:
    """The law objects for a configuration: chosen once, at construction.

    Args:
        config: The law's fixed parameters.
        kin: The kinematic state the numpy step reads (its caller updates it at q).
        accelerate: 'numpy', 'compiled' or 'auto' (compiled where supported and a C compiler
            is found, numpy otherwise, with one warning when only the compiler is missing).
        qp_options: Options of the QP law, for law 'qp'.
        gated: A compiled step gets the measurement gate's block (its ``gate_io`` and
            ``gated_step``, see :mod:`constrained_servo.compiled.gate`).
    """
    if accelerate not in ACCELERATIONS:
        raise UnknownNameError(
            f"unknown accelerate {accelerate!r}; valid choices: {', '.join(ACCELERATIONS)}"
        )
    numpy_step: NumpyQP | NumpyClosedForm = (
        NumpyQP(config, kin, qp_options) if config.law is Law.QP else NumpyClosedForm(config, kin)
    )
    if accelerate == "numpy":
        return LawSteps(numpy_step, numpy_step)
    why = _not_compilable(config, kin, numpy_step)
    if why:
        if accelerate == "compiled":
            raise InvalidInputError(
                f"accelerate='compiled' supports jacobian='current', and for law 'qp' "
                f"backend 'daqp' and the built-in secondary tasks: {why}"
            )
        return LawSteps(numpy_step, numpy_step)
    from ..compiled.codegen import find_compiler

    if accelerate == "auto" and find_compiler() is None:
        warnings.warn(
            "no C compiler found (cc, gcc, clang or $CC): the control law runs in numpy, "
            "several times slower; install one (e.g. 'apt-get install gcc') or pass "
            "accelerate='numpy' to choose numpy explicitly",
            RuntimeWarning,
            stacklevel=3,
        )
        return LawSteps(numpy_step, numpy_step)
    if isinstance(numpy_step, NumpyQP):
        compiled: _Compiled = CompiledQP(config, kin, numpy_step, gated)
    else:
        compiled = CompiledClosedForm(config, kin, gated)
    return LawSteps(WithFallback(compiled, numpy_step), numpy_step)


def _not_compilable(config: LawConfig, kin: KinematicState, numpy_step: Any) -> str:
    """Why the compiled step cannot serve this configuration ('' when it can)."""
    if config.jacobian_mode != "current":
        return f"got jacobian={config.jacobian_mode!r}"
    if config.acceleration_limit is not None:
        return "got an acceleration limit"
    if isinstance(numpy_step, NumpyQP):
        qp = numpy_step.qp
        from ..compiled.tasks import task_kinds

        if task_kinds(qp.tasks) is None:
            return "got a secondary task of a class with no compiled form"
        if qp.options.backend != "daqp":
            return f"got backend {qp.options.backend!r}"
        if getattr(qp.options, "acceleration_limit", None) is not None:
            return "got an acceleration limit in the QP options"
    return ""
