r"""Study ``rotations`` (paper, introduction): the 180 degree rotation, a free-flying tool.

The introduction says the stereo rig "avoids these singularities (e.g. 180 degree
rotations)" of monocular servoing. The classic analysis (Chaumette 1998, "Potential problems
of stability and convergence in image-based and position-based visual servoing"): under a
rotation of pi about the optical axis, a monocular image-based law with the current
interaction matrix drives the points' images along straight lines through their centre, which
needs the object at infinite depth: the tool retreats along the line of sight and the law
stalls or diverges. This study tests that where no arm interferes: a **free-flying tool**
(a 6-DOF free body, no joint limits, no arm), whose pose integrates the commanded screw
T = (v, w) (``LOCAL_WORLD_ALIGNED`` at the tool origin) exactly over each period
(:func:`integrate_screw`: ``M <- M exp6(R^T v dt, R^T w dt)``, as a Pinocchio free-flyer
joint integrates its velocity).

Per start/goal pair: a goal pose (the Panda's goal tool pose moved by up to
:data:`GOAL_SHIFT_M` and :data:`GOAL_TILT_DEG` about the plate centre) where both cameras
of the shipped Panda rig see all four coplanar control points of the plate; the start is
the goal rotated by the level about an axis through the plate centre (``optical``: the left
camera's optical axis; ``normal``: the plate's normal at the goal; ``image``: a random axis
in the left image plane), then perturbed by a small random rotation (up to
:data:`PERTURB_DEG`) and shift (up to :data:`PERTURB_M` per axis); a pair whose start leaves
an image (with a :data:`MARGIN_PX` margin) is drawn again. Every law servos the same pair,
noiselessly by default (``--noise``: Gaussian measurement noise on s every cycle): the
monocular laws (left, right; eq. 2) with each image Jacobian of the controller
(``'current'``: at the true pose; ``'desired'``: at the goal; ``'mean'``: their mean;
``'estimated'``: at the pose re-estimated every cycle from the law's own image, planar
PnP), against the stacked (eq. 4) and constrained (eq. 9) stereo laws with the current
Jacobian (identical without noise: P J = J).

Outcome of a run: *reached* (final mean 3-D point error <= 5 mm), *stalled* (at rest
elsewhere: |T dt| below :data:`REST_STEP`), *retreated* (the plate centre more than
:data:`RETREAT_STOP_M` behind its start along the left camera's line of sight: Chaumette's
retreat to infinity, stopped), *left the image* (a point left an image the law uses, or went
behind its camera), *singular* (a singular task or an unusable pose estimate) or *unsettled*
(still moving at the cycle cap). **Retreat**: the largest motion of the plate centre along the
left camera's line of sight to it at the start, away from the camera [m] (0 if it never moves
away). Rates carry Wilson intervals; retreats and final errors bootstrap intervals; stereo
against each monocular law is paired by pair (Newcombe's paired interval, McNemar's test).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from .._types import FloatArray
from ..constants import MIN_DEPTH
from ..controller.config import LawConfig
from ..controller.jacobians import ImageJacobian
from ..exceptions import ConstrainedServoError, InvalidInputError
from ..geometry.epipolar import gradient_operator
from ..geometry.pose import estimate_tool_pose_monocular
from ..geometry.stereo import StereoRig, camera_rows
from ..laws.fused import constrained_normal_matrix, screw_from_normal_matrix, stacked_normal_matrix
from ..laws.reference import Law
from ..loops.simulation import REACHED_3D_M
from ..robot.setup import RobotSetup
from . import ci_figures
from . import stats as st
from . import verdicts as vd
from .common import STUDY_DT, STUDY_GAIN, robot
from .framework import Claim, Context, Option, declare, noise_option
from .report import Report

#: Rotation axes through the plate centre.
AXES = ("optical", "normal", "image")
AXIS_TEXT = {
    "optical": "about the left camera's optical axis",
    "normal": "about the plate's normal",
    "image": "about an axis in the left image plane",
}
MONO_LAWS = ("left", "right")
JACOBIANS = ("current", "desired", "mean", "estimated")
#: The stereo laws, current Jacobian only.
STEREO_LAWS = ("stereo", "constrained")
OUTCOMES = ("reached", "stalled", "retreated", "left-image", "singular", "unsettled")
#: Default rotation levels [deg].
DEFAULT_LEVELS = "0,30,60,90,120,150,180"
QUICK_LEVELS = "0,90,180"
#: Levels at and above this [deg] get ``--pairs`` pairs; those below ``--small-pairs``.
LARGE_LEVEL_DEG = 120.0
#: Goal poses: the Panda's goal tool pose shifted by up to this per axis [m] ...
GOAL_SHIFT_M = 0.05
#: ... and rotated about the plate centre by up to this [deg].
GOAL_TILT_DEG = 15.0
#: Start perturbation: a rotation about the plate centre of up to this [deg] ...
PERTURB_DEG = 3.0
#: ... and a shift of up to this per axis [m].
PERTURB_M = 0.005
#: Every point keeps this margin to the image borders at the start and the goal [px].
MARGIN_PX = 10.0
#: A run is at rest (stalled) when |T| dt falls below this [m, rad].
REST_STEP = 1e-7
#: A run stops once the mean 3-D point error is below this [m] (a fifth of the 5 mm
#: tolerance: the law is a contraction there and does not leave again).
DONE_M = 1e-3
#: A run stops as *retreated* once the plate centre is this far behind its start along the
#: left camera's line of sight [m]: the plate (8.75 cm) then spans a few pixels, and an
#: image-based law that comes back from there (a 150 deg rotation needs about 2.5 m) has
#: had its chance.
RETREAT_STOP_M = 10.0
#: Practical margin of "stereo converges where monocular laws fail": a difference of reached
#: fractions below 0.1 (10 pairs in 100) is no difference.
REACHED_MARGIN = 0.1
#: Practical margin of "monocular laws retreat, stereo does not" [m]: a retreat below 5 cm
#: (about the plate's diagonal, 6 % of its depth) is none.
RETREAT_MARGIN_M = 0.05
#: The claims' level [deg] and the levels of "large rotations" [deg].
CLAIM_LEVEL_DEG = 180.0
LARGE_ROTATION_DEG = 150.0


def parse_levels(text: str) -> list[float]:
    """``'0,30,180'`` -> [0.0, 30.0, 180.0] [deg].

    Raises:
        InvalidInputError: (one line) a list that does not parse, a level outside
            [0, 180] deg, a repeated level.
    """
    parts = [p.strip() for p in str(text).split(",")]
    try:
        levels = [float(p) for p in parts]
    except ValueError:
        raise InvalidInputError(
            f"rotations: --levels: {text!r} does not parse: give comma-separated angles in "
            "degrees, e.g. 0,90,180"
        ) from None
    for v in levels:
        if not (math.isfinite(v) and 0.0 <= v <= 180.0):
            raise InvalidInputError(
                f"rotations: --levels: rotation level {v:g} deg is outside [0, 180] deg"
            )
    if len(set(levels)) != len(levels):
        raise InvalidInputError(f"rotations: --levels: repeated level in {text!r}")
    return levels


# -- the free-flying tool ------------------------------------------------------------------


def integrate_screw(pose: pin.SE3, screw: FloatArray, dt: float) -> pin.SE3:
    """The tool pose after the screw T = (v [m/s], w [rad/s]), ``LOCAL_WORLD_ALIGNED`` at
    the tool origin, held for ``dt`` [s]: ``pose * exp6(R^T v dt, R^T w dt)`` (the twist is
    held constant in the tool frame, as a free-flyer joint integrates its velocity)."""
    R = pose.rotation
    local = pin.Motion(R.T @ screw[:3], R.T @ screw[3:])
    return pose * pin.exp6(local * dt)


def world_points(pose: pin.SE3, points_tool: FloatArray) -> FloatArray:
    """Tool-fixed points (m, 3) in the world at ``pose`` [m]."""
    out: FloatArray = points_tool @ pose.rotation.T + pose.translation
    return out


def plate_normal(points_tool: FloatArray) -> FloatArray:
    """Unit normal of the (coplanar) control points' plane, tool frame."""
    c = points_tool - points_tool.mean(axis=0)
    n: FloatArray = np.linalg.svd(c)[2][-1]
    return n / np.linalg.norm(n)


def rotation_axis(
    axis: str, rig: StereoRig, goal: pin.SE3, points_tool: FloatArray, rng: np.random.Generator
) -> FloatArray:
    """The unit rotation axis of one pair (world), with a random sign: the left optical axis,
    the plate's normal at the goal, or a random direction in the left image plane."""
    sign = 1.0 if rng.random() < 0.5 else -1.0
    z = rig.left.rotation[:, 2]
    if axis == "optical":
        return sign * z
    if axis == "normal":
        return sign * (goal.rotation @ plate_normal(points_tool))
    v = rng.normal(size=3)
    u = v - (v @ z) * z
    out: FloatArray = u / np.linalg.norm(u)
    return out


def rotated_about(pose: pin.SE3, centre: FloatArray, rotvec: FloatArray) -> pin.SE3:
    """``pose`` rotated by the rotation vector ``rotvec`` [rad] about ``centre`` [m]."""
    R = pin.exp3(rotvec)
    return pin.SE3(R @ pose.rotation, centre + R @ (pose.translation - centre))


def _ball(rng: np.random.Generator, radius: float) -> FloatArray:
    v = rng.normal(size=3)
    out: FloatArray = v / np.linalg.norm(v) * radius * rng.random() ** (1 / 3)
    return out


def visible(rig: StereoRig, pts: FloatArray, margin: float = MARGIN_PX) -> bool:
    """Both cameras see every point (in front, inside the image with ``margin`` [px])."""
    return bool(rig.in_view(pts, margin).all())


def goal_pose(setup: RobotSetup) -> pin.SE3:
    """The Panda's goal tool pose (forward kinematics at its goal configuration)."""
    data = setup.model.createData()
    fid = setup.model.getFrameId(setup.tool_frame)
    pin.framesForwardKinematics(setup.model, data, setup.q_goal)
    return pin.SE3(data.oMf[fid])


class Pair(NamedTuple):
    """One start/goal pair."""

    start: pin.SE3
    goal: pin.SE3
    axis: FloatArray
    """The unit rotation axis (world)."""
    angle_deg: float
    """The start's rotation from the goal, perturbation included [deg]."""
    attempts: int


def draw_pair(
    setup: RobotSetup, axis: str, level_deg: float, rng: np.random.Generator, attempts: int
) -> Pair | None:
    """An admissible pair (both cameras see every point at start and goal), or None."""
    rig, P = setup.rig, setup.points_tool
    base = goal_pose(setup)
    for k in range(1, attempts + 1):
        c0 = world_points(base, P).mean(axis=0)
        g = rotated_about(base, c0, _ball(rng, math.radians(GOAL_TILT_DEG)))
        goal = pin.SE3(g.rotation, g.translation + rng.uniform(-GOAL_SHIFT_M, GOAL_SHIFT_M, 3))
        gp = world_points(goal, P)
        u = rotation_axis(axis, rig, goal, P, rng)
        c = gp.mean(axis=0)
        s = rotated_about(goal, c, math.radians(level_deg) * u)
        s = rotated_about(s, c, _ball(rng, math.radians(PERTURB_DEG)))
        start = pin.SE3(s.rotation, s.translation + rng.uniform(-PERTURB_M, PERTURB_M, 3))
        if visible(rig, gp) and visible(rig, world_points(start, P)):
            angle = math.degrees(np.linalg.norm(pin.log3(start.rotation @ goal.rotation.T)))
            return Pair(start, goal, u, angle, k)
    return None


# -- one run ---------------------------------------------------------------------------------


class RunOutcome(NamedTuple):
    """One law with one Jacobian on one pair."""

    outcome: str
    error_3d_m: float
    """Final mean 3-D point error [m]."""
    retreat_m: float
    """Largest motion of the plate centre away from the left camera along its line of sight
    at the start [m]."""
    retreat_own_m: float
    """The same along the law's own camera's line of sight (left for the stereo laws) [m]."""
    cycles: int


def law_key(law: str, jacobian: str) -> str:
    """``'left/current'``."""
    return f"{law}/{jacobian}"


def law_keys(jacobians: tuple[str, ...] = JACOBIANS) -> list[str]:
    """Every run of a pair: the monocular laws per Jacobian, then the stereo laws."""
    return [law_key(m, j) for m in MONO_LAWS for j in jacobians] + [
        law_key(s, "current") for s in STEREO_LAWS
    ]


def screw(
    law: Law, J: FloatArray, error: FloatArray, s: FloatArray, operator: Operator, gain: float
) -> FloatArray:
    """The closed-form law's screw (eq. 2, 4 or 9) [m/s, rad/s] from the image Jacobian J
    (4m, 6), the error s - s* (4m,) [px] and the features s (4m,) [px] (eq. 9's P), by the
    controller's fused normal equations (:mod:`constrained_servo.laws.fused`);
    ``operator``: the rig's epipolar gradient operator (:func:`gradient_operator` of F).

    Raises:
        SingularTaskError: a singular normal matrix.
    """
    m = J.shape[0] // 4
    Je = np.concatenate([J, error[:, None]], axis=1)
    if law in (Law.LEFT, Law.RIGHT):
        M = stacked_normal_matrix(Je[camera_rows(law.value, m)])
    elif law is Law.STEREO:
        M = stacked_normal_matrix(Je)
    else:
        M = constrained_normal_matrix(Je, s, *operator)
    return screw_from_normal_matrix(M, gain, f"law {law.value!r}")


Operator = tuple[FloatArray, FloatArray]


def servo_free(
    rig: StereoRig,
    points_tool: FloatArray,
    law: str,
    jacobian: str,
    start: pin.SE3,
    goal: pin.SE3,
    steps: int,
    gain: float,
    dt: float,
    noise_px: float = 0.0,
    seed: int = 0,
) -> RunOutcome:
    """Servo the free-flying tool from ``start`` to ``goal`` with one law and image Jacobian,
    at most ``steps`` cycles of ``dt`` [s] with gain ``gain`` [1/s]; with ``noise_px`` > 0,
    Gaussian measurement noise [px] on s every cycle (drawn from ``seed``: the same draws for
    every law), which the law, eq. 9's P and the pose estimate see (no early stop then).

    The Jacobian modes are the controller's
    (:class:`~constrained_servo.controller.jacobians.ImageJacobian`): 'current' at the true
    pose, 'desired' at the goal pose (which the controller triangulates from s*: exact
    without noise), 'mean' their mean, 'estimated' at the pose estimated every cycle from
    the law's own image (planar PnP: :func:`estimate_tool_pose_monocular`; the stereo laws
    run 'current' only)."""
    L = Law.parse(law)
    if jacobian not in JACOBIANS or (L not in (Law.LEFT, Law.RIGHT) and jacobian != "current"):
        raise InvalidInputError(f"rotations: no run of law {law!r} with Jacobian {jacobian!r}")
    cfg = LawConfig(L, rig, points_tool, gain, None, dt, 0.0, None, 0.0, jacobian)
    at_pose = ImageJacobian(cfg).at_pose
    operator = gradient_operator(rig.F)
    m = len(points_tool)
    goal_pts = world_points(goal, points_tool)
    s_goal = rig.features(goal_pts)
    J_goal = at_pose(goal)
    cams = [0] if L is Law.LEFT else [1] if L is Law.RIGHT else [0, 1]
    sizes = np.array([[c.width, c.height] for c in (rig.left, rig.right)], dtype=float)[cams]
    cam = rig.camera("right" if L is Law.RIGHT else "left")
    c0 = world_points(start, points_tool).mean(axis=0)
    sight = [(c0 - c.center) / np.linalg.norm(c0 - c.center) for c in (rig.left, rig.right)]
    own = sight[1] if L is Law.RIGHT else sight[0]
    noise = np.random.default_rng(seed) if noise_px > 0 else None
    pose, retreat, retreat_own, outcome, k = start, 0.0, 0.0, "", 0
    for k in range(1, steps + 1):  # noqa: B007
        pts = world_points(pose, points_tool)
        fj = rig.features_and_jacobian(pts, pose.translation, check=False)
        uv = fj.features.reshape(-1, 2, 2)[:, cams]
        if not (fj.depths[cams].min() > MIN_DEPTH and (uv >= 0).all() and (uv <= sizes).all()):
            outcome = "left-image"
            break
        s = fj.features if noise is None else fj.features + noise.normal(0.0, noise_px, 4 * m)
        try:
            if jacobian == "current":
                J = fj.jacobian
            elif jacobian == "desired":
                J = J_goal
            elif jacobian == "mean":
                J = 0.5 * (fj.jacobian + J_goal)
            else:
                uv_own = s[camera_rows(L.value, m)].reshape(-1, 2)
                J = at_pose(estimate_tool_pose_monocular(cam, uv_own, points_tool))
            T = screw(L, J, s - s_goal, s, operator, gain)
        except ConstrainedServoError:
            outcome = "singular"
            break
        if not np.all(np.isfinite(T)):
            outcome = "singular"
            break
        pose = integrate_screw(pose, T, dt)
        now = world_points(pose, points_tool)
        c = now.mean(axis=0)
        retreat = max(retreat, float((c - c0) @ sight[0]))
        retreat_own = max(retreat_own, float((c - c0) @ own))
        err = float(np.linalg.norm(now - goal_pts, axis=1).mean())
        if err <= DONE_M and noise is None:
            break
        if retreat > RETREAT_STOP_M:
            outcome = "retreated"
            break
        if float(np.linalg.norm(T)) * dt < REST_STEP and noise is None:
            outcome = "stalled"
            break
    err = float(np.linalg.norm(world_points(pose, points_tool) - goal_pts, axis=1).mean())
    if err <= REACHED_3D_M and outcome in ("", "stalled"):
        outcome = "reached"
    elif not outcome:
        outcome = "unsettled"
    return RunOutcome(outcome, err, retreat, retreat_own, k)


# -- trials ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class RotationTask:
    """One start/goal pair at one rotation level about one axis, servoed by every law."""

    axis: str
    level_deg: float
    pair: int
    robot: str
    seed: int
    jacobians: tuple[str, ...]
    steps: int
    gain: float
    dt: float
    attempts: int
    noise_px: float = 0.0


class PairOutcome(NamedTuple):
    """A pair and its runs (empty when no admissible pair was drawn within the attempts)."""

    axis: str
    level_deg: float
    pair: int
    found: bool
    attempts: int
    angle_deg: float
    """The start's actual rotation from the goal (perturbation included) [deg]."""
    axis_to_optical_deg: float
    """Angle between the rotation axis and the left optical axis (sign ignored) [deg]."""
    runs: dict[str, RunOutcome]
    seconds: float


def run_pair(task: RotationTask) -> PairOutcome:
    """Draw the pair of ``task`` and servo it with every law (a pure function of the task)."""
    t0 = time.perf_counter()
    setup = robot(task.robot)
    rng = np.random.default_rng(task.seed)
    pair = draw_pair(setup, task.axis, task.level_deg, rng, task.attempts)
    if pair is None:
        nan = math.nan
        return PairOutcome(
            task.axis, task.level_deg, task.pair, False, task.attempts, nan, nan, {}, 0.0
        )
    z = setup.rig.left.rotation[:, 2]
    tilt = math.degrees(math.acos(min(1.0, abs(float(pair.axis @ z)))))
    runs = {}
    for key in law_keys(task.jacobians):
        law, jac = key.split("/")
        runs[key] = servo_free(
            setup.rig,
            setup.points_tool,
            law,
            jac,
            pair.start,
            pair.goal,
            task.steps,
            task.gain,
            task.dt,
            task.noise_px,
            task.seed + 1,
        )
    return PairOutcome(
        task.axis,
        task.level_deg,
        task.pair,
        True,
        pair.attempts,
        pair.angle_deg,
        tilt,
        runs,
        time.perf_counter() - t0,
    )


def _levels(ctx: Context) -> list[float]:
    return parse_levels(ctx.levels)


def pairs_at(ctx: Context, level_deg: float) -> int:
    """Pairs drawn at a level: ``--pairs`` at and above :data:`LARGE_LEVEL_DEG`, else
    ``--small-pairs``."""
    return int(ctx.pairs if level_deg >= LARGE_LEVEL_DEG else ctx.small_pairs)


def tasks(ctx: Context) -> list[RotationTask]:
    """One task per axis, level and pair (every option checked first)."""
    vd.check_band(ctx.margin, "rotations: --margin (practical margin)")
    vd.check_band(ctx.retreat_margin, "rotations: --retreat-margin (practical margin)")
    levels = _levels(ctx)
    axes = list(dict.fromkeys(ctx.axes))
    jacs = tuple(dict.fromkeys(ctx.jacobians))
    return [
        RotationTask(
            axis,
            lv,
            i,
            ctx.robot,
            ctx.seed_of(ai, li, i),
            jacs,
            ctx.steps,
            ctx.gain,
            ctx.dt,
            ctx.attempts,
            ctx.noise,
        )
        for ai, axis in enumerate(axes)
        for li, lv in enumerate(levels)
        for i in range(pairs_at(ctx, lv))
    ]


# -- summary ---------------------------------------------------------------------------------


def level_key(axis: str, level_deg: float) -> str:
    """``'optical:180'``."""
    return f"{axis}:{level_deg:g}"


def paired_counts(stereo: list[bool], mono: list[bool]) -> dict[str, int]:
    """The paired 2 x 2 table of reached: both, stereo only, mono only, neither."""
    if len(stereo) != len(mono):
        raise InvalidInputError(
            f"paired outcomes need the same pairs, got {len(stereo)} and {len(mono)}"
        )
    return {
        "both": sum(a and b for a, b in zip(stereo, mono)),
        "stereo_only": sum(a and not b for a, b in zip(stereo, mono)),
        "mono_only": sum(b and not a for a, b in zip(stereo, mono)),
        "neither": sum(not (a or b) for a, b in zip(stereo, mono)),
    }


def summarize(ctx: Context, results: list[PairOutcome]) -> dict[str, Any]:
    """Per axis, level and law: outcome fractions with Wilson intervals, retreat and final
    error with bootstrap intervals; stereo against each monocular law paired by pair; the
    per-pair values of the claims' cells."""
    levels = _levels(ctx)
    axes = list(dict.fromkeys(ctx.axes))
    keys = law_keys(tuple(dict.fromkeys(ctx.jacobians)))
    cells, paired, levels_out = [], [], []
    per_pair: dict[str, Any] = {}
    for ai, axis in enumerate(axes):
        for li, lv in enumerate(levels):
            drawn = [r for r in results if r.axis == axis and r.level_deg == lv]
            mine = sorted([r for r in drawn if r.found], key=lambda r: r.pair)
            levels_out.append(
                {
                    "axis": axis,
                    "level_deg": lv,
                    "pairs": len(mine),
                    "pairs_not_found": len(drawn) - len(mine),
                    "angle_deg_range": (
                        [min(r.angle_deg for r in mine), max(r.angle_deg for r in mine)]
                        if mine
                        else None
                    ),
                    "axis_to_optical_deg_mean": (
                        float(np.mean([r.axis_to_optical_deg for r in mine])) if mine else None
                    ),
                    "draw_attempts_mean": (
                        float(np.mean([r.attempts for r in mine])) if mine else None
                    ),
                    "pair_seconds_mean": (
                        float(np.mean([r.seconds for r in mine])) if mine else None
                    ),
                }
            )
            for ki, key in enumerate(keys):
                law, jac = key.split("/")
                outs = [r.runs[key] for r in mine]
                n = len(outs)
                cell: dict[str, Any] = {
                    "axis": axis,
                    "level_deg": lv,
                    "law": law,
                    "jacobian": jac,
                    "pairs": n,
                }
                for o in OUTCOMES:
                    p, lo, hi = vd.wilson(sum(x.outcome == o for x in outs), n)
                    cell[o] = p
                    cell[f"{o}_ci95"] = [lo, hi]
                seed = ctx.seed_of(ai, li, ki, 7)
                for name, field in (
                    ("retreat_m", "retreat_m"),
                    ("retreat_own_m", "retreat_own_m"),
                    ("error_3d_m", "error_3d_m"),
                ):
                    x = [getattr(o, field) for o in outs]
                    st.with_ci(cell, name, st.mean_ci(x, seed + len(name)))
                    cell[f"{name}_median"] = float(np.median(x)) if x else None
                cell["cycles_mean"] = float(np.mean([o.cycles for o in outs])) if outs else None
                cells.append(cell)
            stereo = [r.runs[law_key("stereo", "current")].outcome == "reached" for r in mine]
            for key in keys:
                if key.split("/")[0] not in MONO_LAWS:
                    continue
                mono = [r.runs[key].outcome == "reached" for r in mine]
                t = paired_counts(stereo, mono)
                iv = vd.paired_proportion_difference(
                    t["both"], t["stereo_only"], t["mono_only"], t["neither"]
                )
                paired.append(
                    {
                        "axis": axis,
                        "level_deg": lv,
                        "mono": key,
                        **t,
                        "difference": iv.value,
                        "difference_ci95": iv.ci,
                        "mcnemar_p": vd.mcnemar(t["stereo_only"], t["mono_only"]),
                    }
                )
            if axis == "optical" and lv >= LARGE_ROTATION_DEG:
                per_pair[level_key(axis, lv)] = {
                    key: {
                        "reached": [r.runs[key].outcome == "reached" for r in mine],
                        "retreat_m": [r.runs[key].retreat_m for r in mine],
                    }
                    for key in keys
                }
    found = [r for r in results if r.found]
    return {
        "identities": identities(found),
        "axes": axes,
        "levels_deg": levels,
        "laws": keys,
        "jacobians": list(dict.fromkeys(ctx.jacobians)),
        "pairs_large": ctx.pairs,
        "pairs_small": ctx.small_pairs,
        "large_level_deg": LARGE_LEVEL_DEG,
        "steps": ctx.steps,
        "gain": ctx.gain,
        "dt": ctx.dt,
        "noise_px": ctx.noise,
        "reached_3d_m": REACHED_3D_M,
        "retreat_stop_m": RETREAT_STOP_M,
        "margin": ctx.margin,
        "retreat_margin_m": ctx.retreat_margin,
        "perturbation": {"rotation_deg": PERTURB_DEG, "shift_m": PERTURB_M},
        "goal_spread": {"rotation_deg": GOAL_TILT_DEG, "shift_m": GOAL_SHIFT_M},
        "level_stats": levels_out,
        "cells": cells,
        "paired_reached": paired,
        "per_pair": per_pair,
        "pair_seconds_mean": float(np.mean([r.seconds for r in found])) if found else None,
    }


def identities(found: list[PairOutcome]) -> dict[str, Any]:
    """What holds by construction in these noiseless runs, measured: the constrained law's
    runs equal the stacked law's (P J = J), and the re-estimated Jacobian's the current
    one's (planar PnP of exact pixels returns the true pose)."""
    out: dict[str, Any] = {}
    a, b = law_key("constrained", "current"), law_key("stereo", "current")
    d = [abs(r.runs[a].error_3d_m - r.runs[b].error_3d_m) for r in found if a in r.runs]
    out["constrained_minus_stacked_max_abs_m"] = float(max(d)) if d else None
    for mono in MONO_LAWS:
        e, c = law_key(mono, "estimated"), law_key(mono, "current")
        same = [
            r.runs[e].outcome == r.runs[c].outcome
            and abs(r.runs[e].error_3d_m - r.runs[c].error_3d_m) < 1e-6
            for r in found
            if e in r.runs
        ]
        out[f"{mono}_estimated_as_current_fraction"] = float(np.mean(same)) if same else None
    return out


# -- claims ----------------------------------------------------------------------------------


def convergence_ruling(
    stereo: list[bool], mono: list[bool], margin: float = REACHED_MARGIN, what: str = "mono"
) -> vd.Ruling:
    """Claim "stereo converges where the monocular law fails", paired by pair: the paired
    difference of reached fractions, stereo - mono (Newcombe's method 10), claimed above
    ``margin`` (:func:`~constrained_servo.studies.verdicts.direction_verdict`), with
    McNemar's exact p in the evidence."""
    t = paired_counts(list(stereo), list(mono))
    n = sum(t.values())
    if n == 0:
        return vd.Ruling(vd.NOT_TESTABLE, "no pair", 0)
    iv = vd.paired_proportion_difference(t["both"], t["stereo_only"], t["mono_only"], t["neither"])
    r = vd.direction_verdict(
        iv, 0.0, +1, f"reached fraction, stereo - {what}", margin=margin, n=n, digits=2
    )
    p = vd.mcnemar(t["stereo_only"], t["mono_only"])
    said = (
        f"stereo {t['both'] + t['stereo_only']}/{n}, {what} {t['both'] + t['mono_only']}/{n}; "
        f"discordant {t['stereo_only']} stereo only, {t['mono_only']} {what} only, "
        f"McNemar exact p = {p:.2g}"
    )
    return r._replace(evidence=f"{said}; {r.evidence}")


#: "Stereo converges": its reached fraction's Wilson interval inside [this, 1].
CONVERGED_FRACTION = 0.9


def stereo_converges_ruling(stereo: list[bool]) -> vd.Ruling:
    """Stereo's own reached fraction (Wilson) against the band [:data:`CONVERGED_FRACTION`,
    1] (no effect: 0.5)."""
    n = len(stereo)
    p, lo, hi = vd.wilson(sum(bool(x) for x in stereo), n)
    return vd.value_verdict(
        st.Interval(p, lo, hi, "Wilson"),
        1.0,
        vd.Band(CONVERGED_FRACTION, 1.0),
        null=0.5,
        n=n,
        digits=2,
        reference="the claim's",
    )


def retreat_ruling(
    mono: list[float], stereo: list[float], margin: float, seed: int, what: str = "mono"
) -> vd.Ruling:
    """Claim "the monocular law retreats, stereo does not", paired by pair: the mean retreat
    difference mono - stereo (paired bootstrap) claimed above ``margin`` [m], and stereo's
    retreat equal to 0 within ``margin`` (TOST)."""
    a, b = np.asarray(mono, float), np.asarray(stereo, float)
    iv = st.difference_ci(a, b, seed)
    n = int(np.sum(np.isfinite(a) & np.isfinite(b)))
    more = vd.direction_verdict(
        iv,
        0.0,
        +1,
        f"mean retreat, {what} - stereo",
        margin=margin,
        n=n,
        digits=3,
        scale=1e3,
        unit="mm",
    )
    none = vd.equality_verdict(b, margin, digits=3, scale=1e3, unit="mm")
    return vd.combine(
        [(f"{what} retreats more", more), ("stereo does not retreat (its retreat - 0)", none)]
    )


def claims(s: dict[str, Any]) -> list[Claim]:
    """The introduction's "avoids these singularities (e.g. 180 degree rotations)", at 180
    deg about the left optical axis, per monocular Jacobian; Chaumette's retreat at the large
    rotations (current Jacobian)."""
    out: list[Claim] = []
    cell = s.get("per_pair", {}).get(level_key("optical", CLAIM_LEVEL_DEG))
    claim1 = (
        "The stereo rig avoids the 180 degree rotation singularity: stereo converges at "
        "180 deg about the optical axis where monocular laws fail (introduction)"
    )
    if cell is None:
        out.append(Claim(claim1, vd.NOT_TESTABLE, "180 deg about the optical axis was not run", 0))
    else:
        stereo = cell[law_key("stereo", "current")]["reached"]
        for jac in s["jacobians"]:
            rulings = [("stereo converges", stereo_converges_ruling(stereo))]
            rulings += [
                (
                    f"stereo - {mono}",
                    convergence_ruling(
                        stereo, cell[law_key(mono, jac)]["reached"], s["margin"], mono
                    ),
                )
                for mono in MONO_LAWS
            ]
            out.append(
                Claim.ruled(
                    f"{claim1}, monocular J {jac}",
                    vd.combine(rulings),
                    f"paired by start/goal pair; practical margin {s['margin']:g}",
                    section="1 (introduction)",
                    paper="stereo avoids the 180 deg singularity",
                    figure="rotations_reached.png",
                )
            )
    large = [
        (k, v)
        for k, v in s.get("per_pair", {}).items()
        if k.startswith("optical:") and float(k.split(":")[1]) >= LARGE_ROTATION_DEG
    ]
    claim2 = (
        "Monocular laws retreat along the line of sight at large rotations about the optical "
        "axis, stereo does not (Chaumette 1998; current J)"
    )
    if not large:
        out.append(
            Claim(
                claim2,
                vd.NOT_TESTABLE,
                f"no level >= {LARGE_ROTATION_DEG:g} deg about the optical axis was run",
                0,
            )
        )
        return out
    rulings = []
    for i, (k, v) in enumerate(large):
        stereo_r = v[law_key("stereo", "current")]["retreat_m"]
        for j, mono in enumerate(MONO_LAWS):
            rulings.append(
                (
                    f"{k.split(':')[1]} deg, {mono}",
                    retreat_ruling(
                        v[law_key(mono, "current")]["retreat_m"],
                        stereo_r,
                        s["retreat_margin_m"],
                        int(s["seed"]) + 10 * i + j,
                        mono,
                    ),
                )
            )
    out.append(
        Claim.ruled(
            claim2,
            vd.combine(rulings),
            f"retreat: the plate centre's largest motion away from the left camera along "
            f"its line of sight; runs stop at {RETREAT_STOP_M:g} m (a censored lower bound); "
            f"practical margin {1e3 * s['retreat_margin_m']:g} mm",
            section="1 (introduction)",
            paper="no retreat with stereo",
            figure="rotations_retreat.png",
        )
    )
    return out


def _cell(s: dict[str, Any], axis: str, level: float, key: str) -> dict[str, Any] | None:
    law, jac = key.split("/")
    for c in s["cells"]:
        if (c["axis"], c["level_deg"], c["law"], c["jacobian"]) == (axis, level, law, jac):
            return c
    return None


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    top = max(s["levels_deg"])
    axis = "optical" if "optical" in s["axes"] else s["axes"][0]
    parts = []
    for key in [law_key("stereo", "current")] + [law_key("left", j) for j in s["jacobians"]]:
        c = _cell(s, axis, top, key)
        if c is not None and c["pairs"]:
            parts.append(f"{key} {100 * c['reached']:.0f} %")
    return f"reached at {top:g} deg {AXIS_TEXT[axis].replace('about ', 'about ')}: " + ", ".join(
        parts
    )


# -- report ----------------------------------------------------------------------------------


def _pct(c: dict[str, Any], o: str) -> str:
    if not c["pairs"]:
        return "-"
    lo, hi = c[f"{o}_ci95"]
    return f"{100 * c[o]:.0f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def _mm(c: dict[str, Any], key: str) -> str:
    v = c.get(key)
    if v is None or not np.isfinite(v):
        return "-"
    lo, hi = c.get(f"{key}_ci95") or (math.nan, math.nan)
    f = lambda x: "-" if x is None or not np.isfinite(x) else f"{1e3 * x:.3g}"  # noqa: E731
    return f"{f(v)} [{f(lo)}, {f(hi)}]"


Series = dict[str, list[tuple[float, float, float, float]]]


def figure_panels(s: dict[str, Any], what: str, scale: float = 1.0) -> dict[str, Series]:
    """Panel (axis) -> law -> [(level, value, low, high)] of ``what`` ('reached',
    'retreat_m', ...) times ``scale``."""
    panels: dict[str, Series] = {}
    for c in s["cells"]:
        if not c["pairs"] or c.get(what) is None:
            continue
        lo, hi = c[f"{what}_ci95"]
        lo = c[what] if lo is None else lo
        hi = c[what] if hi is None else hi
        panels.setdefault(AXIS_TEXT[c["axis"]], {}).setdefault(
            law_key(c["law"], c["jacobian"]), []
        ).append((c["level_deg"], scale * c[what], scale * lo, scale * hi))
    return panels


def report(ctx: Context, s: dict[str, Any], results: list[PairOutcome], rep: Report) -> None:
    """Setup, one table per axis, the paired table, the figures and the identities."""
    rep.text(
        f"A free-flying tool (no arm, no limits; the screw integrated exactly, M <- M exp6(R^T "
        f"T dt)) and the four coplanar points of the Panda's plate, seen by the shipped Panda "
        f"rig. Goals: the Panda's goal tool pose moved by up to {GOAL_TILT_DEG:g} deg and "
        f"{1e3 * GOAL_SHIFT_M:g} mm; starts: the goal rotated by the level about an axis "
        f"through the plate centre, then by up to {PERTURB_DEG:g} deg and "
        f"{1e3 * PERTURB_M:g} mm at random; every point in both images (margin "
        f"{MARGIN_PX:g} px) at start and goal. {s['pairs_large']} pairs per axis and level at "
        f"and above {LARGE_LEVEL_DEG:g} deg, {s['pairs_small']} below. "
        + (
            f"Measurement noise {s['noise_px']:g} px on s every cycle (every cycle run), "
            if s["noise_px"] > 0
            else "Noiseless, "
        )
        + f"gain {s['gain']:g} /s, period {s['dt']:g} s, at most {s['steps']} cycles. Reached: "
        f"final mean 3-D point error <= {1e3 * REACHED_3D_M:g} mm; retreated: the plate centre "
        f"{RETREAT_STOP_M:g} m behind its start along the left camera's line of sight (the run "
        "stops: Chaumette's retreat to infinity). Retreat: the largest such motion [mm]. "
        "Percentages with 95 % Wilson intervals, means with 95 % bootstrap intervals."
    )
    for axis in s["axes"]:
        rep.heading(f"Rotation {AXIS_TEXT[axis]}")
        stats = [x for x in s["level_stats"] if x["axis"] == axis]
        tilt = [x["axis_to_optical_deg_mean"] for x in stats if x["axis_to_optical_deg_mean"]]
        short = [f"{x['level_deg']:g} deg ({x['pairs']})" for x in stats if x["pairs_not_found"]]
        rep.text(
            (
                f"Angle between the rotation axis and the left optical axis: "
                f"{np.mean(tilt):.1f} deg on average. "
                if tilt
                else ""
            )
            + (
                f"Levels with fewer pairs than asked (no admissible pair within "
                f"{ctx.attempts} draws): {', '.join(short)}."
                if short
                else "Every level drew all its pairs."
            )
        )
        rows = [
            [f"{c['level_deg']:g}", law_key(c["law"], c["jacobian"]), c["pairs"]]
            + [_pct(c, o) for o in OUTCOMES]
            + [_mm(c, "retreat_m"), _mm(c, "error_3d_m")]
            for c in s["cells"]
            if c["axis"] == axis
        ]
        rep.table(
            ["level [deg]", "law / J", "n"]
            + [f"{o} [%]" for o in OUTCOMES]
            + ["retreat [mm]", "final 3-D error [mm]"],
            rows,
        )
    rep.heading("Stereo against each monocular law, paired by pair")
    rep.table(
        [
            "axis",
            "level [deg]",
            "mono",
            "both",
            "stereo only",
            "mono only",
            "neither",
            "stereo - mono [95 % CI]",
            "McNemar p",
        ],
        [
            [
                r["axis"],
                f"{r['level_deg']:g}",
                r["mono"],
                r["both"],
                r["stereo_only"],
                r["mono_only"],
                r["neither"],
                "-"
                if r["difference"] is None or not np.isfinite(r["difference"])
                else f"{r['difference']:.2f} [{r['difference_ci95'][0]:.2f}, "
                f"{r['difference_ci95'][1]:.2f}]",
                f"{r['mcnemar_p']:.2g}",
            ]
            for r in s["paired_reached"]
            if r["level_deg"] >= LARGE_LEVEL_DEG
        ],
    )
    rep.text(top_level_sentence(s))
    reached = figure_panels(s, "reached")
    if reached:
        xl = {k: "rotation [deg]" for k in reached}
        rep.figure(
            ci_figures.curves_with_ci(
                reached,
                xl,
                "reached fraction",
                "Reached fraction against the rotation",
                ncols=len(reached),
                interval="Wilson interval",
            ),
            "rotations_reached.png",
            "Fraction of pairs reaching the goal against the rotation, per law and image "
            "Jacobian, one panel per axis (95 % Wilson intervals)",
        )
        retreat = figure_panels(s, "retreat_m", 1e3)
        rep.figure(
            ci_figures.curves_with_ci(
                retreat,
                {k: "rotation [deg]" for k in retreat},
                "mean retreat [mm]",
                "Retreat along the left camera's line of sight",
                logy=True,
                ncols=len(retreat),
                interval="bootstrap CI",
            ),
            "rotations_retreat.png",
            "Mean retreat of the plate centre away from the left camera along its line of "
            f"sight [mm, log scale; a mean of 0 is not drawn] (runs stop at {RETREAT_STOP_M:g} "
            "m) against the rotation, per law and Jacobian, one panel per axis (95 % bootstrap "
            "intervals)",
        )
    idn = s["identities"]
    if idn.get("constrained_minus_stacked_max_abs_m") is not None:
        est = ", ".join(
            f"{m} {100 * idn[f'{m}_estimated_as_current_fraction']:.0f} %"
            for m in MONO_LAWS
            if idn.get(f"{m}_estimated_as_current_fraction") is not None
        )
        rep.text(
            (
                "By construction (noiseless, exact rig): the constrained law's runs equal the "
                "stacked law's (P J = J)"
                if s["noise_px"] == 0
                else f"With {s['noise_px']:g} px of measurement noise (G J != 0)"
            )
            + "; largest difference of their final 3-D errors "
            f"{idn['constrained_minus_stacked_max_abs_m']:.2g} m. The re-estimated Jacobian "
            "is the current one when planar PnP returns the true pose (exact pixels): "
            f"runs with the same outcome and final error (within 1 um): {est or '-'}."
        )
    if s["pair_seconds_mean"]:
        rep.text(f"Mean wall time per pair (every law): {s['pair_seconds_mean']:.2f} s.")


def top_level_sentence(s: dict[str, Any]) -> str:
    """The reached fractions and mean retreats at the largest level, per axis (computed)."""
    top = max(s["levels_deg"])
    parts = []
    for axis in s["axes"]:
        cs = [c for c in s["cells"] if c["axis"] == axis and c["level_deg"] == top and c["pairs"]]
        if not cs:
            continue
        best = max(cs, key=lambda c: (c["law"] in STEREO_LAWS, c["reached"]))
        mono = [c for c in cs if c["law"] in MONO_LAWS]
        best_mono = max(mono, key=lambda c: c["reached"]) if mono else None
        text = (
            f"{AXIS_TEXT[axis]}: {best['law']} reached {round(best['reached'] * best['pairs'])}"
            f"/{best['pairs']} (mean retreat {1e3 * best['retreat_m']:.3g} mm)"
        )
        if best_mono is not None:
            text += (
                f", the best monocular run {law_key(best_mono['law'], best_mono['jacobian'])} "
                f"{round(best_mono['reached'] * best_mono['pairs'])}/{best_mono['pairs']} "
                f"(mean retreat {1e3 * best_mono['retreat_m']:.3g} mm)"
            )
        parts.append(text)
    return (f"At {top:g} deg, " + "; ".join(parts) + ".") if parts else ""


STUDY = declare(
    __name__,
    name="rotations",
    title="The 180 degree rotation: monocular against stereo on a free-flying tool",
    positions=1,
    quick_positions=1,
    options=(
        Option(
            "--levels",
            str,
            DEFAULT_LEVELS,
            "rotation levels [deg], comma-separated, each in [0, 180]",
            quick=QUICK_LEVELS,
        ),
        Option("--axes", str, list(AXES), "rotation axes", nargs="+", choices=AXES),
        Option(
            "--pairs",
            int,
            100,
            f"start/goal pairs per axis and level at and above {LARGE_LEVEL_DEG:g} deg",
            low=1,
            high=100000,
            quick=3,
        ),
        Option(
            "--small-pairs",
            int,
            30,
            f"start/goal pairs per axis and level below {LARGE_LEVEL_DEG:g} deg",
            low=1,
            high=100000,
            quick=2,
        ),
        Option(
            "--jacobians",
            str,
            list(JACOBIANS),
            "image Jacobians of the monocular laws",
            nargs="+",
            choices=JACOBIANS,
        ),
        Option("--steps", int, 100, "max control cycles per run", low=5, high=100000, quick=80),
        Option("--gain", float, STUDY_GAIN, "task gain [1/s]", low=1e-3, high=1e3),
        Option("--dt", float, STUDY_DT, "control period [s]", low=1e-4, high=0.5),
        noise_option(0.0),
        Option(
            "--attempts", int, 200, "draws of a pair before a level gives up", low=1, high=10000
        ),
        Option(
            "--margin",
            float,
            REACHED_MARGIN,
            "practical margin of 'stereo converges where mono fails' (reached fraction)",
            high=1.0,
        ),
        Option(
            "--retreat-margin",
            float,
            RETREAT_MARGIN_M,
            "practical margin of 'mono retreats, stereo does not' [m]",
            high=10.0,
        ),
    ),
    trial=run_pair,
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
