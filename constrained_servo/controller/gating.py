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
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._checks import as_array
from .._types import BoolArray, FloatArray
from ..exceptions import InvalidInputError, ShapeError
from ..geometry.epipolar import epipolar_gradient_rows, epipolar_residual
from ..geometry.stereo import CAMERA_NAMES, StereoRig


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
        self.reset()

    def reset(self) -> None:
        """Forget the reference features (a new episode)."""
        self._ref: FloatArray | None = None
        self._allowed: FloatArray | None = None
        self._rejected: NDArray[np.intp] | None = None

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
        if J_q_prev is None or dt is None:
            return None
        Jq = np.asarray(J_q_prev, float)
        speed = None if qdot_prev is None else np.abs(np.asarray(qdot_prev, float))
        if speed is None:
            if self.velocity_limit is None:
                return None
            speed = self.velocity_limit
        if Jq.shape != (size, speed.size):
            raise ShapeError(f"J_q_prev must have shape ({size}, {speed.size}), got {Jq.shape}")
        return self.jump_slack * (np.abs(Jq) @ speed) * float(dt) + self.jump_floor

    # -- the stateful filter -----------------------------------------------------------
    def filter(
        self,
        s: ArrayLike,
        qdot_prev: ArrayLike | None = None,
        J_q_prev: ArrayLike | None = None,
        dt: float | None = None,
    ) -> GateResult:
        """:meth:`check` against the last accepted features of each point, then remember.

        A rejected point keeps its old reference, and the motion allowed since then
        accumulates, so one outlier cycle costs one cycle. A feature equal to its reference
        (held between camera frames) keeps it too, accumulating the commanded motion (without
        the floor), so the next frame is allowed the motion of the whole frame interval.
        """
        s = np.asarray(s, dtype=float)
        if (
            self._ref is None
            or self._allowed is None
            or self._rejected is None
            or self._ref.shape != s.shape
        ):  # (the three are set together)
            res = self.check(s)
            self._ref = s.copy()
            self._allowed = np.zeros_like(s)
            self._rejected = np.zeros(s.size // 4, dtype=np.intp)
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
        return res


def _add(reasons: dict[int, str], i: int, text: str) -> None:
    reasons[i] = f"{reasons[i]}; {text}" if i in reasons else text
