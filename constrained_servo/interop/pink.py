r"""The epipolar stereo task as a `pink <https://github.com/stephane-caron/pink>`_ task.

:class:`StereoServoTask` is a :class:`pink.tasks.Task`: next to a ``FrameTask``, a
``PostureTask``, pink's limits and barriers, ``pink.solve_ik`` drives the control
points' images to their goal images. :class:`VisibilityBarrier` is a
:class:`pink.barriers.Barrier` that keeps every point inside both images and in front
of both cameras. :class:`PinkServoController` runs ``solve_ik`` with these as a drop-in
for :func:`~constrained_servo.simulate` (same traces and metrics as our own laws).

Pink's conventions: a task returns an error :math:`e(q)` and its Jacobian
:math:`J(q) = \partial e / \partial q` w.r.t. the configuration tangent (pink's
``FrameTask`` and ``PostureTask`` do the same), and ``solve_ik`` minimises
:math:`\tfrac12 \|W (J \Delta q + \alpha e)\|^2` over the displacement
:math:`\Delta q = \dot q\, \mathrm{d}t`, W = diag(cost). With gain :math:`\alpha`
per call, :math:`J \Delta q = -\alpha e` matches our closed-form law of gain g [1/s]
and period dt [s] when :math:`\alpha = g\, \mathrm{d}t`.

Importing this module without pink installed raises
:class:`~constrained_servo.exceptions.BackendNotInstalledError`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array, as_points
from ..constants import DEGENERATE_GRADIENT_TOL
from ..controller.law_steps import ACCELERATIONS
from ..exceptions import (
    BackendNotInstalledError,
    InvalidInputError,
    RobotConfigError,
    ShapeError,
    SolverError,
    TargetNotSetError,
    UnknownNameError,
)
from ..geometry.epipolar import gradient_operator
from ..geometry.stereo import StereoRig
from ..laws.output import ControlOutput, CycleInfo
from ..laws.registry import LAWS, get_law

if TYPE_CHECKING:
    from ..compiled.pink_task import CompiledTask

try:  # absolute import: the PyPI package pin-pink, not this module
    import pink
    from pink.barriers import Barrier
    from pink.exceptions import NoSolutionFound, NotWithinConfigurationLimits
    from pink.limits import ConfigurationLimit, Limit
    from pink.tasks import Task
except ImportError as e:
    raise BackendNotInstalledError(
        "constrained_servo.interop.pink needs pink (PyPI: pin-pink): "
        'pip install "constrained-servo[pink]"'
    ) from e

FloatArray = NDArray[np.float64]

#: The built-in laws of :class:`StereoServoTask` (any law registered in
#: :mod:`constrained_servo.laws.registry` is taken too).
PINK_LAWS: tuple[str, ...] = ("constrained", "stereo", "left", "right")


class ToolImages(NamedTuple):
    """The tool points seen by the rig at one configuration (see :class:`ToolPointsModel`)."""

    features: FloatArray
    """(4m,) predicted features s(q) [px]."""
    depths: FloatArray
    """(m, 2) depth of each point in the left and right camera [m]."""
    pixel_rate: FloatArray
    """(m, 4, 3) pixel velocity per body-frame velocity of each point [px/m]."""
    point_jacobian: FloatArray
    """(m, 3, nv) body-frame point velocity per joint velocity [m/rad]."""
    depth_rows: FloatArray
    """(2, 3) depth rate per body-frame point velocity, left and right [-]."""


class ToolPointsModel:
    r"""Features of tool-fixed points and their joint-space Jacobian, from pink's kinematics.

    Uses the forward kinematics a :class:`pink.Configuration` has already run
    (``computeJointJacobians`` and ``updateFramePlacements``): the frame pose
    ``data.oMf`` and the frame Jacobian read from ``data.J``; nothing is recomputed.
    The points are projected by the rig (:meth:`StereoRig.project_with_rates`, the one
    numpy projection) at :math:`{}^0T_{tool}\, t_i`; their pixel rates per body-frame
    displacement are the world rates times :math:`{}^0R_{tool}`, and the point's body
    velocity is :math:`[I \mid -[t_i]_\times] J_{local}(q)\, \dot q` with a constant left
    factor, so the Jacobian is a few small products per cycle. It equals
    ``rig.features_and_jacobian(...)`` times the LOCAL_WORLD_ALIGNED tool Jacobian
    (tested).

    Args:
        rig: The calibrated stereo rig.
        tool_frame: Name of the frame carrying the points.
        points_tool: (m, 3) control points in the tool frame [m].
    """

    def __init__(self, rig: StereoRig, tool_frame: str, points_tool: ArrayLike) -> None:
        if not isinstance(rig, StereoRig):
            raise InvalidInputError(f"rig must be a StereoRig, got {type(rig).__name__}")
        if not isinstance(tool_frame, str):
            raise InvalidInputError(f"tool_frame must be a frame name, got {tool_frame!r}")
        t = as_points(points_tool, "points_tool")
        self.rig = rig
        self.tool_frame = tool_frame
        self.points_tool = t.copy()
        self.m = m = t.shape[0]
        wt = np.zeros((m, 3, 6))
        wt[:, :, :3] = np.eye(3)
        wt[:, 0, 4], wt[:, 0, 5] = t[:, 2], -t[:, 1]  # -[t]x, row by row
        wt[:, 1, 3], wt[:, 1, 5] = -t[:, 2], t[:, 0]
        wt[:, 2, 3], wt[:, 2, 4] = t[:, 1], -t[:, 0]
        self.twist_rows = wt.reshape(3 * m, 6)
        """(3m, 6) [I | -[t_i]x] stacked: body velocity of each point per body twist."""
        self._model: pin.Model | None = None
        self._frame_id = -1
        self._key: tuple[object, object] | None = None
        self._images: ToolImages | None = None

    def frame_id(self, model: pin.Model) -> int:
        """The tool frame's index in ``model``.

        Raises:
            RobotConfigError: if the model has no such frame (the error lists its frames).
        """
        if model is not self._model:
            if not model.existFrame(self.tool_frame):
                names = ", ".join(f.name for f in model.frames)
                raise RobotConfigError(
                    f"tool frame {self.tool_frame!r} is not in the configuration's model; "
                    f"valid choices: {names}"
                )
            self._frame_id = model.getFrameId(self.tool_frame)
            self._model = model
        return self._frame_id

    def evaluate(self, configuration: pink.Configuration) -> ToolImages:
        """Features and Jacobians at ``configuration`` (cached on its q and data objects:
        pink's ``Configuration.update`` replaces q, so a new configuration recomputes)."""
        key = (configuration.q, configuration.data)
        if self._key is not None and key[0] is self._key[0] and key[1] is self._key[1]:
            return self._images  # type: ignore[return-value]
        model, data = configuration.model, configuration.data
        fid = self.frame_id(model)
        m = self.m
        pose = data.oMf[fid]
        R = pose.rotation
        seen = self.rig.project_with_rates(self.points_tool @ R.T + pose.translation, check=False)
        # per body-frame displacement of the point: the world rates times world_R_tool
        rate = np.matmul(seen.rates.reshape(m, 4, 3), R)
        J_local = pin.getFrameJacobian(model, data, fid, pin.LOCAL)
        WJ = (self.twist_rows @ J_local).reshape(m, 3, -1)
        images = ToolImages(
            seen.pixels.reshape(-1), seen.depths, rate, WJ, self.rig.optical_axes @ R
        )
        self._key, self._images = key, images
        return images


def _check_gain(gain: float, name: str) -> float:
    g = float(gain)
    if not (np.isfinite(g) and 0.0 <= g <= 1.0):
        raise InvalidInputError(f"{name} is pink's per-step gain, in [0, 1]; got {gain}")
    return g


class StereoServoTask(Task):
    r"""Drive the control points' stereo images to goal images, as a pink task.

    Error and Jacobian (pink's sign convention: :math:`J = \partial e / \partial q`,
    ``solve_ik`` seeks :math:`J \Delta q = -\alpha e`):

    * ``"stereo"``: :math:`e = s - s^*` (4m) and :math:`J = J_s J_{tool}`, with
      :math:`J_s` the image Jacobian w.r.t. the tool screw (eq. 4's task).
    * ``"left"`` / ``"right"``: the 2m rows of one camera (eq. 2).
    * ``"constrained"``: :math:`e = P (s - s^*)` and :math:`J = P J_s J_{tool}`, with the
      epipolar projector :math:`P = I - G^\top (G G^\top)^{-1} G` taken at the measured
      features (eq. 9's weighting). P is symmetric and idempotent, so
      :math:`\|P(J_q \Delta q + \alpha e)\|^2 = (J_q \Delta q + \alpha e)^\top P
      (J_q \Delta q + \alpha e)`, whose normal equations are eq. 9's,
      :math:`(J^\top P J)\, T = -g J^\top P e` with :math:`T = J_{tool} \Delta q /
      \mathrm{d}t` and :math:`g = \alpha / \mathrm{d}t`: the same minimiser. P is the
      cycle's weight, frozen at the measurement: J is the derivative of :math:`P(s(q)
      - s^*)` with P held fixed (eq. 9 does not differentiate P either). P is block
      diagonal (4x4 blocks :math:`I - g_i g_i^\top / \|g_i\|^2`), applied per point.
    * any other law registered in :mod:`constrained_servo.laws.registry`: its rows
      weighed by :math:`W^{1/2}` (:meth:`~constrained_servo.laws.base.ClosedFormLaw.weigh`).

    Features are always the full stereo vector (4m) [px], laid out
    :math:`s_i = (u^l_i, v^l_i, u^r_i, v^r_i)`. Until :meth:`set_measurement` is called
    (or after ``set_measurement(None)``), s is predicted from the configuration,
    :math:`s(q)` = ``rig.features(points_world)``: then the error is a function of q
    and J its exact derivative for 'stereo', 'left' and 'right'. With a measurement,
    the error uses it and J stays the kinematic one at the configuration (our
    controller's ``jacobian="current"``).

    Args:
        rig: The calibrated stereo rig.
        tool_frame: Name of the frame carrying the points.
        points_tool: (m, 3) control points in the tool frame [m].
        law: 'constrained', 'stereo', 'left', 'right' or another registered law's name.
        cost: Weight of a pixel of error [cost]/[px], scalar or one per error row.
        gain: Pink's task gain :math:`\alpha \in [0, 1]` per ``solve_ik`` call
            (:math:`\alpha = g\, \mathrm{d}t` for our gain g [1/s]).
        lm_damping: Pink's Levenberg-Marquardt damping [-].
        accelerate: 'auto' (the default, as the controller's: compiled when a C compiler
            is found, else numpy), 'numpy' (the readable reference) or 'compiled' (the same
            algebra generated as C by CasADi, compiled once per law, m and nv and cached).
    """

    def __init__(
        self,
        rig: StereoRig,
        tool_frame: str,
        points_tool: ArrayLike,
        law: str = "constrained",
        cost: float | Sequence[float] | FloatArray = 1.0,
        gain: float = 1.0,
        lm_damping: float = 0.0,
        *,
        accelerate: str = "auto",
    ) -> None:
        try:
            self.closed_form = get_law(law)
            """The task's law (from :mod:`constrained_servo.laws.registry`)."""
        except UnknownNameError as e:
            raise UnknownNameError(f"unknown law {law!r}; valid choices: {', '.join(LAWS)}") from e
        if accelerate not in ACCELERATIONS:
            raise UnknownNameError(
                f"unknown accelerate {accelerate!r}; valid choices: {', '.join(ACCELERATIONS)}"
            )
        self.accelerate = accelerate
        self._fast: CompiledTask | None = None
        self._fast_version = -1
        self.law = law
        self.points = ToolPointsModel(rig, tool_frame, points_tool)
        m = self.points.m
        self.rows = self.closed_form.rows(m)
        self.dim = self.closed_form.size(m)
        lm = float(lm_damping)
        if not (np.isfinite(lm) and lm >= 0.0):
            raise InvalidInputError(f"lm_damping must be finite and >= 0, got {lm_damping}")
        super().__init__(cost=self._check_cost(cost), gain=_check_gain(gain, "gain"), lm_damping=lm)
        self._B, self._b0 = gradient_operator(rig.F)
        self._aug = np.empty((m, 4, 4))  # [d pix / d p | e] per point, projected in place
        self.s_goal: FloatArray | None = None
        self.s_measured: FloatArray | None = None
        self._version = 0
        self._cache: tuple[object, object, int, FloatArray, FloatArray] | None = None

    @property
    def rig(self) -> StereoRig:
        """The stereo rig."""
        return self.points.rig

    @property
    def tool_frame(self) -> str:
        """Name of the frame carrying the points."""
        return self.points.tool_frame

    def _check_cost(self, cost: float | Sequence[float] | FloatArray) -> float | FloatArray:
        # pink's Task accepts a float or a vector (np.diag of an int would fail).
        if np.ndim(cost) == 0:
            c = as_array(cost, "cost", ())
            out: float | FloatArray = float(c)
        else:
            out = as_array(cost, "cost", (self.dim,))
            c = out
        if np.any(np.asarray(c) < 0.0):
            raise InvalidInputError(f"cost must be >= 0, got {cost}")
        return out

    def _features(self, value: ArrayLike, name: str) -> FloatArray:
        n = 4 * self.points.m
        arr = as_array(value, name, None)
        if arr.shape != (n,):
            raise ShapeError(
                f"{name} must be the stereo feature vector of length 4m = {n} "
                f"(u_l, v_l, u_r, v_r per point) [px], got shape {arr.shape}"
            )
        return arr.copy()

    def set_target(self, s_goal: ArrayLike) -> None:
        """Set the goal features s* (4m,) [px]."""
        self.s_goal = self._features(s_goal, "s_goal")
        self._version += 1

    def set_measurement(self, s: ArrayLike | None) -> None:
        """Set the latest measured features s (4m,) [px]; None predicts s from q again."""
        self.s_measured = None if s is None else self._features(s, "s")
        self._version += 1

    def _evaluate(self, configuration: pink.Configuration) -> tuple[FloatArray, FloatArray]:
        if self.s_goal is None:
            raise TargetNotSetError(
                "StereoServoTask has no target: call set_target(s_goal) with the goal features"
            )
        c = self._cache
        if (
            c is not None
            and c[0] is configuration.q
            and c[1] is configuration.data
            and c[2] == self._version
        ):
            return c[3], c[4]
        if self.accelerate != "numpy":
            fast = self._compiled(configuration.model)
            if fast is not None:
                e, J, min_n2 = self._evaluate_compiled(fast, configuration)
                if min_n2 > DEGENERATE_GRADIENT_TOL**2:
                    self._cache = (configuration.q, configuration.data, self._version, e, J)
                    return e, J  # else the numpy path below names the degenerate points
        img = self.points.evaluate(configuration)
        m = self.points.m
        s = img.features if self.s_measured is None else self.s_measured
        aug = self._aug
        aug[:, :, :3] = img.pixel_rate
        np.subtract(s.reshape(m, 4), self.s_goal.reshape(m, 4), out=aug[:, :, 3])
        aug = self.closed_form.weigh(aug, s, self._B, self._b0)  # W^1/2 per point
        J = np.matmul(aug[:, :, :3], img.point_jacobian).reshape(4 * m, -1)
        e = aug[:, :, 3].reshape(-1)
        if self.rows is not None:
            J, e = J[self.rows], e[self.rows]
        self._cache = (configuration.q, configuration.data, self._version, e, J)
        return e, J

    def _compiled(self, model: pin.Model) -> CompiledTask | None:
        fast = self._fast
        if fast is None or fast.n != model.nv:
            try:
                from ..compiled.pink_task import CompiledTask

                pts = self.points
                fast = CompiledTask(
                    self.closed_form, pts.rig, pts.points_tool, pts.twist_rows, model.nv
                )
            except (BackendNotInstalledError, SolverError):
                if self.accelerate == "compiled":
                    raise
                self.accelerate = "numpy"  # 'auto' without a working C compiler
                return None
            self._fast, self._fast_version = fast, -1
        return fast

    def _evaluate_compiled(
        self, fast: CompiledTask, configuration: pink.Configuration
    ) -> tuple[FloatArray, FloatArray, float]:
        if self._fast_version != self._version:
            np.copyto(fast.s_goal, self.s_goal)  # type: ignore[arg-type]
            measured = self.s_measured is not None
            if measured:
                np.copyto(fast.s_meas, self.s_measured)  # type: ignore[arg-type]
            fast.flag[0] = 1.0 if measured else 0.0
            self._fast_version = self._version
        model, data = configuration.model, configuration.data
        fid = self.points.frame_id(model)
        return fast(data.oMf[fid].homogeneous, pin.getFrameJacobian(model, data, fid, pin.LOCAL))

    def compute_error(self, configuration: pink.Configuration) -> FloatArray:
        r"""Task error e (``dim``,) [px]: :math:`s - s^*`, one camera's rows, or
        :math:`P (s - s^*)` ('constrained').

        Raises:
            TargetNotSetError: if :meth:`set_target` was never called.
            RobotConfigError: if the tool frame is not in the configuration's model.
        """
        return self._evaluate(configuration)[0]

    def compute_jacobian(self, configuration: pink.Configuration) -> FloatArray:
        r"""Task Jacobian (``dim``, nv) [px/rad]: :math:`\partial e / \partial q` (P frozen)."""
        return self._evaluate(configuration)[1]

    def __repr__(self) -> str:
        """Human-readable representation of the task."""
        return (
            f"StereoServoTask(tool_frame={self.tool_frame!r}, m={self.points.m}, "
            f"law={self.law!r}, cost={self.cost}, gain={self.gain}, "
            f"lm_damping={self.lm_damping})"
        )


class VisibilityBarrier(Barrier):
    r"""Keep every control point ``margin_px`` inside both images and in front of both cameras.

    Per point and camera, five barrier rows :math:`h \geq 0` (point-major, left camera
    first): :math:`u - \mu`, :math:`W - \mu - u`, :math:`v - \mu`, :math:`H - \mu - v`
    [px] and :math:`Z - Z_{min}` [m], with :math:`\mu` the margin. Pink enforces
    :math:`\dot h \geq -\gamma h` (each row in its own unit, so mixing px and m is
    harmless), with :math:`\gamma` = ``gain`` [1/s].

    Args:
        rig: The calibrated stereo rig.
        tool_frame: Name of the frame carrying the points.
        points_tool: (m, 3) control points in the tool frame [m].
        margin_px: Distance kept from the image borders [px].
        gain: Barrier gain :math:`\gamma` [1/s], scalar or one per row.
        safe_displacement_gain: Pink's safe-displacement cost gain [-] (0: off).
        min_depth: Smallest depth in front of each camera [m].
        gain_function: Pink's class-kappa function of h (default identity).
    """

    def __init__(
        self,
        rig: StereoRig,
        tool_frame: str,
        points_tool: ArrayLike,
        margin_px: float,
        gain: float | Sequence[float] | FloatArray = 1.0,
        safe_displacement_gain: float = 0.0,
        min_depth: float = 0.05,
        gain_function: Callable[[float], float] | None = None,
    ) -> None:
        self.points = ToolPointsModel(rig, tool_frame, points_tool)
        for name, v in (
            ("margin_px", margin_px),
            ("min_depth", min_depth),
            ("safe_displacement_gain", safe_displacement_gain),
        ):
            if not (np.isfinite(v) and v >= 0.0):
                raise InvalidInputError(f"{name} must be finite and >= 0, got {v}")
        m = self.points.m
        dim = 10 * m
        gains = np.asarray(gain, dtype=np.float64)
        if gains.ndim == 0:
            gains = np.full(dim, float(gains))
        gains = as_array(gains, "gain", (dim,))
        if np.any(gains < 0.0):
            raise InvalidInputError(f"gain [1/s] must be >= 0, got {gain}")
        super().__init__(
            dim,
            gain=gains,
            gain_function=gain_function,
            safe_displacement_gain=float(safe_displacement_gain),
        )
        self.margin_px = float(margin_px)
        self.min_depth = float(min_depth)
        sizes = np.array(
            [[rig.left.width, rig.left.height], [rig.right.width, rig.right.height]],
            dtype=np.float64,
        )
        self._upper = sizes - self.margin_px  # (2 cams, 2)

    def compute_barrier(self, configuration: pink.Configuration) -> FloatArray:
        """Barrier values h(q) (10m,) [px, px, px, px, m per point and camera]."""
        img = self.points.evaluate(configuration)
        m = self.points.m
        uv = img.features.reshape(m, 2, 2)
        h = np.empty((m, 2, 5))
        h[:, :, 0:4:2] = uv - self.margin_px
        h[:, :, 1:4:2] = self._upper - uv
        h[:, :, 4] = img.depths - self.min_depth
        return h.reshape(-1)

    def compute_jacobian(self, configuration: pink.Configuration) -> FloatArray:
        """Jacobian dh/dq (10m, nv) [px/rad and m/rad]."""
        img = self.points.evaluate(configuration)
        m = self.points.m
        duv = np.matmul(img.pixel_rate, img.point_jacobian).reshape(m, 2, 2, -1)
        J = np.empty((m, 2, 5, duv.shape[-1]))
        J[:, :, 0:4:2] = duv
        J[:, :, 1:4:2] = -duv
        J[:, :, 4] = img.depth_rows @ img.point_jacobian
        return J.reshape(10 * m, -1)

    def __repr__(self) -> str:
        """Human-readable representation of the barrier."""
        return (
            f"VisibilityBarrier(tool_frame={self.points.tool_frame!r}, m={self.points.m}, "
            f"margin_px={self.margin_px}, min_depth={self.min_depth}, dim={self.dim})"
        )


class _LawLabel(NamedTuple):
    """The law name a :class:`~constrained_servo.Trace` records (``controller.law.value``)."""

    value: str


class PinkServoController:
    r"""``pink.solve_ik`` with a :class:`StereoServoTask` behind our controller interface.

    ``compute(q, s, s_goal)`` returns a :class:`~constrained_servo.ControlOutput`, so
    :func:`~constrained_servo.simulate` and the studies run pink stacks like our own laws.
    The task gain is :math:`\alpha = g\, \mathrm{d}t` (pink's per-step gain), the
    commanded velocity ``solve_ik``'s :math:`\Delta q / \mathrm{d}t`.

    Args:
        model: Pinocchio model of the arm (the controller owns its configuration).
        tool_frame: Name of the frame carrying the points.
        rig: The calibrated stereo rig.
        points_tool: (m, 3) control points in the tool frame [m].
        gain: Our task gain g [1/s]; g dt must lie in [0, 1].
        dt: Control period [s].
        law: The task's law ('constrained', 'stereo', 'left', 'right').
        tasks: Further pink tasks (e.g. a ``PostureTask`` with its target set).
        limits: Pink limits (None: pink's default configuration and velocity limits;
            ``[]``: none).
        barriers: Pink barriers (e.g. a :class:`VisibilityBarrier`).
        solver: qpsolvers solver name (``"daqp"``, ``"proxqp"``, ``"osqp"``, ...).
        damping: ``solve_ik``'s Tikhonov damping of :math:`\Delta q` [cost^2].
        name: The law name recorded in traces.
        safety_break: Passed to ``solve_ik``: raise if q is outside its limits.
        accelerate: The task's implementation ('numpy', 'compiled', 'auto').
    """

    def __init__(
        self,
        model: pin.Model,
        tool_frame: str,
        rig: StereoRig,
        points_tool: ArrayLike,
        gain: float,
        dt: float,
        law: str = "constrained",
        tasks: Sequence[Task] = (),
        limits: Sequence[Limit] | None = None,
        barriers: Sequence[Barrier] = (),
        solver: str = "daqp",
        damping: float = 1e-12,
        name: str = "pink",
        safety_break: bool = True,
        accelerate: str = "auto",
    ) -> None:
        dt = float(dt)
        if not (np.isfinite(dt) and dt > 0.0):
            raise InvalidInputError(f"dt [s] must be finite and > 0, got {dt}")
        self.dt = dt
        self.gain = float(gain)
        self.task = StereoServoTask(
            rig,
            tool_frame,
            points_tool,
            law=law,
            gain=_check_gain(self.gain * dt, "gain * dt"),
            accelerate=accelerate,
        )
        self.task.points.frame_id(model)  # fail early on an unknown frame
        self.tasks: list[Task] = [self.task, *tasks]
        self.limits = None if limits is None else list(limits)
        self.barriers = list(barriers)
        self.solver = solver
        self.damping = float(damping)
        self.safety_break = safety_break
        self.law = _LawLabel(name)
        self.configuration = pink.Configuration(model, model.createData(), pin.neutral(model))
        self._frame_id = self.task.points.frame_id(model)

    def compute(
        self,
        q: ArrayLike,
        s: ArrayLike,
        s_goal: ArrayLike,
        *,
        now: float | None = None,
    ) -> ControlOutput:
        """One cycle: joint velocities [rad/s] from the measured and goal features [px].

        ``now`` [s], the cycle's time that the project's loops pass to every controller, is
        accepted and unused: this controller has no feature-age check.

        Raises:
            SolverError: if the QP solver finds no solution.
            InvalidInputError: if q is outside its limits (with ``safety_break``).
        """
        conf = self.configuration
        conf.update(as_array(q, "q", (conf.model.nq,)))
        self.task.set_measurement(s)
        self.task.set_target(s_goal)
        t0 = time.perf_counter()
        try:
            v = pink.solve_ik(
                conf,
                self.tasks,
                self.dt,
                solver=self.solver,
                damping=self.damping,
                limits=self.limits,
                barriers=self.barriers,
                safety_break=self.safety_break,
            )
        except NoSolutionFound as e:
            raise SolverError(f"pink found no solution with solver {self.solver!r}: {e}") from e
        except NotWithinConfigurationLimits as e:
            raise InvalidInputError(f"pink: the configuration is outside its limits: {e}") from e
        solve = time.perf_counter() - t0
        J_tool = pin.getFrameJacobian(
            conf.model, conf.data, self._frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        error = self.task.s_measured - self.task.s_goal  # type: ignore[operator]
        return ControlOutput(
            qdot=v,
            screw=J_tool @ v,
            error=error,
            at_limit=self._at_limit(v),
            info=CycleInfo(solve_time_s=solve),
        )

    def _at_limit(self, v: FloatArray) -> NDArray[np.intp]:
        """Joints held by an active configuration-limit row this cycle."""
        conf = self.configuration
        limits = self.limits if self.limits is not None else [conf.model.configuration_limit]
        dq = v * self.dt
        active: list[int] = []
        for limit in limits:
            if not isinstance(limit, ConfigurationLimit):
                continue
            Gh = limit.compute_qp_inequalities(conf, self.dt)
            if Gh is None:
                continue
            G, h = Gh
            rows = np.flatnonzero(G @ dq >= h - 1e-9 * np.maximum(1.0, np.abs(h)))
            active.extend(np.flatnonzero(np.abs(G[rows]).sum(axis=0)).tolist())
        return np.array(sorted(set(active)), dtype=np.intp)


__all__ = [
    "PINK_LAWS",
    "PinkServoController",
    "StereoServoTask",
    "ToolImages",
    "ToolPointsModel",
    "VisibilityBarrier",
]
