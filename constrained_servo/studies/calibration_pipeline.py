"""The calibration study's second part: the paper's goal pipeline, the baseline, taught basins.

The paper's s* is "computed" through a stereo reconstruction of the goal (its ref. [6]): the
goal points are triangulated with the rig the controller believes in, from the images the
*true* cameras took at the goal, and projected back through the believed rig. Here the
believed rig has one camera wrong (the right one: rotated, shifted or with a wrong focal
length; the left camera exact), so each monocular law can be compared with stereo twice: the
*perturbed* camera's law (right) and the *other* camera's (left). Goal modes:

- ``direct``: s* = the true goal points projected through the believed rig (a goal known in
  3-D, as the study's "modelled" goal);
- ``reconstructed``: s* = believed.features(believed.triangulate(true goal images + noise)).

The rig's baseline is swept (rigs placed symmetrically about the default's centre, same
viewpoints and aim points), which shows the Z/b amplification: a right-camera shift delta
along the baseline moves the triangulated depth by delta Z / b to first order.

Basins under calibration error: start/goal pairs drawn as in the basins study
(:func:`~constrained_servo.studies.basins.draw_pair`), a taught goal (s* = the true goal
images), the believed rig off by each level of each kind and by a stress level
(:data:`BASIN_STRESS_FACTOR` times the largest, capped at the kind's maximum); per law the
fraction of runs that reached the goal (Wilson interval; noiseless, so reaching is
converging), the path's straightness (chord over path length of each control point's 3-D
path, averaged) and the final 3-D error.

The introduction's "less strict calibration" claim is judged on the ratio perturbed-camera
mono / stereo 3-D error at the largest level of each kind, default baseline: a direction
above 1 beyond ``--ratio-margin``; ``contradicted`` when stereo is worse than the perturbed
camera beyond the margin.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import ConstrainedServoError, InvalidInputError
from ..geometry.camera import Camera
from ..geometry.stereo import StereoRig
from . import stats as st
from . import verdicts as vd
from .common import STUDY_DT, STUDY_GAIN, robot
from .rigs import RigGeometry, RigPlacement, perturb_rig, rig_at
from .trials import outcome_of_run

FloatArray = NDArray[np.float64]
#: Laws of the pipeline part: the two monocular laws and stereo (stacked).
PIPELINE_LAWS = ("left", "right", "stereo")
#: The camera the believed rig gets wrong, and the exact one.
PERTURBED, OTHER = "right", "left"
#: Kind -> (label, unit, default levels, largest valid level). The right camera only.
PIPELINE_KINDS: dict[str, tuple[str, str, tuple[float, ...], float]] = {
    "rotation": ("right-camera rotation error", "deg", (0.3, 1.0), 10.0),
    "translation": ("right-camera translation error", "mm", (3.0, 10.0), 100.0),
    "focal": ("right-camera focal length error", "%", (2.0, 5.0), 50.0),
}
GOAL_MODES = ("direct", "reconstructed")
#: Baselines swept [m]: symmetric about the default 0.15 m (factors 1/2, 1, 2, 4).
BASELINES_M = (0.075, 0.15, 0.3, 0.6)
MAX_BASELINE_M = 2.0
#: Practical margin of "stereo is less sensitive to calibration than one camera": perturbed
#: mono / stereo within 1 +- 0.1 is no difference (as the study's RATIO_MARGIN).
RATIO_MARGIN = 0.1
#: Basins: the displacement of the start from the goal (a basins-study level) and the cap.
BASIN_LEVEL = ("rz", 90.0)
BASIN_STEPS = 150
#: Basins also run each kind at this multiple of its largest level (capped at the kind's
#: valid maximum): where a taught goal's convergence could break.
BASIN_STRESS_FACTOR = 10.0
#: Basins run noiselessly (as the basins study): "reached" is then convergence, not accuracy.
BASIN_GOAL_NOISE_PX = 0.0
BASIN_ATTEMPTS = 60
#: Tolerance of the first-order Z/b prediction of the goal's depth error [fraction].
ZB_TOLERANCE = 0.05


def parse_list(
    text: str, name: str, unit: str, high: float, *, allow_empty: bool = False
) -> tuple[float, ...]:
    """``'0.3,1'`` -> (0.3, 1.0): comma-separated values in (0, ``high``].

    Raises:
        InvalidInputError: (one line, naming the option) a list that does not parse, a value
            that is not positive and finite or above ``high``, a repeated value.
    """
    parts = [p.strip() for p in str(text).split(",") if p.strip()]
    if not parts and allow_empty:
        return ()
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if not vals:
        raise InvalidInputError(
            f"calibration: {name}: {text!r} does not parse: give comma-separated numbers "
            f"[{unit}], e.g. 1,2"
        )
    for v in vals:
        if not (math.isfinite(v) and 0.0 < v <= high):
            raise InvalidInputError(
                f"calibration: {name}: {v:g} {unit} is outside (0, {high:g}] {unit}"
            )
    if len(set(vals)) != len(vals):
        raise InvalidInputError(f"calibration: {name}: repeated value in {text!r}")
    return tuple(sorted(vals))


def right_camera_error(
    rig: StereoRig, kind: str, level: float, rng: np.random.Generator
) -> StereoRig:
    """The believed rig: the right camera off by ``level`` of ``kind`` (rotation [deg] about
    and translation [mm] along a random direction, by :func:`~.rigs.perturb_rig`; focal
    length [%], random sign), the left camera exact; 'exact' returns ``rig``."""
    if kind == "exact":
        return rig
    if kind == "rotation":
        return perturb_rig(rig, level, 0.0, rng)
    if kind == "translation":
        return perturb_rig(rig, 0.0, 1e-3 * level, rng)
    if kind == "focal":
        cam = rig.right
        K = cam.K.copy()
        K[:2, :2] *= 1.0 + rng.choice([-1.0, 1.0]) * level / 100.0
        return StereoRig(rig.left, Camera(K, cam.world_T_camera, cam.width, cam.height))
    raise InvalidInputError(
        f"unknown pipeline kind {kind!r}; valid choices: exact, {', '.join(PIPELINE_KINDS)}"
    )


def reconstructed_goal(believed: StereoRig, s_images: FloatArray) -> FloatArray:
    """The paper's s*: the goal points triangulated with the believed rig from the images
    ``s_images`` (4 m,) [px], projected back through the believed rig (4 m,) [px]."""
    X = believed.triangulate(s_images)
    return np.asarray(believed.features(X, check=False), dtype=float)


class GoalDepthError(NamedTuple):
    """The reconstructed goal's error and its first-order prediction."""

    error_m: float
    """Mean distance of the triangulated goal points to the true ones [m]."""
    along_sight_m: float
    """Mean signed error along the line of sight from the rig centre [m]."""
    predicted_m: float
    """First order for a shift delta of the right camera (NaN for other kinds): per point
    (delta . x) Z / b + (delta . u) / 2 along the line of sight u from the rig centre, x
    the unit baseline (left to right), Z the point's distance to the rig centre, averaged
    [m]: the component along the baseline amplified by Z / b, the one along the line of sight
    halved, the one across the epipolar plane second order."""


def goal_depth_error(
    true: StereoRig, believed: StereoRig, goal_points: FloatArray, kind: str
) -> GoalDepthError:
    """How far the believed rig's triangulation of the true goal images puts the goal."""
    X = believed.triangulate(true.features(goal_points, check=False))
    centre = 0.5 * (true.left.center + true.right.center)
    sight = goal_points - centre
    Z = np.linalg.norm(sight, axis=1)
    along = np.einsum("ij,ij->i", X - goal_points, sight / Z[:, None])
    pred = math.nan
    if kind == "translation":
        b = true.baseline
        x = (true.right.center - true.left.center) / b
        delta = believed.right.center - true.right.center
        pred = float(np.mean((delta @ x) * Z / b + 0.5 * (sight / Z[:, None]) @ delta))
    return GoalDepthError(
        float(np.linalg.norm(X - goal_points, axis=1).mean()), float(along.mean()), pred
    )


def rig_with_baseline(
    placement: RigPlacement, baseline_m: float, geometry: RigGeometry
) -> StereoRig:
    """The placement's rig with another baseline: same centre, viewpoint and aim point."""
    return rig_at(
        placement.target,
        geometry.distance_m,
        baseline_m,
        placement.azimuth_deg,
        placement.elevation_deg,
        geometry,
    )


@dataclass(frozen=True)
class PipelineTask:
    """One rig position and baseline, one right-camera error, one goal mode, every law."""

    position: int
    robot: str
    rig: StereoRig
    baseline_m: float
    kind: str
    level: float
    goal: str
    seed: int
    error_seed: int
    goal_noise_px: float
    steps: int


class PipelineOutcome(NamedTuple):
    """Results of one :class:`PipelineTask`."""

    position: int
    baseline_m: float
    kind: str
    level: float
    goal: str
    error_3d_m: dict[str, float]
    goal_shift_px: float
    """RMS of s* - the true goal images (noiseless) [px]."""
    depth: GoalDepthError
    failures: dict[str, str]


def _controller(setup: Any, rig: StereoRig, law: str) -> Any:
    from ..controller.controller import StereoServoController

    return StereoServoController(
        setup.model,
        setup.tool_frame,
        rig,
        setup.points_tool,
        law=law,
        gain=STUDY_GAIN,
        dt=STUDY_DT,
        damping=setup.damping,
        q_rest=setup.q_rest,
    )


def goal_map(
    true: StereoRig, believed: StereoRig, goal_points: FloatArray, goal: str
) -> Callable[[FloatArray], FloatArray]:
    """s* from the (noisy) true goal images, per goal mode."""
    if goal == "reconstructed":
        return lambda s: reconstructed_goal(believed, s)
    if goal == "direct":
        off = believed.features(goal_points, check=False) - true.features(goal_points, check=False)
        return lambda s: s + off
    if goal == "taught":
        return lambda s: s
    raise InvalidInputError(f"unknown goal mode {goal!r}; valid: taught, {', '.join(GOAL_MODES)}")


def run_pipeline(task: PipelineTask) -> PipelineOutcome:
    """Servo under every pipeline law with the believed rig; the world projects with the true."""
    from ..loops.simulation import rms_pixel_error
    from ..robot.kinematics import KinematicState
    from .loop import servo

    setup = robot(task.robot)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    goal_pts = kin.points_world(setup.points_tool)
    wrong = right_camera_error(
        task.rig, task.kind, task.level, np.random.default_rng(task.error_seed)
    )
    gmap = goal_map(task.rig, wrong, goal_pts, task.goal)
    s_true = task.rig.features(goal_pts, check=False)
    shift = rms_pixel_error(gmap(s_true) - s_true)
    depth = goal_depth_error(task.rig, wrong, goal_pts, task.kind)
    errors: dict[str, float] = {}
    failures: dict[str, str] = {}
    for law in PIPELINE_LAWS:
        try:
            tr = servo(
                setup,
                _controller(setup, wrong, law),
                task.steps,
                true_rig=task.rig,
                goal_noise_px=task.goal_noise_px,
                seed=task.seed,
                goal_transform=gmap,
            )
        except ConstrainedServoError as e:
            failures[law] = f"{type(e).__name__}: {e}"
            continue
        errors[law] = tr.final_error_3d_m
    return PipelineOutcome(
        task.position,
        task.baseline_m,
        task.kind,
        task.level,
        task.goal,
        errors,
        float(shift),
        depth,
        failures,
    )


@dataclass(frozen=True)
class BasinCalTask:
    """One start/goal pair, one right-camera error (largest level), a taught goal."""

    pair: int
    robot: str
    rig: StereoRig
    kind: str
    level: float
    seed: int
    """Seed of the pair's draw and the goal noise (the same for every kind)."""
    error_seed: int
    goal_noise_px: float
    steps: int


class BasinCalOutcome(NamedTuple):
    """Per law: how the run ended, the path's straightness and the final 3-D error."""

    pair: int
    kind: str
    level: float
    drawn: bool
    reached: dict[str, bool]
    outcome: dict[str, str]
    straightness: dict[str, float]
    error_3d_m: dict[str, float]
    failures: dict[str, str]


def straightness(points: FloatArray) -> float:
    """Mean over the control points of chord over path length of each point's 3-D path
    (``points``: (T, m, 3) [m]) [-]: 1 when every point moves on a straight line
    (:func:`~constrained_servo.loops.metrics.path_straightness`)."""
    from ..loops.metrics import path_straightness

    x = np.asarray(points, dtype=float)
    return float(np.mean([path_straightness(x[:, i]) for i in range(x.shape[1])]))


def run_basin(task: BasinCalTask) -> BasinCalOutcome:
    """Draw the pair (seeded: every kind gets the same), servo every law from it."""
    from .basins import draw_pair
    from .loop import servo
    from .rigs import with_rig

    setup = with_rig(robot(task.robot), task.rig)
    pair = draw_pair(
        setup, BASIN_LEVEL[0], BASIN_LEVEL[1], np.random.default_rng(task.seed), BASIN_ATTEMPTS
    )
    empty: dict[str, Any] = {}
    if pair is None:
        return BasinCalOutcome(task.pair, task.kind, task.level, False, {}, {}, {}, {}, empty)
    qs, qg, _ = pair
    wrong = right_camera_error(
        task.rig, task.kind, task.level, np.random.default_rng(task.error_seed)
    )
    reached: dict[str, bool] = {}
    ends: dict[str, str] = {}
    straight: dict[str, float] = {}
    errors: dict[str, float] = {}
    failures: dict[str, str] = {}
    for law in PIPELINE_LAWS:
        try:
            tr = servo(
                setup,
                _controller(setup, wrong, law),
                task.steps,
                q_start=qs,
                q_goal=qg,
                goal_noise_px=task.goal_noise_px,
                seed=task.seed,
            )
        except ConstrainedServoError as e:
            failures[law] = f"{type(e).__name__}: {e}"
            reached[law], ends[law] = False, "failed"
            continue
        reached[law] = bool(tr.reached)
        ends[law] = outcome_of_run(tr)
        straight[law] = straightness(tr.points_world)
        errors[law] = tr.final_error_3d_m
    return BasinCalOutcome(
        task.pair, task.kind, task.level, True, reached, ends, straight, errors, failures
    )


# -- summary ------------------------------------------------------------------------------


def _errs(group: Sequence[PipelineOutcome], law: str) -> FloatArray:
    return np.array([r.error_3d_m.get(law, np.nan) for r in group])


def pipeline_condition(group: Sequence[PipelineOutcome], seed: int) -> dict[str, Any]:
    """Per law the error statistics; perturbed / stereo and other / stereo with intervals;
    the goal's image shift and depth error with its first-order prediction."""
    d: dict[str, Any] = {"laws": {}}
    for j, law in enumerate(PIPELINE_LAWS):
        d["laws"][law] = st.describe(_errs(group, law), seed + j, prefix="error_3d_m_")
    stereo = _errs(group, "stereo")
    for name, law in (("perturbed", PERTURBED), ("other", OTHER)):
        st.with_ci(
            d,
            f"ratio_{name}_over_stereo",
            st.ratio_of_means_ci(_errs(group, law), stereo, seed + 5, paired=True),
        )
    st.with_ci(d, "goal_shift_px", st.mean_ci([r.goal_shift_px for r in group], seed + 6))
    st.with_ci(d, "goal_error_m", st.mean_ci([r.depth.error_m for r in group], seed + 7))
    along = np.array([r.depth.along_sight_m for r in group])
    pred = np.array([r.depth.predicted_m for r in group])
    d["goal_depth_along_sight_abs_m"] = float(np.mean(np.abs(along))) if len(along) else math.nan
    d["goal_depth_predicted_abs_m"] = (
        float(np.mean(np.abs(pred))) if np.isfinite(pred).any() else None
    )
    d["failures"] = sum(len(r.failures) for r in group)
    d["n"] = int(np.sum(np.isfinite(_errs(group, PERTURBED)) & np.isfinite(stereo)))
    return d


def summarize_pipeline(
    results: Sequence[PipelineOutcome],
    levels: dict[str, tuple[float, ...]],
    baselines: Sequence[float],
    default_baseline: float,
    seed: int,
) -> dict[str, Any]:
    """Per baseline: the exact rig; per kind, goal mode and level: :func:`pipeline_condition`."""

    def grp(b: float, kind: str, level: float, goal: str) -> list[PipelineOutcome]:
        return sorted(
            (
                r
                for r in results
                if r.baseline_m == b
                and r.kind == kind
                and (kind == "exact" or (r.level == level and r.goal == goal))
            ),
            key=lambda r: r.position,
        )

    out: dict[str, Any] = {
        "perturbed_camera": PERTURBED,
        "other_camera": OTHER,
        "baselines_m": list(baselines),
        "default_baseline_m": default_baseline,
        "exact": {},
        "kinds": {},
    }
    for bi, b in enumerate(baselines):
        out["exact"][f"{b:g}"] = pipeline_condition(grp(b, "exact", 0.0, ""), seed + 1000 * bi)
    for ki, (kind, lv) in enumerate(levels.items()):
        label, unit = PIPELINE_KINDS[kind][:2]
        conds = []
        for bi, b in enumerate(baselines):
            for gi, goal in enumerate(GOAL_MODES):
                for li, level in enumerate(lv):
                    c = pipeline_condition(
                        grp(b, kind, level, goal),
                        seed + 1000 * bi + 100 * ki + 10 * gi + li,
                    )
                    c.update(baseline_m=b, goal=goal, level=level)
                    conds.append(c)
        out["kinds"][kind] = {"label": label, "unit": unit, "levels": list(lv), "conditions": conds}
    return out


def condition(
    p: dict[str, Any], kind: str, goal: str, baseline: float | None = None
) -> dict[str, Any]:
    """The largest-level condition of ``kind`` and ``goal`` at ``baseline`` (default the
    pipeline's default baseline)."""
    k = p["kinds"][kind]
    b = p["default_baseline_m"] if baseline is None else baseline
    return next(
        c
        for c in k["conditions"]
        if c["goal"] == goal and c["baseline_m"] == b and c["level"] == max(k["levels"])
    )


def summarize_basins(results: Sequence[BasinCalOutcome], seed: int) -> dict[str, Any]:
    """Per condition, keyed ``exact`` or ``"KIND LEVEL"`` (in task order): per law reached
    fraction (Wilson), outcome counts, mean straightness and final error (bootstrap); stereo
    against the perturbed camera's law (paired difference of reached fractions, McNemar)."""
    out: dict[str, Any] = {"level": f"{BASIN_LEVEL[0]}:{BASIN_LEVEL[1]:g}", "kinds": {}}
    conds = list(dict.fromkeys((r.kind, r.level) for r in results))
    for ki, (kind, level) in enumerate(conds):
        mine = [r for r in results if r.kind == kind and r.level == level]
        rs = sorted((r for r in mine if r.drawn), key=lambda r: r.pair)
        d: dict[str, Any] = {
            "kind": kind,
            "level": level,
            "stress": kind != "exact" and level > max(PIPELINE_KINDS[kind][2]),
            "pairs": len(rs),
            "undrawn": len(mine) - len(rs),
            "laws": {},
        }
        for j, law in enumerate(PIPELINE_LAWS):
            k = sum(r.reached.get(law, False) for r in rs)
            p, lo, hi = vd.wilson(k, len(rs))
            L: dict[str, Any] = {"reached": p, "reached_ci95": [lo, hi], "n": len(rs)}
            ends = [r.outcome.get(law, "failed") for r in rs]
            L["outcomes"] = {o: ends.count(o) for o in sorted(set(ends))}
            st.with_ci(
                L,
                "straightness",
                st.mean_ci([r.straightness.get(law, np.nan) for r in rs], seed + 31 * ki + j),
            )
            st.with_ci(
                L,
                "error_3d_m",
                st.mean_ci([r.error_3d_m.get(law, np.nan) for r in rs], seed + 31 * ki + j + 7),
            )
            d["laws"][law] = L
        a = [r.reached.get("stereo", False) for r in rs]
        b = [r.reached.get(PERTURBED, False) for r in rs]
        both = sum(x and y for x, y in zip(a, b))
        s_only = sum(x and not y for x, y in zip(a, b))
        m_only = sum(y and not x for x, y in zip(a, b))
        if rs:
            iv = vd.paired_proportion_difference(
                both, s_only, m_only, len(rs) - both - s_only - m_only
            )
            st.with_ci(d, "reached_stereo_minus_perturbed", iv)
            d["mcnemar_p"] = vd.mcnemar(s_only, m_only)
        out["kinds"]["exact" if kind == "exact" else f"{kind} {level:g}"] = d
    return out


def less_strict_ruling(p: dict[str, Any], goal: str, margin: float) -> vd.Ruling:
    """Judge "stereo needs less strict calibration than one camera": perturbed mono / stereo 3-D
    error at the largest level of every kind, default baseline, above 1 beyond ``margin``
    (:func:`~.verdicts.direction_verdict`); combined over the kinds."""
    rulings = []
    for kind, k in p["kinds"].items():
        c = condition(p, kind, goal)
        iv = st.Interval(c["ratio_perturbed_over_stereo"], *c["ratio_perturbed_over_stereo_ci95"])
        rulings.append(
            (
                f"{kind} {c['level']:g} {k['unit']}",
                vd.direction_verdict(
                    iv,
                    1.0,
                    +1,
                    f"{PERTURBED} (perturbed) / stereo",
                    margin=margin,
                    n=c.get("n"),
                    digits=3,
                ),
            )
        )
    return vd.combine(rulings)


def zb_sentence(p: dict[str, Any]) -> str:
    """The Z/b amplification, computed: stereo's direct-goal error and the goal's depth
    error against the first-order prediction, per baseline (translation, largest level)."""
    if "translation" not in p["kinds"]:
        return ""
    parts = []
    for b in p["baselines_m"]:
        c = condition(p, "translation", "direct", b)
        r = condition(p, "translation", "reconstructed", b)
        pred = r["goal_depth_predicted_abs_m"]
        parts.append(
            f"b = {b:g} m: stereo {1e3 * c['laws']['stereo']['error_3d_m_mean']:.3g} mm, "
            f"{PERTURBED} {1e3 * c['laws'][PERTURBED]['error_3d_m_mean']:.3g} mm; the "
            f"triangulated goal {1e3 * r['goal_depth_along_sight_abs_m']:.3g} mm off in depth "
            f"(first order (delta . x) Z / b + (delta . u) / 2: {1e3 * (pred or math.nan):.3g} mm)"
        )
    lv = max(p["kinds"]["translation"]["levels"])
    return (
        f"Right-camera shift of {lv:g} mm, direct goal, mean 3-D error by baseline: "
        + "; ".join(parts)
        + ". The reconstructed goal moves the goal points by the amplified depth error but "
        "projects them back through the same believed rig, so s* stays close to the true "
        "goal images (the goal's image shift is in the table)."
    )
