r"""The law behind :class:`~constrained_servo.StereoServoController`: one object per implementation.

The controller checks its inputs, updates the kinematics and calls ``step``; everything
specific to a law and its implementation lives here, behind one interface:

.. code-block:: python

    step(q, s, s_goal, visible) -> ControlOutput

``q`` is the checked configuration (the controller's :class:`KinematicState` is already
updated at it), ``s`` and ``s_goal`` are finite (4m,) feature vectors [px] and ``visible``
is None (every point measured) or an (m,) boolean mask with at least one False. A lost
point weighs zero: its rows of the image Jacobian and of the error are zeroed, which for
the constrained law also removes its projector term (:math:`n_i = J_i^\top g_i = 0`), and
the controller fills its features with the goal's so that every quantity stays finite.

Adding a law, or a compiled variant of one, means adding a class here and a line in
:func:`make_law_step`.
"""

from __future__ import annotations

import warnings
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np
from numpy.typing import NDArray

from ..constants import SINGULAR_RATIO
from ..exceptions import InvalidInputError, PoseEstimationError, SingularTaskError, UnknownNameError
from ..laws.fused import screw_from_normal_matrix
from ..laws.output import ControlOutput, ControlStatus
from ..laws.reference import Law
from ..robot.joint_mapping import (
    limit_joint_velocity,
    limit_with_secondary,
    screw_to_joint_velocity,
    screw_to_joint_velocity_parts,
)

if TYPE_CHECKING:
    from .controller import StereoServoController

FloatArray = NDArray[np.float64]
ACCELERATIONS: tuple[str, ...] = ("numpy", "compiled", "auto")
_NONE = np.zeros(0, dtype=np.intp)


class LawStep(Protocol):
    """One implementation of one law: what the controller dispatches to every cycle."""

    implementation: str
    """'numpy' or 'compiled'."""

    def step(
        self, q: FloatArray, s: FloatArray, s_goal: FloatArray, visible: NDArray[np.bool_] | None
    ) -> ControlOutput:
        """Joint velocities for this cycle (see the module docstring for the arguments)."""
        ...


def stopped(ctrl: StereoServoController, e: FloatArray, status: ControlStatus, why: str,
            visible: NDArray[np.bool_] | None) -> ControlOutput:
    """The defined safe command: zero joint velocity, with the reason in the output."""
    info: dict[str, Any] = {"stop_reason": why}
    if visible is not None:
        info["dropped"] = np.flatnonzero(~visible).tolist()
    return ControlOutput(np.zeros(ctrl.kin.nv), np.zeros(6), e, _NONE, info, status)


def masked_rows(J: FloatArray, e: FloatArray, visible: NDArray[np.bool_]) -> tuple[FloatArray, FloatArray]:
    """J and e with the rows of lost points zeroed (copies)."""
    lost = np.repeat(~visible, 4)
    J, e = J.copy(), e.copy()
    J[lost] = 0.0
    e[lost] = 0.0
    return J, e


def task_rows(
    ctrl: StereoServoController, s: FloatArray, s_goal: FloatArray,
    visible: NDArray[np.bool_] | None,
) -> tuple[FloatArray, FloatArray] | ControlOutput:
    """The cycle's image Jacobian and error (lost points' rows zeroed), or the safe stop
    when the pose the Jacobian needs cannot be estimated from the visible points."""
    e = s - s_goal
    try:
        J = ctrl.image_jacobian(s, s_goal, visible)
    except PoseEstimationError as err:
        if visible is None:
            raise
        return stopped(ctrl, e, ControlStatus.STOPPED_UNDERCONSTRAINED, str(err), visible)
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


def _reduced_info(visible: NDArray[np.bool_] | None, info: dict[str, Any] | None) -> tuple[
    ControlStatus, dict[str, Any] | None
]:
    qp_status = (info or {}).get("status", "ok")
    status = ControlStatus.OK if qp_status == "ok" else ControlStatus(qp_status)
    if visible is None:
        return status, info
    out = dict(info or {})
    out["dropped"] = np.flatnonzero(~visible).tolist()
    return (ControlStatus.REDUCED if status is ControlStatus.OK else status), out


def qp_closed_form_fallback(ctrl: StereoServoController, qp: Any, J: FloatArray, e: FloatArray,
                            s: FloatArray, q: FloatArray) -> Any:
    """The QP law's stand-in when its solve fails: the closed form of its objective (eq. 9 or
    eq. 4) at this cycle's data, mapped to the joints and limited strictly."""

    def closed_form() -> FloatArray:
        kin = ctrl.kin
        M = qp.builder.normal_matrix(J, e, s)
        gain = ctrl.gain
        if ctrl.gain_schedule is not None:
            gain = ctrl.gain_schedule(float(np.sqrt(max(M[6, 6], 0.0))))
        screw = screw_from_normal_matrix(M, gain, "QP fallback (closed form)")
        qdot = screw_to_joint_velocity(kin.tool_jacobian, screw, ctrl.damping)
        return limit_joint_velocity(q, qdot, ctrl.dt, kin.lower, kin.upper, kin.velocity_limit,
                                    ctrl.previous_qdot, ctrl.acceleration_limit).qdot

    return closed_form


class NumpyClosedForm:
    """The closed-form laws (monocular eq. 2, stacked eq. 4, constrained eq. 9) in numpy."""

    implementation = "numpy"

    def __init__(self, ctrl: StereoServoController) -> None:
        self.ctrl = ctrl

    def step(
        self, q: FloatArray, s: FloatArray, s_goal: FloatArray, visible: NDArray[np.bool_] | None
    ) -> ControlOutput:
        """One cycle of the closed-form law, damped least squares to the joints, limits."""
        ctrl, kin = self.ctrl, self.ctrl.kin
        task = task_rows(ctrl, s, s_goal, visible)
        if isinstance(task, ControlOutput):
            return task
        J, e = task
        try:
            screw = ctrl.closed_form_screw(J, e, s)
        except SingularTaskError as err:
            if visible is None:
                raise
            return stopped(ctrl, e, ControlStatus.STOPPED_UNDERCONSTRAINED, str(err), visible)
        prev, accel = ctrl.previous_qdot, ctrl.acceleration_limit
        if ctrl.q_rest is not None and ctrl.posture_gain > 0.0:
            z = -ctrl.posture_gain * (q - ctrl.q_rest)
            task, null = screw_to_joint_velocity_parts(kin.tool_jacobian, screw, ctrl.damping, z)
            # the posture is scaled to fit, never clipped per joint: no leak into the task
            qdot, at_limit, _ = limit_with_secondary(
                q, task, null, ctrl.dt, kin.lower, kin.upper, kin.velocity_limit, prev, accel
            )
        else:
            qdot = screw_to_joint_velocity(kin.tool_jacobian, screw, ctrl.damping)
            qdot, at_limit, _ = limit_joint_velocity(
                q, qdot, ctrl.dt, kin.lower, kin.upper, kin.velocity_limit, prev, accel
            )
        status, info = _reduced_info(visible, None)
        return ControlOutput(qdot, kin.tool_jacobian @ qdot, e, at_limit, info, status)


class NumpyQP:
    """The QP law (:mod:`constrained_servo.qp`) with the cost built in numpy."""

    implementation = "numpy"

    def __init__(self, ctrl: StereoServoController, options: Any) -> None:
        from ..qp import QPLaw  # optional dependency tree, imported only when asked

        self.ctrl = ctrl
        self.qp = QPLaw.for_controller(ctrl, options)

    def step(
        self, q: FloatArray, s: FloatArray, s_goal: FloatArray, visible: NDArray[np.bool_] | None
    ) -> ControlOutput:
        """One cycle of the QP law."""
        ctrl = self.ctrl
        task = task_rows(ctrl, s, s_goal, visible)
        if isinstance(task, ControlOutput):
            return task
        J, e = task
        if visible is not None:
            if not constrains_six_dof(J):
                return stopped(ctrl, e, ControlStatus.STOPPED_UNDERCONSTRAINED,
                               "the visible points constrain fewer than 6 DOF of the tool",
                               visible)
        self.qp.previous_qdot = ctrl.previous_qdot
        res = self.qp.compute(ctrl.kin, J, e, s, qp_closed_form_fallback(ctrl, self.qp, J, e, s, q))
        status, info = _reduced_info(visible, res.info)
        return ControlOutput(res.qdot, ctrl.kin.tool_jacobian @ res.qdot, e, res.at_limit, info, status)


class CompiledClosedForm:
    """The closed-form step generated as C (:mod:`constrained_servo.compiled.closed_form`), masks included.

    It takes the cycle's raw inputs (``checks_inputs``): the controller hands them over
    unchecked, the generated step checks them and runs the kinematics itself.
    """

    implementation = "compiled"
    checks_inputs = True

    def __init__(self, ctrl: StereoServoController, reference: Any) -> None:
        from ..compiled.closed_form import CompiledClosedFormStep

        kin = ctrl.kin
        use_rest = ctrl.q_rest is not None
        self.fn = CompiledClosedFormStep(
            ctrl.law, kin.model, kin.tool_frame, ctrl.rig, ctrl.points_tool, ctrl.gain,
            ctrl.damping, ctrl.dt, ctrl.posture_gain if use_rest else 0.0,
            ctrl.q_rest if use_rest else np.zeros(kin.nq), kin.lower, kin.upper,
            kin.velocity_limit, ctrl.gain_schedule, reference,
        )
        self.step = self.fn.step


class CompiledQP:
    """The QP law generated as C around daqp (:mod:`constrained_servo.compiled.qp`): the
    cycle's data (cost, bounds, visibility rows, secondary tasks) in one C call, lost-point
    masks included. Weighted priority solves with daqp's workspace directly; strict priority
    runs the numpy law's two stages on the compiled data. Takes raw inputs, as
    :class:`CompiledClosedForm`.
    """

    implementation = "compiled"
    checks_inputs = True

    def __init__(self, ctrl: StereoServoController, numpy_qp: NumpyQP, reference: Any) -> None:
        from ..compiled.qp import CompiledQPStep, CompiledStrictQPStep

        qp, kin = numpy_qp.qp, ctrl.kin
        self.qp = qp  # the numpy QP law: options, and the cycle redone when the solve fails
        kind = CompiledStrictQPStep if qp.strict else CompiledQPStep
        self.fn = kind(qp, kin.model, kin.tool_frame, ctrl.rig, ctrl.points_tool, ctrl.gain,
                       ctrl.gain_schedule, reference)
        self.step = self.fn.step


def make_law_step(ctrl: StereoServoController, accelerate: str, qp_options: Any) -> LawStep:
    """The law object for a controller: chosen once, at construction.

    Args:
        ctrl: The controller (its law, gain, Jacobian mode, points, limits are read).
        accelerate: 'numpy', 'compiled' or 'auto' (compiled where supported and a C compiler
            is found, numpy otherwise, with one warning when only the compiler is missing).
        qp_options: Options of the QP law, for law 'qp'.
    """
    if accelerate not in ACCELERATIONS:
        raise UnknownNameError(
            f"unknown accelerate {accelerate!r}; valid choices: {', '.join(ACCELERATIONS)}"
        )
    numpy_step: NumpyQP | NumpyClosedForm = (
        NumpyQP(ctrl, qp_options) if ctrl.law is Law.QP else NumpyClosedForm(ctrl)
    )
    ctrl._numpy_step = numpy_step  # the reference, and the fallback of a failed compiled QP
    if accelerate == "numpy":
        return numpy_step
    why = _not_compilable(ctrl, numpy_step)
    if why:
        if accelerate == "compiled":
            raise InvalidInputError(
                f"accelerate='compiled' supports jacobian='current', nq == nv, and for law 'qp' "
                f"backend 'daqp' and the built-in secondary tasks: {why}"
            )
        return numpy_step
    from ..compiled.codegen import find_compiler

    if accelerate == "auto" and find_compiler() is None:
        warnings.warn(
            "no C compiler found (cc, gcc, clang or $CC): the control law runs in numpy, "
            "several times slower; install one (e.g. 'apt-get install gcc') or pass "
            "accelerate='numpy' to choose numpy explicitly", RuntimeWarning, stacklevel=3,
        )
        return numpy_step

    def reference(q: Any, s: Any, s_goal: Any, visible: Any) -> Any:
        return ctrl.compute_with(numpy_step, q, s, s_goal, visible)

    if isinstance(numpy_step, NumpyQP):
        return CompiledQP(ctrl, numpy_step, reference)
    return CompiledClosedForm(ctrl, reference)


def _not_compilable(ctrl: StereoServoController, numpy_step: Any) -> str:
    """Why the compiled step cannot serve this controller ('' when it can)."""
    if ctrl.jacobian_mode != "current":
        return f"got jacobian={ctrl.jacobian_mode!r}"
    if ctrl.kin.nq != ctrl.kin.nv:
        return f"got nq={ctrl.kin.nq}, nv={ctrl.kin.nv}"
    if getattr(ctrl, "acceleration_limit", None) is not None:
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
