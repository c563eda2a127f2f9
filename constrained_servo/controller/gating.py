r"""Plausibility and epipolar gates on measured features: flag outliers, never obey them.

Three tests per control point i, each with its own reason:

* **image**: a feature more than ``image_margin`` [px] outside its image (a tracker that
  lost the point, or garbage such as 1e50 px);
* **epipolar**: the stereo pair violates the epipolar constraint of the calibrated rig
  by more than ``epipolar_threshold`` [px] of Sampson distance,
  :math:`d_i = |h_i| / \|\nabla h_i\|` with :math:`h_i = \tilde s^{l\top}_i F \tilde s^r_i`
  (the first-order distance of the pair to the epipolar manifold, in pixels);
* **jump**: the feature moved more than the last command can explain. Over one period the
  image moves by :math:`J_q \dot q_{k-1} \Delta t`; each feature row r may move by at most
  :math:`\sigma \sum_j |J_{q,rj}|\, |\dot q_{k-1,j}| \Delta t + \delta` (slack
  :math:`\sigma`, floor :math:`\delta` [px] for noise). Without a previous command the
  velocity limits stand in for :math:`|\dot q_{k-1}|`. A camera slower than the control
  loop holds its features between frames: a feature exactly equal to its reference is a held
  one, not a new measurement, and the motion the commands explain keeps accumulating over the
  held cycles (the floor counted once), so a new frame may move by what the commands of the
  whole frame interval explain.

:meth:`MeasurementGate.check` is a pure function of its inputs. :meth:`MeasurementGate.filter`
keeps, per point, the last accepted features and the motion allowed since, so a point that
was an outlier for a few cycles is compared with its last good value, not with the outlier.

With a compiled step built with the gate's block (:mod:`constrained_servo.compiled.gate`, at
most :data:`GATE_IN_C_MAX_POINTS` points), :class:`GateFilter` keeps that state in the step's
buffer: the step's C call runs the whole-array pre-test of :meth:`MeasurementGate._fast_filter`
and, when it passes every point, the state update; a cycle it flags runs here
(:meth:`GateFilter.in_python`) on the same state. The gate's thresholds are copied into the
step on each cycle decided here (the first of an episode included).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array
from .._types import BoolArray, FloatArray
from ..constants import ABSURD_PX
from ..exceptions import InvalidInputError, NonFiniteError, ShapeError
from ..geometry.epipolar import epipolar_gradient_rows, epipolar_residual, gradient_operator
from ..geometry.stereo import CAMERA_NAMES, StereoRig
from ..laws.output import ControlOutput, ControlStatus, CycleInfo

#: A joint-space image Jacobian (4m, n) [px/rad], or a callable computing it when needed.
JointJacobian = ArrayLike | Callable[[], FloatArray | None] | None
#: Largest feature [px] the vectorised pass tests (the epipolar test's domain, see ``check``).
_FAST_RANGE = 1e12
#: Relative margin of the vectorised epipolar pre-test: it may only flag more than ``check``.
_EPIPOLAR_MARGIN = 1e-9
#: Most control points whose gate a compiled step runs in its C call (the gate's per-point C
#: costs about 0.2 us a point, its numpy a fixed 25 us and 0.04 us a point: measured on the
#: Panda, C is faster up to m = 100 for both laws, numpy from m = 200 for the closed form).
GATE_IN_C_MAX_POINTS = 100
#: Most held cycles whose allowance waits (a callable J_q_prev); beyond, one is added per cycle.
_MAX_PENDING = 8


class GateResult(NamedTuple):
    """Which points passed the gate, and why the others did not."""

    valid: BoolArray
    """(m,) True for points that may be used this cycle."""
    reasons: dict[int, str]
    """Point index -> why it was flagged: each failed test named with its numbers, joined by
    '; '."""

    @property
    def dropped(self) -> list[int]:
        """Indices of the flagged points."""
        return sorted(self.reasons)


class MeasurementGate:
    """Flags implausible features before a control law sees them.

    Args:
        rig: The calibrated rig (image sizes).
        F: (3, 3) fundamental matrix, paper convention; None: ``rig.F``.
        image_margin: How far outside its image a feature may be [px] (trackers report
            points slightly outside while they leave); None: no image test.
        epipolar_threshold: Largest Sampson distance of a stereo pair, k [px]; None: off.
        jump_slack: Factor sigma on the motion the last command explains [-], >= 1;
            None: no jump test.
        jump_floor: Motion always allowed per cycle [px] (noise, sub-pixel jitter).
        velocity_limit: (n,) joint velocity limits [rad/s] used for the jump bound when no
            previous command is given; None: then the jump test needs a command.
        reacquire_after: After this many consecutive jump rejections a point is accepted
            again if it passes the other tests (a real fast motion, not a glitch).
    """

    def __init__(
        self,
        rig: StereoRig,
        F: ArrayLike | None = None,
        image_margin: float | None = 20.0,
        epipolar_threshold: float | None = 3.0,
        jump_slack: float | None = 2.0,
        jump_floor: float = 5.0,
        velocity_limit: ArrayLike | None = None,
        reacquire_after: int = 25,
    ) -> None:
        self.rig = rig
        self.F = rig.F if F is None else as_array(F, "F", (3, 3))
        for name, val, ok in (
            ("image_margin [px] must be >= 0", image_margin, lambda v: v >= 0),
            ("epipolar_threshold [px] must be > 0", epipolar_threshold, lambda v: v > 0),
            ("jump_slack [-] must be >= 1", jump_slack, lambda v: v >= 1),
        ):
            if val is not None and not (np.isfinite(val) and ok(val)):
                raise InvalidInputError(f"{name} (finite) or None, got {val}")
        if not (np.isfinite(jump_floor) and jump_floor >= 0):
            raise InvalidInputError(f"jump_floor [px] must be finite and >= 0, got {jump_floor}")
        if reacquire_after < 1:
            raise InvalidInputError(f"reacquire_after must be >= 1, got {reacquire_after}")
        self.image_margin = image_margin
        self.epipolar_threshold = epipolar_threshold
        self.jump_slack = jump_slack
        self.jump_floor = float(jump_floor)
        self.velocity_limit = (
            None if velocity_limit is None else as_array(velocity_limit, "velocity_limit")
        )
        self.reacquire_after = int(reacquire_after)
        self._sizes = np.array(
            [rig.left.width, rig.left.height, rig.right.width, rig.right.height], float
        )
        self._centre = self._sizes / 2.0
        self._reach = None if image_margin is None else self._centre + float(image_margin)
        # h_i = (z_i . (z_i S)) / 2 with z_i = (s_i, 1) and S symmetric: the epipolar residual
        # and (first four entries of z_i S) its gradient, in one product (see _fast_filter)
        B, b0 = gradient_operator(self.F)
        self._S = np.zeros((5, 5))
        self._S[:4, :4], self._S[:4, 4], self._S[4, :4] = B, b0, b0
        self._S[4, 4] = 2.0 * self.F[2, 2]
        k = 0.0 if epipolar_threshold is None else float(epipolar_threshold)
        self._epi_k2 = 4.0 * k * k * (1.0 - _EPIPOLAR_MARGIN)
        self.reset()

    def reset(self) -> None:
        """Forget the reference features (a new episode)."""
        self._ref: FloatArray | None = None
        self._allowed: FloatArray | None = None
        self._rejected: NDArray[np.intp] | None = None
        self._ref_ok: BoolArray | None = None
        """(m,) True where a point's reference is features the tests accepted."""
        self._all_ok = False
        self._z: FloatArray | None = None
        self._all_valid: BoolArray | None = None
        self._abs_J: tuple[object, FloatArray] | None = None
        self._pending: list[tuple[JointJacobian, FloatArray | None, float | None]] = []
        """Cycles on a held frame whose allowance is not added yet (see :meth:`_settle`)."""

    # -- the pure test ---------------------------------------------------------------
    def check(
        self,
        s: ArrayLike,
        s_prev: ArrayLike | None = None,
        qdot_prev: ArrayLike | None = None,
        J_q_prev: ArrayLike | None = None,
        dt: float | None = None,
        allowed_extra: FloatArray | None = None,
    ) -> GateResult:
        """Test the features s (4m,) [px]; NaN entries mark points already lost.

        Args:
            s: (4m,) measured features [px], layout (u_l, v_l, u_r, v_r) per point.
            s_prev: (4m,) previous features [px]; None: no jump test.
            qdot_prev: (n,) the command applied since s_prev [rad/s].
            J_q_prev: (4m, n) joint-space image Jacobian at s_prev [px/rad].
            dt: Period [s] between s_prev and s.
            allowed_extra: (4m,) motion allowed on top of this cycle's bound [px]
                (accumulated while a point was rejected; used by :meth:`filter`).
        """
        s = np.asarray(s, dtype=float)
        if s.ndim != 1 or s.size % 4 or not s.size:
            raise ShapeError(f"s must be a vector of length 4m, got shape {s.shape}")
        m = s.size // 4
        reasons: dict[int, str] = {}
        pts = s.reshape(m, 4)
        lost = ~np.all(np.isfinite(pts), axis=1)
        for i in np.flatnonzero(lost):
            reasons[int(i)] = "lost: the tracker gave no (finite) feature"
        if self.image_margin is not None:
            self._image_test(pts, lost, reasons)
        if self.epipolar_threshold is not None:
            self._epipolar_test(pts, reasons)
        if self.jump_slack is not None and s_prev is not None:
            self._jump_test(
                s, np.asarray(s_prev, float), qdot_prev, J_q_prev, dt, allowed_extra, reasons
            )
        valid = np.ones(m, dtype=bool)
        valid[list(reasons)] = False
        return GateResult(valid, reasons)

    def _image_test(self, pts: FloatArray, lost: BoolArray, reasons: dict[int, str]) -> None:
        with np.errstate(invalid="ignore"):
            below = -pts
            above = pts - self._sizes
            out = np.maximum(below, above)  # (m, 4): how far outside [px], negative inside
        for i in np.flatnonzero(~lost & np.any(out > self.image_margin, axis=1)):
            c = int(np.argmax(out[i]))
            cam = CAMERA_NAMES[c // 2]
            _add(
                reasons,
                int(i),
                (
                    f"outside the {cam} image by {out[i, c]:.3g} px (more than the "
                    f"{self.image_margin:g} px margin)"
                ),
            )

    def _epipolar_test(self, pts: FloatArray, reasons: dict[int, str]) -> None:
        ok = np.flatnonzero(np.all(np.isfinite(pts), axis=1) & (np.abs(pts).max(axis=1) < 1e12))
        if not ok.size:
            return
        sub = pts[ok].reshape(-1)
        h = epipolar_residual(self.F, sub)
        g = epipolar_gradient_rows(self.F, sub)
        norm = np.sqrt(np.einsum("mi,mi->m", g, g))
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.where(norm > 0, np.abs(h) / norm, np.inf)
        for j in np.flatnonzero(~(d <= self.epipolar_threshold)):
            _add(
                reasons,
                int(ok[j]),
                (
                    f"epipolar outlier: Sampson distance {d[j]:.3g} px > "
                    f"{self.epipolar_threshold:g} px "
                    "(the left and right features are not images of one point)"
                ),
            )

    def _jump_test(self, s, s_prev, qdot_prev, J_q_prev, dt, extra, reasons) -> None:
        if s_prev.shape != s.shape:
            raise ShapeError(f"s_prev must have shape {s.shape}, got {s_prev.shape}")
        bound = self.jump_bound(s.size, qdot_prev, J_q_prev, dt)
        if bound is None:
            return
        if extra is not None:
            bound = bound + extra
        with np.errstate(invalid="ignore"):
            excess = np.abs(s - s_prev) - bound  # NaN where either is lost: not a jump
        per_point = excess.reshape(-1, 4)
        for i in np.flatnonzero(np.any(per_point > 0, axis=1)):
            r = int(np.nanargmax(per_point[i]))
            moved = abs(s[4 * i + r] - s_prev[4 * i + r])
            _add(
                reasons,
                int(i),
                (
                    f"jump: moved {moved:.3g} px in one cycle, the last command explains at most "
                    f"{bound[4 * i + r]:.3g} px"
                ),
            )

    def jump_bound(self, size: int, qdot_prev, J_q_prev, dt) -> FloatArray | None:
        """Per-row motion bound (4m,) [px] for one period, or None if it cannot be formed."""
        if J_q_prev is None or dt is None or self.jump_slack is None:
            return None  # (no jump test: no bound, and nothing accumulates)
        speed = None if qdot_prev is None else np.abs(np.asarray(qdot_prev, float))
        if speed is None:
            if self.velocity_limit is None:
                return None
            speed = self.velocity_limit
        cached = self._abs_J
        if cached is not None and cached[0] is J_q_prev:
            abs_J = cached[1]  # the same (read-only) Jacobian as the last cycle's
        else:
            Jq = np.asarray(J_q_prev, float)
            if Jq.shape != (size, speed.size):
                raise ShapeError(f"J_q_prev must have shape ({size}, {speed.size}), got {Jq.shape}")
            abs_J = np.abs(Jq)
            if Jq is J_q_prev and Jq.base is None and not Jq.flags.writeable:  # immutable
                self._abs_J = (J_q_prev, abs_J)
        if abs_J.shape != (size, speed.size):
            raise ShapeError(f"J_q_prev must have shape ({size}, {speed.size}), got {abs_J.shape}")
        return self.jump_slack * (abs_J @ speed) * float(dt) + self.jump_floor

    # -- the stateful filter -----------------------------------------------------------
    def filter(
        self,
        s: ArrayLike,
        qdot_prev: ArrayLike | None = None,
        J_q_prev: JointJacobian = None,
        dt: float | None = None,
    ) -> GateResult:
        """:meth:`check` against the last accepted features of each point, then remember.

        ``J_q_prev`` may be a callable returning it (or None): it is then called only when a
        jump bound is needed, possibly on a later cycle, so it must return the Jacobian of
        its own cycle whenever called (bind the cycle's q). When every point passes, the tests
        run as a few whole-array operations (no per-point Python).

        A rejected point keeps its old reference, and the motion allowed since then
        accumulates, so one outlier cycle costs one cycle. A feature equal to its reference
        (held between camera frames) keeps it too, accumulating the commanded motion (without
        the floor), so the next frame is allowed the motion of the whole frame interval.
        """
        s = np.asarray(s, dtype=float)
        ref = self._ref
        if ref is not None and ref.shape == s.shape:
            fast = self._fast_filter(s, ref, qdot_prev, J_q_prev, dt)
            if fast is not None:
                return fast
        self._settle()
        J_q_prev = _resolved(J_q_prev)
        if (
            self._ref is None
            or self._allowed is None
            or self._rejected is None
            or self._ref_ok is None
            or self._ref.shape != s.shape
        ):  # (the four are set together)
            res = self.check(s)
            self._ref = s.copy()
            self._allowed = np.zeros_like(s)
            self._rejected = np.zeros(s.size // 4, dtype=np.intp)
            self._ref_ok = res.valid.copy()
        else:
            res = self.check(s, self._ref, qdot_prev, J_q_prev, dt, self._allowed)
            jumped = [i for i, why in res.reasons.items() if why.startswith("jump")]  # only a jump
            late = [i for i in jumped if self._rejected[i] + 1 >= self.reacquire_after]
            if late:  # a motion this long is real: take the point back
                valid = res.valid.copy()
                valid[late] = True
                reasons = {i: r for i, r in res.reasons.items() if i not in late}
                res = GateResult(valid, reasons)
        bound = self.jump_bound(s.size, qdot_prev, J_q_prev, dt)
        rows = np.repeat(res.valid, 4)
        held = rows & (s == self._ref)  # no new measurement of this row since its reference
        fresh = rows & ~held
        self._ref[fresh] = s[fresh]
        self._allowed[fresh] = 0.0
        if bound is not None:
            self._allowed[~rows] += bound[~rows]
            self._allowed[held] += bound[held] - self.jump_floor  # the floor: once per frame
        self._rejected[res.valid] = 0
        self._rejected[~res.valid] += 1
        self._ref_ok[res.valid] = True
        self._all_ok = bool(self._ref_ok.all())
        return res

    def _fast_filter(
        self,
        s: FloatArray,
        ref: FloatArray,
        qdot_prev: ArrayLike | None,
        J_q_prev: JointJacobian,
        dt: float | None,
        checked: bool = False,
    ) -> GateResult | None:
        r""":meth:`filter` when every point passes, in a few whole-array operations; None when
        a point may fail (then :meth:`filter` runs the tests that name the reasons).

        Each test here flags a superset of what :meth:`check` flags, so a pass is exact: the
        image test as in ``check``; the epipolar test as :math:`h_i^2 \ge k^2 \|\nabla
        h_i\|^2` less a relative margin of 1e-9 for rounding; the jump test first as a move
        beyond the floor plus the allowance (the bound is at least the floor), and only when
        a row moved that far, or is held, with the jump bound (and J_q_prev, which may be a
        callable, formed then), as ``check`` does.
        Features equal to references the tests accepted pass without the image and epipolar
        tests (they are pure functions of the features), and with a callable J_q_prev their
        allowance waits (:meth:`_settle`) until a test needs it: a new frame that moved less
        than the floor needs none. ``checked``: the caller knows every feature finite and
        below 1e12 px. The ``valid`` returned is read-only.
        """
        allowed, rejected, ok = self._allowed, self._rejected, self._ref_ok
        if allowed is None or rejected is None or ok is None or s.ndim != 1:
            return None
        if not checked and not np.maximum.reduce(np.abs(s)) < _FAST_RANGE:
            return None  # lost (NaN propagates through the maximum) or absurd points
        m = s.size // 4
        held = s == ref
        all_held = bool(np.logical_and.reduce(held))
        if all_held and self._all_ok:  # a held frame of accepted features: it passes again
            if self.jump_slack is not None and J_q_prev is not None and dt is not None:
                if callable(J_q_prev):  # its allowance can wait until a test needs it
                    prev = None if qdot_prev is None else np.array(qdot_prev, dtype=float)
                    self._pending.append((J_q_prev, prev, dt))
                    if len(self._pending) > _MAX_PENDING:
                        self._settle(1)  # a long hold: one cycle's allowance per cycle
                else:
                    self._settle()
                    now_bound = self.jump_bound(s.size, qdot_prev, J_q_prev, dt)
                    if now_bound is not None:
                        np.add(allowed, now_bound - self.jump_floor, out=allowed)
            rejected.fill(0)
            return GateResult(self._valid_all(m), {})
        pts = s.reshape(m, 4)
        reach = self._reach
        if reach is not None and np.logical_or.reduce(
            np.abs(pts - self._centre) > reach, axis=None
        ):
            return None
        if self.epipolar_threshold is not None:
            z = self._z
            if z is None or z.shape[0] != m:
                z = self._z = np.ones((m, 5))
            z[:, :4] = pts
            zS = z @ self._S
            h2 = np.einsum("ij,ij->i", z, zS)  # 2 h_i
            g = zS[:, :4]
            if np.logical_or.reduce(h2 * h2 >= self._epi_k2 * np.einsum("ij,ij->i", g, g)):
                return None
        bound: FloatArray | None = None
        formed = False
        if self.jump_slack is not None:
            moved = np.abs(s - ref)
            if np.logical_or.reduce(moved > allowed + self.jump_floor):  # maybe a jump
                self._settle()
                bound = self.jump_bound(s.size, qdot_prev, _resolved(J_q_prev), dt)
                formed = True
                if bound is not None and np.logical_or.reduce(moved > bound + allowed):
                    return None  # a jump: check names it
        np.copyto(ref, s)  # the fresh rows; held rows are equal
        if all_held or np.logical_or.reduce(held):
            if not formed:
                self._settle()
                bound = self.jump_bound(s.size, qdot_prev, _resolved(J_q_prev), dt)
            if bound is None:
                allowed[~held] = 0.0
            elif all_held:
                np.add(allowed, bound - self.jump_floor, out=allowed)
            else:
                np.copyto(allowed, np.where(held, allowed + (bound - self.jump_floor), 0.0))
        else:  # a new frame of every point: the allowance (and what was pending) restarts
            self._pending.clear()
            allowed.fill(0.0)
        rejected.fill(0)
        if not self._all_ok:
            ok.fill(True)
            self._all_ok = True
        return GateResult(self._valid_all(m), {})

    def _valid_all(self, m: int) -> BoolArray:
        valid = self._all_valid
        if valid is None or valid.size != m:
            valid = self._all_valid = np.ones(m, dtype=bool)
            valid.flags.writeable = False
        return valid

    def _settle(self, count: int | None = None) -> None:
        """Add the allowance of the pending held cycles (the oldest ``count``; None: all), in
        order, as :meth:`filter` would have on each: the same sums, whenever this runs."""
        pending, allowed = self._pending, self._allowed
        if not pending or allowed is None:
            pending.clear()
            return
        n = len(pending) if count is None else min(count, len(pending))
        for J, qdot, dt in pending[:n]:
            bound = self.jump_bound(allowed.size, qdot, _resolved(J), dt)
            if bound is not None:
                np.add(allowed, bound - self.jump_floor, out=allowed)
        del pending[:n]


class Gated(NamedTuple):
    """What the gate lets through to the law this cycle."""

    s: ArrayLike
    """The features as given (lost and flagged points are masked by ``visible``)."""
    visible: BoolArray | ArrayLike | None
    """(m,) the points the law may use (None: all); the input mask when nothing is flagged."""
    reasons: dict[int, str]
    """Measured points the gate flagged -> why (empty: none); lost points are not listed."""


class GateFilter:
    """The controller's gate: a :class:`MeasurementGate` on the raw features, and its hold.

    Each cycle, :meth:`__call__` runs the gate's :meth:`~MeasurementGate.filter` on the
    measured points (lost ones, NaN, ``visible`` False or beyond :data:`ABSURD_PX`, are NaN to
    the gate) and masks the points it flags; :meth:`hold` then reports them in the law's
    output and, on a cycle the gate cut, keeps |qdot| at most the previous cycle's.

    Args:
        gate: The measurement gate (its thresholds, its per-point history).
        m: Number of control points.
        dt: Control period [s] (the jump bound's period).
    """

    def __init__(self, gate: MeasurementGate, m: int, dt: float) -> None:
        self.gate, self.m, self.dt = gate, int(m), float(dt)
        self._n = 4 * self.m
        self._io: Any = None
        self.in_c = False
        """True when the next cycle's gate may run in the compiled step (:meth:`attach`): its
        state is in the step's buffer and every point passed or was decided in Python."""
        self._dirty = False
        self._ready = False
        self.in_python_now = False
        """True from :meth:`in_python` until the controller's cycle ends (it clears it)."""

    def reset(self) -> None:
        """A new episode: the gate forgets its references."""
        self.gate.reset()
        self.in_c = self._ready = False

    # -- the gate in the compiled step ---------------------------------------------------
    def attach(self, io: Any) -> None:
        """Run the gate's pre-test in a compiled step built with the gate block: ``io`` its
        :class:`~constrained_servo.compiled.gate.GateIO`. The controller then calls
        :meth:`passed` after a cycle the compiled pre-test passed, and :meth:`in_python`
        (after its flagged call, or instead of it) to decide a cycle here. Only a
        :class:`MeasurementGate` itself (not a subclass, whose tests may differ) is run in C."""
        if type(self.gate) is not MeasurementGate:
            raise InvalidInputError(
                f"only a MeasurementGate runs in the compiled step, got {type(self.gate)!r}"
            )
        self._io = io
        self.in_c = False

    def passed(self) -> None:
        """The compiled pre-test passed every point: the counters a pass clears, cleared."""
        if self._dirty:
            g = self.gate
            if g._rejected is not None and g._ref_ok is not None:
                g._rejected.fill(0)
                g._ref_ok.fill(True)
            g._all_ok = True
            self._dirty = False

    def in_python(
        self,
        s: ArrayLike,
        visible: ArrayLike | None,
        previous_qdot: FloatArray | None,
        J_q_prev: JointJacobian,
    ) -> Gated:
        """:meth:`__call__` on the state the compiled step holds, which is then given back to
        it (references, allowances, the gate's parameters); ``J_q_prev``: the compiled
        |J_q| at the last cycle's q, or None at the start of an episode. After the step's
        call, :meth:`stepped` keeps that call's |J_q| for the next cycle."""
        io, g = self._io, self.gate
        self.in_python_now = True
        ref, allowed = g._ref, g._allowed
        if self.in_c and ref is not None and allowed is not None and ref.shape == (self._n,):
            np.copyto(ref, io.reference)
            np.copyto(allowed, io.allowed)
        self.in_c = False
        out = self(s, visible, previous_qdot, J_q_prev)
        ref, allowed = g._ref, g._allowed
        if ref is None or allowed is None or ref.shape != (self._n,) or g._pending:
            return out
        from ..compiled.gate import gate_parameters  # (only with a compiled step)

        np.copyto(io.reference, ref)
        np.copyto(io.allowed, allowed)
        io.parameters[:] = gate_parameters(
            g._centre,
            g._reach,
            g._S,
            None if g.epipolar_threshold is None else g._epi_k2,
            g.jump_slack,
            g.jump_floor,
            self.dt,
            ABSURD_PX,
        )
        rejected = g._rejected
        self._dirty = not g._all_ok or rejected is None or bool(rejected.any())
        self._ready = True
        return out

    def stepped(self) -> None:
        """After the step's call on a cycle :meth:`in_python` decided: the gate's state given
        to the step again (its call may have kept its own pre-test's), that call's |J_q| the
        next cycle's, and the next cycle's pre-test may run in C."""
        io, ref, allowed = self._io, self.gate._ref, self.gate._allowed
        if self._ready and ref is not None and allowed is not None:
            np.copyto(io.reference, ref)
            np.copyto(io.allowed, allowed)
            np.copyto(io.abs_jq_in, io.abs_jq)
            self.in_c = True
            self._ready = False

    def __call__(
        self,
        s: ArrayLike,
        visible: ArrayLike | None,
        previous_qdot: FloatArray | None,
        J_q_prev: JointJacobian,
    ) -> Gated:
        """Gate one cycle's raw features.

        Args:
            s: (4m,) measured features [px] (NaN: lost).
            visible: (m,) boolean mask of measured points, or None.
            previous_qdot: The command applied since the last cycle [rad/s], or None.
            J_q_prev: The joint-space image Jacobian (4m, n) at the last cycle's q [px/rad],
                or a callable computing it only when the jump bound needs it, or None.

        Raises:
            ShapeError, NonFiniteError: as the law would (a wrong length, an infinite pixel).
        """
        n = self._n
        if visible is None and (
            type(s) is np.ndarray
            and s.dtype == np.float64
            and s.shape == (n,)
            and np.maximum.reduce(np.abs(s)) < ABSURD_PX  # False for a NaN or an inf too
        ):
            raw, lost = s, None  # every point measured
            ref = self.gate._ref
            res = None
            if ref is not None and ref.shape == s.shape:
                res = self.gate._fast_filter(s, ref, previous_qdot, J_q_prev, self.dt, True)
            if res is None:
                res = self.gate.filter(raw, previous_qdot, J_q_prev, self.dt)
        else:
            raw, lost = self._raw(s, visible)
            res = self.gate.filter(raw, previous_qdot, J_q_prev, self.dt)
        if not res.reasons:
            return Gated(s, visible, {})
        if lost is None:
            return Gated(s, res.valid, dict(res.reasons))
        gated = {i: why for i, why in res.reasons.items() if not lost[i]}
        if not gated:
            return Gated(s, visible, {})
        return Gated(s, res.valid & ~lost, gated)

    def _raw(self, s: ArrayLike, visible: ArrayLike | None) -> tuple[FloatArray, BoolArray]:
        """The features with lost points NaN, and the (m,) mask of lost points."""
        arr = np.array(s, dtype=float)
        if arr.shape != (self._n,):
            raise ShapeError(f"s must be a vector of length {self._n}, got shape {arr.shape}")
        if np.isinf(arr).any():
            raise NonFiniteError(
                f"s has infinite entries {np.flatnonzero(np.isinf(arr)).tolist()}: a lost point "
                "is marked by NaN (or visible=False), an infinite pixel is garbage"
            )
        with np.errstate(invalid="ignore"):
            arr[np.abs(arr) >= ABSURD_PX] = np.nan  # garbage from a tracker: lost
        lost = np.isnan(arr).reshape(self.m, 4).any(axis=1)
        if visible is not None:
            vis = np.asarray(visible)
            if vis.shape != (self.m,) or vis.dtype != np.bool_:
                raise ShapeError(
                    f"visible must be a boolean vector of length {self.m}, "
                    f"got {vis.dtype} of shape {vis.shape}"
                )
            lost |= ~vis
        arr[np.repeat(lost, 4)] = np.nan
        return arr, lost

    def hold(
        self, out: ControlOutput, previous_qdot: FloatArray | None, reasons: dict[int, str]
    ) -> ControlOutput:
        """The law's output on a cycle the gate cut (``reasons`` not empty): the reasons in
        ``info["gate"]``, and |qdot| at most the previous cycle's (scaled, direction kept;
        ``info["gate_hold"]`` the factor), so neither a glitch nor the changed balance of a
        reduced point set can speed the arm up. Unchanged when nothing was flagged."""
        if not reasons:
            return out
        info = (out.info or CycleInfo()).replace(gate=reasons)
        if out.status is ControlStatus.STOPPED_NO_POINTS:
            info = info.replace(stop_reason="the gate dropped every measured point")
        out = out._replace(info=info)
        if previous_qdot is None:
            return out
        n, n_prev = float(np.linalg.norm(out.qdot)), float(np.linalg.norm(previous_qdot))
        if not n > n_prev:
            return out
        f = n_prev / n
        return out._replace(qdot=out.qdot * f, screw=out.screw * f, info=info.replace(gate_hold=f))


def _resolved(J: JointJacobian) -> ArrayLike | None:
    """A joint-space image Jacobian given as an array, or as a callable computing it."""
    return J() if callable(J) else J


def _add(reasons: dict[int, str], i: int, text: str) -> None:
    reasons[i] = f"{reasons[i]}; {text}" if i in reasons else text
