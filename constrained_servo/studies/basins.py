r"""Study ``basins``: convergence basins of the laws against the size of the tool displacement.

Per displacement level (a rotation of the tool about the rig's mean optical axis, ``rz``;
about a random axis in the image plane, ``rx``; a translation along the optical axis,
``tz``; each about or at the control points' centroid at the goal) and per start/goal pair:
a goal configuration (the robot's goal moved by up to 0.12 rad per joint), the tool pose
displaced by the level, and the start configuration solved from it by damped least squares
(Pinocchio); pairs outside the joint limits or with a point outside an image (or behind a
camera) at the start are drawn again. Every law (left, right, stereo, constrained, qp) with
every image Jacobian ('current': at s; 'desired': at s*; 'mean': their mean) servos the
same pair, noiselessly, on the compiled step where it exists. Outcome of a run: *reached*
the goal (mean 3-D point error <= 5 mm and RMS image error <= 2 px), *stalled* at a
stationary point of the law (the controller's 'stalled' report, see
:mod:`~constrained_servo.controller.stall`), *left the image* (a point left an image or
went behind a camera), *singular* (:class:`~constrained_servo.exceptions.SingularTaskError`
or 'stopped-underconstrained') or *unsettled* (none of these at the end: still moving, or
held by a joint bound). Fractions over pairs with 95 % Wilson intervals.

Each monocular run that ends stalled or unsettled at rest is checked against the global
least-squares pose for the same s*: a reprojection fit of the tool pose in the law's camera
from many starts, and one from next to the end pose. An end pose that reprojects s* as well
as the global fit (within :data:`SECOND_POSE_TOL_PX`) is a second solution of the pose (the
planar ambiguity of four coplanar points); one whose residual is above it and which the
nearby fit does not leave is a local minimum of the law; one the nearby fit leaves is not a
minimum of the reprojection cost (a saddle, a joint bound, or still moving). The stall
monitor only reports a stall above its floor (0.25 px RMS, well above the tolerance), so
a stalled run is never a second solution by construction: second solutions end at rest
below the floor, as *unsettled* runs at rest, which is why those are checked too (a pose
fit costs about a second: runs still moving at the cycle cap are not checked).

Noisy images (``--noise``, default 0.5 px): the same pairs again by the monocular and stereo
laws with the Jacobian re-estimated every cycle from the noisy images (``jacobian=
"estimated"``: planar IPPE pose in the law's camera, triangulation for stereo), the same
noise draws for every law, every cycle run. Stereo against each monocular law is paired by
pair (McNemar's exact test, a paired interval of the reached fractions) for every Jacobian,
the mean Jacobian's result in the headline beside the current one's.

Weak calibration (``--weak-pairs``): some of the pairs again, with 1 px error on s* and 0.5 px
measurement noise, by the stacked and constrained laws whose rig has one camera off by 2 deg
and 20 mm and whose F is estimated from 8-30 noisy correspondences, with J from that model
(current, desired) or estimated online (``jacobian="broyden"``: Hosoda and Asada's
recursive-least-squares Broyden estimate with a forgetting factor,
:class:`~constrained_servo.controller.broyden.RLSBroyden`): reached fraction, final 3-D
error and the paired constrained - stacked difference, with intervals.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from .._types import FloatArray
from ..controller.broyden import FORGETTING
from ..controller.controller import StereoServoController
from ..controller.stall import STALL_CYCLES, STALL_STRIDE
from ..exceptions import ConstrainedServoError, InvalidInputError, SingularTaskError
from ..geometry.camera import pinhole_pixels
from ..geometry.stereo import StereoRig
from ..laws.output import ControlStatus
from ..loops.metrics import rms_pixel_error
from ..loops.simulation import REACHED_3D_M, REACHED_PX
from ..robot.setup import RobotSetup
from . import ci_figures
from . import verdicts as vd
from .common import robot
from .framework import OWN, Claim, Context, Option, declare
from .outcomes import Outcome
from .report import Report

LAWS = ("left", "right", "stereo", "constrained", "qp")
JACOBIANS = ("current", "desired", "mean")
OUTCOMES = (
    Outcome.REACHED,
    Outcome.STALLED,
    Outcome.LEFT_IMAGE,
    Outcome.SINGULAR,
    Outcome.UNSETTLED,
)
#: Displacement kinds and the largest magnitude of each ([deg] for rotations, [m] for depth).
KINDS = {"rz": 180.0, "rx": 180.0, "tz": 0.5}
KIND_TEXT = {
    "rz": "rotation about the optical axis [deg]",
    "rx": "rotation about an axis in the image plane [deg]",
    "tz": "translation in depth [m]",
}
#: Default levels. On the Panda's default rig (optical axes 45 deg from the tool's axis) a
#: rotation of 120 deg or more about the optical axis found no admissible pair in 40 draws
#: (joint limits): such levels are accepted and report the pairs they could draw.
#: Four levels keep the default run near 5 min on two idle cores (docs/basins.md ran six).
DEFAULT_LEVELS = ("rz:30", "rz:90", "rx:90", "tz:0.25")
QUICK_LEVELS = ("rz:30", "rx:90", "tz:0.1")
#: Goal configurations: the robot's goal moved by up to this per joint [rad].
GOAL_SPREAD = 0.12
#: Margin [px] every point keeps to the image borders at the start.
START_MARGIN_PX = 10.0
Z_95 = 1.959963984540054
#: The weakly calibrated controller: its right camera off by this rotation [deg] and shift
#: [m]; F from noisy correspondences of this deviation [px].
WEAK_ROTATION_DEG = 2.0
WEAK_SHIFT_M = 0.02
WEAK_NOISE_PX = 0.5
#: ... and the weak runs' Gaussian error on s* [px] (measurement noise: WEAK_NOISE_PX).
WEAK_GOAL_NOISE_PX = 1.0
WEAK_LAWS = ("stereo", "constrained")
WEAK_JACOBIANS = ("current", "desired", "broyden")
#: The noisy-image runs: these laws with the Jacobian re-estimated from the images.
NOISY_LAWS = ("left", "right", "stereo")
NOISY_JACOBIAN = "estimated"
#: Default measurement noise of the noisy-image runs [px] (0: none).
NOISE_PX = 0.5
#: The IK follows the displacement in this many stages (each from the last solution).
IK_STAGES = 8
#: An end pose reprojecting s* within this of the global fit's RMS residual is a second
#: solution of the pose [px] (below the stall monitor's 0.25 px floor).
SECOND_POSE_TOL_PX = 0.05
#: The fit started next to the end pose stays within this of it: a local minimum [m].
LOCAL_FIT_M = 2e-3
#: The pose checks' verdicts.
SECOND_POSE = "second solution of the pose"
LOCAL_MINIMUM = "local minimum of the law"
NOT_MINIMUM = "not a minimum of the reprojection cost"
STALL_VERDICTS = (SECOND_POSE, LOCAL_MINIMUM, NOT_MINIMUM)
#: Monocular outcomes whose end pose is checked against the global pose fit (unsettled runs
#: only when they ended at rest, before the cycle cap: a second solution does), and the
#: summary keys' prefix of each.
CHECKED_OUTCOMES = {Outcome.STALLED: "stall", Outcome.UNSETTLED: "unsettled"}
#: Practical margin of "two cameras servo more reliably than one": a difference of
#: reached fractions below 0.05 (5 pairs in 100) is no difference.
REACHED_MARGIN = 0.05


def parse_level(text: str) -> tuple[str, float]:
    """``'rz:90'`` -> ('rz', 90.0); one-line :class:`InvalidInputError` when unusable."""
    kind, _, mag = str(text).partition(":")
    try:
        value = float(mag)
    except ValueError:
        value = math.nan
    if kind not in KINDS or not (0.0 < value <= KINDS[kind]):
        raise InvalidInputError(
            f"basins: --levels: {text!r} is not a displacement level: KIND:MAGNITUDE with KIND "
            + ", ".join(f"{k} (0, {v:g}]" for k, v in KINDS.items())
            + " (degrees for rz and rx, metres for tz)"
        )
    return kind, value


def wilson(k: int, n: int) -> tuple[float, float, float]:
    """Fraction k/n and its 95 % Wilson score interval (NaNs for n = 0)."""
    return vd.wilson(k, n, Z_95)


#: Default practical margin of "eq. 9 beats eq. 4" [m]: a gain below it is none.
MARGIN_M = 1e-4


@dataclass(frozen=True)
class BasinTask:
    """One start/goal pair at one displacement level, servoed by every law and Jacobian."""

    level: str
    pair: int
    robot: str
    seed: int
    laws: tuple[str, ...]
    jacobians: tuple[str, ...]
    steps: int
    dt: float
    gain: float
    attempts: int
    weak: bool = False
    """The weak-calibration runs instead (miscalibrated model, F from a few correspondences)."""
    noise_px: float = 0.0
    """Measurement noise of the noisy-image runs [px] (0: none)."""


class StallCheck(NamedTuple):
    """A stalled monocular run against the global least-squares pose for the same s*."""

    stall_rms_px: float
    """RMS reprojection error of s* at the stalled pose, in the law's camera [px]."""
    global_rms_px: float
    """RMS residual of the best pose fit over every start [px]."""
    pose_distance_m: float
    """Mean distance of the control points, stalled pose to the global fit [m]."""
    local_minimum: bool
    """The fit started next to the stalled pose stays there (a local minimum of the cost)."""
    verdict: str
    """One of :data:`STALL_VERDICTS` (:func:`classify_end_pose`)."""


def classify_end_pose(stall_rms_px: float, global_rms_px: float, stays: bool) -> str:
    """:data:`SECOND_POSE` when the end pose reprojects s* as well as the global fit (within
    :data:`SECOND_POSE_TOL_PX`), else :data:`LOCAL_MINIMUM` when the fit started next to it
    stays there (``stays``), else :data:`NOT_MINIMUM`."""
    if stall_rms_px <= global_rms_px + SECOND_POSE_TOL_PX:
        return SECOND_POSE
    return LOCAL_MINIMUM if stays else NOT_MINIMUM


class RunOutcome(NamedTuple):
    """One law with one Jacobian on one pair."""

    outcome: Outcome
    error_3d_m: float
    steps: int
    check: StallCheck | None
    jacobian_error: tuple[float, float] | None = None
    """Online-estimated J: relative error against the true Jacobian at the end, of the
    starting model and of the final estimate [-] (:func:`jacobian_relative_error`)."""


class BasinOutcome(NamedTuple):
    """A pair and its runs (empty when no pair was found within the attempts)."""

    level: str
    pair: int
    found: bool
    attempts: int
    runs: dict[str, RunOutcome]
    seconds: float
    weak: bool = False
    correspondences: int = 0
    """Weak runs: correspondences F was estimated from."""


def optical_axis(rig: StereoRig) -> FloatArray:
    """Unit mean of the two cameras' optical axes (world)."""
    a = rig.left.rotation[:, 2] + rig.right.rotation[:, 2]
    return a / np.linalg.norm(a)


def displacement_axis(kind: str, axis: FloatArray, rng: np.random.Generator) -> FloatArray:
    """The signed unit direction of one displacement: along or about the optical axis
    (random sign), or about a random axis in the image plane."""
    sign = 1.0 if rng.random() < 0.5 else -1.0
    if kind != "rx":
        return sign * axis
    v = rng.normal(size=3)
    u = v - (v @ axis) * axis
    return u / np.linalg.norm(u)


def displaced_pose(
    pose: pin.SE3, centre: FloatArray, kind: str, magnitude: float, u: FloatArray
) -> pin.SE3:
    """The tool pose moved by ``magnitude`` ([deg] or [m]) along or about ``u`` (through
    ``centre`` [m] for rotations)."""
    if kind == "tz":
        return pin.SE3(pose.rotation, pose.translation + magnitude * u)
    R = pin.exp3(math.radians(magnitude) * u)
    return pin.SE3(R @ pose.rotation, centre + R @ (pose.translation - centre))


def solve_ik(
    setup: RobotSetup,
    target: pin.SE3,
    q0: FloatArray,
    iterations: int = 200,
    damping: float = 1e-6,
    tol: float = 1e-8,
) -> FloatArray | None:
    """Damped least squares for the tool frame at ``target`` from q0, each iterate clipped to
    the joint limits; None if the pose error stays above sqrt(tol) ([m], [rad])."""
    model = setup.model
    data = model.createData()
    fid = model.getFrameId(setup.tool_frame)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    q = q0.copy()
    for _ in range(iterations):
        pin.framesForwardKinematics(model, data, q)
        iMd = data.oMf[fid].actInv(target)
        err = pin.log6(iMd).vector  # in the tool frame
        if err @ err < tol:
            return q
        J = -pin.Jlog6(iMd.inverse()) @ pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
        v = -J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
        step = np.clip(v, -0.2, 0.2)  # [rad] per iteration
        q = np.clip(pin.integrate(model, q, step), lo, hi)
    return None


def draw_pair(
    setup: RobotSetup, kind: str, magnitude: float, rng: np.random.Generator, attempts: int
) -> tuple[FloatArray, FloatArray, int] | None:
    """(q_start, q_goal, attempts used) of an admissible pair, or None."""
    model, rig = setup.model, setup.rig
    data = model.createData()
    fid = model.getFrameId(setup.tool_frame)
    axis = optical_axis(rig)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    for k in range(1, attempts + 1):
        qg = np.clip(setup.q_goal + rng.uniform(-GOAL_SPREAD, GOAL_SPREAD, model.nq), lo, hi)
        pin.framesForwardKinematics(model, data, qg)
        goal = pin.SE3(data.oMf[fid])
        pts = setup.points_tool @ goal.rotation.T + goal.translation
        if not _visible(rig, pts):
            continue
        u = displacement_axis(kind, axis, rng)
        qs: FloatArray | None = qg
        for t in np.linspace(0.0, 1.0, IK_STAGES + 1)[1:]:  # continuation along the displacement
            start = displaced_pose(goal, pts.mean(axis=0), kind, t * magnitude, u)
            qs = solve_ik(setup, start, qs) if qs is not None else None
            if qs is None:
                break
        if qs is None or np.any(qs < lo) or np.any(qs > hi):
            continue
        if _visible(rig, setup.points_tool @ start.rotation.T + start.translation):
            return qs, qg, k
    return None


def _visible(rig: StereoRig, pts: FloatArray) -> bool:
    fj = rig.features_and_jacobian(pts, pts[0], check=False)
    return bool(np.all(fj.depths > 0.05) and rig.in_images(fj.features, START_MARGIN_PX).all())


@functools.lru_cache(maxsize=32)
def _controller(
    name: str, law: str, jacobian: str, gain: float, dt: float
) -> StereoServoController:
    setup = robot(name)
    return StereoServoController(
        setup.model,
        setup.tool_frame,
        setup.rig,
        setup.points_tool,
        law=law,
        gain=gain,
        dt=dt,
        jacobian=jacobian,
        damping=setup.damping,
        q_rest=setup.q_rest,
    )


def servo_outcome(
    setup: RobotSetup,
    ctrl: StereoServoController,
    q_start: FloatArray,
    q_goal: FloatArray,
    steps: int,
    goal_noise_px: float = 0.0,
    noise_px: float = 0.0,
    rng: np.random.Generator | None = None,
) -> tuple[Outcome, float, int, FloatArray]:
    """Run one law from q_start to q_goal: (outcome, final 3-D error [m], cycles, final q).

    With noise (Gaussian on s* once [px], on s every cycle [px], drawn from ``rng``) every
    cycle runs (no early stop)."""
    ctrl.reset()
    rig, P = setup.rig, setup.points_tool
    model = setup.model
    data = model.createData()
    fid = model.getFrameId(setup.tool_frame)

    def points(q: FloatArray) -> FloatArray:
        pin.framesForwardKinematics(model, data, q)
        M = data.oMf[fid]
        out: FloatArray = P @ M.rotation.T + M.translation
        return out

    goal_pts = points(q_goal)
    s_goal = rig.features(goal_pts)
    noisy = goal_noise_px > 0 or noise_px > 0
    if noisy:
        rng = rng if rng is not None else np.random.default_rng(0)
        s_goal = s_goal + rng.normal(0.0, goal_noise_px, s_goal.shape)
    q, quiet, status, k = q_start.copy(), 0, ControlStatus.OK, 0
    outcome: Outcome | None = None
    for k in range(steps):  # noqa: B007
        pts = points(q)
        if not _visible_now(rig, pts):
            outcome = Outcome.LEFT_IMAGE
            break
        s = rig.features(pts, check=False)
        if noise_px > 0:
            s = s + rng.normal(0.0, noise_px, s.shape)  # type: ignore[union-attr]
        try:
            out = ctrl.compute(q, s, s_goal)
        except SingularTaskError:
            outcome = Outcome.SINGULAR
            break
        status = out.status
        if status is ControlStatus.STOPPED_UNDERCONSTRAINED:
            outcome = Outcome.SINGULAR
            break
        q_next = pin.integrate(model, q, out.qdot * ctrl.dt)
        quiet = quiet + 1 if np.max(np.abs(q_next - q)) < 1e-7 else 0
        q = q_next
        stalled = status is ControlStatus.STALLED
        if not noisy and (quiet >= 3 + STALL_CYCLES + STALL_STRIDE or stalled):
            break
    pts = points(q)
    err3 = float(np.linalg.norm(pts - goal_pts, axis=1).mean())
    if outcome is None:
        rms = rms_pixel_error(rig.features(pts, check=False) - s_goal)
        if err3 <= REACHED_3D_M and rms <= REACHED_PX:
            outcome = Outcome.REACHED
        elif status is ControlStatus.STALLED:
            outcome = Outcome.STALLED
        else:
            outcome = Outcome.UNSETTLED
    return outcome, err3, k + 1, q


def _visible_now(rig: StereoRig, pts: FloatArray) -> bool:
    fj = rig.features_and_jacobian(pts, pts[0], check=False)
    return bool(np.all(fj.depths > 1e-3) and rig.in_images(fj.features).all())


def pose_fit_check(
    setup: RobotSetup,
    camera: str,
    q_stall: FloatArray,
    q_goal: FloatArray,
    rng: np.random.Generator,
    starts: int = 16,
) -> StallCheck:
    """The stalled pose against the best reprojection fit of s* in ``camera`` over many starts
    (the goal pose, the stalled pose and random poses around the goal)."""
    from scipy.optimize import least_squares

    cam = setup.rig.camera(camera)
    model = setup.model
    data = model.createData()
    fid = model.getFrameId(setup.tool_frame)
    P = setup.points_tool

    def pose(q: FloatArray) -> pin.SE3:
        pin.framesForwardKinematics(model, data, q)
        return pin.SE3(data.oMf[fid])

    goal, stall = pose(q_goal), pose(q_stall)
    uv_goal = cam.project(P @ goal.rotation.T + goal.translation, check=False).pixels

    def world(x: FloatArray) -> FloatArray:
        out: FloatArray = P @ pin.exp3(x[:3]).T + x[3:]
        return out

    def residual(x: FloatArray) -> FloatArray:
        pc = cam.to_camera(world(x))
        pc[:, 2] = np.maximum(pc[:, 2], 1e-6)
        uv = pinhole_pixels(pc, cam.K)
        out: FloatArray = (uv - uv_goal).ravel()
        return out

    def vec(M: pin.SE3) -> FloatArray:
        return np.concatenate([pin.log3(M.rotation), M.translation])

    x0s = [vec(goal), vec(stall)]
    for _ in range(starts):
        R = pin.exp3(rng.normal(size=3) * rng.uniform(0, math.pi) / math.sqrt(3))
        x0s.append(
            np.concatenate(
                [pin.log3(R @ goal.rotation), goal.translation + rng.uniform(-0.05, 0.05, 3)]
            )
        )
    fits = [least_squares(residual, x0, method="lm", xtol=1e-12, ftol=1e-12) for x0 in x0s]
    best = min(fits, key=lambda f: f.cost)
    n = P.shape[0] * 2
    rms = lambda r: float(np.sqrt(np.mean(r * r)))  # noqa: E731
    x_stall = vec(stall)
    near = least_squares(
        residual, x_stall + rng.normal(scale=1e-3, size=6), method="lm", xtol=1e-12, ftol=1e-12
    )
    local = float(np.linalg.norm(world(near.x) - world(x_stall), axis=1).mean()) < LOCAL_FIT_M
    stall_rms = rms(residual(x_stall))
    global_rms = float(np.sqrt(2 * best.cost / n))
    dist = float(np.linalg.norm(world(x_stall) - world(best.x), axis=1).mean())
    return StallCheck(
        stall_rms, global_rms, dist, local, classify_end_pose(stall_rms, global_rms, local)
    )


def weak_rig(setup: RobotSetup, rng: np.random.Generator) -> tuple[StereoRig, int]:
    """The rig a weakly calibrated controller believes in: the right camera off by
    :data:`WEAK_ROTATION_DEG` and :data:`WEAK_SHIFT_M` (its image Jacobian), with F estimated
    (8-point, then Sampson refinement) from 8-30 random 3-D points in front of both cameras
    projected by the true rig with :data:`WEAK_NOISE_PX` Gaussian noise."""
    from ..vision.fundamental import estimate_fundamental
    from .rigs import perturb_rig

    rig = setup.rig
    n = int(rng.integers(8, 31))
    data = setup.model.createData()
    fid = setup.model.getFrameId(setup.tool_frame)
    pin.framesForwardKinematics(setup.model, data, setup.q_goal)
    centre = data.oMf[fid].translation
    while True:
        pts = centre + rng.uniform(-0.25, 0.25, (4 * n, 3))
        fj = rig.features_and_jacobian(pts, centre, check=False)
        ok = np.all(fj.depths > 0.05, axis=0) & rig.in_images(fj.features).all(axis=1)
        if ok.sum() >= n:
            break
    uv = fj.features.reshape(-1, 4)[ok][:n] + rng.normal(0.0, WEAK_NOISE_PX, (n, 4))
    F = estimate_fundamental(uv[:, :2], uv[:, 2:], method="8point")
    return perturb_rig(rig, WEAK_ROTATION_DEG, WEAK_SHIFT_M, rng).with_fundamental(F), n


def true_jacobian(setup: RobotSetup, q: FloatArray) -> FloatArray:
    """The (4m, 6) image Jacobian of the true rig at q."""
    data = setup.model.createData()
    pin.framesForwardKinematics(setup.model, data, q)
    M = data.oMf[setup.model.getFrameId(setup.tool_frame)]
    pts = setup.points_tool @ M.rotation.T + M.translation
    out: FloatArray = setup.rig.features_and_jacobian(pts, M.translation, check=False).jacobian
    return out


def jacobian_relative_error(J: FloatArray, J_true: FloatArray, length_m: float) -> float:
    """||J - J_true|| / ||J_true|| (Frobenius) with the rotation columns [px/rad] divided by
    ``length_m`` [m], so that every column is in px/m (consistent units) [-]."""
    d = np.array([1.0, 1.0, 1.0, 1.0 / length_m, 1.0 / length_m, 1.0 / length_m])
    return float(np.linalg.norm((J - J_true) * d) / np.linalg.norm(J_true * d))


def run_weak(
    task: BasinTask, setup: RobotSetup, qs: FloatArray, qg: FloatArray, rng: np.random.Generator
) -> tuple[dict[str, RunOutcome], int]:
    """The stacked and constrained laws with a weakly calibrated rig, per weak Jacobian."""
    rig, n = weak_rig(setup, rng)
    runs: dict[str, RunOutcome] = {}
    for law in WEAK_LAWS:
        for jac in WEAK_JACOBIANS:
            ctrl = StereoServoController(
                setup.model,
                setup.tool_frame,
                rig,
                setup.points_tool,
                law=law,
                gain=task.gain,
                dt=task.dt,
                jacobian=jac,
                damping=setup.damping,
                q_rest=setup.q_rest,
                accelerate="numpy",
                stall_floor_px=None,
            )
            noise = np.random.default_rng(task.seed + 1)  # the same draws for every law
            jerr = None
            try:
                outcome, err3, k, q_end = servo_outcome(
                    setup, ctrl, qs, qg, task.steps, WEAK_GOAL_NOISE_PX, WEAK_NOISE_PX, noise
                )
                est: Any = ctrl.law_step
                if jac == "broyden" and est.jacobian._rls is not None:
                    rls = est.jacobian._rls
                    J_true = true_jacobian(setup, q_end)
                    jerr = (
                        jacobian_relative_error(rls.J0, J_true, rls.length_m),
                        jacobian_relative_error(rls.J, J_true, rls.length_m),
                    )
            except ConstrainedServoError:
                outcome, err3, k = Outcome.SINGULAR, math.nan, 0
            runs[f"{law}/{jac}"] = RunOutcome(outcome, err3, k, None, jerr)
    return runs, n


def run_pair(task: BasinTask) -> BasinOutcome:
    """Draw the pair of ``task`` and servo it with every law and Jacobian (or, for a weak
    task, the weakly calibrated stacked and constrained laws)."""
    t0 = time.perf_counter()
    setup = robot(task.robot)
    kind, mag = parse_level(task.level)
    rng = np.random.default_rng(task.seed)
    pair = draw_pair(setup, kind, mag, rng, task.attempts)
    if pair is None:
        return BasinOutcome(
            task.level, task.pair, False, task.attempts, {}, time.perf_counter() - t0, task.weak
        )
    qs, qg, used = pair
    if task.weak:
        weak_runs, n = run_weak(task, setup, qs, qg, rng)
        return BasinOutcome(
            task.level, task.pair, True, used, weak_runs, time.perf_counter() - t0, True, n
        )
    runs: dict[str, RunOutcome] = {}
    for law in task.laws:
        for jac in task.jacobians:
            ctrl = _controller(task.robot, law, jac, task.gain, task.dt)
            try:
                outcome, err3, n, q_end = servo_outcome(setup, ctrl, qs, qg, task.steps)
            except ConstrainedServoError:
                outcome, err3, n, q_end = Outcome.SINGULAR, math.nan, 0, qs
            check = None
            at_rest = n < task.steps  # stopped early: quiet, or the stall report
            if law in ("left", "right") and (
                outcome == Outcome.STALLED or (outcome == Outcome.UNSETTLED and at_rest)
            ):
                check = pose_fit_check(setup, law, q_end, qg, rng)
            runs[f"{law}/{jac}"] = RunOutcome(outcome, err3, n, check)
    if task.noise_px > 0:
        for law in (x for x in NOISY_LAWS if x in task.laws):
            ctrl = _controller(task.robot, law, NOISY_JACOBIAN, task.gain, task.dt)
            noise = np.random.default_rng(task.seed + 11)  # the same draws for every law
            try:
                outcome, err3, n, _ = servo_outcome(
                    setup, ctrl, qs, qg, task.steps, 0.0, task.noise_px, noise
                )
            except ConstrainedServoError:
                outcome, err3, n = Outcome.SINGULAR, math.nan, 0
            runs[f"{law}/{NOISY_JACOBIAN}"] = RunOutcome(outcome, err3, n, None)
    return BasinOutcome(task.level, task.pair, True, used, runs, time.perf_counter() - t0)


def _levels(ctx: Context) -> list[str]:
    levels = list(ctx.levels)
    for lv in levels:
        parse_level(lv)
    if len(set(levels)) != len(levels):
        raise InvalidInputError(f"basins: --levels: repeated level in {levels}")
    return levels


def tasks(ctx: Context) -> list[BasinTask]:
    """One task per level and pair (every option checked first)."""
    vd.check_band(ctx.margin, "basins: --margin (practical margin)")
    levels = _levels(ctx)
    laws, jacs = tuple(ctx.laws), tuple(ctx.jacobians)
    main = [
        BasinTask(
            lv,
            i,
            ctx.robot,
            ctx.seed_of(li, i),
            laws,
            jacs,
            ctx.steps,
            ctx.dt,
            ctx.gain,
            ctx.attempts,
            noise_px=ctx.noise,
        )
        for li, lv in enumerate(levels)
        for i in range(ctx.pairs)
    ]
    weak = [
        BasinTask(
            lv,
            i,
            ctx.robot,
            ctx.seed_of(li, i),
            WEAK_LAWS,
            WEAK_JACOBIANS,
            ctx.steps,
            ctx.dt,
            ctx.gain,
            ctx.attempts,
            True,
        )
        for li, lv in enumerate(levels)
        for i in range(ctx.weak_pairs)
    ]
    return main + weak


def summarize(ctx: Context, results: list[BasinOutcome]) -> dict[str, Any]:
    """Outcome fractions with Wilson intervals per level, law and Jacobian; stall checks."""
    levels = _levels(ctx)
    weak = [r for r in results if r.weak]
    results = [r for r in results if not r.weak]
    cells = []
    for lv in levels:
        mine = [r for r in results if r.level == lv and r.found]
        drawn = [r for r in results if r.level == lv]
        for law, jac in law_jacobians(ctx):
            key = f"{law}/{jac}"
            outs = [r.runs[key] for r in mine if key in r.runs]
            n = len(outs)
            cell: dict[str, Any] = {
                "level": lv,
                "law": law,
                "jacobian": jac,
                "pairs": n,
                "pairs_not_found": len(drawn) - len(mine),
            }
            for o in OUTCOMES:
                p, lo, hi = wilson(sum(x.outcome == o for x in outs), n)
                cell[o] = p
                cell[f"{o}_ci95"] = [lo, hi]
            for outcome, pre in CHECKED_OUTCOMES.items():
                checks = [x.check for x in outs if x.check is not None and x.outcome == outcome]
                cell.update(check_counts(checks, pre))
            reached = [x.error_3d_m for x in outs if x.outcome == Outcome.STALLED]
            cell["stalled_error_3d_m_median"] = float(np.median(reached)) if reached else None
            finals = [x.error_3d_m for x in outs if np.isfinite(x.error_3d_m)]
            cell["error_3d_m_median"] = float(np.median(finals)) if finals else None
            cell["error_3d_m_p90"] = float(np.percentile(finals, 90)) if finals else None
            cells.append(cell)
    found = [r for r in results if r.found]
    return {
        "levels": levels,
        "laws": list(ctx.laws),
        "jacobians": all_jacobians(ctx),
        "noise_px": float(getattr(ctx, "noise", 0.0)),
        "pairs_per_level": ctx.pairs,
        "steps": ctx.steps,
        "dt": ctx.dt,
        "gain": ctx.gain,
        "cells": cells,
        "paired_reached": paired_reached(ctx, results),
        "pair_seconds_mean": float(np.mean([r.seconds for r in found])) if found else None,
        "draw_attempts_mean": float(np.mean([r.attempts for r in found])) if found else None,
        "weak": summarize_weak(ctx, levels, weak),
    }


def all_jacobians(ctx: Any) -> list[str]:
    """``--jacobians``, then the noisy-image runs' 'estimated' when ``--noise`` > 0."""
    jacs = list(ctx.jacobians)
    if float(getattr(ctx, "noise", 0.0)) > 0 and NOISY_JACOBIAN not in jacs:
        jacs.append(NOISY_JACOBIAN)
    return jacs


def law_jacobians(ctx: Any) -> list[tuple[str, str]]:
    """Every (law, Jacobian) run on each pair: ``--laws`` x ``--jacobians``, then the
    noisy-image laws with the re-estimated Jacobian."""
    out = [(law, jac) for law in ctx.laws for jac in ctx.jacobians]
    if NOISY_JACOBIAN in all_jacobians(ctx) and NOISY_JACOBIAN not in ctx.jacobians:
        out += [(law, NOISY_JACOBIAN) for law in NOISY_LAWS if law in ctx.laws]
    return out


def check_counts(checks: list[StallCheck], prefix: str) -> dict[str, Any]:
    """The pose checks of one outcome, counted: ``{prefix}_checks``, ``_local_minima``,
    ``_second_pose``, ``_not_minimum``, ``_fit_stays`` (the nearby fit stayed at the end
    pose, whatever the verdict) and, when any, the medians of the residuals and distances."""
    d: dict[str, Any] = {
        f"{prefix}_checks": len(checks),
        f"{prefix}_local_minima": sum(c.verdict == LOCAL_MINIMUM for c in checks),
        f"{prefix}_second_pose": sum(c.verdict == SECOND_POSE for c in checks),
        f"{prefix}_not_minimum": sum(c.verdict == NOT_MINIMUM for c in checks),
        f"{prefix}_fit_stays": sum(bool(c.local_minimum) for c in checks),
    }
    if checks:
        d[f"{prefix}_rms_px_median"] = float(np.median([c.stall_rms_px for c in checks]))
        d[f"{prefix}_global_rms_px_max"] = float(max(c.global_rms_px for c in checks))
        d[f"{prefix}_distance_m_median"] = float(np.median([c.pose_distance_m for c in checks]))
    return d


def paired_reached(ctx: Context, results: list[BasinOutcome]) -> list[dict[str, Any]]:
    """Stereo against each monocular law on the same pairs: per level and Jacobian, the
    paired 2 x 2 table of reached (both, stereo only, mono only, neither)."""
    out = []
    for lv in _levels(ctx):
        mine = [r for r in results if r.level == lv and r.found]
        for jac in all_jacobians(ctx):
            for mono in ("left", "right"):
                ks, km = f"stereo/{jac}", f"{mono}/{jac}"
                both = [r for r in mine if ks in r.runs and km in r.runs]
                st = [r.runs[ks].outcome == Outcome.REACHED for r in both]
                mo = [r.runs[km].outcome == Outcome.REACHED for r in both]
                out.append(
                    {
                        "level": lv,
                        "jacobian": jac,
                        "mono": mono,
                        "both": sum(a and b for a, b in zip(st, mo)),
                        "stereo_only": sum(a and not b for a, b in zip(st, mo)),
                        "mono_only": sum(b and not a for a, b in zip(st, mo)),
                        "neither": sum(not (a or b) for a, b in zip(st, mo)),
                    }
                )
    return out


def summarize_weak(ctx: Context, levels: list[str], results: list[BasinOutcome]) -> dict[str, Any]:
    """Weak calibration: reached fraction, 3-D error, constrained - stacked, per level and J."""
    from . import stats as st

    cells = []
    for li, lv in enumerate(levels):
        mine = [r for r in results if r.level == lv and r.found]
        for ji, jac in enumerate(WEAK_JACOBIANS):
            cell: dict[str, Any] = {"level": lv, "jacobian": jac, "pairs": len(mine)}
            errs = {}
            for law in WEAK_LAWS:
                outs = [r.runs[f"{law}/{jac}"] for r in mine]
                p, lo, hi = wilson(sum(o.outcome == Outcome.REACHED for o in outs), len(outs))
                cell[f"{law}_reached"], cell[f"{law}_reached_ci95"] = p, [lo, hi]
                errs[law] = np.array([o.error_3d_m for o in outs])
                je = [o.jacobian_error for o in outs if o.jacobian_error is not None]
                if je:
                    cell[f"{law}_jacobian_error_start_median"] = float(
                        np.median([a for a, _ in je])
                    )
                    cell[f"{law}_jacobian_error_final_median"] = float(
                        np.median([b for _, b in je])
                    )
                st.with_ci(cell, f"{law}_error_3d_m", st.mean_ci(errs[law], ctx.seed + li + ji))
            st.with_ci(
                cell,
                "constrained_minus_stereo_m",
                st.difference_ci(errs["constrained"], errs["stereo"], ctx.seed + 7 * li + ji),
            )
            cells.append(cell)
    corr = [r.correspondences for r in results if r.found]
    return {
        "cells": cells,
        "equivalence_margin_m": ctx.margin,
        "rotation_deg": WEAK_ROTATION_DEG,
        "shift_m": WEAK_SHIFT_M,
        "noise_px": WEAK_NOISE_PX,
        "correspondences": [min(corr), max(corr)] if corr else None,
        "pairs_per_level": ctx.weak_pairs,
    }


def _weak_ruling(c: dict[str, Any], margin: float) -> vd.Ruling:
    iv = vd.Interval(c["constrained_minus_stereo_m"], *c["constrained_minus_stereo_m_ci95"])
    return vd.interval_effect_verdict(
        iv, margin, -1, "constrained - stacked", n=c["pairs"], digits=3, scale=1e3, unit="mm"
    )


def weak_sentence(w: dict[str, Any]) -> str:
    """Whether eq. 9 pays off under weak calibration, from the paired differences and the
    practical margin (a gain below it is none)."""
    cells = [c for c in w["cells"] if c["pairs"] > 1]
    if not cells:
        return "Too few weak-calibration pairs to compare the laws."
    margin = w.get("equivalence_margin_m", MARGIN_M)
    rul = [(c, _weak_ruling(c, margin)) for c in cells]
    better = [c for c, r in rul if r.verdict == vd.QUALITATIVE]
    none = [
        c
        for c, r in rul
        if r.verdict == vd.CONTRADICTED and c["constrained_minus_stereo_m_ci95"][0] <= 0
    ]
    worse = [c for c in cells if c["constrained_minus_stereo_m_ci95"][0] > 0]
    span = ", ".join(
        f"{c['level']} J {c['jacobian']}: {1e3 * c['constrained_minus_stereo_m']:+.3g} mm"
        for c in cells
    )
    m = f"{1e3 * margin:g} mm"

    def where(cs: list[dict[str, Any]]) -> str:
        js = sorted({c["jacobian"] for c in cs})
        return f"{len(cs)} of {len(cells)} cells (J {', '.join(js)})"

    parts = []
    if better:
        parts.append(f"eq. 9 pays off by more than {m} (interval below -{m}) in {where(better)}")
    if none:
        parts.append(f"the difference lies within ±{m} (no practical effect) in {where(none)}")
    if worse:
        parts.append(f"eq. 9 is worse (interval above 0) in {where(worse)}")
    rest = len(cells) - len(better) - len(none) - len(worse)
    if rest:
        parts.append(f"{rest} {'cell is' if rest == 1 else 'cells are'} undecided")
    return (
        f"Constrained - stacked final 3-D error (paired, 95 % bootstrap): {span}. With a "
        f"practical margin of {m}: " + "; ".join(parts) + "."
    )


def _x(level: str) -> float:
    return parse_level(level)[1]


Series = dict[str, list[tuple[float, float, float, float]]]


def figure_panels(s: dict[str, Any]) -> dict[str, Series]:
    """Panel (kind, Jacobian) -> law -> [(magnitude, reached, low, high)]."""
    panels: dict[str, Series] = {}
    for c in s["cells"]:
        kind = c["level"].split(":")[0]
        if c["pairs"] == 0:
            continue
        panel = panels.setdefault(f"{kind}, J {c['jacobian']}", {})
        low, high = c["reached_ci95"]
        panel.setdefault(c["law"], []).append(
            (_x(c["level"]), float(c["reached"]), float(low), float(high))
        )
    return panels


def _pct(c: dict[str, Any], o: str) -> str:
    if c["pairs"] == 0:
        return "-"
    lo, hi = c[f"{o}_ci95"]
    return f"{100 * c[o]:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def table_rows(s: dict[str, Any]) -> list[list[Any]]:
    """The Markdown table: one row per level, law and Jacobian."""
    return [
        [c["level"], c["law"], c["jacobian"], c["pairs"]] + [_pct(c, o) for o in OUTCOMES]
        for c in s["cells"]
    ]


def report(ctx: Context, s: dict[str, Any], results: list[BasinOutcome], rep: Report) -> None:
    """The table, the figure and the stall checks."""
    rep.text(
        f"{s['pairs_per_level']} start/goal pairs per level (goal: the robot's goal moved by up "
        f"to {GOAL_SPREAD} rad per joint; start: the tool displaced by the level, solved by "
        f"damped least squares), noiseless, gain {s['gain']:g} /s, period {s['dt']:g} s, at "
        f"most {s['steps']} cycles. Levels: rz = rotation about the rig's mean optical axis "
        "[deg], rx = about a random axis in the image plane [deg], tz = translation in depth "
        "[m], about the control points' centroid. Percent of pairs with 95 % Wilson intervals."
        + (
            f" J {NOISY_JACOBIAN}: the same pairs by the "
            + ", ".join(x for x in NOISY_LAWS if x in s["laws"])
            + f" laws with {s['noise_px']:g} px Gaussian noise on every measured image and the "
            "Jacobian re-estimated from those images every cycle (monocular: IPPE planar pose "
            "in the law's camera; stereo: triangulation and a rigid fit), the same noise "
            "draws for every law, every cycle run."
            if NOISY_JACOBIAN in s["jacobians"]
            else ""
        )
    )
    rep.text(headline(s) + ".")
    rep.heading("Outcomes per level, law and Jacobian")
    rep.table(["level", "law", "J", "pairs"] + [f"{o} [%]" for o in OUTCOMES], table_rows(s))
    noisy = [c for c in s["cells"] if c["jacobian"] == NOISY_JACOBIAN and c["pairs"]]
    if noisy:
        rep.text(
            f"Final 3-D error of the runs with J {NOISY_JACOBIAN} ({s['noise_px']:g} px), "
            "median / 90th percentile over the pairs [mm] (a run that ends *unsettled* near "
            "the goal jitters there; one far from it left the basin): "
            + "; ".join(
                f"{c['level']} {c['law']} {1e3 * c['error_3d_m_median']:.3g} / "
                f"{1e3 * c['error_3d_m_p90']:.3g}"
                for c in noisy
                if c.get("error_3d_m_median") is not None
            )
            + "."
        )
    short = [c for c in s["cells"] if c["pairs_not_found"]]
    if short:
        rep.text(
            "Levels with fewer pairs than asked (no admissible pair within "
            f"{ctx.attempts} draws): "
            + ", ".join(sorted({f"{c['level']} ({c['pairs']})" for c in short}))
            + "."
        )
    panels = figure_panels(s)
    if panels:
        xl = {k: KIND_TEXT[k.split(",")[0]] for k in panels}
        rep.figure(
            ci_figures.curves_with_ci(
                panels,
                xl,
                "reached fraction",
                "Convergence basins: reached fraction per law",
                ncols=len(s["jacobians"]),
                interval="Wilson interval",
            ),
            "basins_reached.png",
            "Fraction of pairs reaching the goal against the "
            "displacement, per law, one panel per displacement kind and Jacobian "
            "(95 % Wilson intervals). Look at where each law's curve falls below 1 and "
            "whether stereo's stays above the monocular ones",
        )
    w = s["weak"]
    if w["cells"] and w["correspondences"]:
        rep.heading("Weak calibration: a miscalibrated model, F from a few correspondences")
        rep.text(
            f"{w['pairs_per_level']} of the pairs per level, with {WEAK_GOAL_NOISE_PX:g} px "
            f"Gaussian error on s* and {WEAK_NOISE_PX:g} px measurement noise, every cycle run, "
            "servoed by the stacked (eq. 4) and "
            f"constrained (eq. 9) laws whose rig has the right camera off by "
            f"{w['rotation_deg']:g} deg and {1e3 * w['shift_m']:g} mm (the image Jacobian's "
            f"model) and whose F was estimated from {w['correspondences'][0]}-"
            f"{w['correspondences'][1]} correspondences with {w['noise_px']:g} px noise; J at "
            "the current pose of that model, at the goal, or estimated online from the "
            "motion (Hosoda and Asada's recursive-least-squares Broyden update, forgetting "
            f"factor {FORGETTING:g}, rotations weighed by the points' RMS radius; from the "
            "goal Jacobian with depths x 1.5). Numpy step."
        )
        rep.table(
            [
                "level",
                "J",
                "pairs",
                "stacked reached [%]",
                "constrained reached [%]",
                "stacked 3-D error [mm]",
                "constrained 3-D error [mm]",
                "constrained - stacked [mm]",
            ],
            [
                [c["level"], c["jacobian"], c["pairs"]]
                + [
                    f"{100 * c[f'{law}_reached']:.0f} [{100 * c[f'{law}_reached_ci95'][0]:.0f}, "
                    f"{100 * c[f'{law}_reached_ci95'][1]:.0f}]"
                    if c["pairs"]
                    else "-"
                    for law in WEAK_LAWS
                ]
                + [
                    _mm(c, "stereo_error_3d_m"),
                    _mm(c, "constrained_error_3d_m"),
                    _mm(c, "constrained_minus_stereo_m"),
                ]
                for c in w["cells"]
            ],
        )
        rep.text(weak_sentence(w))
        je = [
            c
            for c in w["cells"]
            if c["jacobian"] == "broyden" and "stereo_jacobian_error_final_median" in c
        ]
        if je:
            rep.text(
                "The online estimate against the true Jacobian at the end of each run (relative "
                "Frobenius error, rotation columns divided by the points' RMS radius; medians "
                "over pairs, starting model -> final estimate): "
                + "; ".join(
                    f"{c['level']} "
                    + ", ".join(
                        f"{law} {c[f'{law}_jacobian_error_start_median']:.2f} -> "
                        f"{c[f'{law}_jacobian_error_final_median']:.2f}"
                        for law in WEAK_LAWS
                        if f"{law}_jacobian_error_final_median" in c
                    )
                    for c in je
                )
                + "."
            )
    rep.heading("Stalled monocular runs against the global pose fit")
    rep.text(stall_sentence(s))
    rep.text(
        f"Mean wall time per pair (all {len(s['laws']) * len(s['jacobians'])} runs): "
        f"{s['pair_seconds_mean']:.2f} s; mean draws per admissible pair: "
        f"{s['draw_attempts_mean']:.2f}."
        if s["pair_seconds_mean"]
        else "No pair drawn."
    )


def _mm(c: dict[str, Any], key: str) -> str:
    v, (lo, hi) = c.get(key), c.get(f"{key}_ci95", [None, None])
    if v is None or not np.isfinite(v):
        return "-"
    return f"{1e3 * v:.3g} [{1e3 * lo:.3g}, {1e3 * hi:.3g}]"


def stall_sentence(s: dict[str, Any]) -> str:
    """What the pose fits say about the monocular runs that ended stalled or unsettled at
    rest."""
    parts = []
    for outcome, pre in CHECKED_OUTCOMES.items():
        cells = [c for c in s["cells"] if c.get(f"{pre}_checks")]
        n = sum(c[f"{pre}_checks"] for c in cells)
        if not n:
            parts.append(f"No monocular run ended {outcome}{' at rest' * (pre != 'stall')}.")
            continue

        def total(key: str, cells: list[dict[str, Any]] = cells, pre: str = pre) -> int:
            return int(sum(c.get(f"{pre}_{key}", 0) for c in cells))

        worst = max(c[f"{pre}_global_rms_px_max"] for c in cells)
        med = float(np.median([c[f"{pre}_rms_px_median"] for c in cells]))
        parts.append(
            f"{n} monocular runs ended {outcome}{' at rest' * (pre != 'stall')}: "
            f"{total('second_pose')} second solutions of "
            f"the pose (s* reprojected within {SECOND_POSE_TOL_PX:g} px of the global fit), "
            f"{total('local_minima')} local minima of the law (above it, and a fit started "
            f"next to the end pose stays within {1e3 * LOCAL_FIT_M:g} mm), "
            f"{total('not_minimum')} not a minimum of the reprojection cost (the nearby fit "
            f"leaves); the nearby fit stayed in {total('fit_stays')} of {n}. Median end-pose "
            f"residual {med:.2g} px RMS; the global least-squares pose fits s* to at most "
            f"{worst:.2g} px."
        )
    parts.append(
        "A stall is reported only above the monitor's 0.25 px floor, so a stalled run cannot "
        "be a second solution; second solutions end at rest below it, among the unsettled."
    )
    return " ".join(parts)


def paired_ruling(s: dict[str, Any], jacobian: str = "current") -> tuple[vd.Ruling, str]:
    """Stereo against each monocular law on the same pairs, pooled over the levels: the
    paired difference of reached fractions (Newcombe's method 10) against
    :data:`REACHED_MARGIN`, one ruling per camera, combined; and the McNemar sentence."""
    rows = [r for r in s.get("paired_reached", []) if r["jacobian"] == jacobian]
    rulings, said = [], []
    for mono in ("left", "right"):
        mine = [r for r in rows if r["mono"] == mono]
        t = {k: int(sum(r[k] for r in mine)) for k in ("both", "stereo_only", "mono_only")}
        t["neither"] = int(sum(r["neither"] for r in mine))
        n = sum(t.values())
        if not n:
            continue
        iv = vd.paired_proportion_difference(
            t["both"], t["stereo_only"], t["mono_only"], t["neither"]
        )
        p = vd.mcnemar(t["stereo_only"], t["mono_only"])
        rulings.append(
            (
                f"stereo - {mono}",
                vd.direction_verdict(
                    iv,
                    0.0,
                    +1,
                    "reached fraction",
                    margin=REACHED_MARGIN,
                    n=n,
                    digits=2,
                ),
            )
        )
        said.append(
            f"{mono}: {t['both'] + t['stereo_only']}/{n} stereo against "
            f"{t['both'] + t['mono_only']}/{n}, discordant {t['stereo_only']} stereo only and "
            f"{t['mono_only']} {mono} only, McNemar exact p = {p:.2g}"
        )
    return vd.combine(rulings), "; ".join(said)


#: The paired 2 x 2 table's cells, in :func:`~.verdicts.paired_proportion_difference`'s order.
PAIRED_KEYS = ("both", "stereo_only", "mono_only", "neither")


def _jacobian_text(s: dict[str, Any], jac: str) -> str:
    if jac == NOISY_JACOBIAN:
        return f"J {jac} from {s.get('noise_px', NOISE_PX):g} px noisy images"
    return f"J {jac}"


def claims(s: dict[str, Any]) -> list[Claim]:
    """Stereo against mono over the basins (not a claim the paper tested), one row per
    Jacobian (current first, then desired, mean, and re-estimated from noisy images): the
    paired difference of reached fractions (the same pairs, Newcombe's paired interval and
    McNemar's test) beyond a practical margin; eq. 9 against eq. 4 under weak calibration,
    per Jacobian, beyond the practical margin."""
    jacs = list(dict.fromkeys(r["jacobian"] for r in s.get("paired_reached", [])))
    out = []
    for jac in sorted(jacs, key=lambda j: j != "current"):
        ruling, said = paired_ruling(s, jac)
        if ruling.n is None:
            continue
        out.append(
            Claim.ruled(
                f"(implied) two cameras servo more reliably than one ({_jacobian_text(s, jac)})",
                ruling,
                f"{_jacobian_text(s, jac)}, paired by start/goal pair, pooled over the levels: "
                f"{said}; Newcombe paired interval (method 10); practical margin "
                f"{REACHED_MARGIN:g}",
                section="1 (implied)",
                figure="basins_reached.png",
            )
        )
    if not out:
        out.append(
            Claim(
                "(implied) two cameras servo more reliably than one",
                "not testable",
                "no runs of the mono and stereo laws on the same pairs",
                0,
                section="1 (implied)",
                figure="basins_reached.png",
            )
        )
    w = s.get("weak", {})
    cells = [c for c in w.get("cells", []) if c["pairs"] > 1]
    margin = w.get("equivalence_margin_m", MARGIN_M)
    for jac in dict.fromkeys(c["jacobian"] for c in cells):
        mine = [c for c in cells if c["jacobian"] == jac]
        r = vd.combine([(c["level"], _weak_ruling(c, margin)) for c in mine])
        r = r._replace(n=sum(c["pairs"] for c in mine))
        out.append(
            Claim.ruled(
                f"eq. 9 (constrained) beats eq. 4 (stacked) when J and F come "
                f"from weak calibration (J {jac})",
                r,
                f"practical margin {1e3 * margin:g} mm; n: pairs over the levels"
                + (
                    "; J broyden: recursive least squares with forgetting (Hosoda-Asada)"
                    if jac == "broyden"
                    else ""
                ),
                kind=OWN,
                section="eqs. 4, 9",
                figure="basins_reached.png",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end: reached fractions (mean over levels) with the current, the mean
    and the noisy re-estimated Jacobian, and stereo - mono paired over the pairs."""
    parts = []
    for jac in [j for j in ("current", "mean", NOISY_JACOBIAN) if j in s["jacobians"]]:
        got = []
        for law in s["laws"]:
            cs = [c for c in s["cells"] if c["law"] == law and c["jacobian"] == jac and c["pairs"]]
            if cs:
                got.append(f"{law} {np.mean([c['reached'] for c in cs]):.2f}")
        if got:
            diffs = []
            for mono in ("left", "right"):
                rows = [
                    r
                    for r in s.get("paired_reached", [])
                    if r["jacobian"] == jac and r["mono"] == mono
                ]
                k = [int(sum(r[x] for r in rows)) for x in PAIRED_KEYS]
                if sum(k):
                    diffs.append(f"stereo - {mono} {vd.paired_proportion_difference(*k).text(2)}")
            parts.append(
                f"{_jacobian_text(s, jac)}: " + ", ".join(got) + "".join(f"; {d}" for d in diffs)
            )
    return "reached (mean over levels): " + " | ".join(parts)


STUDY = declare(
    __name__,
    name="basins",
    title="Convergence basins: reached, stalled, lost, singular against the displacement",
    positions=1,
    quick_positions=1,
    options=(
        Option(
            "--levels",
            str,
            list(DEFAULT_LEVELS),
            "displacement levels KIND:MAGNITUDE (rz, rx [deg] up to 180; tz [m] up to 0.5)",
            nargs="+",
            quick=list(QUICK_LEVELS),
        ),
        Option("--pairs", int, 200, "start/goal pairs per level", low=1, high=100000, quick=2),
        Option("--laws", str, list(LAWS), "laws", nargs="+", choices=LAWS),
        Option(
            "--jacobians", str, list(JACOBIANS), "image Jacobians", nargs="+", choices=JACOBIANS
        ),
        Option("--steps", int, 120, "max control cycles per run", low=5, high=100000, quick=60),
        Option("--dt", float, 0.05, "control period [s]", low=1e-4, high=0.5),
        Option("--gain", float, 6.0, "task gain [1/s]", low=1e-3, high=1e3),
        Option(
            "--noise",
            float,
            NOISE_PX,
            "measurement noise of the runs with the Jacobian re-estimated from the images "
            "[px] (0: no such runs)",
            low=0.0,
            high=50.0,
        ),
        Option(
            "--weak-pairs",
            int,
            10,
            "pairs per level of the weak-calibration section (0: none)",
            low=0,
            high=100000,
            quick=2,
        ),
        Option(
            "--attempts",
            int,
            40,
            "draws of a pair before a level gives up on it",
            low=1,
            high=10000,
        ),
        Option(
            "--margin",
            float,
            MARGIN_M,
            "practical margin of 'eq. 9 beats eq. 4' under weak calibration [m]",
            high=1.0,
        ),
    ),
    trial=run_pair,
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
