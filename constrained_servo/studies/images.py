"""Study ``images`` (paper, section 5.2 from rendered images): mono vs stereo on detected tags.

The MuJoCo world renders the arm's tag plate with the true rig; the controller servos from
the tags detected in those images (:func:`~constrained_servo.loops.image_loop.simulate_images`:
goal images rendered at the goal configuration and detected, frames at ``--camera-rate``
held between frames, one camera period of latency). A handful of rig positions (the
mono-vs-stereo generation, keeping rigs that see every tag with a margin at start and goal)
times sensor-noise levels [grey levels]; per law (left, right, stereo, constrained): the
3-D error at convergence with intervals, mono over stereo, right over left (the paper's
asymmetry), the variances beside the paper's table; a fixed gain and an adaptive gain
shared by every law; and the screw peaks with the pose re-estimated from the detections
every cycle (``jacobian="estimated"``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from ..exceptions import ConstrainedServoError
from ..geometry.stereo import StereoRig
from ..laws.reference import AdaptiveGain
from ..robot.kinematics import KinematicState
from . import ci_figures, figures, stats
from .common import robot
from .framework import Claim, Context, Option, declare
from .mono_vs_stereo import DEFAULT_GEOMETRY, PAPER, PAPER_RATIO, error_statistics, ratio_interval
from .report import Report
from .rigs import generate_rigs, with_rig
from .smoothness import peak_sentences, screw_measures

NAME = "images"
LAWS = ("left", "right", "stereo", "constrained")
SMOOTH_LAWS = ("left", "right", "stereo")
#: Paper: right / left mean 3-D error.
PAPER_RIGHT_LEFT = PAPER["right"][0] / PAPER["left"][0]
#: Brightness of the dim-light condition (a factor of the default scene's lights).
DIM_LIGHT = 0.25
#: Other conditions at the default noise level: key -> what the report calls them.
OTHER_CONDITIONS = {"dim": f"dim light ({DIM_LIGHT:g} of the default)",
                    "apriltag": "AprilTag library detector (~0.05 px class)"}
#: Tags must stay this far inside both images at start and goal [px] (tags are ~50 px wide).
TAG_MARGIN_PX = 40.0


@dataclasses.dataclass(frozen=True)
class ImageTask:
    """One rig position under one condition: every law in one rendered world.

    Attributes:
        position: Rig position index.
        robot: Robot name or TOML path.
        rig: The true (and believed) rig.
        condition: ``fixed``, ``adaptive`` or ``estimated`` (fixed gain, pose re-estimated).
        noise_std: Sensor noise [grey levels].
        laws: The laws run.
        gain: Fixed gain [1/s] or adaptive-gain parameters (g0, g_inf, slope).
        jacobian: ``current`` or ``estimated``.
        steps: Control cycles.
        dt: Control period [s].
        rate_hz: Camera rate [Hz].
        seed: Seed of the sensor noise.
        keep_traces: Return the traces (figures).
        light: Brightness of the scene's lights (1: the default scene).
        detector: Tag detector ('opencv', or 'apriltag': the AprilTag library, the
            ~0.05 px class of precision).
    """

    position: int
    robot: str
    rig: StereoRig
    condition: str
    noise_std: float
    laws: tuple[str, ...]
    gain: float | tuple[float, float, float]
    jacobian: str
    steps: int
    dt: float
    rate_hz: float
    seed: int
    keep_traces: bool = False
    light: float = 1.0
    detector: str = "opencv"


class ImageLawOutcome(NamedTuple):
    """What one law reached from detected features."""

    error_3d_m: float
    centroid_error_m: list[float]
    detected_fraction: float
    settled: bool
    peaks: int
    total_variation_v: float


class ImageOutcome(NamedTuple):
    """Every law of one task."""

    position: int
    condition: str
    noise_std: float
    outcomes: dict[str, ImageLawOutcome]
    failures: dict[str, str]
    traces: dict[str, Any] | None


def _gain(g: float | tuple[float, float, float]) -> float | AdaptiveGain:
    return AdaptiveGain(*g) if isinstance(g, tuple) else float(g)


def run_images(task: ImageTask) -> ImageOutcome:
    """Render the world with the task's rig and servo every law from its detections."""
    from ..loops.image_loop import CameraTiming, Measurement, simulate_images
    from ..loops.simulation import make_controller
    from ..world import MujocoWorld, WorldOptions

    setup = robot(task.robot)
    believed = with_rig(setup, task.rig)
    world = MujocoWorld(setup, rig=task.rig, options=WorldOptions(
        noise_std=task.noise_std, seed=task.seed, light=task.light))
    outcomes: dict[str, ImageLawOutcome] = {}
    failures: dict[str, str] = {}
    traces: dict[str, Any] = {}
    per_frame = max(1, round(1.0 / (task.rate_hz * task.dt)))
    try:
        for law in task.laws:
            try:
                ctrl = make_controller(believed, law, gain=_gain(task.gain), dt=task.dt,
                                       jacobian=task.jacobian)
                tr = simulate_images(setup, ctrl, world, task.steps,
                                     timing=CameraTiming(task.rate_hz),
                                     measure=Measurement(setup, task.detector))
            except ConstrainedServoError as e:
                failures[law] = f"{type(e).__name__}: {e}"
                continue
            # the screw only changes when a frame arrives: measure it at the camera rate
            # and from the first command (no features before the first frame arrives)
            moving = np.flatnonzero(np.linalg.norm(tr.screw, axis=1) > 0)
            screw = tr.screw[moving[0]::per_frame] if len(moving) else tr.screw[:1]
            sm = screw_measures(screw, 0.25)
            outcomes[law] = ImageLawOutcome(
                tr.final_error_3d_m,
                (tr.points_world[-1].mean(0) - tr.goal_points_world.mean(0)).tolist(),
                float(tr.extra["detected_fraction"]), bool(tr.settled), sm.peaks,
                sm.total_variation_v)
            if task.keep_traces:
                traces[law] = tr
    finally:
        world.close()
    return ImageOutcome(task.position, task.condition, task.noise_std, outcomes, failures,
                        traces if task.keep_traces else None)


def visible_rigs(ctx: Context) -> list[StereoRig]:
    """The first ``--positions`` generated rigs that see every tag at start and goal."""
    setup = robot(ctx.robot)
    geo = dataclasses.replace(DEFAULT_GEOMETRY, distance_m=ctx.distance, baseline_m=ctx.baseline)
    kin = KinematicState(setup.model, setup.tool_frame)
    pts = []
    for q in (setup.q_start, setup.q_goal):
        kin.update(q)
        pts.append(kin.points_world(setup.points_tool))
    out = []
    for cand in generate_rigs(setup, 4 * ctx.positions, ctx.seed, geo):
        if all(cand.rig.in_images(cand.rig.features(p, check=False), TAG_MARGIN_PX).all()
               for p in pts):
            out.append(cand.rig)
        if len(out) == ctx.positions:
            break
    return out


def tasks(ctx: Context) -> list[ImageTask]:
    """Fixed gain at every noise level; adaptive gain and re-estimated pose at the middle one."""
    steps = int(round(ctx.duration / ctx.dt))
    mid = ctx.noise_levels[len(ctx.noise_levels) // 2]
    out = []
    for i, rig in enumerate(visible_rigs(ctx)):
        def task(condition: str, noise: float, laws: tuple[str, ...], gain: Any,
                 jacobian: str = "current", key: int = 0, i: int = i, rig: Any = rig,
                 **kw: Any) -> ImageTask:
            return ImageTask(i, ctx.robot, rig, condition, float(noise), laws, gain, jacobian,
                             steps, ctx.dt, ctx.camera_rate, ctx.seed_of(i, key),
                             keep_traces=(i == 0 and noise == mid
                                          and condition not in OTHER_CONDITIONS), **kw)
        out += [task("fixed", n, LAWS, ctx.gain, key=k) for k, n in enumerate(ctx.noise_levels)]
        out.append(task("adaptive", mid, LAWS, tuple(ctx.adaptive_gain), key=100))
        out.append(task("estimated", mid, SMOOTH_LAWS, ctx.gain, "estimated", key=200))
        out.append(task("dim", mid, LAWS, ctx.gain, key=300, light=DIM_LIGHT))
        if importlib.util.find_spec("pupil_apriltags") is not None:
            out.append(task("apriltag", mid, LAWS, ctx.gain, key=400, detector="apriltag"))
    return out


def _condition(results: Sequence[ImageOutcome], condition: str, noise: float,
               laws: Sequence[str]) -> list[ImageOutcome]:
    return sorted((r for r in results if r.condition == condition and r.noise_std == noise
                   and all(law in r.outcomes for law in laws)), key=lambda r: r.position)


def accuracy(rs: Sequence[ImageOutcome], seed: int) -> dict[str, Any]:
    """Per law the 3-D error statistics; mono pooled; mono / stereo and right / left ratios."""
    err = {law: np.array([r.outcomes[law].error_3d_m for r in rs]) for law in LAWS}
    d: dict[str, Any] = {"positions": len(rs), "laws": {}}
    for k, law in enumerate(LAWS):
        e = error_statistics(err[law], seed + 10 * k)
        e["errors_3d_m"] = err[law].tolist()
        stats.put_means(e, seed + 10 * k + 5,
                        detected_fraction=[r.outcomes[law].detected_fraction for r in rs],
                        settled_fraction=[r.outcomes[law].settled for r in rs])
        d["laws"][law] = e
    mono = np.concatenate([err["left"], err["right"]])
    d["mono_pooled"] = error_statistics(mono, seed + 100)
    if len(rs):
        stats.with_ci(d["mono_pooled"], "ratio_to_stereo", ratio_interval(err, seed + 102))
        stats.with_ci(d, "ratio_right_over_left",
                      stats.ratio_of_means_ci(err["right"], err["left"], seed + 103, paired=True))
        for law in ("left", "right") if len(rs) > 2 else ():
            stats.with_ci(d["laws"][law], "var_ratio_to_stereo", stats.bootstrap_ci(
                [err[law], err["stereo"]], _var_ratio, seed + 104, paired=True))
    return d


def _var_ratio(a: np.ndarray, b: np.ndarray, axis: int = -1) -> Any:
    # a resample of one repeated position has no variance: a huge ratio, not an infinite one
    return np.var(a, ddof=1, axis=axis) / np.maximum(np.var(b, ddof=1, axis=axis), 1e-300)


def summarize(ctx: Context, results: list[ImageOutcome]) -> dict[str, Any]:
    """Accuracy per noise level and gain, the re-estimated screws, computed sentences."""
    mid = ctx.noise_levels[len(ctx.noise_levels) // 2]
    fixed = {f"{n:g}": accuracy(_condition(results, "fixed", n, LAWS), ctx.seed + 1000 * k)
             for k, n in enumerate(ctx.noise_levels)}
    adaptive = accuracy(_condition(results, "adaptive", mid, LAWS), ctx.seed + 5000)
    others = {key: accuracy(rs, ctx.seed + 7000 + 100 * k)
              for k, key in enumerate(OTHER_CONDITIONS)
              if (rs := _condition(results, key, mid, LAWS))}
    est = _condition(results, "estimated", mid, SMOOTH_LAWS)
    smooth: dict[str, Any] = {}
    for k, law in enumerate(SMOOTH_LAWS):
        d: dict[str, Any] = {"peaks": [r.outcomes[law].peaks for r in est]}
        stats.put_means(d, ctx.seed + 6000 + 10 * k,
                        mean_peaks=d["peaks"],
                        mean_total_variation_v_m_s=[r.outcomes[law].total_variation_v for r in est],
                        mean_3d_error_m=[r.outcomes[law].error_3d_m for r in est])
        smooth[law] = d
    s: dict[str, Any] = {
        "noise_levels": list(ctx.noise_levels),
        "default_noise": mid,
        "gain": ctx.gain,
        "adaptive_gain": list(ctx.adaptive_gain),
        "duration_s": ctx.duration,
        "dt": ctx.dt,
        "camera_rate_hz": ctx.camera_rate,
        "tag_margin_px": TAG_MARGIN_PX,
        "rig_geometry": {"distance_m": ctx.distance, "baseline_m": ctx.baseline},
        "rig_positions_used": len({r.position for r in results}),
        "fixed_gain": fixed,
        "adaptive_gain_results": adaptive,
        "estimated_jacobian": smooth,
        "other_conditions": others,
        "paper": {
            law: {"mean_3d_error_m": m, "var_3d_error_m2": v} for law, (m, v) in PAPER.items()
        },
        "paper_ratio_mono_over_stereo": PAPER_RATIO,
        "paper_ratio_right_over_left": PAPER_RIGHT_LEFT,
        "failures": {
            f"{r.condition}/{r.noise_std:g}/{r.position}": r.failures for r in results if r.failures
        },
    }
    s["sentences"] = _sentences(s, ctx.seed)
    return s


def _sentences(s: dict[str, Any], seed: int) -> dict[str, str]:
    out: dict[str, str] = {}
    conds = list(s["fixed_gain"].items()) + [("adaptive", s["adaptive_gain_results"])]
    conds += list(s.get("other_conditions", {}).items())
    for key, acc in conds:
        if "ratio_to_stereo" not in acc["mono_pooled"]:
            continue
        mp = acc["mono_pooled"]
        r = stats.Interval(mp["ratio_to_stereo"], *mp["ratio_to_stereo_ci95"])
        a = stats.Interval(acc["ratio_right_over_left"], *acc["ratio_right_over_left_ci95"])
        where = ("adaptive gain" if key == "adaptive" else OTHER_CONDITIONS[key]
                 if key in OTHER_CONDITIONS else f"noise {key} grey levels")
        out[key] = (
            f"At {where}: "
            + stats.compare_sentence("pooled mono", "stereo", r, "3-D error", ratio=True).sentence
            + f" The paper's {PAPER_RATIO:.2f} is "
            f"{'inside' if _inside(r, PAPER_RATIO) else 'outside'} "
            "the interval. "
            + stats.compare_sentence(
                "the right law", "the left law", a, "3-D error", ratio=True
            ).sentence
            + f" The paper's right / left {PAPER_RIGHT_LEFT:.2f} is "
            f"{'inside' if _inside(a, PAPER_RIGHT_LEFT) else 'outside'} the interval."
        )
    out["peaks"] = " ".join(peak_sentences(s["estimated_jacobian"], seed).values())
    return out


def _inside(iv: stats.Interval, x: float) -> bool:
    return bool(np.isfinite(iv.low) and iv.low <= x <= iv.high)


def report(ctx: Context, s: dict[str, Any], results: list[ImageOutcome], rep: Report) -> None:
    """Tables, figures and sentences."""
    g0, ginf, slope = s["adaptive_gain"]
    rep.text(
        f"{s['rig_positions_used']} rig positions (mono-vs-stereo generation, seed {s['seed']}, "
        f"distance {s['rig_geometry']['distance_m']:g} m, baseline "
        f"{s['rig_geometry']['baseline_m']:g} m; kept when every tag is {TAG_MARGIN_PX:g} px "
        f"inside both images at start and goal). MuJoCo renders with the true rig; the "
        f"controller servos from AprilTags detected in the images, camera at "
        f"{s['camera_rate_hz']:g} Hz, features held between frames with one period of latency, "
        f"goal features detected in images rendered at the goal configuration. Control period "
        f"{1e3 * s['dt']:g} ms, {s['duration_s']:g} s per run, fixed gain {s['gain']:g} /s or "
        f"adaptive gain g(0) = {g0:g}, g(inf) = {ginf:g} /s, slope {slope:g} (the same for every "
        f"law). Sensor noise: additive Gaussian on every pixel [grey levels]. Means and "
        f"variances over positions with 95 % bootstrap intervals.")
    rep.heading("3-D error at convergence from detected features")
    rows = []
    conds = [(f"fixed gain, noise {k}", acc) for k, acc in s["fixed_gain"].items()]
    conds.append((f"adaptive gain, noise {s['default_noise']:g}", s["adaptive_gain_results"]))
    conds += [(f"{OTHER_CONDITIONS[k]}, noise {s['default_noise']:g}", acc)
              for k, acc in s.get("other_conditions", {}).items()]
    for name, acc in conds:
        for law in LAWS:
            p = acc["laws"][law]
            rows.append([name, law, stats.cell(p, "mean_3d_error_m", 3, 1e3),
                         stats.cell(p, "var_3d_error_m2", 3, 1e6),
                         stats.cell(p, "detected_fraction", 3)])
        if "ratio_to_stereo" in acc["mono_pooled"]:
            rows.append([name, "mono / stereo", stats.cell(acc["mono_pooled"], "ratio_to_stereo"),
                         "", ""])
            rows.append([name, "right / left", stats.cell(acc, "ratio_right_over_left"), "", ""])
    rep.table(["condition", "law", "mean 3-D error [mm]", "variance [mm^2]",
               "tags detected"], rows, 3)
    rep.text(" ".join(s["sentences"].get(k, "") for k in list(s["fixed_gain"]) + ["adaptive"]
                      + list(s.get("other_conditions", {}))))
    rep.heading("Variances beside the paper's table")
    acc = s["fixed_gain"][f"{s['default_noise']:g}"]
    vrows = []
    for law in ("left", "right", "stereo"):
        p = acc["laws"][law]
        vrows.append([law, stats.cell(p, "var_3d_error_m2", 3, 1e6),
                      1e6 * PAPER[law][1], stats.cell(p, "var_ratio_to_stereo") if law != "stereo"
                      else "1", f"{PAPER[law][1] / PAPER['stereo'][1]:.3g}"])
    rep.table(["law", f"variance at noise {s['default_noise']:g} [mm^2]", "paper [mm^2]",
               "variance / stereo's", "paper: variance / stereo's"], vrows, 3)
    rep.text("The absolute variances depend on the error source (here detection in rendered "
             "images, in the paper a Gaussian error on s*), so the ratios to stereo's are the "
             "comparable numbers.")
    series: dict[str, list[tuple[float, float, float, float]]] = {}
    for k, acc in s["fixed_gain"].items():
        for law in LAWS:
            p = acc["laws"][law]
            lo, hi = p["mean_3d_error_m_ci95"]
            series.setdefault(law, []).append(
                (float(k), 1e3 * p["mean_3d_error_m"], 1e3 * (lo if lo is not None else math.nan),
                 1e3 * (hi if hi is not None else math.nan)))
    rep.figure(
        ci_figures.curves_with_ci(
            {"3-D error": series},
            {"3-D error": "sensor noise [grey levels]"},
            "mean 3-D error [mm]",
            "Detected features, fixed gain",
        ),
        "images_error_vs_noise.png",
        "Mean 3-D error at convergence against sensor noise per law (95 % intervals)",
    )
    rep.heading("Smoothness with the pose re-estimated from the detections")
    sm = s["estimated_jacobian"]
    rep.table(["law", "peaks / run", "TV v [m/s]", "3-D error [mm]"],
              [[law, stats.cell(p, "mean_peaks", 2), stats.cell(p, "mean_total_variation_v_m_s"),
                stats.cell(p, "mean_3d_error_m", 3, 1e3)] for law, p in sm.items()])
    rep.text(
        f"Noise {s['default_noise']:g} grey levels, fixed gain, Jacobian from the pose "
        "estimated from the detected tags every cycle (monocular: planar PnP, stereo: "
        "triangulation). Screws measured at the camera rate (they change only when a frame "
        "arrives); a peak is a jump above 0.25 of the initial speed. " + s["sentences"]["peaks"]
    )
    ex = next((r for r in results if r.traces and r.condition == "estimated"), None)
    if ex is not None and ex.traces:
        rep.figure(figures.screws({k: v.screw for k, v in ex.traces.items()}, s["dt"],
                                  f"screws at rig position {ex.position}, pose re-estimated "
                                  "from detections"),
                   "images_screws_estimated.png", "Screws with the pose re-estimated from the "
                   "detected tags (left, right, stereo)")
    ex = next((r for r in results if r.traces and r.condition == "fixed"), None)
    if ex is not None and ex.traces:
        rig = next(t.rig for t in tasks(ctx) if t.position == ex.position)
        rep.figure(figures.image_paths_per_law({k: v for k, v in ex.traces.items()
                                                if k != "constrained"}, rig,
                                               f"image paths at rig position {ex.position}, "
                                               "detected features"),
                   "images_paths.png", "Image paths of the tags (true projections) per law")
    if s["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- {k}: {v}" for k, v in s["failures"].items()))


def claims(s: dict[str, Any]) -> list[Claim]:
    """The image-based claims of section 5.2, from the default noise level."""
    acc = s["fixed_gain"][f"{s['default_noise']:g}"]
    mp = acc["mono_pooled"]
    out = []
    if "ratio_to_stereo" in mp:
        r = stats.Interval(mp["ratio_to_stereo"], *mp["ratio_to_stereo_ci95"])
        v = ("reproduced" if _inside(r, PAPER_RATIO) else
             "reproduced qualitatively" if r.low > 1 else "contradicted")
        out.append(Claim("Stereo is about 2.3 times more accurate in 3-D than one camera, with "
                         "features detected in images", v,
                         f"mono / stereo = {r.text(3)} at {s['default_noise']:g} grey levels, "
                         f"{acc['positions']} positions"))
        a = stats.Interval(acc["ratio_right_over_left"], *acc["ratio_right_over_left_ci95"])
        if _inside(a, PAPER_RIGHT_LEFT):
            v = "reproduced" if a.low > 1 else "not testable"
        else:
            v = "reproduced qualitatively" if a.low > 1 else "contradicted"
        out.append(Claim("The right camera is about twice as bad as the left, with detected "
                         "features (0.0142 vs 0.0074 m)", v,
                         f"right / left = {a.text(3)} (the rendering has no per-camera lighting "
                         "bias; a difference comes from the rig geometry)"))
        lv, rv = acc["laws"]["left"], acc["laws"]["right"]
        cis = [x.get("var_ratio_to_stereo_ci95") or [None, None] for x in (lv, rv)]
        if all(c[0] is not None and c[0] > 1 for c in cis):
            v = "reproduced qualitatively"
        elif any(c[1] is not None and c[1] < 1 for c in cis):
            v = "contradicted"
        else:  # too few positions for the interval of a variance ratio to exclude 1
            v = "not testable"
        out.append(Claim(f"Monocular variances are several times stereo's (paper: left "
                         f"{PAPER['left'][1] / PAPER['stereo'][1]:.1f}x, right "
                         f"{PAPER['right'][1] / PAPER['stereo'][1]:.1f}x)", v,
                         f"left / stereo {stats.cell(lv, 'var_ratio_to_stereo')}, right / stereo "
                         f"{stats.cell(rv, 'var_ratio_to_stereo')}"))
    sm = s["estimated_jacobian"]
    if all(law in sm and sm[law]["peaks"] for law in SMOOTH_LAWS):
        sig = [
            stats.difference_ci(sm[m]["peaks"], sm["stereo"]["peaks"], 7) for m in ("left", "right")
        ]
        v = ("reproduced" if all(iv.low > 0 for iv in sig) else
             "reproduced qualitatively" if all(iv.value > 0 for iv in sig) else "contradicted")
        out.append(
            Claim(
                "With the pose re-estimated from detected features, monocular screws "
                "show sharp peaks, stereo ones do not",
                v,
                ", ".join(f"{law} {stats.cell(sm[law], 'mean_peaks', 2)}" for law in SMOOTH_LAWS)
                + " peaks per run",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    acc = s["fixed_gain"][f"{s['default_noise']:g}"]
    st = acc["laws"]["stereo"]
    return (f"at {s['default_noise']:g} grey levels stereo "
            f"{stats.cell(st, 'mean_3d_error_m', 3, 1e3)} mm, mono / stereo "
            f"{stats.cell(acc['mono_pooled'], 'ratio_to_stereo')}, right / left "
            f"{stats.cell(acc, 'ratio_right_over_left')}")


STUDY = declare(
    __name__, name=NAME, positions=4, quick_positions=2, trial=run_images,
    title="Mono vs stereo from rendered images: detected tags, sensor noise, adaptive gain",
    options=(
        Option("--noise-levels", float, [0.0, 2.0, 6.0], "sensor noise levels [grey levels]; the "
               "middle one also runs the adaptive gain and the re-estimated pose", low=0.0,
               high=100.0, nargs="+", quick=[2.0]),
        Option("--gain", float, 6.0, "fixed gain [1/s]", low=1e-3, high=100.0),
        Option("--adaptive-gain", float, (15.0, 5.0, 5.0), "adaptive gain shared by the laws: "
               "g(0) [1/s], g(inf) [1/s], slope at 0 [1/(s px)]", low=1e-3, high=1e3, nargs=3),
        Option("--duration", float, 1.6, "simulated time per run [s]", low=0.05, high=60.0,
               quick=1.2),
        Option("--dt", float, 0.004, "control period [s]", low=1e-4, high=0.05),
        Option("--camera-rate", float, 30.0, "camera rate [Hz]", low=1.0, high=1000.0),
        Option("--distance", float, DEFAULT_GEOMETRY.distance_m, "rig distance [m] (tags are "
               "~50 px at 1 m: much beyond 1.2 m they may not be detected)", low=0.3, high=3.0),
        Option("--baseline", float, DEFAULT_GEOMETRY.baseline_m, "rig baseline [m]", low=0.01,
               high=2.0),
    ),
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
