r"""Study ``target`` (paper, introduction and section 4): servo to a tagged object, calibration.

Four parts, all in the kinematic world (exact projections plus Gaussian noise, a frame every
control cycle, the goal from the target's tags in every frame through the image loop's servo
cycle, :func:`~constrained_servo.loops.world_run.run_kinematic_target`'s path):

* **static**: the robot file's target at ``--positions`` placements (its default pose moved by
  up to :data:`SHIFT_M` per horizontal axis, :data:`LIFT_M` vertically and :data:`YAW_RAD`
  about the vertical), ``--seeds`` noise seeds each, the goal recomputed every frame
  (``live``) against fixed at the first frame (``once``): final tool-to-target error (mean
  distance of the tool's control points to their places relative to the true target) and
  reached rate (within :data:`~constrained_servo.loops.simulation.REACHED_3D_M`).
* **calibration**: the believed rig off by an extrinsic error (``--extrinsic`` levels
  ``ROT_DEG:TRANS_MM``, each camera turned and moved at random,
  :func:`~constrained_servo.geometry.perturb.apply_rig_error`) or a focal-length error
  (``--focal`` levels [%], each camera's fx and fy scaled by 1 ± level, the sign drawn per
  camera), ``--draws`` random
  draws each, while the world's cameras stay true. Two encodings of the same goal: the
  **fixed goal** (goal images taught with the true cameras: the projection of the tool at its
  desired placement, today's behaviour) and the **target-relative** goal (s* from the
  target's pose estimated through the believed rig, every frame). The goal's distance to the
  target is swept (``--distances``: the goal's offset in the part's plane scaled by these
  factors, the height above the part kept), since the endpoint closed-loop argument (Hager,
  IEEE T-RA 1997) predicts the cancellation of calibration errors to improve as the goal
  approaches the target.
* **moving**: the target on lines (``--speeds`` [mm/s] along the world's x) and a circle
  (:data:`CIRCLE_RADIUS_M`, :data:`CIRCLE_PERIOD_S`), the tool starting at its goal relative to
  the target's start; RMS tool-to-target error after :data:`TRANSIENT_S` with and without
  feed-forward, against the predicted first-order lag v/g.
* **epipolar**: section 4's correction of s* (:func:`~constrained_servo.geometry.epipolar.
  correct_goal`) when s* is noisy in every frame (a goal measured afresh, Gaussian
  ``--goal-noise`` on every coordinate, every cycle): final error (mean over the last
  :data:`TAIL_FRACTION` of the run) and command jitter (RMS change of q̇ between cycles over
  the same tail), with and without the correction, paired by seed.

Intervals are bootstrap (BCa) intervals of means over units (placements x seeds, draws,
seeds); each claim declares its margin below and prints n.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ConstrainedServoError, InvalidInputError
from ..geometry.camera import Camera
from ..geometry.epipolar import correct_goal
from ..geometry.perturb import RigError, apply_rig_error
from ..geometry.stereo import StereoRig
from ..loops.image_loop import CameraTiming, simulate_images
from ..loops.simulation import REACHED_3D_M, Scenario, Trace, make_controller, simulate
from ..robot.kinematics import KinematicState
from ..robot.setup import RobotSetup
from ..robot.target import TargetSpec, pose_matrix, pose_vector
from ..robot.target import parse_motion as _parse_motion
from ..servo import TargetGoalSource
from . import stats as st
from . import verdicts as vd
from .common import robot
from .framework import OWN, Claim, Context, Option, declare
from .report import Report

FloatArray = NDArray[np.float64]

#: Static placements: the default pose moved by up to this per horizontal axis [m] ...
SHIFT_M = 0.04
#: ... this vertically [m] ...
LIFT_M = 0.02
#: ... and turned by up to this about the vertical [rad].
YAW_RAD = 0.2
#: Measurement noise on every tag corner and tool feature [px].
NOISE_PX = 0.2
#: The target's fit bound in the calibration part [m] (generous: a wrong rig distorts the
#: triangulated corners; the bound only decides whether the target counts as seen).
CALIBRATION_FIT_BOUND_M = 0.05
#: Circle of the moving part: radius [m] and period [s].
CIRCLE_RADIUS_M = 0.04
CIRCLE_PERIOD_S = 8.0
#: The moving-target error is measured after this [s].
TRANSIENT_S = 2.0
#: The epipolar part measures over the last this fraction of the run.
TAIL_FRACTION = 0.5
#: Claim margins (declared here, before any run):
#: the fixed goal "cancels" calibration error when it ends within this of the target [m];
CALIBRATION_TOL_M = 1e-3
#: the endpoint claim needs the near goal better than the far one by more than this [m] ...
CANCEL_MARGIN_M = 1e-3
#: ... and the near goal within this of the target [m] (the endpoint claim's tolerance);
ENDPOINT_TOL_M = 2e-3
#: "live is as good as once": |mean difference| below this [m] (TOST);
LIVE_ONCE_MARGIN_M = 5e-4
#: "without feed-forward the lag is v/g": the ratio RMS / (v/g) within this relative band;
LAG_BAND = 0.25
#: "feed-forward removes most of the lag": the ratio falls by more than this [-];
FEEDFORWARD_MARGIN = 0.5
#: section 4: the correction lowers the final error by more than this [m] ...
EPIPOLAR_MARGIN_M = 5e-5
#: ... and the command jitter by more than this fraction of the uncorrected one [-].
JITTER_MARGIN = 0.05
#: Laws of the noisy-goal part: the stacked law (eq. 4) and the constrained one (eq. 9).
EPIPOLAR_LAWS = ("stereo", "constrained")
LAW_TEXT = {"stereo": "stacked law, eq. 4", "constrained": "constrained law, eq. 9"}
PARTS = ("static", "calibration", "moving", "epipolar")


def parse_extrinsic(text: str) -> list[tuple[float, float]]:
    """``'0:0,1:10,2:20'`` -> [(0, 0), (1, 10), (2, 20)] ((rotation [deg], shift [mm])).

    Raises:
        InvalidInputError: (one line) a list that does not parse or a level out of range.
    """
    out = []
    for part in str(text).split(","):
        try:
            rot_s, mm_s = part.split(":")
            rot, mm = float(rot_s), float(mm_s)
        except ValueError:
            raise InvalidInputError(
                f"target: --extrinsic: {text!r} does not parse: give comma-separated "
                "ROT_DEG:TRANS_MM levels, e.g. 0:0,1:10,2:20"
            ) from None
        if not (math.isfinite(rot) and math.isfinite(mm) and 0 <= rot <= 10 and 0 <= mm <= 100):
            raise InvalidInputError(
                f"target: --extrinsic: level {part!r} out of range: rotation in [0, 10] deg, "
                "translation in [0, 100] mm"
            )
        out.append((rot, mm))
    return out


def parse_numbers(text: str, flag: str, low: float, high: float, unit: str) -> list[float]:
    """``'0,2.5,5'`` -> [0.0, 2.5, 5.0], each in [low, high].

    Raises:
        InvalidInputError: (one line) a list that does not parse or a value out of range.
    """
    try:
        vals = [float(p) for p in str(text).split(",")]
    except ValueError:
        raise InvalidInputError(
            f"target: {flag}: {text!r} does not parse: give comma-separated numbers [{unit}]"
        ) from None
    for v in vals:
        if not (math.isfinite(v) and low <= v <= high):
            raise InvalidInputError(
                f"target: {flag}: {v:g} {unit} is outside [{low:g}, {high:g}] {unit}"
            )
    return vals


def focal_rig(rig: StereoRig, percent: float, seed: int | None = None) -> StereoRig:
    """The rig with each camera's focal lengths (fx, fy) scaled by 1 + ``percent`` / 100
    (``seed`` None), or by 1 ± ``percent`` / 100 with each camera's sign drawn from ``seed``."""
    if percent == 0.0:
        return rig
    signs = [1.0, 1.0] if seed is None else np.random.default_rng(seed).choice([-1.0, 1.0], 2)
    cams = []
    for c, sign in zip((rig.left, rig.right), signs, strict=True):
        K = np.array(c.K, float)
        K[0, 0] *= 1 + sign * percent / 100
        K[1, 1] *= 1 + sign * percent / 100
        cams.append(Camera(K, c.world_T_camera, c.width, c.height, c.distortion))
    return StereoRig(cams[0], cams[1])


# -- trials ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TargetTask:
    """One run (see the module). ``kind`` is one of :data:`PARTS`."""

    kind: str
    robot: str
    seed: int
    steps: int
    gain: float
    dt: float
    index: int = 0
    placement: tuple[float, ...] = ()
    mode: str = "live"
    extrinsic: tuple[float, float] = (0.0, 0.0)
    focal_pct: float = 0.0
    distance: float = 1.0
    method: str = "target"
    motion: str = ""
    feedforward: bool = True
    goal_noise: float = 0.0
    correct: bool = False
    law: str = "constrained"


class TargetOutcome(NamedTuple):
    """What one run gives (NaN where a quantity does not apply)."""

    task: TargetTask
    final_error_m: float
    reached: bool
    status: str
    rms_error_m: float = math.nan
    jitter: float = math.nan
    goal_distance_m: float = math.nan


def scaled_goal(spec: TargetSpec, points_tool: Any, factor: float) -> FloatArray:
    """``tool_in_target`` moved in the part's plane so that the horizontal offset of the
    control points' centroid from the part's origin is scaled by ``factor`` (0: the centroid
    right above the part's centre, at the robot file's goal height; 1: the robot file's goal).
    """
    assert spec.tool_in_target is not None
    T = np.array(spec.tool_in_target, float)
    c = T[:3, :3] @ np.asarray(points_tool, float).mean(axis=0) + T[:3, 3]
    T[:2, 3] -= (1.0 - factor) * c[:2]
    return T


def desired_points(
    setup: RobotSetup, world_T_target: FloatArray, tool_in_target: FloatArray
) -> FloatArray:
    """(m, 3) the tool's control points at the desired placement [m]."""
    T = world_T_target @ tool_in_target
    P = np.asarray(setup.points_tool, float)
    return P @ T[:3, :3].T + T[:3, 3]


def _target_run(
    setup: RobotSetup,
    believed: StereoRig,
    task: TargetTask,
    spec: TargetSpec,
    motion: Any,
    tool_in_target: FloatArray | None,
    q_start: FloatArray | None,
    fit_bound_m: float | None,
    noise_px: float,
) -> Trace:
    from ..servo.target import fit_bound
    from ..world.kinematic import KinematicWorld

    bel = dataclasses.replace(setup, rig=believed)
    controller = make_controller(bel, "constrained", task.gain, task.dt)
    world = KinematicWorld(setup, noise_px=noise_px, seed=task.seed, target=spec, motion=motion)
    source = TargetGoalSource(
        spec,
        believed,
        setup.points_tool,
        tool_in_target=tool_in_target,
        mode=task.mode,  # type: ignore[arg-type]
        feedforward=task.feedforward,
        max_rms_m=fit_bound(None) if fit_bound_m is None else fit_bound_m,
    )
    timing = CameraTiming(rate_hz=1.0 / controller.dt, latency_s=0.0)
    return simulate_images(
        setup, controller, world, task.steps, q_start, None, timing, goal_source=source
    )


def _last_status(trace: Trace) -> str:
    s = trace.extra.get("status") or ["ok"]
    return str(s[-1])


def _believed(setup: RobotSetup, task: TargetTask) -> StereoRig:
    rot, mm = task.extrinsic
    rig = apply_rig_error(setup.rig, RigError(rot, mm, task.seed)) if rot or mm else setup.rig
    return focal_rig(rig, task.focal_pct, task.seed)


def run_task(task: TargetTask) -> TargetOutcome:
    """Run one task (a pure function of it)."""
    setup = robot(task.robot)
    spec = setup.target
    if spec is None or spec.tool_in_target is None:
        raise InvalidInputError(f"target: robot {task.robot!r} has no [target] with a goal")
    try:
        if task.kind == "static":
            spec = spec.at(np.asarray(task.placement))
            tr = _target_run(
                setup, setup.rig, task, spec, None, spec.tool_in_target, None, None, NOISE_PX
            )
            e = float(tr.extra["final_target_error_3d_m"])
            return TargetOutcome(task, e, bool(e <= REACHED_3D_M), _last_status(tr))
        if task.kind == "calibration":
            return _calibration(setup, spec, task)
        if task.kind == "moving":
            return _moving(setup, spec, task)
        return _epipolar(setup, task)
    except ConstrainedServoError as e:
        return TargetOutcome(task, math.nan, False, type(e).__name__)


def _calibration(setup: RobotSetup, spec: TargetSpec, task: TargetTask) -> TargetOutcome:
    believed = _believed(setup, task)
    goal = scaled_goal(spec, setup.points_tool, task.distance)
    want = desired_points(setup, spec.world_T_target, goal)
    centre = spec.world_T_target[:3, 3]
    dist = float(np.mean(np.linalg.norm(want - centre, axis=1)))
    if task.method == "target":
        tr = _target_run(
            setup, believed, task, spec, None, goal, None, CALIBRATION_FIT_BOUND_M, 0.0
        )
        e = float(tr.extra["final_target_error_3d_m"])
    else:  # goal images taught with the true cameras
        s_star = setup.rig.features(want)
        bel = dataclasses.replace(setup, rig=believed)
        controller = make_controller(bel, "constrained", task.gain, task.dt)
        scenario = Scenario.from_setup(setup, true_rig=setup.rig)
        tr = simulate(scenario, controller, task.steps, goal_transform=lambda s: s_star.copy())
        e = float(np.mean(np.linalg.norm(tr.points_world[-1] - want, axis=1)))
    return TargetOutcome(task, e, bool(e <= REACHED_3D_M), _last_status(tr), goal_distance_m=dist)


def motion_speed(spec: str) -> float:
    """The part's speed [m/s] of a motion spec (``line:VX,VY,VZ`` or ``circle:R,PERIOD``)."""
    kind, _, rest = spec.partition(":")
    v = [float(x) for x in rest.split(",")]
    return float(np.linalg.norm(v)) if kind == "line" else 2 * math.pi * v[0] / v[1]


def _moving(setup: RobotSetup, spec: TargetSpec, task: TargetTask) -> TargetOutcome:
    motion = _parse_motion(task.motion, spec.world_T_target)
    tr = _target_run(
        setup, setup.rig, task, spec, motion, spec.tool_in_target, setup.q_goal, None, NOISE_PX
    )
    err = np.asarray(tr.extra["target_error_3d_m"], float)
    t = np.arange(len(err)) * task.dt
    tail = err[t >= TRANSIENT_S]
    rms = float(np.sqrt(np.mean(tail**2))) if len(tail) else math.nan
    return TargetOutcome(
        task, float(err[-1]), bool(err[-1] <= REACHED_3D_M), _last_status(tr), rms_error_m=rms
    )


def _epipolar(setup: RobotSetup, task: TargetTask) -> TargetOutcome:
    """The fixed goal re-measured (noisy) every cycle, corrected onto F or not."""
    rng = np.random.default_rng(task.seed)
    kin = KinematicState(setup.model, setup.tool_frame)
    controller = make_controller(setup, task.law, task.gain, task.dt)
    F = setup.rig.F
    kin.update(setup.q_goal)
    want = kin.points_world(setup.points_tool)
    s_true = setup.rig.features(want)
    q = np.array(setup.q_start, float)
    lo, hi = setup.model.lowerPositionLimit, setup.model.upperPositionLimit
    errors, qdots = [], []
    status = "ok"
    for k in range(task.steps):
        kin.update(q)
        pts = kin.points_world(setup.points_tool)
        errors.append(float(np.mean(np.linalg.norm(pts - want, axis=1))))
        s = setup.rig.features(pts) + rng.normal(0.0, NOISE_PX, s_true.shape)
        s_goal = s_true + rng.normal(0.0, task.goal_noise, s_true.shape)
        if task.correct:
            s_goal = correct_goal(F, s_goal)
        out = controller.compute(q, s, s_goal, now=k * task.dt)
        status = str(getattr(out.status, "value", out.status))
        qdots.append(np.asarray(out.qdot, float))
        q = np.clip(q + task.dt * np.asarray(out.qdot, float), lo, hi)
    n0 = int(len(errors) * (1 - TAIL_FRACTION))
    tail = np.asarray(errors[n0:])
    dq = np.diff(np.asarray(qdots[n0:]), axis=0)
    jitter = float(np.sqrt(np.mean(np.sum(dq**2, axis=1)))) if len(dq) else math.nan
    e = float(np.mean(tail))
    return TargetOutcome(task, e, bool(e <= REACHED_3D_M), status, jitter=jitter)


# -- tasks -----------------------------------------------------------------------------------


def placements(setup: RobotSetup, n: int, seed: int) -> list[tuple[float, ...]]:
    """``n`` target placements about the default one, ``[x, y, z, rx, ry, rz]`` (seeded)."""
    assert setup.target is not None
    rng = np.random.default_rng(seed)
    W0 = setup.target.world_T_target
    out = []
    for _ in range(n):
        d = rng.uniform(-1, 1, 4) * np.array([SHIFT_M, SHIFT_M, LIFT_M, YAW_RAD])
        Z = pose_matrix([d[0], d[1], d[2], 0.0, 0.0, d[3]])
        W = W0.copy()
        W[:3, :3] = Z[:3, :3] @ W0[:3, :3]
        W[:3, 3] = W0[:3, 3] + Z[:3, 3]
        out.append(tuple(float(x) for x in pose_vector(W)))
    return out


def _motions(ctx: Context) -> list[str]:
    speeds = parse_numbers(ctx.speeds, "--speeds", 0.0, 500.0, "mm/s")
    return [f"line:{-v / 1000:g},0,0" for v in speeds] + [
        f"circle:{CIRCLE_RADIUS_M:g},{CIRCLE_PERIOD_S:g}"
    ]


def tasks(ctx: Context) -> list[TargetTask]:
    """Every run (every option checked first)."""
    for name, m in (
        ("--calibration-tol", ctx.calibration_tol),
        ("--cancel-margin", ctx.cancel_margin),
        ("--endpoint-tol", ctx.endpoint_tol),
    ):
        vd.check_band(m, f"target: {name} (practical margin)")
    ext = parse_extrinsic(ctx.extrinsic)
    focal = parse_numbers(ctx.focal, "--focal", 0.0, 20.0, "%")
    dists = parse_numbers(ctx.distances, "--distances", 0.0, 2.0, "x")
    motions = _motions(ctx)
    parts = list(dict.fromkeys(ctx.parts))
    setup = robot(ctx.robot)
    if setup.target is None or setup.target.tool_in_target is None:
        raise InvalidInputError(f"target: robot {ctx.robot!r} has no [target] with a goal")
    base = dict(robot=ctx.robot, gain=ctx.gain, dt=ctx.dt)
    out: list[TargetTask] = []
    if "static" in parts:
        for i, pl in enumerate(placements(setup, ctx.positions, ctx.seed)):
            for j in range(ctx.seeds):
                for mode in ("live", "once"):
                    out.append(
                        TargetTask(
                            "static",
                            seed=ctx.seed_of(1, i, j),
                            steps=ctx.steps,
                            index=i,
                            placement=pl,
                            mode=mode,
                            **base,  # type: ignore[arg-type]
                        )
                    )
    if "calibration" in parts:
        levels = [((r, m), 0.0) for r, m in ext] + [((0.0, 0.0), f) for f in focal if f > 0]
        for li, (e, f) in enumerate(levels):
            for d in range(ctx.draws):
                for dist in dists:
                    for method in ("fixed", "target"):
                        out.append(
                            TargetTask(
                                "calibration",
                                seed=ctx.seed_of(2, li, d),
                                steps=ctx.steps,
                                index=d,
                                extrinsic=e,
                                focal_pct=f,
                                distance=dist,
                                method=method,
                                **base,  # type: ignore[arg-type]
                            )
                        )
    if "moving" in parts:
        for mi, m in enumerate(motions):
            for j in range(ctx.seeds):
                for ff in (True, False):
                    out.append(
                        TargetTask(
                            "moving",
                            seed=ctx.seed_of(3, mi, j),
                            steps=ctx.moving_steps,
                            index=j,
                            motion=m,
                            feedforward=ff,
                            robot=ctx.robot,
                            gain=ctx.gain,
                            dt=ctx.moving_dt,
                        )
                    )
    if "epipolar" in parts:
        for law in EPIPOLAR_LAWS:
            for j in range(ctx.epipolar_runs):
                for corr in (False, True):
                    out.append(
                        TargetTask(
                            "epipolar",
                            seed=ctx.seed_of(4, j),
                            steps=ctx.steps,
                            index=j,
                            goal_noise=ctx.goal_noise,
                            correct=corr,
                            law=law,
                            **base,  # type: ignore[arg-type]
                        )
                    )
    return out


# -- summary ---------------------------------------------------------------------------------


def _mean(d: dict[str, Any], key: str, x: Any, seed: int) -> None:
    a = np.asarray(x, float)
    a = a[np.isfinite(a)]
    d[key + "_n"] = int(len(a))
    if len(a) >= 2:
        st.with_ci(d, key, st.mean_ci(a, seed))
    elif len(a) == 1:
        d[key] = float(a[0])


def _rate(d: dict[str, Any], key: str, flags: list[bool]) -> None:
    k, n = int(sum(flags)), len(flags)
    p, lo, hi = vd.wilson(k, n) if n else (math.nan, math.nan, math.nan)
    d[key] = p
    d[key + "_ci95"] = [lo, hi]
    d[key + "_k"] = k
    d[key + "_n"] = n


def level_name(t: TargetTask) -> str:
    """``'1:10'`` for an extrinsic level, ``'f2.5%'`` for a focal one."""
    if t.focal_pct:
        return f"f{t.focal_pct:g}%"
    return f"{t.extrinsic[0]:g}:{t.extrinsic[1]:g}"


def summarize(ctx: Context, results: list[TargetOutcome]) -> dict[str, Any]:
    """``summary.json``: every part's means, rates and intervals."""
    seed = ctx.seed
    s: dict[str, Any] = {"gain": ctx.gain, "dt": ctx.dt, "noise_px": NOISE_PX}
    by = {p: [r for r in results if r.task.kind == p] for p in PARTS}
    if by["static"]:
        d: dict[str, Any] = {"placements": ctx.positions, "seeds": ctx.seeds}
        for mode in ("live", "once"):
            rs = [r for r in by["static"] if r.task.mode == mode]
            _mean(d, f"{mode}_error_m", [r.final_error_m for r in rs], seed)
            _rate(d, f"{mode}_reached", [r.reached for r in rs])
        live = {
            (r.task.index, r.task.seed): r.final_error_m
            for r in by["static"]
            if r.task.mode == "live"
        }
        diffs = [
            live[(r.task.index, r.task.seed)] - r.final_error_m
            for r in by["static"]
            if r.task.mode == "once"
        ]
        d["live_minus_once_m"] = [x for x in diffs if math.isfinite(x)]
        _mean(d, "live_minus_once_mean_m", d["live_minus_once_m"], seed + 1)
        s["static"] = d
    if by["calibration"]:
        cells: dict[str, Any] = {}
        for r in by["calibration"]:
            key = f"{level_name(r.task)}|{r.task.distance:g}|{r.task.method}"
            cells.setdefault(key, []).append(r)
        out: dict[str, Any] = {}
        for key, rs in cells.items():
            c: dict[str, Any] = {
                "level": level_name(rs[0].task),
                "distance_factor": rs[0].task.distance,
                "method": rs[0].task.method,
                "goal_distance_m": float(np.nanmean([r.goal_distance_m for r in rs])),
                "errors_m": [r.final_error_m for r in sorted(rs, key=lambda r: r.task.index)],
            }
            _mean(c, "error_m", c["errors_m"], seed)
            _rate(c, "reached", [r.reached for r in rs])
            out[key] = c
        s["calibration"] = {
            "cells": out,
            "draws": ctx.draws,
            "distances": parse_numbers(ctx.distances, "--distances", 0.0, 2.0, "x"),
            "largest_extrinsic": level_name(
                max(
                    (r.task for r in by["calibration"] if not r.task.focal_pct),
                    key=lambda t: t.extrinsic,
                )
            ),
            "largest_focal": max((r.task.focal_pct for r in by["calibration"]), default=0.0),
            "calibration_tol_m": ctx.calibration_tol,
            "cancel_margin_m": ctx.cancel_margin,
            "endpoint_tol_m": ctx.endpoint_tol,
        }
    if by["moving"]:
        mv: dict[str, Any] = {"dt": ctx.moving_dt, "transient_s": TRANSIENT_S}
        motions: dict[str, Any] = {}
        mv["motions"] = motions
        for m in dict.fromkeys(r.task.motion for r in by["moving"]):
            v = motion_speed(m)
            c = {"speed_m_s": v, "predicted_lag_m": v / ctx.gain}
            for ff in (True, False):
                rs = [r for r in by["moving"] if r.task.motion == m and r.task.feedforward == ff]
                name = "ff" if ff else "no_ff"
                c[f"{name}_rms_m"] = [r.rms_error_m for r in rs]
                _mean(c, f"{name}_rms_mean_m", c[f"{name}_rms_m"], seed)
            motions[m] = c
        s["moving"] = mv
    if by["epipolar"]:
        ep: dict[str, Any] = {"goal_noise_px": ctx.goal_noise}
        for law in dict.fromkeys(r.task.law for r in by["epipolar"]):
            e: dict[str, Any] = {}
            for corr in (False, True):
                rs = sorted(
                    [r for r in by["epipolar"] if r.task.correct == corr and r.task.law == law],
                    key=lambda r: r.task.index,
                )
                name = "corrected" if corr else "raw"
                e[f"{name}_error_m"] = [r.final_error_m for r in rs]
                e[f"{name}_jitter"] = [r.jitter for r in rs]
                _mean(e, f"{name}_error_mean_m", e[f"{name}_error_m"], seed)
                _mean(e, f"{name}_jitter_mean", e[f"{name}_jitter"], seed + 1)
            ep[law] = e
        s["epipolar"] = ep
    return s


# -- claims ----------------------------------------------------------------------------------


def below_ruling(values: Any, tol: float, what: str, seed: int = 0) -> vd.Ruling:
    """Whether the mean lies below ``tol``: reproduced qualitatively when the whole 95 % interval
    lies below it, contradicted when it lies above, otherwise not testable."""
    a = np.asarray(values, float)
    a = a[np.isfinite(a)]
    n = int(len(a))
    if n < 2:
        return vd.Ruling(vd.NOT_TESTABLE, f"{what}: n = {n}: no interval", n)
    iv = st.mean_ci(a, seed)
    ev = f"{what} {iv.text(3, 1000)} mm against the declared tolerance {1000 * tol:.3g} mm"
    if iv.high < tol:
        return vd.Ruling(vd.QUALITATIVE, ev + ": the interval lies below it", n)
    if iv.low > tol:
        return vd.Ruling(vd.CONTRADICTED, ev + ": the interval lies above it", n)
    return vd.Ruling(vd.NOT_TESTABLE, ev + ": the interval contains it", n)


def _cell_errors(s: dict[str, Any], level: str, dist: float, method: str) -> list[float]:
    c = s["calibration"]["cells"].get(f"{level}|{dist:g}|{method}")
    return [] if c is None else list(c["errors_m"])


def calibration_ruling(s: dict[str, Any]) -> vd.Ruling:
    """The introduction's claim on the fixed (taught) goal at the largest levels."""
    cal = s["calibration"]
    tol = cal["calibration_tol_m"]
    rulings = []
    for level in [cal["largest_extrinsic"]] + (
        [f"f{cal['largest_focal']:g}%"] if cal["largest_focal"] else []
    ):
        errs = [e for d in cal["distances"] for e in _cell_errors(s, level, d, "fixed")]
        rulings.append((f"fixed goal at {level}", below_ruling(errs, tol, "final error")))
    return vd.combine(rulings)


def endpoint_ruling(s: dict[str, Any]) -> vd.Ruling:
    """Hager's endpoint claim on the target-relative goal at the largest extrinsic level:
    nearer goal better by more than the margin, and the nearest within its tolerance."""
    cal = s["calibration"]
    level = cal["largest_extrinsic"]
    near, far = min(cal["distances"]), max(cal["distances"])
    a = np.asarray(_cell_errors(s, level, near, "target"), float)
    b = np.asarray(_cell_errors(s, level, far, "target"), float)
    ok = np.isfinite(a) & np.isfinite(b)
    eff = vd.effect_verdict(
        a[ok] - b[ok],
        cal["cancel_margin_m"],
        -1,
        f"near ({near:g}x) minus far ({far:g}x) goal error",
        scale=1000,
        unit="mm",
    )
    tol = below_ruling(a, cal["endpoint_tol_m"], f"near goal ({near:g}x) final error")
    return vd.combine([(f"cancellation at {level}", eff), ("near goal", tol)])


def live_once_ruling(s: dict[str, Any]) -> vd.Ruling:
    """``live`` as good as ``once`` for a static target (TOST) and reaching it."""
    d = s["static"]
    eq = _tost_ruling(d["live_minus_once_m"], LIVE_ONCE_MARGIN_M)
    k, n = d["live_reached_k"], d["live_reached_n"]
    p, lo, hi = vd.wilson(k, n) if n else (math.nan, math.nan, math.nan)
    ev = f"live reached {k}/{n} (95 % CI {lo:.2f}..{hi:.2f}) against 0.9"
    reach = vd.Ruling(
        vd.QUALITATIVE if lo > 0.9 else vd.CONTRADICTED if hi < 0.9 else vd.NOT_TESTABLE, ev, n
    )
    return vd.combine([("live - once", eq), ("reached", reach)])


def _tost_ruling(diffs: Any, margin: float) -> vd.Ruling:
    eq = vd.tost(diffs, margin)
    if eq.n < 2:
        return vd.Ruling(vd.NOT_TESTABLE, f"n = {eq.n}: no test", eq.n)
    ev = (
        f"mean {1000 * eq.mean:.3g} mm (90 % CI {1000 * eq.ci90[0]:.3g}..{1000 * eq.ci90[1]:.3g}) "
        f"against ±{1000 * margin:.3g} mm, TOST p = {eq.p_value:.2g}"
    )
    if eq.equivalent:
        return vd.Ruling(vd.REPRODUCED, ev + ": equivalent", eq.n)
    if eq.ci90[0] > margin or eq.ci90[1] < -margin:
        return vd.Ruling(vd.CONTRADICTED, ev + ": a difference beyond the margin", eq.n)
    return vd.Ruling(vd.NOT_TESTABLE, ev + ": neither shown", eq.n)


def lag_ruling(s: dict[str, Any]) -> vd.Ruling:
    """Without feed-forward the RMS tracking error is v/g (check), and feed-forward cuts the
    ratio by more than :data:`FEEDFORWARD_MARGIN` (effect)."""
    no, ff = [], []
    for c in s["moving"]["motions"].values():
        lag = c["predicted_lag_m"]
        if lag <= 0:
            continue
        for a, b in zip(c["no_ff_rms_m"], c["ff_rms_m"], strict=True):
            if math.isfinite(a) and math.isfinite(b):
                no.append(a / lag)
                ff.append(b / lag)
    if len(no) < 2:
        return vd.Ruling(vd.NOT_TESTABLE, f"n = {len(no)}: no interval", len(no))
    iv = st.mean_ci(no, 0)
    check = vd.check_verdict(
        iv, 1.0, vd.relative_band(1.0, LAG_BAND), "first-order lag v/g", n=len(no)
    )
    eff = vd.effect_verdict(
        np.asarray(ff) - np.asarray(no), FEEDFORWARD_MARGIN, -1, "ratio with minus without"
    )
    return vd.combine([("RMS/(v/g) without feed-forward", check), ("feed-forward", eff)])


def epipolar_ruling(s: dict[str, Any], law: str) -> vd.Ruling:
    """Section 4: correcting a noisy s* lowers the final error and the jitter of ``law``."""
    ep = s["epipolar"][law]
    a, b = np.asarray(ep["corrected_error_m"]), np.asarray(ep["raw_error_m"])
    ja, jb = np.asarray(ep["corrected_jitter"]), np.asarray(ep["raw_jitter"])
    e1 = vd.effect_verdict(
        a - b, EPIPOLAR_MARGIN_M, -1, "final error corrected minus raw", scale=1000, unit="mm"
    )
    rel = (ja - jb) / np.where(jb > 0, jb, np.nan)
    e2 = vd.effect_verdict(rel[np.isfinite(rel)], JITTER_MARGIN, -1, "relative jitter change")
    return vd.combine([("error", e1), ("jitter", e2)])


def claims(s: dict[str, Any]) -> list[Claim]:
    """The statements this study can break."""
    out = []
    if "calibration" in s:
        out.append(
            Claim.ruled(
                "a stereo rig requires less strict calibration (introduction): the fixed goal "
                "taught through the true cameras is reached despite rig errors",
                calibration_ruling(s),
                section="1 (introduction)",
                paper="less strict calibration",
                figure="calibration.png",
            )
        )
        out.append(
            Claim.ruled(
                "endpoint closed loop (Hager 1997): calibration errors cancel as the goal "
                "approaches the target seen through the same cameras",
                endpoint_ruling(s),
                kind=OWN,
                figure="calibration.png",
            )
        )
    if "static" in s:
        out.append(
            Claim.ruled(
                "a goal recomputed every frame (live) is as good as one fixed at the first (once)",
                live_once_ruling(s),
                kind=OWN,
            )
        )
    if "moving" in s:
        out.append(
            Claim.ruled(
                "a target moving at v lags by v/g; feed-forward removes most of it",
                lag_ruling(s),
                kind=OWN,
            )
        )
    for law in [k for k in s.get("epipolar", {}) if k in EPIPOLAR_LAWS]:
        out.append(
            Claim.ruled(
                "correcting s* onto the epipolar constraint (section 4) helps when s* is noisy "
                f"every frame ({LAW_TEXT[law]})",
                epipolar_ruling(s, law),
                section="4",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """One line of numbers."""
    bits = []
    if "static" in s:
        bits.append(f"static live {st.cell(s['static'], 'live_error_m', 3, 1000)} mm")
    if "calibration" in s:
        cal = s["calibration"]
        lv = cal["largest_extrinsic"]
        for d in (max(cal["distances"]), min(cal["distances"])):
            c = cal["cells"].get(f"{lv}|{d:g}|target")
            if c:
                bits.append(f"target-relative at {lv}, {d:g}x: {st.cell(c, 'error_m', 3, 1000)} mm")
    return "; ".join(bits)


# -- report ----------------------------------------------------------------------------------


def report(ctx: Context, s: dict[str, Any], results: list[TargetOutcome], rep: Report) -> None:
    """Tables and figures of every part."""
    rep.text(
        f"Kinematic world, robot {ctx.robot}, seed {ctx.seed}, gain {ctx.gain:g} 1/s, "
        f"dt {ctx.dt:g} s, noise {NOISE_PX:g} px (none in the calibration part)."
    )
    if "static" in s:
        d = s["static"]
        rep.heading("Static targets")
        rep.table(
            ["goal", "final error [mm]", "reached", "n"],
            [
                [
                    m,
                    st.cell(d, f"{m}_error_m", 3, 1000),
                    f"{d[f'{m}_reached_k']}/{d[f'{m}_reached_n']}",
                    str(d[f"{m}_reached_n"]),
                ]
                for m in ("live", "once")
            ],
        )
    if "calibration" in s:
        cal = s["calibration"]
        rep.heading("Calibration sweep")
        rows = []
        for c in cal["cells"].values():
            rows.append(
                [
                    c["level"],
                    f"{c['distance_factor']:g}x ({1000 * c['goal_distance_m']:.0f} mm)",
                    c["method"],
                    st.cell(c, "error_m", 3, 1000),
                    f"{c['reached_k']}/{c['reached_n']}",
                ]
            )
        rep.table(
            ["level (deg:mm or focal)", "goal distance", "goal", "final error [mm]", "reached"],
            rows,
        )
        _calibration_figure(s, rep)
    if "moving" in s:
        rep.heading("Moving target")
        rep.text(
            f"The tool starts at its goal relative to the part's start; RMS error after "
            f"{TRANSIENT_S:g} s, control period {s['moving']['dt']:g} s, {ctx.seeds} seeds."
        )
        rep.table(
            ["motion", "v/g [mm]", "RMS without ff [mm]", "RMS with ff [mm]"],
            [
                [
                    m,
                    f"{1000 * c['predicted_lag_m']:.3g}",
                    st.cell(c, "no_ff_rms_mean_m", 3, 1000),
                    st.cell(c, "ff_rms_mean_m", 3, 1000),
                ]
                for m, c in s["moving"]["motions"].items()
            ],
        )
    if "epipolar" in s:
        ep = s["epipolar"]
        rep.heading(f"Noisy s* every frame ({ep['goal_noise_px']:g} px)")
        rep.table(
            ["law", "s*", "final error [mm]", "jitter [rad/s per cycle]"],
            [
                [
                    LAW_TEXT[law],
                    n,
                    st.cell(e, f"{n}_error_mean_m", 3, 1000),
                    st.cell(e, f"{n}_jitter_mean", 3),
                ]
                for law, e in ep.items()
                if law in EPIPOLAR_LAWS
                for n in ("raw", "corrected")
            ],
        )


def _calibration_figure(s: dict[str, Any], rep: Report) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal = s["calibration"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for method, mk in (("fixed", "s"), ("target", "o")):
        for d in cal["distances"]:
            cs = [
                c
                for c in cal["cells"].values()
                if c["method"] == method and c["distance_factor"] == d
            ]
            xs = list(range(len(cs)))
            ys = [1000 * c.get("error_m", math.nan) for c in cs]
            lo = [1000 * (c.get("error_m_ci95") or [math.nan])[0] for c in cs]
            hi = [1000 * (c.get("error_m_ci95") or [math.nan, math.nan])[1] for c in cs]
            yerr = np.array([np.subtract(ys, lo), np.subtract(hi, ys)])
            ax.errorbar(
                xs, ys, yerr=np.nan_to_num(yerr), marker=mk, capsize=3, label=f"{method}, {d:g}x"
            )
            ax.set_xticks(xs, [c["level"] for c in cs])
    ax.set_yscale("symlog", linthresh=0.1)
    ax.set_xlabel("rig error (deg:mm, or focal %)")
    ax.set_ylabel("final tool-to-target error [mm]")
    ax.legend(fontsize=7)
    rep.figure(
        fig, "calibration.png", "Final tool-to-target error against the rig error (95 % CI)."
    )
    plt.close(fig)


STUDY = declare(
    __name__,
    name="target",
    title="Servo to a tagged target: static, calibration, moving, noisy goal",
    positions=30,
    quick_positions=3,
    trial=run_task,
    options=(
        Option("--seeds", int, 3, "noise seeds per placement / motion", low=1, high=100, quick=1),
        Option("--steps", int, 100, "control cycles per run", low=1, high=100000, quick=60),
        Option(
            "--moving-steps",
            int,
            250,
            "control cycles of a moving run",
            low=1,
            high=100000,
            quick=150,
        ),
        Option("--gain", float, 4.0, "task gain [1/s]", low=1e-3, high=1e3),
        Option("--dt", float, 0.05, "control period [s]", low=1e-4, high=0.5),
        Option(
            "--moving-dt",
            float,
            0.02,
            "control period of the moving part [s] (the goal filter is tuned at 50 Hz)",
            low=1e-4,
            high=0.5,
        ),
        Option(
            "--extrinsic",
            str,
            "0:0,0.5:5,1:10,2:20",
            "extrinsic levels ROT_DEG:TRANS_MM",
            quick="0:0,2:20",
        ),
        Option("--focal", str, "2.5,5", "focal-length error levels [%%]", quick="5"),
        Option(
            "--distances",
            str,
            "1,0.3,0",
            "goal offset factors (1: the robot file's goal)",
            quick="1,0",
        ),
        Option("--draws", int, 10, "random rig draws per level", low=1, high=1000, quick=2),
        Option("--speeds", str, "10,30,60", "line speeds [mm/s]", quick="30"),
        Option("--goal-noise", float, 1.0, "noise on s* every frame [px]", low=0.0, high=50.0),
        Option(
            "--epipolar-runs", int, 20, "seeds of the noisy-goal part", low=1, high=10000, quick=3
        ),
        Option(
            "--calibration-tol", float, CALIBRATION_TOL_M, "tolerance of the calibration claim [m]"
        ),
        Option("--cancel-margin", float, CANCEL_MARGIN_M, "margin of the cancellation effect [m]"),
        Option("--endpoint-tol", float, ENDPOINT_TOL_M, "tolerance of the near goal [m]"),
        Option("--parts", str, list(PARTS), "parts to run", nargs="+", choices=PARTS),
    ),
)

main, build_parser = STUDY.main, STUDY.parser
