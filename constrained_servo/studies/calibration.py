"""Study ``calibration``: mono, stereo and constrained laws when the controller's rig is wrong.

Over rig positions around the robot (as mono-vs-stereo), the controller is given a rig
that is wrong the ways real rigs are: focal lengths off by a few percent (each camera,
random sign), principal points off by a few pixels (random direction), the right camera's
extrinsics off by millimetres or tenths of a degree, or F estimated from N noisy
correspondences (``constrained_servo.vision.estimate_fundamental``) while the cameras are
exact. The world always projects with the true rig (kinematic world).

Two ways of giving the goal: *taught* (s* = the true cameras' images at the goal, plus the
goal noise: the classic "teach by showing", where an image-based law converges to s = s*
whatever its calibration) and *modelled* (s* = the goal points projected through the
controller's believed rig, plus noise: the goal comes from a model, so calibration errors
become 3-D errors). Per condition: the 3-D error at convergence per law, mono / stereo,
|G J| / |J| at the start (0: eq. 9 and eq. 4 coincide) and the difference between the
constrained and stacked laws.

A second part (:mod:`~constrained_servo.studies.calibration_pipeline`) gives s* as the
paper computes it, through a stereo reconstruction with the believed rig, beside the direct
goal, compares stereo with the perturbed and the exact camera's monocular laws, sweeps the
baseline (the Z/b amplification) and runs taught-goal basins under calibration error; the
introduction's "less strict calibration" claim is judged there (``--ratio-margin``).

Verdicts: with a taught goal an image-based law's fixed point is s = s* whatever its
calibration (and the mono and stacked laws never use F), so "stereo beats mono under
calibration errors" is a *check* there (prediction: the exact rig's ratio); with a modelled
goal it is a direction (mono / stereo above 1); "eq. 9 = eq. 4 with the exact rig" is a
check (G J = 0 by construction) and "they differ with an estimated F" needs the mean
|constrained - stacked| beyond ``--margin`` (0.1 mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .._types import FloatArray
from ..exceptions import ConstrainedServoError
from ..geometry.camera import Camera
from ..geometry.epipolar import epipolar_gradient_rows
from ..geometry.stereo import StereoRig
from ..loops.simulation import REACHED_3D_M, REACHED_PX
from . import calibration_pipeline as cp
from . import ci_figures
from . import stats as st
from . import verdicts as vd
from .common import STUDY_DT, STUDY_GAIN, robot
from .framework import (
    CHECK_KIND,
    OWN,
    Claim,
    Context,
    Option,
    declare,
    goal_noise_option,
    steps_option,
)
from .loop import servo
from .mono_vs_stereo import DEFAULT_GEOMETRY
from .report import Report
from .rigs import generate_rigs, perturb_rig
from .trials import outcome_cell, outcome_fractions, outcome_of_run

LAWS = ("left", "right", "stereo", "constrained")
#: Kind -> (label, unit, default levels).
KINDS: dict[str, tuple[str, str, tuple[float, ...]]] = {
    "focal": ("focal length error", "%", (1.0, 2.0, 5.0)),
    "principal": ("principal point error", "px", (2.0, 5.0, 10.0)),
    "translation": ("right-camera translation error", "mm", (1.0, 3.0, 10.0)),
    "rotation": ("right-camera rotation error", "deg", (0.1, 0.3, 1.0)),
    "fundamental": ("F estimated from N correspondences", "N", (8.0, 15.0, 30.0, 60.0, 200.0)),
}
GOALS = ("taught", "modelled")
#: Kinds whose error shrinks as the level grows (more correspondences, a better F).
SHRINKING = ("fundamental",)
#: Half-width of the taught-goal check's band around 1, the ratio of a condition's mono / stereo
#: to the exact rig's on the same positions [fraction].
TAUGHT_CHECK_FRACTION = 0.10
#: Default margin of "constrained = stacked" and of "they differ" [m].
MARGIN_M = 1e-4
#: F estimated from at most this many correspondences: "few" (the reconciling sentence).
FEW_CORRESPONDENCES = 15
#: Where the target-relative case (tool and target seen through the same cameras) is tested.
TARGET_RELATIVE_NOTE = (
    "Here the goal is fixed in the world (taught, direct or reconstructed s*). The "
    "target-relative case, where tool and target are seen through the same cameras "
    "(endpoint closed-loop positioning, Hager 1997), is issue 25's (servoing to an object "
    "the cameras see), which judges the same introduction claim with a target-relative goal."
)
#: Practical margin of "stereo is more accurate than one camera": mono / stereo within
#: 1 ± 0.1 is no difference.
RATIO_MARGIN = 0.1


def largest_error(kind: str, pts: list[dict[str, Any]]) -> dict[str, Any]:
    """The condition of ``pts`` with the largest calibration error: the largest level, or
    for F (level = number of correspondences) the smallest."""
    pick = min if kind in SHRINKING else max
    return pick(pts, key=lambda p: p["level"])


@dataclass(frozen=True)
class CalibrationTask:
    """One rig position, one calibration error, one goal mode, every law."""

    position: int
    robot: str
    rig: StereoRig
    kind: str
    level: float
    goal: str
    seed: int
    """Seed of the goal noise (per position: every condition sees the same s* error)."""
    error_seed: int
    """Seed of the calibration error's signs, directions and correspondences."""
    goal_noise_px: float
    f_noise_px: float
    steps: int


class CalibrationOutcome(NamedTuple):
    """Results of one task."""

    position: int
    kind: str
    level: float
    goal: str
    error_3d_m: dict[str, float]
    gj_ratio: float
    screw_rel_diff: float
    failures: dict[str, str]
    outcome: dict[str, str] | None = None
    """How each law's run ended (:data:`~constrained_servo.studies.trials.OUTCOMES`)."""


def _camera_with_K(cam: Camera, K: FloatArray) -> Camera:
    return Camera(K, cam.world_T_camera, cam.width, cam.height)


def _estimate_fundamental(left: FloatArray, right: FloatArray) -> FloatArray:
    """F (paper convention) from pixel correspondences: the image front end's estimator."""
    try:
        from ..vision import estimate_fundamental
    except ImportError:  # front end not in this tree: OpenCV's 8-point, transposed
        import cv2

        F, _ = cv2.findFundamentalMat(left, right, cv2.FM_8POINT)
        return F.T / np.linalg.norm(F)
    return np.asarray(estimate_fundamental(left, right, method="lmeds"), float)


def believed_rig(
    true: StereoRig,
    kind: str,
    level: float,
    rng: np.random.Generator,
    workspace: FloatArray,
    f_noise_px: float,
) -> StereoRig:
    """The rig the controller believes in for one calibration error.

    Args:
        true: The true rig.
        kind: A key of :data:`KINDS` ('exact' for no error).
        level: Size of the error in the kind's unit.
        rng: Draws signs and directions (and the correspondences for 'fundamental').
        workspace: (3,) centre of the volume correspondences are drawn from [m].
        f_noise_px: Pixel noise on those correspondences [px].
    """
    if kind == "exact":
        return true
    if kind == "focal":
        cams = []
        for cam in (true.left, true.right):
            K = cam.K.copy()
            K[:2, :2] *= 1.0 + rng.choice([-1.0, 1.0]) * level / 100.0
            cams.append(_camera_with_K(cam, K))
        return StereoRig(*cams)
    if kind == "principal":
        cams = []
        for cam in (true.left, true.right):
            K = cam.K.copy()
            a = rng.uniform(0.0, 2 * np.pi)
            K[:2, 2] += level * np.array([np.cos(a), np.sin(a)])
            cams.append(_camera_with_K(cam, K))
        return StereoRig(*cams)
    if kind == "translation":
        return perturb_rig(true, 0.0, level * 1e-3, rng)
    if kind == "rotation":
        return perturb_rig(true, level, 0.0, rng)
    if kind == "fundamental":
        n = int(level)
        for _ in range(20):
            pts = workspace + rng.uniform(-0.15, 0.15, (n, 3))
            pl, pr = true.left.project(pts).pixels, true.right.project(pts).pixels
            pl = pl + rng.normal(0.0, f_noise_px, pl.shape)
            pr = pr + rng.normal(0.0, f_noise_px, pr.shape)
            try:
                return true.with_fundamental(_estimate_fundamental(pl, pr))
            except (ConstrainedServoError, ValueError, TypeError):
                continue
        return true
    raise ValueError(f"unknown calibration kind {kind!r}; valid choices: exact, {', '.join(KINDS)}")


def gj_ratio(ctrl: Any, q: FloatArray, s: FloatArray, s_goal: FloatArray) -> float:
    r"""|G_n J|_F / |J|_F with G (unit rows) at ``s`` and J the controller's at ``q``:
    0 when the constrained and stacked laws coincide [-]."""
    ctrl.kin.update(q)
    J = ctrl.image_jacobian(s, s_goal)
    g = epipolar_gradient_rows(ctrl.F, s)
    gn = g / np.linalg.norm(g, axis=1, keepdims=True)
    m = g.shape[0]
    GJ = np.einsum("mi,mij->mj", gn, J.reshape(m, 4, 6))
    return float(np.linalg.norm(GJ) / np.linalg.norm(J))


def run_calibration(task: CalibrationTask) -> CalibrationOutcome:
    """Servo under every law with the believed rig; the world projects with the true one."""
    from ..controller.controller import StereoServoController
    from ..robot.kinematics import KinematicState

    setup = robot(task.robot)
    rng = np.random.default_rng(task.error_seed)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    goal_pts = kin.points_world(setup.points_tool)
    kin.update(setup.q_start)
    centre = 0.5 * (goal_pts.mean(0) + kin.points_world(setup.points_tool).mean(0))
    wrong = believed_rig(task.rig, task.kind, task.level, rng, centre, task.f_noise_px)
    offset = (
        wrong.features(goal_pts, check=False) - task.rig.features(goal_pts, check=False)
        if task.goal == "modelled"
        else np.zeros(4 * len(goal_pts))
    )
    errors: dict[str, float] = {}
    ends: dict[str, str] = {}
    failures: dict[str, str] = {}
    screws: dict[str, FloatArray] = {}
    gj = float("nan")
    for law in LAWS:
        try:
            ctrl = StereoServoController(
                setup.model,
                setup.tool_frame,
                wrong,
                setup.points_tool,
                law=law,
                gain=STUDY_GAIN,
                dt=STUDY_DT,
                damping=setup.damping,
                q_rest=setup.q_rest,
            )
            tr = servo(
                setup,
                ctrl,
                task.steps,
                true_rig=task.rig,
                goal_noise_px=task.goal_noise_px,
                seed=task.seed,
                goal_transform=lambda s: s + offset,
            )
        except ConstrainedServoError as e:
            failures[law] = f"{type(e).__name__}: {e}"
            continue
        errors[law] = tr.final_error_3d_m
        ends[law] = outcome_of_run(tr)
        screws[law] = tr.screw
        if law == "constrained":
            gj = gj_ratio(ctrl, tr.q[0], tr.features[0], tr.goal_features)
    rel = float("nan")
    if "stereo" in screws and "constrained" in screws:
        a, b = screws["stereo"], screws["constrained"]
        n = min(len(a), len(b))
        rel = float(
            np.mean(
                np.linalg.norm(a[:n] - b[:n], axis=1)
                / np.maximum(np.linalg.norm(a[:n], axis=1), 1e-12)
            )
        )
    return CalibrationOutcome(
        task.position, task.kind, task.level, task.goal, errors, gj, rel, failures, ends
    )


def _levels(ctx: Context) -> dict[str, tuple[float, ...]]:
    lv = {k: v[2] for k, v in KINDS.items()}
    if ctx.quick:
        lv = {k: (v[0], v[-1]) for k, v in lv.items()}
    return lv


def tasks(ctx: Context) -> list[Any]:
    """Every (position, kind, level, goal mode); F estimation only with taught goals
    (its cameras are exact, so a modelled goal is the taught one)."""
    vd.check_band(ctx.margin, "calibration: --margin (equivalence margin)")
    vd.check_band(ctx.ratio_margin, "calibration: --ratio-margin (practical margin)")
    pipe_levels, baselines = pipeline_levels(ctx), pipeline_baselines(ctx)
    conds = [("exact", 0.0)] + [(k, v) for k, lv in _levels(ctx).items() for v in lv]
    if ctx.trials:  # as many positions as --trials needs; the summary reports them
        per_position = sum(
            1
            for kind, _ in conds
            for goal in GOALS
            if not (kind in ("exact", "fundamental") and goal == "modelled")
        )
        ctx.args.positions = -(-ctx.trials // per_position)
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY)
    out: list[Any] = []
    for i, r in enumerate(rigs):
        for ci, (kind, level) in enumerate(conds):
            for goal in GOALS:
                if kind in ("exact", "fundamental") and goal == "modelled":
                    continue
                # the same rig error for both goal modes; the same goal noise for every condition
                out.append(
                    CalibrationTask(
                        i,
                        ctx.robot,
                        r.rig,
                        kind,
                        level,
                        goal,
                        ctx.seed_of(i),
                        ctx.seed_of(i, ci),
                        ctx.goal_noise,
                        ctx.f_noise,
                        ctx.steps,
                    )
                )
    return out + pipeline_tasks(ctx, pipe_levels, baselines) + basin_tasks(ctx, pipe_levels)


def pipeline_levels(ctx: Context) -> dict[str, tuple[float, ...]]:
    """The pipeline part's levels per kind, from ``--rotation-levels`` etc. (checked)."""
    out = {}
    for kind, (_, unit, _, high) in cp.PIPELINE_KINDS.items():
        flag = f"--{kind}-levels"
        out[kind] = cp.parse_list(getattr(ctx, f"{kind}_levels"), flag, unit, high)
    return out


def pipeline_baselines(ctx: Context) -> tuple[float, ...]:
    """``--baselines`` (checked), with the default rig's baseline always among them."""
    b = cp.parse_list(ctx.baselines, "--baselines", "m", cp.MAX_BASELINE_M)
    return tuple(sorted({*b, DEFAULT_GEOMETRY.baseline_m}))


def pipeline_tasks(
    ctx: Context, levels: dict[str, tuple[float, ...]], baselines: tuple[float, ...]
) -> list[cp.PipelineTask]:
    """Per position and baseline: the exact rig, then every (kind, level, goal mode); the
    same right-camera error for both goal modes and every baseline, the same goal noise for
    every condition of a position."""
    n = ctx.pipeline_positions
    if n <= 0:
        return []
    placements = generate_rigs(robot(ctx.robot), n, ctx.seed, DEFAULT_GEOMETRY)
    conds = [("exact", 0.0, "taught")] + [
        (k, v, g) for k, lv in levels.items() for v in lv for g in cp.GOAL_MODES
    ]
    out = []
    for i, pl in enumerate(placements):
        for b in baselines:
            rig = cp.rig_with_baseline(pl, b, DEFAULT_GEOMETRY)
            for ci, (kind, level, goal) in enumerate(conds):
                out.append(
                    cp.PipelineTask(
                        i,
                        ctx.robot,
                        rig,
                        b,
                        kind,
                        level,
                        goal,
                        ctx.seed_of(7, i),
                        ctx.seed_of(7, i, (ci + 1) // 2),
                        ctx.goal_noise,
                        ctx.steps,
                    )
                )
    return out


def basin_tasks(ctx: Context, levels: dict[str, tuple[float, ...]]) -> list[cp.BasinCalTask]:
    """Per start/goal pair (default rig of position 0): the exact rig, every level of every
    kind and its stress level, a taught goal."""
    n = ctx.basin_pairs
    if n <= 0:
        return []
    rig = generate_rigs(robot(ctx.robot), 1, ctx.seed, DEFAULT_GEOMETRY)[0].rig
    conds = [("exact", 0.0)] + [
        (k, v)
        for k, lv in levels.items()
        for v in (
            *lv,
            min(cp.BASIN_STRESS_FACTOR * max(lv), cp.PIPELINE_KINDS[k][3]),
        )
    ]
    conds = list(dict.fromkeys(conds))
    return [
        cp.BasinCalTask(
            j,
            ctx.robot,
            rig,
            kind,
            level,
            ctx.seed_of(8, j),
            ctx.seed_of(8, j, ki),
            cp.BASIN_GOAL_NOISE_PX,
            cp.BASIN_STEPS,
        )
        for j in range(n)
        for ki, (kind, level) in enumerate(conds)
    ]


def run_trial(task: Any) -> Any:
    """Dispatch: :func:`run_calibration`, the pipeline part or the taught basins."""
    if isinstance(task, cp.PipelineTask):
        return cp.run_pipeline(task)
    if isinstance(task, cp.BasinCalTask):
        return cp.run_basin(task)
    return run_calibration(task)


def _group(
    results: list[CalibrationOutcome], kind: str, level: float, goal: str
) -> list[CalibrationOutcome]:
    if kind == "exact":
        return [r for r in results if r.kind == "exact"]
    return sorted(
        (r for r in results if r.kind == kind and r.level == level and r.goal == goal),
        key=lambda r: r.position,
    )


def _errs(group: list[CalibrationOutcome], law: str) -> FloatArray:
    return np.array([r.error_3d_m.get(law, np.nan) for r in group])


def _ratio_to_exact(
    left: FloatArray,
    right: FloatArray,
    stereo: FloatArray,
    left0: FloatArray,
    right0: FloatArray,
    stereo0: FloatArray,
    axis: int = -1,
) -> Any:
    """Mono / stereo of a condition over the exact rig's, on the same positions."""
    return st.mono_ratio(left, right, stereo, axis=axis) / st.mono_ratio(
        left0, right0, stereo0, axis=axis
    )


def _condition(
    group: list[CalibrationOutcome],
    seed: int,
    exact: list[CalibrationOutcome] | None = None,
) -> dict[str, Any]:
    d: dict[str, Any] = {"laws": {}}
    for j, law in enumerate(LAWS):
        d["laws"][law] = st.describe(_errs(group, law), seed + j, prefix="error_3d_m_")
        ran = [r for r in group if law in r.error_3d_m and r.outcome]
        d["laws"][law]["outcomes"] = outcome_fractions(
            [(r.outcome or {})[law] for r in ran], [r.error_3d_m[law] for r in ran], seed + 20 + j
        )
    left, right, stereo = (_errs(group, k) for k in ("left", "right", "stereo"))
    st.with_ci(
        d,
        "ratio_mono_over_stereo",
        st.bootstrap_ci([left, right, stereo], st.mono_ratio, seed + 7, paired=True),
    )
    if exact is not None:  # paired by position: a change of the ratio, not two samples
        by_position = {r.position: r for r in exact}
        pairs = [r for r in group if r.position in by_position]
        base = [by_position[r.position] for r in pairs]
        errs = [_errs(g, k) for g in (pairs, base) for k in ("left", "right", "stereo")]
        st.with_ci(
            d, "ratio_to_exact", st.bootstrap_ci(errs, _ratio_to_exact, seed + 11, paired=True)
        )
    diff = np.abs(_errs(group, "constrained") - stereo)
    st.with_ci(d, "constrained_minus_stacked_abs_m", st.mean_ci(diff, seed + 8))
    st.with_ci(d, "gj_ratio", st.mean_ci([r.gj_ratio for r in group], seed + 9))
    st.with_ci(d, "screw_rel_diff", st.mean_ci([r.screw_rel_diff for r in group], seed + 10))
    d["failures"] = sum(len(r.failures) for r in group)
    d["n"] = int(np.sum(np.isfinite(left) & np.isfinite(right) & np.isfinite(stereo)))
    d["n_pairs"] = int(np.sum(np.isfinite(_errs(group, "constrained")) & np.isfinite(stereo)))
    return d


def summarize(ctx: Context, results: list[Any]) -> dict[str, Any]:
    """Per kind, goal mode and level: per-law error statistics, ratios, G J, law difference;
    the pipeline part (``pipeline``), the taught basins (``basins``) and the "less strict
    calibration" verdicts (``less_strict_calibration``)."""
    pipe = [r for r in results if isinstance(r, cp.PipelineOutcome)]
    basin = [r for r in results if isinstance(r, cp.BasinCalOutcome)]
    results = [r for r in results if isinstance(r, CalibrationOutcome)]
    exact_group = _group(results, "exact", 0.0, "taught")
    exact = _condition(exact_group, ctx.seed)
    kinds: dict[str, Any] = {}
    for ki, (kind, levels) in enumerate(_levels(ctx).items()):
        kinds[kind] = {"label": KINDS[kind][0], "unit": KINDS[kind][1], "goals": {}}
        for goal in GOALS:
            if kind == "fundamental" and goal == "modelled":
                continue
            pts = []
            for li, lv in enumerate(levels):
                c = _condition(
                    _group(results, kind, lv, goal), ctx.seed + 100 * ki + 11 * li, exact_group
                )
                c["level"] = lv
                pts.append(c)
            kinds[kind]["goals"][goal] = pts
    sentences = _sentences(exact, kinds, results, ctx.seed, ctx.margin)
    s = {
        "goal_noise_px": ctx.goal_noise,
        "f_noise_px": ctx.f_noise,
        "steps_max": ctx.steps,
        "equivalence_margin_m": ctx.margin,
        "rig_geometry": DEFAULT_GEOMETRY.describe(),
        "exact": exact,
        "kinds": kinds,
        "sentences": sentences,
    }
    sentences["few_correspondences"] = few_correspondences_sentence(s)
    if pipe:
        p = cp.summarize_pipeline(
            pipe,
            pipeline_levels(ctx),
            pipeline_baselines(ctx),
            DEFAULT_GEOMETRY.baseline_m,
            ctx.seed + 5000,
        )
        p["positions"] = ctx.pipeline_positions
        s["pipeline"] = p
        s["ratio_margin"] = ctx.ratio_margin
        s["less_strict_calibration"] = {
            goal: dict(cp.less_strict_ruling(p, goal, ctx.ratio_margin)._asdict())
            for goal in cp.GOAL_MODES
        }
        sentences["z_over_b"] = cp.zb_sentence(p)
    if basin:
        s["basins"] = cp.summarize_basins(basin, ctx.seed + 6000)
    return s


def few_correspondences_sentence(s: dict[str, Any]) -> str:
    """Why the laws differ here by more than the constrained-vs-stacked study's bound."""
    f = s["kinds"].get("fundamental", {}).get("goals", {}).get("taught", [])
    few = [p for p in f if p["level"] <= FEW_CORRESPONDENCES] or f[:1]
    if not few:
        return ""
    lv = sorted(p["level"] for p in few)
    d = [1e3 * p["constrained_minus_stacked_abs_m"] for p in few]
    g = [p["gj_ratio"] for p in few]

    def span(x: list[float], fmt: str) -> str:
        return f"{min(x):{fmt}}-{max(x):{fmt}}" if len(x) > 1 else f"{x[0]:{fmt}}"

    return (
        f"With F estimated from {span(lv, 'g')} correspondences the constrained and stacked "
        f"laws differ by {span(d, '.2g')} mm on average (|G J|/|J| = {span(g, '.2g')}, "
        f"exact rig {s['exact']['gj_ratio']:.1g}): the controller's J is the exact cameras' "
        "Jacobian and is not consistent with the estimated F, so G J != 0; the "
        "constrained-vs-stacked study's sub-millimetre bound holds with an exact model "
        "Jacobian, where G J = 0 up to the measurement noise."
    )


def _sentences(
    exact: dict[str, Any],
    kinds: dict[str, Any],
    results: list[CalibrationOutcome],
    seed: int,
    margin: float = MARGIN_M,
) -> dict[str, str]:
    out: dict[str, str] = {}
    for kind, k in kinds.items():
        for goal, pts in k["goals"].items():
            top = largest_error(kind, pts)
            lv = top["level"]
            grp = _group(results, kind, lv, goal)
            ex = _group(results, "exact", 0.0, "taught")
            stereo = _errs(grp, "stereo")
            mono = (_errs(grp, "left") + _errs(grp, "right")) / 2
            name = f"{k['label']} {lv:g} {k['unit']}, {goal} goal"
            v1 = st.compare_sentence(
                "stereo",
                "mono (mean of left and right)",
                st.Interval(
                    1 / top["ratio_mono_over_stereo"],
                    1 / top["ratio_mono_over_stereo_ci95"][1],
                    1 / top["ratio_mono_over_stereo_ci95"][0],
                ),
                "3-D error",
                ratio=True,
            )
            ex_by_pos = {r.position: r.error_3d_m.get("stereo", np.nan) for r in ex}
            base = np.array([ex_by_pos.get(r.position, np.nan) for r in grp])
            v2 = st.compare_sentence(
                "the miscalibrated stereo law",
                "the exact one",
                st.difference_ci(stereo, base, seed),
                "3-D error",
                scale=1e3,
                unit="mm",
            )
            ec = _errs(grp, "constrained")
            v3 = vd.equality_verdict(
                ec - stereo,
                margin,
                st.difference_ci(ec, stereo, seed + 1),
                digits=2,
                scale=1e3,
                unit="mm",
            )
            out[f"{kind}/{goal}"] = (
                f"{name}: {v1.sentence} {v2.sentence} Constrained - "
                f"stacked 3-D error: {v3.evidence}."
            )
            del mono
    return out


def figure_laws(kind: str) -> tuple[str, ...]:
    """The laws the 3-D error figure plots for a kind of calibration error: both monocular
    laws (an error of the right camera moves the right law, not the left), stereo and
    constrained; for an estimated F only stereo and constrained (no monocular law uses F)."""
    if kind == "fundamental":
        return ("stereo", "constrained")
    return ("left", "right", "stereo", "constrained")


def report(ctx: Context, s: dict[str, Any], results: list[Any], rep: Report) -> None:
    """Tables per kind, the figures and the computed sentences."""
    rep.text(
        f"{s['positions']} rig positions ({s['rig_geometry']}); goal noise "
        f"{s['goal_noise_px']:g} px; correspondences for F with {s['f_noise_px']:g} px noise in "
        f"a 0.3 m cube around the workspace. Each cell: mean over positions with its 95 % "
        "bootstrap interval. *Taught* goal: s* is what the true cameras saw at the goal; "
        "*modelled* goal: s* is the goal projected through the controller's (wrong) rig."
    )
    ex = s["exact"]
    rep.heading("Exact rig (control)")
    rep.table(
        ["law", "mean 3-D error [mm]", "95 % CI [mm]"],
        [
            [
                law,
                1e3 * ex["laws"][law]["error_3d_m_mean"],
                _ci_mm(ex["laws"][law]["error_3d_m_mean_ci95"]),
            ]
            for law in LAWS
        ],
        3,
    )
    rep.text(
        f"|G J| / |J| = {ex['gj_ratio']:.2g}; constrained - stacked |delta| = "
        f"{1e3 * ex['constrained_minus_stacked_abs_m']:.2g} mm (noiseless measurements, exact "
        "rig: the laws coincide)."
    )
    panels: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
    gj_panels: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
    for kind, k in s["kinds"].items():
        rep.heading(f"{k['label']} [{k['unit']}]")
        rows = []
        for goal, pts in k["goals"].items():
            for p in pts:
                rows.append(
                    [goal, p["level"]]
                    + [
                        f"{1e3 * p['laws'][law]['error_3d_m_mean']:.3g} "
                        f"{_ci_mm(p['laws'][law]['error_3d_m_mean_ci95'])}"
                        for law in LAWS
                    ]
                    + [
                        f"{p['ratio_mono_over_stereo']:.3g} "
                        f"[{p['ratio_mono_over_stereo_ci95'][0]:.3g}, "
                        f"{p['ratio_mono_over_stereo_ci95'][1]:.3g}]",
                        f"{p['gj_ratio']:.2g}",
                        f"{1e3 * p['constrained_minus_stacked_abs_m']:.2g}",
                    ]
                )
                for law in figure_laws(kind):
                    L = p["laws"][law]
                    panels.setdefault(k["label"], {}).setdefault(f"{law}, {goal}", []).append(
                        (
                            p["level"],
                            1e3 * L["error_3d_m_mean"],
                            1e3 * L["error_3d_m_mean_ci95"][0],
                            1e3 * L["error_3d_m_mean_ci95"][1],
                        )
                    )
                gj_panels.setdefault(k["label"], {}).setdefault(f"|GJ|/|J|, {goal}", []).append(
                    (p["level"], p["gj_ratio"], *p["gj_ratio_ci95"])
                )
                gj_panels[k["label"]].setdefault(f"|c - s| / |s| screw, {goal}", []).append(
                    (p["level"], p["screw_rel_diff"], *p["screw_rel_diff_ci95"])
                )
        rep.table(
            ["goal", f"level [{k['unit']}]"]
            + [f"{law} [mm]" for law in LAWS]
            + ["mono / stereo", "|GJ|/|J|", "|constrained - stacked| [mm]"],
            rows,
            3,
        )
        ends = [
            [goal, p["level"], *(outcome_cell(p["laws"][law]["outcomes"]) for law in LAWS)]
            for goal, pts in k["goals"].items()
            for p in pts
            if all("outcomes" in p["laws"][law] for law in LAWS)
        ]
        if ends:
            rep.table(
                ["goal", f"level [{k['unit']}]"]
                + [f"{law}: reached / stalled / settled elsewhere / unsettled" for law in LAWS],
                ends,
            )
            rep.text(
                f"How each run ended (reached: final 3-D error <= {1e3 * REACHED_3D_M:g} "
                f"mm and RMS image error <= {REACHED_PX:g} px; stalled: the controller's "
                "stall report; settled elsewhere: at rest, neither; unsettled: still "
                "moving at the cap), with the reached runs' mean 3-D error; the errors "
                "above are those of all runs."
            )
        for goal in k["goals"]:
            rep.text(s["sentences"][f"{kind}/{goal}"])
        if kind == "fundamental" and s["sentences"].get("few_correspondences"):
            rep.text(s["sentences"]["few_correspondences"])
    xl = {k["label"]: f"{k['label']} [{k['unit']}]" for k in s["kinds"].values()}
    rep.figure(
        ci_figures.curves_with_ci(
            panels,
            xl,
            "3-D error at convergence [mm]",
            "3-D error against calibration error",
            logy=True,
        ),
        "calibration_error_3d.png",
        "3-D error at convergence against each calibration error, per law. Look at how "
        "fast each law's error grows with the error level, and where stereo crosses mono",
    )
    rep.figure(
        ci_figures.curves_with_ci(
            gj_panels, xl, "[-]", "Where eq. 9 departs from eq. 4", logy=True
        ),
        "calibration_gj.png",
        "|G J| / |J| at the start and the mean relative screw difference "
        "between the constrained and stacked laws: the laws differ only where |G J| / |J| "
        "leaves zero (an F not consistent with J)",
    )
    report_pipeline(s, rep)


def report_pipeline(s: dict[str, Any], rep: Report) -> None:
    """The pipeline part: per kind, level, baseline and goal mode the three laws, both ratios
    and the goal's errors; the Z/b sentence, the verdicts, the basins and two figures."""
    p = s.get("pipeline")
    if p:
        rep.heading("The paper's goal pipeline: s* reconstructed by the believed rig")
        rep.text(
            f"{p['positions']} rig positions; the believed rig's {p['perturbed_camera']} "
            f"camera is wrong, the {p['other_camera']} one exact; rigs of baseline "
            f"{', '.join(f'{b:g}' for b in p['baselines_m'])} m placed symmetrically about "
            "the default's centre (same viewpoint and aim point). *reconstructed*: s* = the "
            "goal triangulated with the believed rig from the true goal images (plus the goal "
            "noise), projected through the believed rig (the paper's pipeline, its ref. [6]); "
            "*direct*: the true goal points projected through the believed rig. perturbed / "
            "stereo and other / stereo: ratios of mean 3-D errors (paired bootstrap)."
        )
        rep.table(
            ["baseline [m]", "left [mm]", "right [mm]", "stereo [mm]"],
            [
                [b, *(_law_mm(c, law) for law in cp.PIPELINE_LAWS)]
                for b, c in ((float(b), c) for b, c in p["exact"].items())
            ],
        )
        rep.text("Exact rig (taught goal) per baseline.")
        rows = []
        panels: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
        for kind, k in p["kinds"].items():
            for c in k["conditions"]:
                pred = c["goal_depth_predicted_abs_m"]
                rows.append(
                    [
                        kind,
                        f"{c['level']:g} {k['unit']}",
                        c["baseline_m"],
                        c["goal"],
                        *(_law_mm(c, law) for law in cp.PIPELINE_LAWS),
                        _ratio_cell(c, "ratio_perturbed_over_stereo"),
                        _ratio_cell(c, "ratio_other_over_stereo"),
                        f"{c['goal_shift_px']:.3g}",
                        f"{1e3 * c['goal_depth_along_sight_abs_m']:.3g}",
                        "-" if pred is None else f"{1e3 * pred:.3g}",
                    ]
                )
                if c["level"] == max(k["levels"]):
                    for law in cp.PIPELINE_LAWS:
                        L = c["laws"][law]
                        panels.setdefault(
                            f"{k['label']} {c['level']:g} {k['unit']}", {}
                        ).setdefault(f"{law}, {c['goal']}", []).append(
                            (
                                c["baseline_m"],
                                1e3 * L["error_3d_m_mean"],
                                1e3 * L["error_3d_m_mean_ci95"][0],
                                1e3 * L["error_3d_m_mean_ci95"][1],
                            )
                        )
        rep.table(
            [
                "kind",
                "level",
                "baseline [m]",
                "goal",
                "left (other) [mm]",
                "right (perturbed) [mm]",
                "stereo [mm]",
                "perturbed / stereo",
                "other / stereo",
                "s* - true images RMS [px]",
                "goal depth error [mm]",
                "first order [mm]",
            ],
            rows,
        )
        if s["sentences"].get("z_over_b"):
            rep.text(s["sentences"]["z_over_b"])
        for goal, r in s.get("less_strict_calibration", {}).items():
            rep.text(
                f"'Less strict calibration' ({goal} goal, margin +-{s['ratio_margin']:g}): "
                f"**{r['verdict']}**: {r['evidence']}."
            )
        rep.text(TARGET_RELATIVE_NOTE)
        rep.figure(
            ci_figures.curves_with_ci(
                panels,
                {k: "baseline [m]" for k in panels},
                "3-D error at convergence [mm]",
                "3-D error against the baseline, largest calibration error",
                logy=True,
            ),
            "calibration_baseline.png",
            "3-D error of each law against the baseline, direct and reconstructed goals",
        )
    b = s.get("basins")
    if b:
        rep.heading(f"Taught-goal basins under calibration error ({b['level']})")
        rows = []
        bp: dict[str, dict[str, list[tuple[float, float, float, float]]]] = {}
        for x, d in enumerate(b["kinds"].values()):
            row: list[Any] = [
                x,
                d["kind"] + (" (stress)" if d["stress"] else ""),
                f"{d['level']:g}",
                d["pairs"],
            ]
            for law in cp.PIPELINE_LAWS:
                L = d["laws"][law]
                row.append(
                    f"{L['reached']:.2f} [{L['reached_ci95'][0]:.2f}, {L['reached_ci95'][1]:.2f}]"
                    f"; {L['straightness']:.3f}; {1e3 * L['error_3d_m']:.3g} mm"
                )
                bp.setdefault("reached fraction", {}).setdefault(law, []).append(
                    (float(x), L["reached"], L["reached_ci95"][0], L["reached_ci95"][1])
                )
                bp.setdefault("path straightness", {}).setdefault(law, []).append(
                    (float(x), L["straightness"], *_pair(L["straightness_ci95"]))
                )
            if "reached_stereo_minus_perturbed" in d:
                lo, hi = d["reached_stereo_minus_perturbed_ci95"]
                row.append(
                    f"{d['reached_stereo_minus_perturbed']:+.2f} [{lo:+.2f}, {hi:+.2f}], "
                    f"McNemar p = {d['mcnemar_p']:.2g}"
                )
            else:
                row.append("-")
            rows.append(row)
        rep.table(
            ["#", "error", "level", "pairs"]
            + [f"{law}: reached [Wilson]; straightness; final error" for law in cp.PIPELINE_LAWS]
            + ["reached: stereo - perturbed (paired)"],
            rows,
        )
        rep.text(
            "Start/goal pairs drawn as in the basins study (the same pairs for every error); "
            "taught goal (s* = the true goal images, noiseless: reached is converged); "
            "straightness: chord over path length of each control point's 3-D path, averaged "
            "(1: straight)."
        )
        rep.figure(
            ci_figures.curves_with_ci(
                bp,
                {k: "calibration error (# in the table)" for k in bp},
                "[-]",
                "Taught-goal basins under calibration error",
                interval="Wilson interval / bootstrap CI",
            ),
            "calibration_basins.png",
            "Reached fraction (Wilson) and path straightness (bootstrap) per calibration error",
        )


def _pair(ci: list[float]) -> tuple[float, float]:
    return float(ci[0]), float(ci[1])


def _law_mm(c: dict[str, Any], law: str) -> str:
    L = c["laws"][law]
    return f"{1e3 * L['error_3d_m_mean']:.3g} {_ci_mm(L['error_3d_m_mean_ci95'])}"


def _ratio_cell(c: dict[str, Any], key: str) -> str:
    lo, hi = c[key + "_ci95"]
    return f"{c[key]:.3g} [{lo:.3g}, {hi:.3g}]"


def _ci_mm(ci: list[float]) -> str:
    return f"[{1e3 * ci[0]:.3g}, {1e3 * ci[1]:.3g}]"


def claims(s: dict[str, Any]) -> list[Claim]:
    """Stereo against mono under calibration errors (taught: a check; modelled: a direction);
    eq. 9 against eq. 4 (exact rig: a check; estimated F: an effect beyond the margin)."""
    ex, kinds, margin = s["exact"], s["kinds"], s["equivalence_margin_m"]

    def ratio(p: dict[str, Any]) -> st.Interval:
        return st.Interval(p["ratio_mono_over_stereo"], *p["ratio_mono_over_stereo_ci95"])

    def worst(goal: str) -> list[tuple[str, dict[str, Any]]]:
        out = []
        for kind, k in kinds.items():
            if goal in k["goals"]:
                p = largest_error(kind, k["goals"][goal])
                out.append((f"{kind} {p['level']:g} {k['unit']}", p))
        return out

    band = vd.relative_band(1.0, TAUGHT_CHECK_FRACTION)

    def to_exact(p: dict[str, Any]) -> st.Interval:
        if "ratio_to_exact" not in p:  # a summary from before the paired check
            return st.Interval(float("nan"), float("nan"), float("nan"))
        return st.Interval(p["ratio_to_exact"], *p["ratio_to_exact_ci95"])

    taught = vd.combine(
        [
            (
                name,
                vd.check_verdict(
                    to_exact(p),
                    1.0,
                    band,
                    "mono / stereo over the exact rig's, paired by position",
                    n=p.get("n"),
                    digits=3,
                ),
            )
            for name, p in worst("taught")
        ]
    )
    modelled = vd.combine(
        [
            (
                name,
                vd.direction_verdict(
                    ratio(p), 1.0, +1, "mono / stereo", margin=RATIO_MARGIN, n=p.get("n"), digits=3
                ),
            )
            for name, p in worst("modelled")
        ]
    )
    out = [
        Claim.ruled(
            "Stereo is more accurate in 3-D than one camera, also with calibration "
            "errors: goals taught by showing (the paper's setting; a check)",
            taught,
            "with a taught goal an image-based law converges to s = s* whatever its "
            "calibration, and the mono and stacked laws never use F: the ratio is the "
            f"exact rig's ({ratio(ex).text(3)}) by construction, not a finding",
            kind=CHECK_KIND,
            section="1 (less strict calibration)",
            figure="calibration_error_3d.png",
            why="a taught goal: an image-based law converges to s = s* whatever its "
            "calibration; the ratio is the exact rig's",
        ),
        Claim.ruled(
            "Stereo is more accurate in 3-D than one camera, also with calibration "
            "errors: goals from a model of the goal (not the paper's setting)",
            modelled,
            "largest error of each kind",
            kind=OWN,
            section="1 (less strict calibration)",
            figure="calibration_error_3d.png",
        ),
    ]
    exact_diff = st.Interval(
        ex["constrained_minus_stacked_abs_m"], *ex["constrained_minus_stacked_abs_m_ci95"]
    )
    out.append(
        Claim.ruled(
            "Eq. 9 and eq. 4 coincide when the features come from real rigid points seen by the "
            "modelled rig (G J = 0; a check)",
            vd.check_verdict(
                exact_diff,
                0.0,
                vd.Band(0.0, margin),
                "G J = 0 by construction",
                n=ex.get("n_pairs"),
                digits=2,
                scale=1e3,
                unit="mm",
            ),
            f"mean |constrained - stacked| 3-D error, exact rig; |GJ|/|J| = {ex['gj_ratio']:.2g}",
            kind=CHECK_KIND,
            section="eqs. 4, 9",
            figure="calibration_gj.png",
            why="G J = 0 by construction with the exact rig",
        )
    )
    f = kinds.get("fundamental", {}).get("goals", {}).get("taught", [])
    if f:
        p = largest_error("fundamental", f)
        iv = st.Interval(
            p["constrained_minus_stacked_abs_m"], *p["constrained_minus_stacked_abs_m_ci95"]
        )
        r = vd.direction_verdict(
            iv,
            0.0,
            +1,
            "mean |constrained - stacked| 3-D error",
            margin=margin,
            n=p.get("n_pairs"),
            digits=2,
            scale=1e3,
            unit="mm",
        )
        out.append(
            Claim.ruled(
                "Eq. 9 and eq. 4 differ when F is not consistent with J (F estimated from few "
                f"correspondences, beyond {1e3 * margin:g} mm)",
                r,
                f"F from N = {p['level']:g} correspondences, |GJ|/|J| = {p['gj_ratio']:.2g} "
                f"(exact rig {ex['gj_ratio']:.2g})",
                kind=OWN,
                section="eqs. 4, 9",
                figure="calibration_gj.png",
            )
        )
    for goal, text in (
        ("reconstructed", "s* reconstructed by the believed rig, the paper's pipeline"),
        ("direct", "s* from a 3-D model of the goal"),
    ):
        r = s.get("less_strict_calibration", {}).get(goal)
        if r:
            out.append(
                Claim.ruled(
                    "Stereo requires less strict camera calibration than one camera "
                    f"(introduction): {text}, against the perturbed camera's law",
                    vd.Ruling(**r),
                    f"largest error of each kind, baseline {s['pipeline']['default_baseline_m']:g}"
                    f" m, margin +-{s['ratio_margin']:g}",
                )
            )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    k = s["kinds"]
    parts = []
    for kind in ("focal", "rotation"):
        if kind in k:
            p = largest_error(kind, k[kind]["goals"]["modelled"])
            parts.append(
                f"{kind} {p['level']:g} {k[kind]['unit']} modelled: stereo "
                f"{1e3 * p['laws']['stereo']['error_3d_m_mean']:.2f} mm, mono/stereo "
                f"{p['ratio_mono_over_stereo']:.2f}"
            )
    for goal, r in s.get("less_strict_calibration", {}).items():
        parts.append(f"less strict calibration ({goal} goal): {r['verdict']}")
    return "; ".join(parts)


STUDY = declare(
    __name__,
    name="calibration",
    title="Calibration errors: mono, stereo and constrained laws with a wrong rig",
    positions=40,
    quick_positions=3,
    options=(
        goal_noise_option(),
        Option(
            "--f-noise",
            float,
            0.5,
            "pixel noise on the correspondences F is estimated from [px]",
            low=0.0,
            high=20.0,
        ),
        steps_option(60, 40),
        Option(
            "--margin",
            float,
            MARGIN_M,
            "margin of 'eq. 9 = eq. 4' and of 'they differ' [m]",
            high=1.0,
        ),
        Option(
            "--ratio-margin",
            float,
            cp.RATIO_MARGIN,
            "practical margin of 'stereo needs less strict calibration': perturbed mono / "
            "stereo within 1 +- this is no difference [-]",
            high=10.0,
        ),
        *(
            Option(
                f"--{kind}-levels",
                str,
                ",".join(f"{v:g}" for v in lv),
                f"pipeline part: {label} levels, comma-separated [{unit.replace('%', '%%')}]",
                quick=f"{max(lv):g}",
            )
            for kind, (label, unit, lv, _) in cp.PIPELINE_KINDS.items()
        ),
        Option(
            "--baselines",
            str,
            ",".join(f"{b:g}" for b in cp.BASELINES_M),
            "pipeline part: rig baselines, comma-separated (the default rig's "
            f"{DEFAULT_GEOMETRY.baseline_m:g} m always included) [m]",
            quick="0.15,0.6",
        ),
        Option(
            "--pipeline-positions",
            int,
            12,
            "pipeline part: rig positions (0 skips the part)",
            low=0,
            high=10000,
            quick=2,
        ),
        Option(
            "--basin-pairs",
            int,
            20,
            "taught basins under calibration error: start/goal pairs (0 skips them)",
            low=0,
            high=10000,
            quick=2,
        ),
        Option(
            "--trials",
            int,
            0,
            "at least this many trials: sets the number of positions (0: --positions decides)",
            low=0,
            high=10**7,
        ),
    ),
    trial=run_trial,
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
