"""Study ``smoothness`` (paper, section 5.2.4): screws with a re-estimated Jacobian.

Every cycle the image Jacobian is re-estimated from the measured (noisy) images alone
(controller option ``jacobian="estimated"``): monocular laws from the pose of the 4
coplanar points by OpenCV's IPPE PnP in their camera (a planar pose has two
near-equivalent solutions and can flip), stereo laws from triangulation plus a rigid
fit. A variable (adaptive) gain, no filtering. Outputs the screws over time (Figure 8),
peak counts and total variation per law over many rig positions, how often the pose
estimate behind the Jacobian is far off (flips), and the image trajectories (Figure 4) with
their deviation from straight lines. ``claims(summary)`` judges the section 5.2.1 / 5.2.4
claims by direction from paired intervals over positions, each with its sample size.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .._types import FloatArray
from ..exceptions import ConstrainedServoError
from ..geometry.pose import estimate_tool_pose, estimate_tool_pose_monocular
from ..geometry.stereo import camera_rows
from ..laws.reference import AdaptiveGain
from ..laws.registry import camera_of
from ..loops.metrics import image_deviation, image_straightness
from ..loops.simulation import Trace
from ..robot.kinematics import KinematicState
from . import figures, stats
from .common import STUDY_DT, robot
from .framework import (
    Claim,
    Context,
    Option,
    declare,
    goal_noise_option,
    noise_option,
    steps_option,
)
from .mono_vs_stereo import DEFAULT_GEOMETRY, DEFAULT_GOAL_NOISE
from .report import Report
from .rigs import generate_rigs
from .trials import LawRun, TrialOutcome, TrialTask, run_trial
from .verdicts import direction_verdict

NAME = "smoothness"
LAWS = ("left", "right", "stereo")
#: A pose estimate whose rotation is this far from the truth counts as a flip [deg].
FLIP_DEG = 20.0
#: Suffix of the control runs (exact Jacobian from the kinematics, same noise).
CONTROL = " (exact J)"
#: Suffix of the Figure 4 runs (Jacobian at the goal, position 0).
DESIRED = " (desired J)"
#: Practical margin of "mono shows peaks, stereo does not" [peaks per run]: fewer than one
#: extra peak every two runs is no visible difference.
PEAKS_MARGIN = 0.5
#: Practical margin of a ratio's direction (image-path deviation mono / stereo; exact /
#: re-estimated peaks against 0.5): within ± 0.1 of the null is no difference.
RATIO_MARGIN = 0.1


class ScrewMeasures(NamedTuple):
    """How rough one screw history is."""

    peaks: int
    """Cycles whose screw jump exceeds the threshold (translation or rotation)."""
    total_variation_v: float
    """Sum of |v_{k+1} - v_k| [m/s]."""
    total_variation_w: float
    """Sum of |w_{k+1} - w_k| [rad/s]."""
    max_jump_v: float
    """Largest |v_{k+1} - v_k| [m/s]."""
    max_jump_w: float
    """Largest |w_{k+1} - w_k| [rad/s]."""


def screw_measures(screw: FloatArray, jump_fraction: float) -> ScrewMeasures:
    """Peaks and total variation of a (n, 6) screw history.

    A peak is a cycle whose translational (rotational) jump exceeds ``jump_fraction``
    of the initial translational (rotational) speed of the same run.
    """
    d = np.diff(screw, axis=0)
    dv = np.linalg.norm(d[:, :3], axis=1)
    dw = np.linalg.norm(d[:, 3:], axis=1)
    v0 = max(float(np.linalg.norm(screw[0, :3])), 1e-12)
    w0 = max(float(np.linalg.norm(screw[0, 3:])), 1e-12)
    peaks = int(np.count_nonzero((dv > jump_fraction * v0) | (dw > jump_fraction * w0)))
    return ScrewMeasures(
        peaks,
        float(dv.sum()),
        float(dw.sum()),
        float(dv.max(initial=0.0)),
        float(dw.max(initial=0.0)),
    )


class PoseErrors(NamedTuple):
    """Errors of the per-cycle pose estimate behind the Jacobian."""

    rotation_deg: FloatArray
    """(n,) rotation error of each cycle's estimate [deg]."""
    flips: int
    """Cycles with a rotation error above :data:`FLIP_DEG`."""
    flip_cycles: NDArray[np.intp]
    """Indices of those cycles."""


def pose_errors(trace: Trace, law: str, task: TrialTask) -> PoseErrors:
    """Re-run the estimator of ``law`` on the recorded measurements; compare with the truth."""
    setup = robot(task.robot)
    kin = KinematicState(setup.model, setup.tool_frame)
    m = len(setup.points_tool)
    errs = []
    for q, s in zip(trace.q, trace.extra["measured"]):
        kin.update(q)
        camera = camera_of(law)  # a monocular law's estimator: PnP in its camera
        if camera is not None:
            uv = s[camera_rows(camera, m)].reshape(-1, 2)
            est = estimate_tool_pose_monocular(task.rig.camera(camera), uv, setup.points_tool)
        else:
            est = estimate_tool_pose(task.rig, s, setup.points_tool)
        R = est.rotation.T @ kin.tool_rotation
        errs.append(np.degrees(Rotation.from_matrix(R).magnitude()))
    e = np.array(errs)
    return PoseErrors(e, int(np.count_nonzero(e > FLIP_DEG)), np.flatnonzero(e > FLIP_DEG))


class SmoothnessOutcome(NamedTuple):
    """One rig position."""

    position: int
    measures: dict[str, ScrewMeasures]
    pose_rotation_p95_deg: dict[str, float]
    flips: dict[str, int]
    flip_jumps: dict[str, list[float]]
    """Per law: translational screw jump into each flip cycle over the initial speed [-]."""
    error_3d_m: dict[str, float]
    image_straightness: dict[str, FloatArray]
    failures: dict[str, str]
    traces: dict[str, Trace] | None
    image_deviation: dict[str, FloatArray]
    """Per law: (m, 2) largest distance of each point's image path from its chord [px]."""


@dataclasses.dataclass(frozen=True)
class SmoothnessTask:
    """A trial plus the peak threshold; ``figure4``: the plain trial of the Figure 4 runs."""

    trial: TrialTask
    jump_fraction: float
    figure4: bool = False


def run_smoothness_trial(task: SmoothnessTask) -> SmoothnessOutcome | TrialOutcome:
    """Run the laws of one position and measure their screws (or the Figure 4 trial)."""
    if task.figure4:
        return run_trial(task.trial)
    res = run_trial(dataclasses.replace(task.trial, keep_traces=True, record_measured=True))
    traces = res.traces or {}
    meas, p95, flips, err, straight, jumps, dev = {}, {}, {}, {}, {}, {}, {}
    failures = dict(res.failures)
    for law, tr in traces.items():
        meas[law] = screw_measures(tr.screw, task.jump_fraction)
        try:
            pe = pose_errors(tr, tr.law, task.trial)
            p95[law], flips[law] = float(np.percentile(pe.rotation_deg, 95)), pe.flips
            dv = np.linalg.norm(np.diff(tr.screw[:, :3], axis=0), axis=1)
            v0 = max(float(np.linalg.norm(tr.screw[0, :3])), 1e-12)
            jumps[law] = [float(dv[k - 1] / v0) for k in pe.flip_cycles if 0 < k <= len(dv)]
        except ConstrainedServoError as e:
            failures[f"{law} pose"] = str(e)
        err[law] = tr.final_error_3d_m
        straight[law] = image_straightness(tr.features)
        dev[law] = image_deviation(tr.features)
    keep = traces if task.trial.position == 0 else None
    return SmoothnessOutcome(
        res.position, meas, p95, flips, jumps, err, straight, failures, keep, dev
    )


def tasks(ctx: Context) -> list[SmoothnessTask]:
    """Every position with the re-estimated (and, unless ``--no-control``, exact) Jacobian,
    then the Figure 4 runs at position 0."""
    gain = AdaptiveGain(*ctx.gain)
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY)
    runs = tuple(LawRun(law, law, jacobian="estimated", gain=gain) for law in LAWS)
    if not ctx.no_control:
        runs += tuple(LawRun(f"{law}{CONTROL}", law, jacobian="current", gain=gain) for law in LAWS)
    out = [
        SmoothnessTask(
            TrialTask(
                i,
                ctx.robot,
                r.rig,
                ctx.seed_of(i),
                runs,
                goal_noise_px=ctx.goal_noise,
                noise_px=ctx.noise,
                steps=ctx.steps,
                stop_early=False,
            ),
            ctx.jump_fraction,
        )
        for i, r in enumerate(rigs)
    ]
    # Figure 4: the same laws at position 0 with the Jacobian at the goal (the paper's
    # classical setting), where a monocular law's image paths curve; noiseless measurements
    # so that the straightness measures the shape, not the jitter.
    desired_runs = tuple(LawRun(f"{law}{DESIRED}", law, jacobian="desired") for law in LAWS)
    fig4 = dataclasses.replace(
        out[0].trial, runs=desired_runs, keep_traces=True, noise_px=0.0, record_measured=False
    )
    return out + [SmoothnessTask(fig4, ctx.jump_fraction, figure4=True)]


def law_measures(outcomes: Sequence[SmoothnessOutcome], law: str, seed: int) -> dict[str, Any]:
    """One law's peaks, variations, flips and errors over positions, means with intervals."""
    ms = [r.measures[law] for r in outcomes]
    d: dict[str, Any] = {"peaks": [m.peaks for m in ms]}
    stats.put_means(
        d,
        seed,
        mean_peaks=[m.peaks for m in ms],
        mean_total_variation_v_m_s=[m.total_variation_v for m in ms],
        mean_total_variation_w_deg_s=[np.degrees(m.total_variation_w) for m in ms],
        mean_max_jump_v_m_s=[m.max_jump_v for m in ms],
        mean_max_jump_w_deg_s=[np.degrees(m.max_jump_w) for m in ms],
        mean_flips=[r.flips[law] for r in outcomes],
        mean_pose_rotation_p95_deg=[r.pose_rotation_p95_deg[law] for r in outcomes],
        mean_3d_error_m=[r.error_3d_m[law] for r in outcomes],
        image_straightness_left=[r.image_straightness[law][:, 0].mean() for r in outcomes],
        image_straightness_right=[r.image_straightness[law][:, 1].mean() for r in outcomes],
        image_deviation_left_px=[r.image_deviation[law][:, 0].mean() for r in outcomes],
        image_deviation_right_px=[r.image_deviation[law][:, 1].mean() for r in outcomes],
    )
    d["image_deviation_px"] = [float(r.image_deviation[law].mean()) for r in outcomes]
    d["positions_with_flips"] = int(sum(r.flips[law] > 0 for r in outcomes))
    d["flip_jumps_over_v0"] = [j for r in outcomes for j in r.flip_jumps.get(law, [])]
    return d


def _split(results: Sequence[Any]) -> tuple[list[SmoothnessOutcome], TrialOutcome | None]:
    runs = [r for r in results if isinstance(r, SmoothnessOutcome)]
    fig4 = next((r for r in results if isinstance(r, TrialOutcome)), None)
    return runs, fig4


def summarize(ctx: Context, results: list[Any]) -> dict[str, Any]:
    """Per law: peaks, variations, flips with intervals; the mono-vs-stereo comparisons."""
    runs, _ = _split(results)
    names = list(LAWS) + ([] if ctx.no_control else [f"{law}{CONTROL}" for law in LAWS])
    ok = [r for r in runs if all(n in r.measures and n in r.flips for n in names)]
    laws = {law: law_measures(ok, law, ctx.seed + 20 * k) for k, law in enumerate(names)}
    more_peaks = all(
        laws[m]["mean_peaks"] > laws["stereo"]["mean_peaks"] for m in ("left", "right")
    )
    s: dict[str, Any] = {
        "noise_px": ctx.noise,
        "goal_noise_px": ctx.goal_noise,
        "steps": ctx.steps,
        "adaptive_gain": list(ctx.gain),
        "jump_fraction": ctx.jump_fraction,
        "flip_threshold_deg": FLIP_DEG,
        "dt": STUDY_DT,
        "laws": {k: v for k, v in laws.items() if k in LAWS},
        "controls_exact_jacobian": {
            k.replace(CONTROL, ""): v for k, v in laws.items() if k not in LAWS
        },
        "mono_more_peaks_than_stereo": bool(more_peaks),
        "positions_mono_more_peaks": int(
            sum(
                min(r.measures["left"].peaks, r.measures["right"].peaks)
                > r.measures["stereo"].peaks
                for r in ok
            )
        ),
        "rig_geometry": dataclasses.asdict(DEFAULT_GEOMETRY),
        "failures": {str(r.position): r.failures for r in runs if r.failures},
    }
    s.update(claim_statistics(laws, ctx.seed + 900))
    s["sentences"] = peak_sentences(s["laws"], ctx.seed)
    s["sentences"]["why"] = _why(s)
    return s


def claim_statistics(laws: dict[str, Any], seed: int) -> dict[str, Any]:
    """Paired intervals behind the claims: peaks mono - stereo, image deviation mono / stereo
    (Figure 4), and peaks re-estimated - exact Jacobian (the peaks' cause)."""

    def mono(key: str, suffix: str = "") -> np.ndarray:
        return (
            np.asarray(laws[f"left{suffix}"][key], float)
            + np.asarray(laws[f"right{suffix}"][key], float)
        ) / 2

    d: dict[str, Any] = {"claim_positions": len(laws["stereo"]["peaks"])}
    stats.with_ci(
        d,
        "peaks_mono_minus_stereo",
        stats.difference_ci(mono("peaks"), laws["stereo"]["peaks"], seed),
    )
    stats.with_ci(
        d,
        "deviation_mono_over_stereo",
        stats.ratio_of_means_ci(
            mono("image_deviation_px"), laws["stereo"]["image_deviation_px"], seed + 1, paired=True
        ),
    )
    stats.with_ci(d, "deviation_mono_px", stats.mean_ci(mono("image_deviation_px"), seed + 2))
    if f"left{CONTROL}" in laws:
        stats.with_ci(
            d,
            "peaks_mono_estimated_minus_exact",
            stats.difference_ci(mono("peaks"), mono("peaks", CONTROL), seed + 3),
        )
        stats.with_ci(
            d,
            "peaks_mono_exact_over_estimated",
            stats.ratio_of_means_ci(mono("peaks", CONTROL), mono("peaks"), seed + 5, paired=True),
        )
        stats.with_ci(
            d,
            "peaks_mono_exact_minus_stereo_exact",
            stats.difference_ci(
                mono("peaks", CONTROL), laws[f"stereo{CONTROL}"]["peaks"], seed + 4
            ),
        )
    return d


def peak_sentences(laws: dict[str, Any], seed: int) -> dict[str, str]:
    """Each monocular law's peaks against stereo's (paired by position), computed."""
    out = {}
    for k, mono in enumerate(("left", "right")):
        if mono in laws and "stereo" in laws:
            iv = stats.difference_ci(laws[mono]["peaks"], laws["stereo"]["peaks"], seed + 700 + k)
            out[mono] = stats.compare_sentence(
                f"the {mono} law", "stereo", iv, "peaks per run", digits=2
            ).sentence
    return out


def report(ctx: Context, summary: dict[str, Any], results: list[Any], rep: Report) -> None:
    """Tables, figures and sentences."""
    runs, fig4 = _split(results)
    all_tasks = tasks(ctx)
    laws = dict(summary["laws"])
    laws.update({k + CONTROL: v for k, v in summary["controls_exact_jacobian"].items()})
    g0, ginf, slope = summary["adaptive_gain"]
    rep.text(
        f"{summary['positions']} rig positions (seed {summary['seed']}, same geometry as "
        f"mono-vs-stereo). Each cycle the Jacobian is re-estimated from the measured images "
        f"alone: monocular laws by OpenCV IPPE planar PnP on the law's camera, stereo by "
        f"triangulation and a rigid fit. Measurement noise {summary['noise_px']:g} px, goal "
        f"noise {summary['goal_noise_px']:g} px, adaptive gain g(0) = {g0:g}, g(inf) = {ginf:g} "
        f"1/s, slope {slope:g}, dt = {summary['dt']:g} s, {summary['steps']} cycles, no "
        f"filtering. A *peak* is a cycle whose screw jump exceeds {summary['jump_fraction']:g} "
        f"of the run's initial translational (or rotational) speed. A *flip* is a cycle whose "
        f"pose estimate is more than {FLIP_DEG:g} deg off in rotation. Means over positions "
        "with 95 % bootstrap intervals."
    )
    rep.table(
        [
            "law",
            "mean peaks / run",
            "mean TV v [m/s]",
            "mean TV w [deg/s]",
            "mean max jump v [m/s]",
            "mean max jump w [deg/s]",
            "pose rot. err p95 [deg]",
            "flips / run",
            "runs with flips",
            "mean 3-D error [m]",
        ],
        [
            [law]
            + [
                stats.cell(p, k)
                for k in (
                    "mean_peaks",
                    "mean_total_variation_v_m_s",
                    "mean_total_variation_w_deg_s",
                    "mean_max_jump_v_m_s",
                    "mean_max_jump_w_deg_s",
                    "mean_pose_rotation_p95_deg",
                    "mean_flips",
                )
            ]
            + [p["positions_with_flips"], stats.cell(p, "mean_3d_error_m")]
            for law, p in laws.items()
        ],
        3,
    )
    verdict = "more" if summary["mono_more_peaks_than_stereo"] else "NOT more"
    rep.text(
        f"Monocular re-estimated screws show {verdict} peaks than stereo ones on average; at "
        f"{summary['positions_mono_more_peaks']} of {summary['positions']} positions both "
        f"monocular laws have more peaks than stereo. "
        + " ".join(summary["sentences"][k] for k in ("left", "right") if k in summary["sentences"])
    )
    rep.text(summary["sentences"]["why"])
    example = next((r for r in runs if r.traces), None)
    if example is not None and example.traces:
        rep.figure(
            figures.screws(
                {k: v.screw for k, v in example.traces.items()},
                summary["dt"],
                f"screws at rig position {example.position} (Figure 8): left, right, stereo",
            ),
            "fig8_screws.png",
            "Figure 8: kinematic screws with the re-estimated Jacobian, one row per law. Look "
            "for sharp isolated spikes in the monocular rows that the stereo row lacks",
        )
        rig = all_tasks[example.position].trial.rig
        estimated = {law: t for law, t in example.traces.items() if law in LAWS}
        rep.figure(
            figures.image_paths_per_law(
                estimated,
                rig,
                f"image paths at rig position {example.position}, Jacobian "
                "re-estimated from the images",
            ),
            "fig4_image_trajectories_estimated.png",
            "Image paths with the re-estimated Jacobian (S = mean straightness in that image)",
        )
    if fig4 is not None and fig4.traces:
        rig = all_tasks[fig4.position].trial.rig
        desired = {k.replace(DESIRED, ""): t for k, t in fig4.traces.items()}
        rep.figure(
            figures.image_paths_per_law(
                desired,
                rig,
                f"image paths at rig position {fig4.position}, Jacobian at the goal, "
                "noiseless measurements (Figure 4)",
            ),
            "fig4_image_trajectories_desired.png",
            "Figure 4: image paths with the Jacobian at the goal (desired J), one column per "
            "law; compare a monocular law in the other camera's image with stereo (S = mean "
            "straightness in that image, 1 = straight)",
        )
    rep.table(
        [
            "law",
            "image straightness left",
            "image straightness right",
            "deviation from straight, left image [px]",
            "right image [px]",
        ],
        [
            [
                law,
                stats.cell(p, "image_straightness_left", 5),
                stats.cell(p, "image_straightness_right", 5),
                stats.cell(p, "image_deviation_left_px"),
                stats.cell(p, "image_deviation_right_px"),
            ]
            for law, p in laws.items()
        ],
    )
    rep.text(_figure4_text(summary))
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- position {k}: {v}" for k, v in summary["failures"].items()))


def _figure4_text(s: dict[str, Any]) -> str:
    """Figure 4's deviations, from the numbers."""
    laws = s["laws"]
    iv = stats.Interval(s["deviation_mono_over_stereo"], *s["deviation_mono_over_stereo_ci95"])
    worse = {
        law: (
            "left"
            if laws[law]["image_deviation_left_px"] > laws[law]["image_deviation_right_px"]
            else "right"
        )
        for law in LAWS
    }
    return (
        "Deviation = largest distance of a point's image path from the straight segment joining "
        "its ends [px], averaged over the points, per image and per position (means over "
        "positions with 95 % intervals). The paper's Figure 4 (same experiment as its Figure 8, "
        "Jacobian re-estimated from the images) shows straight stereo paths and monocular ones "
        "with severe deviations, principally in the left image. Here: monocular deviation "
        f"{stats.cell(s, 'deviation_mono_px')} px, stereo "
        f"{laws['stereo']['image_deviation_left_px']:.3g} / "
        f"{laws['stereo']['image_deviation_right_px']:.3g} px (left / right image); mono / "
        f"stereo = {iv.text(3)}, paired by position: "
        + (
            "monocular paths deviate more"
            if iv.low > 1
            else "stereo paths deviate more"
            if iv.high < 1
            else "no difference is shown"
        )
        + f". The larger deviation is in the {worse['left']} image for the left law and in the "
        f"{worse['right']} image for the right law."
    )


def _why(summary: dict[str, Any]) -> str:
    """The explanation, with this run's numbers (and the exact-Jacobian controls if run)."""
    laws, ctl = summary["laws"], summary.get("controls_exact_jacobian", {})
    text = (
        "Why. Two mechanisms. (1) Noise propagation: one camera observes the depth of an 8 cm "
        "plate poorly, so the monocular interaction matrix is ill-conditioned and J+ maps "
        "pixel noise into large screw jitter along the line of sight; two views observe depth "
        "by disparity and the stacked J+ averages 4m rows instead of 2m. (2) Re-estimation: "
        "the planar PnP pose can flip about a plane parallel to the image (IPPE's two "
        f"solutions); here the monocular estimate was off by more than {FLIP_DEG:g} deg in "
        f"{laws['left']['mean_flips']:.2f} (left) and {laws['right']['mean_flips']:.2f} (right) "
        f"cycles per run on average (stereo: {laws['stereo']['mean_flips']:.2f}). "
    )
    if ctl:
        text += (
            "The control runs with the exact Jacobian (same noise draws) separate the two: "
            f"peaks per run left {ctl['left']['mean_peaks']:.1f} vs "
            f"{laws['left']['mean_peaks']:.1f} "
            f"re-estimated, right {ctl['right']['mean_peaks']:.1f} vs "
            f"{laws['right']['mean_peaks']:.1f}, stereo {ctl['stereo']['mean_peaks']:.1f} vs "
            f"{laws['stereo']['mean_peaks']:.1f} re-estimated. "
        )
        mono_est = laws["left"]["mean_peaks"] + laws["right"]["mean_peaks"]
        mono_ctl = ctl["left"]["mean_peaks"] + ctl["right"]["mean_peaks"]
        if mono_est > 0:
            kept = mono_ctl / mono_est
            text += f"The exact Jacobian keeps {100 * kept:.0f} % of the monocular peaks, so " + (
                "most of the monocular roughness is mechanism (1), noise propagation. "
                if kept >= 0.5
                else "most of the monocular roughness comes from the re-estimation, mechanism (2). "
            )
    fj = laws["left"]["flip_jumps_over_v0"] + laws["right"]["flip_jumps_over_v0"]
    if fj:
        text += (
            f"The translational screw jump into a flip cycle was {np.median(fj):.2f} of the "
            f"initial speed (median over {len(fj)} flips, max {max(fj):.2f}), against the "
            f"peak threshold {summary['jump_fraction']:g}. "
        )
    text += "The paper attributes its sharp peaks to (2)."
    return text


def _iv(d: dict[str, Any], key: str) -> stats.Interval:
    lo, hi = d.get(key + "_ci95") or (float("nan"), float("nan"))
    return stats.Interval(float(d.get(key, float("nan"))), float(lo), float(hi))


def claims(s: dict[str, Any]) -> list[Claim]:
    """The section 5.2.1 and 5.2.4 claims, each from a paired interval with its n."""
    n = int(s.get("claim_positions", s["positions"]))
    laws = s["laws"]
    peaks = ", ".join(f"{law} {stats.cell(laws[law], 'mean_peaks', 2)}" for law in LAWS)
    out = [
        Claim.ruled(
            "With the Jacobian re-estimated from the images, monocular screws show sharp peaks, "
            "stereo ones do not (section 5.2.4)",
            direction_verdict(
                _iv(s, "peaks_mono_minus_stereo"),
                0.0,
                +1,
                "peaks per run, mono (mean of left and right) - stereo",
                margin=PEAKS_MARGIN,
                n=n,
                digits=2,
            ),
            f"peaks per run: {peaks}",
            section="5.2.4",
            paper="peaks (no number)",
            figure="fig8_screws.png",
        )
    ]
    out.append(
        Claim.ruled(
            "Stereo image trajectories are straight, monocular ones deviate (Figure 4, section "
            "5.2.1)",
            direction_verdict(
                _iv(s, "deviation_mono_over_stereo"),
                1.0,
                +1,
                "image-path deviation from straight, mono / stereo",
                margin=RATIO_MARGIN,
                n=n,
            ),
            f"mono {stats.cell(s, 'deviation_mono_px')} px, stereo "
            f"{laws['stereo']['image_deviation_left_px']:.3g} (left image) / "
            f"{laws['stereo']['image_deviation_right_px']:.3g} (right) px; re-estimated Jacobian",
            section="5.2.1, Fig. 4",
            paper="straight (no number)",
            figure="fig4_image_trajectories_estimated.png",
        )
    )
    if "peaks_mono_exact_over_estimated" in s:
        ctl = s["controls_exact_jacobian"]
        out.append(
            Claim.ruled(
                "The monocular peaks come from re-estimating the Jacobian (pose flips), section "
                "5.2.4: the exact Jacobian keeps fewer than half of them",
                direction_verdict(
                    _iv(s, "peaks_mono_exact_over_estimated"),
                    0.5,
                    -1,
                    "monocular peaks per run, exact / re-estimated Jacobian (same noise)",
                    margin=RATIO_MARGIN,
                    n=n,
                    digits=2,
                ),
                "re-estimated - exact "
                f"{stats.cell(s, 'peaks_mono_estimated_minus_exact', 2)} peaks; with the exact "
                "Jacobian mono - stereo "
                f"{stats.cell(s, 'peaks_mono_exact_minus_stereo_exact', 2)} peaks; exact-J peaks "
                + ", ".join(f"{law} {ctl[law]['mean_peaks']:.2g}" for law in LAWS),
                section="5.2.4",
                paper="pose flips (no number)",
                figure="fig8_screws.png",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    return (
        ", ".join(f"{law} {stats.cell(s['laws'][law], 'mean_peaks', 2)}" for law in LAWS) + " peaks"
    )


STUDY = declare(
    __name__,
    name=NAME,
    positions=30,
    quick_positions=3,
    trial=run_smoothness_trial,
    title="Movement smoothness with a re-estimated Jacobian (paper, section 5.2.4)",
    options=(
        noise_option(0.5),
        goal_noise_option(DEFAULT_GOAL_NOISE),
        steps_option(100, 60),
        Option(
            "--gain",
            float,
            (8.0, 2.0, 4.0),
            "adaptive gain: g(0) [1/s], g(inf) [1/s], slope at 0 [1/(s px)]",
            low=0.0,
            high=1e3,
            nargs=3,
        ),
        Option(
            "--jump-fraction",
            float,
            0.25,
            "a peak is a screw jump above this fraction of the run's initial speed",
            low=0.0,
            high=100.0,
        ),
        Option(
            "--no-control",
            bool,
            False,
            "skip the control runs with the exact Jacobian (same noise)",
        ),
    ),
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
