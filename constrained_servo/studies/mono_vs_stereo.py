"""Study ``mono-vs-stereo`` (paper, section 5.2): 3-D and 2-D convergence quality.

N rig positions around the robot (deterministic from ``--seed``); for each, the robot
is servoed from S to S* with s* computed with Gaussian pixel error, under the left,
right, stacked-stereo and constrained laws (all with the Jacobian at the current pose).
Outputs the paper's table beside ours (and as ratios to stereo), the outcome of each run
(reached / stalled / settled elsewhere / unsettled), fitted error distributions with
parametric-bootstrap KS tests (Figures 6 and 7), the isotropy of the 3-D error, 2-D residual
densities (Figure 5) against the least-squares prediction, image trajectories (Figure 4),
2-D and 3-D straightness (Remark 2), a per-camera bias condition (the right image's goal
error scaled by ``--right-noise-factor``), and a sweep of the mono / stereo ratio over noise,
baseline and distance. ``claims(summary)`` judges the section 5.2 claims with the rules of
:mod:`~constrained_servo.studies.verdicts`, each from an interval with its sample size.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..loops.metrics import image_straightness
from ..loops.simulation import REACHED_3D_M, REACHED_PX
from ..viz.plots import plot_image_trajectories, plot_tool_paths
from . import figures, stats
from .common import robot, trial_seed
from .fitting import chi_df, fit_error_distributions, gamma_shape, parametric_ks
from .framework import CHECK_KIND, Claim, Context, Option, declare, goal_noise_option, steps_option
from .report import Report
from .rigs import RigGeometry, generate_rigs
from .trials import (
    OUTCOMES,
    LawRun,
    TrialOutcome,
    TrialTask,
    outcome_of_run,
    proportion,
    run_trial,
)
from .verdicts import (
    QUALITATIVE,
    Band,
    Ruling,
    check_verdict,
    direction_verdict,
    fit_verdict,
    relative_band,
    value_verdict,
)

NAME = "mono-vs-stereo"
LAWS = ("left", "right", "stereo", "constrained")
#: Paper, section 5.2.3: mean [m] and variance [m^2] of the 3-D error at convergence.
PAPER = {
    "left": (0.0074, 1.1e-4),
    "right": (0.0142, 3.6e-4),
    "stereo": (0.0047, 2.9e-5),
    "mono": (0.0108, 2.5e-4),
}
PAPER_RATIO = PAPER["mono"][0] / PAPER["stereo"][0]
DEFAULT_GOAL_NOISE = 1.0
DEFAULT_GEOMETRY = RigGeometry(distance_m=1.0, baseline_m=0.15)
SWEEP = {
    "goal noise": [0.25, 0.5, 1.0, 2.0, 4.0],
    "baseline": [0.075, 0.15, 0.3, 0.6],
    "distance": [0.7, 1.0, 1.4, 2.0],
}
SWEEP_UNITS = {"goal noise": "px", "baseline": "m", "distance": "m"}
#: Relative band of a mean ratio whose squared value predicts a variance ratio (a check:
#: :func:`variance_band`). The paper's own ratios are judged against their sampling
#: interval (:func:`paper_ratio_band`).
MEAN_BAND = 0.25


#: Runs per law behind the paper's means and variances (section 5.2.3; mono pools both
#: cameras' runs).
PAPER_RUNS = {"left": 99, "right": 99, "stereo": 99, "mono": 198}


def paper_ratio_interval(num: str, den: str = "stereo") -> stats.Interval:
    """The paper's ratio of mean 3-D errors ``num`` / ``den`` with its own 95 % sampling
    interval: the delta method on the log ratio from the means and variances the paper
    reports over :data:`PAPER_RUNS` runs (2.30 [1.69, 3.12] for mono / stereo)."""
    (m1, v1), (m2, v2) = PAPER[num], PAPER[den]
    se = math.sqrt(v1 / m1**2 / PAPER_RUNS[num] + v2 / m2**2 / PAPER_RUNS[den])
    r = m1 / m2
    return stats.Interval(
        r, r * math.exp(-1.96 * se), r * math.exp(1.96 * se), "delta method (the paper's sd)"
    )


def paper_ratio_band(num: str, den: str = "stereo") -> Band:
    """The band of a claim on the paper's ratio ``num`` / ``den``: its own sampling interval
    (:func:`paper_ratio_interval`). A measurement inside it is the paper's number within the
    paper's own sampling error."""
    iv = paper_ratio_interval(num, den)
    return Band(iv.low, iv.high)


def paper_ratio_text(num: str, den: str = "stereo") -> str:
    """:func:`paper_ratio_interval` as text: ``2.30 [1.69, 3.12] (its means and sd, ...)``."""
    iv = paper_ratio_interval(num, den)
    return (
        f"{iv.value:.2f} [{iv.low:.2f}, {iv.high:.2f}] "
        f"(its means and sd, {PAPER_RUNS[num]} / {PAPER_RUNS[den]} runs)"
    )


def variance_band(paper: float, fraction: float = MEAN_BAND) -> Band:
    """Band of a ratio of variances: ``paper`` times [(1 - f)^2, (1 + f)^2], the mean's
    band squared (a variance scales as the square of the error)."""
    return Band(paper * (1 - fraction) ** 2, paper * (1 + fraction) ** 2)


#: Band of the free shape of a fit around the model's (df 3 of a chi; shape 1.5 of the
#: gamma that is chi2(3) on the norm): ±20 %.
SHAPE_BAND = 0.2
#: Isotropy: the largest over the smallest eigenvalue of the error covariance within a
#: factor 4 (per-axis deviations within a factor 2). Sampling alone spreads the eigenvalues
#: of 99 isotropic 3-D samples by about a factor 2, so a tighter band could not pass.
ISOTROPY_BAND = Band(1.0, 4.0)
#: Band of a check's prediction (a linearisation): ±10 %.
CHECK_BAND = 0.1
#: Practical margin of "the right camera is worse than the left": a ratio of mean errors
#: within 1 ± 0.1 is no difference (the paper's ratio is 1.92).
CAMERA_RATIO_MARGIN = 0.1
#: Practical margin of "stereo forces a straighter 3-D path": a difference of chord / length
#: below 0.01 (1 % of the path) is no difference.
STRAIGHTNESS_MARGIN = 0.01
#: Outcomes of a run, in the order they are decided.


def _tasks(
    robot_name: str,
    geometry: RigGeometry,
    n: int,
    seed: int,
    noise: float,
    steps: int,
    laws: Sequence[str],
    keep_first: bool,
    tags: dict[str, Any] | None = None,
) -> list[TrialTask]:
    rigs = generate_rigs(robot(robot_name), n, seed, geometry)
    runs = tuple(LawRun(law, law) for law in laws)
    return [
        TrialTask(
            i,
            robot_name,
            r.rig,
            trial_seed(seed, i),
            runs,
            goal_noise_px=noise,
            steps=steps,
            keep_traces=keep_first and i == 0,
            tags=dict(tags or {}),
        )
        for i, r in enumerate(rigs)
    ]


def _geometry(ctx: Context) -> RigGeometry:
    return dataclasses.replace(DEFAULT_GEOMETRY, distance_m=ctx.distance, baseline_m=ctx.baseline)


def _sweep_positions(ctx: Context) -> int:
    return 0 if ctx.no_sweep else min(ctx.sweep_positions, ctx.positions)


def _bias_positions(ctx: Context) -> int:
    return 0 if ctx.right_noise_factor == 1.0 else min(ctx.bias_positions, ctx.positions)


def _is_main(r: TrialOutcome) -> bool:
    return "param" not in r.tags and "bias" not in r.tags


def tasks(ctx: Context) -> list[TrialTask]:
    """The positions (every law), then the sweep points (left, right, stereo), tagged."""
    geometry = _geometry(ctx)
    out = _tasks(
        ctx.robot,
        geometry,
        ctx.positions,
        ctx.seed,
        ctx.goal_noise,
        ctx.steps,
        LAWS,
        keep_first=True,
    )
    kb = _bias_positions(ctx)
    if kb:  # the first positions again (same rigs, same s* draws), right goal error scaled
        bias = _tasks(
            ctx.robot,
            geometry,
            kb,
            ctx.seed,
            ctx.goal_noise,
            ctx.steps,
            ("left", "right", "stereo"),
            False,
            {"bias": ctx.right_noise_factor},
        )
        out += [
            dataclasses.replace(t, goal_error_scale=(1.0, ctx.right_noise_factor)) for t in bias
        ]
    k = _sweep_positions(ctx)
    for param, values in SWEEP.items() if k else ():
        for v in values:
            geo, noise = geometry, ctx.goal_noise
            if param == "goal noise":
                noise = v
            elif param == "baseline":
                geo = dataclasses.replace(geometry, baseline_m=v)
            else:
                geo = dataclasses.replace(geometry, distance_m=v)
            out += _tasks(
                ctx.robot,
                geo,
                k,
                ctx.seed,
                noise,
                ctx.steps,
                ("left", "right", "stereo"),
                False,
                {"param": param, "value": v},
            )
    return out


def paired_errors(results: Sequence[TrialOutcome], laws: Sequence[str]) -> dict[str, np.ndarray]:
    """Per law, the 3-D errors of the positions where every law ran (same index = same rig)."""
    ok = [r for r in results if all(law in r.outcomes for law in laws)]
    return {law: np.array([r.outcomes[law].error_3d_m for r in ok]) for law in laws}


def ratio_interval(errors: dict[str, np.ndarray], seed: int) -> stats.Interval:
    """Pooled mono over stereo 3-D error, paired by rig position."""
    # left, right and stereo of one position share its rig and s*
    return stats.bootstrap_ci(
        [errors["left"], errors["right"], errors["stereo"]], stats.mono_ratio, seed, paired=True
    )


def error_statistics(x: np.ndarray, seed: int) -> dict[str, Any]:
    """Mean and variance of 3-D errors [m, m^2] with their intervals."""
    d: dict[str, Any] = {}
    stats.with_ci(d, "mean_3d_error_m", stats.mean_ci(x, seed))
    stats.with_ci(d, "var_3d_error_m2", stats.var_ci(x, seed + 1))
    return d


def summarize(ctx: Context, results: list[TrialOutcome]) -> dict[str, Any]:
    """Per law: errors, means and variances with intervals, fits; the ratio; the sweep."""
    main_runs = [r for r in results if _is_main(r)]
    sweep_runs = [r for r in results if "param" in r.tags]
    bias_runs = [r for r in results if "bias" in r.tags]
    ok = [r for r in main_runs if all(law in r.outcomes for law in LAWS)]
    errors = paired_errors(main_runs, LAWS)
    mono = np.concatenate([errors["left"], errors["right"]])
    ratio = ratio_interval(errors, ctx.seed)
    laws_summary: dict[str, Any] = {}
    for k, law in enumerate(LAWS):
        o = [r.outcomes[law] for r in ok]
        d = error_statistics(errors[law], ctx.seed + 10 * k + 1)
        d["errors_3d_m"] = [
            r.outcomes[law].error_3d_m if law in r.outcomes else None for r in main_runs
        ]
        stats.put_means(
            d,
            ctx.seed + 10 * k + 3,
            mean_2d_error_px=[x.rms_2d_px for x in o],
            path_straightness=[x.path_straightness for x in o],
            image_straightness_left=[x.image_straightness[:, 0].mean() for x in o],
            image_straightness_right=[x.image_straightness[:, 1].mean() for x in o],
            mean_iterations=[x.iterations for x in o],
            converged_fraction=[x.converged for x in o],
        )
        d["fits"] = fit_error_distributions(errors[law]).as_dict()
        d["outcomes"] = outcome_statistics(o, ctx.seed + 10 * k + 5)
        d["paper_mean_3d_error_m"] = PAPER.get(law, (None, None))[0]
        d["paper_var_3d_error_m2"] = PAPER.get(law, (None, None))[1]
        laws_summary[law] = d
    pooled = error_statistics(mono, ctx.seed + 100)
    stats.with_ci(pooled, "ratio_to_stereo", ratio)
    stats.put_means(
        pooled,
        ctx.seed + 102,
        mean_2d_error_px=[r.outcomes[c].rms_2d_px for r in ok for c in ("left", "right")],
    )
    pooled["fits"] = fit_error_distributions(mono).as_dict()
    pooled["paper_mean_3d_error_m"], pooled["paper_var_3d_error_m2"] = PAPER["mono"]
    sweep: dict[str, list[dict[str, Any]]] = {}
    for param, values in SWEEP.items():
        for j, v in enumerate(values):
            group = [r for r in sweep_runs if r.tags["param"] == param and r.tags["value"] == v]
            if group:
                iv = ratio_interval(
                    paired_errors(group, ("left", "right", "stereo")), ctx.seed + 200 + j
                )
                sweep.setdefault(param, []).append(stats.with_ci({"value": v}, "ratio", iv))
    s: dict[str, Any] = {
        "goal_noise_px": ctx.goal_noise,
        "laws": laws_summary,
        "mono_pooled": pooled,
        "ratio_mono_over_stereo": ratio.value,
        "ratio_mono_over_stereo_ci95": ratio.ci,
        "paper_ratio_mono_over_stereo": PAPER_RATIO,
        "rig_geometry": dataclasses.asdict(_geometry(ctx)),
        "steps_max": ctx.steps,
        "sweep": sweep,
        "sweep_positions": _sweep_positions(ctx) if sweep else 0,
        "failures": {str(r.position): r.failures for r in main_runs if r.failures},
        "reached_tolerance": {"error_3d_m": REACHED_3D_M, "error_px": REACHED_PX},
        "bias_positions": _bias_positions(ctx),
    }
    s.update(claim_statistics(ctx, main_runs, bias_runs, errors))
    s["sentences"] = _sentences(s, errors, ok, ctx.seed)
    return s


# -- the statistics behind the claims ---------------------------------------------------------
def _var_ratio(a: np.ndarray, b: np.ndarray, axis: int = -1) -> Any:
    return np.var(a, ddof=1, axis=axis) / np.var(b, ddof=1, axis=axis)


def _qm_ratio(a: np.ndarray, b: np.ndarray, axis: int = -1) -> Any:
    return np.sqrt(np.mean(a * a, axis=axis) / np.mean(b * b, axis=axis))


def _mono_var_ratio(left: np.ndarray, right: np.ndarray, stereo: np.ndarray, axis: int = -1) -> Any:
    """Variance of the pooled monocular errors (left and right of each position) over the
    variance of stereo's, with the positions as the units (a resample draws a position's
    three runs together)."""
    pooled = np.concatenate([left, right], axis=axis)
    return np.var(pooled, ddof=1, axis=axis) / np.var(stereo, ddof=1, axis=axis)


def mono_variance_ratio_ci(errors: dict[str, np.ndarray], seed: int) -> stats.Interval:
    """Variance of the pooled monocular 3-D errors over stereo's and its interval: the
    bootstrap resamples the positions (each with its left, right and stereo runs), n =
    positions, not the 2n pooled rows (stereo duplicated against them, as before)."""
    return stats.bootstrap_ci(
        [errors["left"], errors["right"], errors["stereo"]], _mono_var_ratio, seed, paired=True
    )


def _eig_ratios(x: np.ndarray, y: np.ndarray, z: np.ndarray, axis: int = -1) -> Any:
    v = np.stack([np.moveaxis(c, axis, -1) for c in (x, y, z)], axis=-2)  # (..., 3, n)
    v = v - v.mean(-1, keepdims=True)
    cov = np.einsum("...in,...jn->...ij", v, v) / (v.shape[-1] - 1)
    ev = np.linalg.eigvalsh(cov)
    return ev[..., 2] / np.maximum(ev[..., 0], 1e-300)


def outcome_statistics(outs: Sequence[Any], seed: int) -> dict[str, Any]:
    """Fractions of each outcome (Wilson intervals) and the 3-D error of all, settled and
    reached runs (means with intervals, and n)."""
    n = len(outs)
    kinds = [outcome_of_run(o) for o in outs]
    d: dict[str, Any] = {"n": n}
    for k in OUTCOMES:
        stats.with_ci(d, k.replace(" ", "_"), proportion(kinds.count(k), n))
    for j, (name, keep) in enumerate(
        (
            ("all", lambda o: True),
            ("settled", lambda o: o.converged),
            ("reached", lambda o: o.reached),
            ("stalled", lambda o: o.stalled),
        )
    ):
        e = [o.error_3d_m for o in outs if keep(o)]
        r2 = [o.rms_2d_px**2 for o in outs if keep(o)]
        sub: dict[str, Any] = {
            "n": len(e),
            "rms_2d_px": float(np.sqrt(np.mean(r2))) if r2 else None,
        }
        stats.with_ci(sub, "mean_3d_error_m", stats.mean_ci(e, seed + j))
        d[f"{name}_runs"] = sub
    return d


def camera_frame_errors(
    results: Sequence[TrialOutcome], law: str, rotations: dict[int, np.ndarray]
) -> np.ndarray:
    """(n, 3) final centroid errors of ``law`` in the left camera's frame (z: optical axis)."""
    return np.array(
        [
            rotations[r.position].T @ r.outcomes[law].centroid_error_m
            for r in results
            if law in r.outcomes and r.position in rotations
        ]
    )


def isotropy(e: np.ndarray, seed: int) -> dict[str, Any]:
    """Eigenvalues of the covariance of (n, 3) errors, largest / smallest with its interval,
    and the angle of the principal axis to the optical axis."""
    d: dict[str, Any] = {"n": len(e)}
    if len(e) < 4:
        stats.with_ci(
            d, "eig_ratio_max_min", stats.Interval(float("nan"), float("nan"), float("nan"))
        )
        return d
    w, v = np.linalg.eigh(np.cov(e.T))
    d["eigenvalues_m2"] = w[::-1].tolist()
    d["eig_ratio_mid_min"] = float(w[1] / w[0])
    d["principal_axis_to_optical_axis_deg"] = float(np.degrees(np.arccos(min(1.0, abs(v[2, 2])))))
    stats.with_ci(
        d,
        "eig_ratio_max_min",
        stats.bootstrap_ci([e[:, 0], e[:, 1], e[:, 2]], _eig_ratios, seed, paired=True),
    )
    return d


def fit_tests(x: np.ndarray, seed: int) -> dict[str, Any]:
    """The two readings of "the norm is chi2(3)": parametric-bootstrap KS and the free shape.

    ``model``: the isotropic Gaussian (Maxwell on the norm = chi2(3) on its square), with
    the df of a free chi; ``literal``: a chi2(3) density on the norm itself (gamma of shape
    1.5), with the shape of a free gamma.
    """
    d: dict[str, Any] = {"n": int(len(x))}
    if len(x) < 3:
        return d
    for key, model, shape, fn in (
        ("model", "maxwell", 3.0, chi_df),
        ("literal", "chi2_norm", 1.5, gamma_shape),
    ):
        D, p = parametric_ks(x, model, seed=seed)
        sub: dict[str, Any] = {"ks_statistic": D, "ks_pvalue_parametric": p, "model_shape": shape}
        stats.with_ci(sub, "free_shape", stats.bootstrap_ci([x], fn, seed + 1))  # type: ignore[arg-type]
        d[key] = sub
    return d


def predicted_2d_ratio(points: int, dof: int = 6) -> float:
    """Stereo over mono RMS image residual at convergence under i.i.d. goal noise.

    Least squares: with k goal coordinates and ``dof`` controlled DOF, the residual is the
    goal noise projected onto a (k - dof)-dimensional space, E|r|^2 = sigma^2 (k - dof).
    Per point and image: mono k = 2m over m point-images, stereo k = 4m over 2m; the ratio
    of root-mean-square residuals is sqrt(((4m - dof) / 2m) / ((2m - dof) / m)).
    """
    m = int(points)
    return float(np.sqrt(((4 * m - dof) / (2 * m)) / ((2 * m - dof) / m)))


def controlled_dof(robot_name: str, rig: Any) -> tuple[int, int]:
    """Control points m and the rank of one camera's image Jacobian (2m x 6) at the goal:
    the DOF a law's least squares removes from the goal noise."""
    from ..geometry.stereo import camera_rows
    from ..robot.kinematics import KinematicState

    setup = robot(robot_name)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    J = kin.image_jacobian(rig, setup.points_tool).jacobian
    m = len(setup.points_tool)
    return m, int(np.linalg.matrix_rank(J[camera_rows("left", m)]))


def claim_statistics(
    ctx: Context,
    main_runs: Sequence[TrialOutcome],
    bias_runs: Sequence[TrialOutcome],
    errors: dict[str, np.ndarray],
) -> dict[str, Any]:
    """Everything the claims are judged from: ratios to stereo, 2-D check, fits,
    isotropy, 3-D straightness, per-camera bias."""
    seed = ctx.seed + 500
    ok = [r for r in main_runs if all(law in r.outcomes for law in LAWS)]
    n = len(ok)
    d: dict[str, Any] = {"paired_positions": n}
    ratios: dict[str, Any] = {}
    for k, law in enumerate(("left", "right")):
        r: dict[str, Any] = {
            "paper_mean_ratio": PAPER[law][0] / PAPER["stereo"][0],
            "paper_var_ratio": PAPER[law][1] / PAPER["stereo"][1],
        }
        stats.with_ci(
            r,
            "mean_ratio",
            stats.ratio_of_means_ci(errors[law], errors["stereo"], seed + k, paired=True),
        )
        stats.with_ci(
            r,
            "var_ratio",
            stats.bootstrap_ci(
                [errors[law], errors["stereo"]], _var_ratio, seed + 10 + k, paired=True
            ),
        )
        ratios[law] = r
    mono_vs = mono_variance_ratio_ci(errors, seed + 12)
    ratios["mono"] = stats.with_ci(
        {"paper_var_ratio": PAPER["mono"][1] / PAPER["stereo"][1]}, "var_ratio", mono_vs
    )
    d["ratios_to_stereo"] = ratios
    st = np.array([r.outcomes["stereo"].rms_2d_px for r in ok])
    mono = np.sqrt(
        np.array(
            [
                (r.outcomes["left"].rms_2d_px ** 2 + r.outcomes["right"].rms_2d_px ** 2) / 2
                for r in ok
            ]
        )
    )
    rigs = generate_rigs(robot(ctx.robot), ctx.positions, ctx.seed, _geometry(ctx))
    m, dof = controlled_dof(ctx.robot, rigs[0].rig)
    d["rms_2d"] = stats.with_ci(
        {
            "stereo_px": float(np.sqrt(np.mean(st**2))) if n else float("nan"),
            "mono_px": float(np.sqrt(np.mean(mono**2))) if n else float("nan"),
            "control_points": m,
            "dof": dof,
            "predicted_ratio": predicted_2d_ratio(m, dof),
        },
        "ratio_stereo_over_mono",
        stats.bootstrap_ci([st, mono], _qm_ratio, seed + 20, paired=True),
    )
    samples = {
        "left": errors["left"],
        "right": errors["right"],
        "stereo": errors["stereo"],
        "mono": np.concatenate([errors["left"], errors["right"]]),
    }
    d["fit_tests"] = {
        k: fit_tests(x, seed + 30 + 3 * j) for j, (k, x) in enumerate(samples.items())
    }
    rot = {i: p.rig.left.rotation for i, p in enumerate(rigs)}
    frame = {law: camera_frame_errors(ok, law, rot) for law in ("left", "right", "stereo")}
    frame["mono"] = np.vstack([frame["left"], frame["right"]])
    d["isotropy"] = {k: isotropy(e, seed + 50 + j) for j, (k, e) in enumerate(frame.items())}
    straight = {law: np.array([r.outcomes[law].path_straightness for r in ok]) for law in LAWS}
    mono_s = (straight["left"] + straight["right"]) / 2
    sd: dict[str, Any] = {}
    for j, (law, v) in enumerate(straight.items()):
        stats.with_ci(sd, law, stats.mean_ci(v, seed + 60 + j))
    stats.with_ci(sd, "mono", stats.mean_ci(mono_s, seed + 65))
    d["straightness_3d"] = stats.with_ci(
        sd, "stereo_minus_mono", stats.difference_ci(straight["stereo"], mono_s, seed + 70)
    )
    stats.with_ci(
        d,
        "right_over_left",
        stats.ratio_of_means_ci(errors["right"], errors["left"], seed + 90, paired=True),
    )
    d["bias"] = bias_statistics(ctx, ok, bias_runs, seed + 80)
    return d


def bias_statistics(
    ctx: Context, ok: Sequence[TrialOutcome], bias_runs: Sequence[TrialOutcome], seed: int
) -> dict[str, Any]:
    """The per-camera bias condition against the same positions without it."""
    laws = ("left", "right", "stereo")
    base = {r.position: r for r in ok}
    pairs = [
        (base[r.position], r)
        for r in bias_runs
        if r.position in base and all(law in r.outcomes for law in laws)
    ]
    d: dict[str, Any] = {"factor": ctx.right_noise_factor, "positions": len(pairs)}
    if not pairs:
        return d
    e0 = {law: np.array([a.outcomes[law].error_3d_m for a, _ in pairs]) for law in laws}
    e1 = {law: np.array([b.outcomes[law].error_3d_m for _, b in pairs]) for law in laws}
    stats.with_ci(
        d, "right_over_left", stats.ratio_of_means_ci(e1["right"], e1["left"], seed, paired=True)
    )
    stats.with_ci(
        d,
        "right_over_left_unbiased",
        stats.ratio_of_means_ci(e0["right"], e0["left"], seed + 1, paired=True),
    )
    for j, law in enumerate(laws):
        stats.with_ci(
            d,
            f"{law}_biased_over_unbiased",
            stats.ratio_of_means_ci(e1[law], e0[law], seed + 2 + j, paired=True),
        )
    stats.with_ci(d, "mono_over_stereo", ratio_interval(e1, seed + 6))
    return d


def _sentences(
    s: dict[str, Any], errors: dict[str, np.ndarray], ok: Sequence[TrialOutcome], seed: int
) -> dict[str, str]:
    """Every comparison of the report, computed from the numbers."""
    mp = s["mono_pooled"]
    out = {}
    r = stats.Interval(mp["ratio_to_stereo"], *mp["ratio_to_stereo_ci95"])
    out["ratio"] = (
        stats.compare_sentence("pooled mono", "stereo", r, "3-D error", ratio=True).sentence
        + f" The paper's ratio {PAPER_RATIO:.2f} is "
        f"{'inside' if r.low <= PAPER_RATIO <= r.high else 'outside'} this interval."
    )
    mono2d = np.array(
        [(o.outcomes["left"].rms_2d_px + o.outcomes["right"].rms_2d_px) / 2 for o in ok]
    )
    st2d = np.array([o.outcomes["stereo"].rms_2d_px for o in ok])
    out["2d"] = stats.compare_sentence(
        "stereo",
        "mono (mean of left and right)",
        stats.difference_ci(st2d, mono2d, seed + 300),
        "2-D error at convergence",
        unit="px",
    ).sentence
    diff = np.abs(errors["constrained"] - errors["stereo"])
    out["pair"] = (
        f"Stacked and constrained final 3-D errors differ by at most "
        f"{diff.max(initial=0.0):.2g} m over {len(diff)} positions (noiseless "
        "measurements: G J = 0 makes the laws identical up to rounding)."
    )
    out["left_right"] = stats.compare_sentence(
        "the right law",
        "the left law",
        stats.ratio_of_means_ci(errors["right"], errors["left"], seed + 301, paired=True),
        "3-D error",
        ratio=True,
    ).sentence + (
        f" (paper: right / left = {PAPER['right'][0] / PAPER['left'][0]:.2f}; this simulation "
        "has no per-camera bias, so a difference can only come from the rig geometry.)"
    )
    return out


def _sweep_text(sweep: dict[str, list[dict[str, Any]]]) -> str:
    """What the sweep shows, with its numbers: how far the ratio moves per parameter."""
    parts, spans = [], {}
    for param, pts in sweep.items():
        rs = [p["ratio"] for p in pts]
        spans[param] = max(rs) / min(rs)
        a, b = pts[0], pts[-1]
        excl = not (
            a["ratio_ci95"][1] >= b["ratio_ci95"][0] and b["ratio_ci95"][1] >= a["ratio_ci95"][0]
        )
        parts.append(
            f"{param} {a['value']:g} -> {b['value']:g} {SWEEP_UNITS[param]}: ratio "
            f"{a['ratio']:.2f} -> {b['ratio']:.2f} (range {min(rs):.2f}..{max(rs):.2f}; "
            f"the end points' intervals {'do not overlap' if excl else 'overlap'})"
        )
    if not spans:
        return ""
    top = max(spans, key=spans.get)  # type: ignore[arg-type]
    low = min(spans, key=spans.get)  # type: ignore[arg-type]
    return (
        "; ".join(parts) + f". The ratio depends most on the {top} (max / min "
        f"{spans[top]:.2f}) and least on the {low} ({spans[low]:.2f})."
    )


def report(ctx: Context, summary: dict[str, Any], results: list[TrialOutcome], rep: Report) -> None:
    """Tables, figures and sentences."""
    out = ctx.out
    main_runs = [r for r in results if _is_main(r)]
    ok = [r for r in main_runs if all(law in r.outcomes for law in LAWS)]
    errors = paired_errors(main_runs, LAWS)
    mono = np.concatenate([errors["left"], errors["right"]])
    residuals = {law: np.vstack([r.outcomes[law].residual_px for r in ok]) for law in LAWS}
    fits = {law: fit_error_distributions(errors[law]) for law in LAWS}
    fits["mono (left+right)"] = fit_error_distributions(mono)
    geometry = _geometry(ctx)
    sweep = summary["sweep"]
    sent = summary["sentences"]
    laws = summary["laws"]
    rep.text(
        f"{summary['positions']} rig positions around the {summary['robot']} robot (seed "
        f"{summary['seed']}; {geometry.describe()}). The robot is servoed from S to S* with "
        f"s* drawn with a Gaussian error of {summary['goal_noise_px']:g} px per coordinate; "
        f"noiseless measurements, Jacobian at the current pose, gain x dt = 0.3, at most "
        f"{ctx.steps} cycles (stopping once still). The 3-D error is the mean distance of the "
        f"4 control points to their true goal positions; the 2-D error is the RMS residual "
        f"s - s* in the images the law servoes. Variances are sample variances (ddof = 1); "
        "[low, high] are 95 % bootstrap intervals over positions."
    )
    rep.heading("3-D positioning error at convergence (Figures 6 and 7)")
    rows = []
    for law in ("left", "right", "stereo", "constrained"):
        p = laws[law]
        rows.append(
            [
                law,
                stats.cell(p, "mean_3d_error_m"),
                stats.cell(p, "var_3d_error_m2"),
                p["paper_mean_3d_error_m"] if p["paper_mean_3d_error_m"] else "-",
                p["paper_var_3d_error_m2"] if p["paper_var_3d_error_m2"] else "-",
                stats.cell(p, "mean_2d_error_px"),
            ]
        )
    mp = summary["mono_pooled"]
    rows.append(
        [
            "mono (left+right pooled)",
            stats.cell(mp, "mean_3d_error_m"),
            stats.cell(mp, "var_3d_error_m2"),
            PAPER["mono"][0],
            PAPER["mono"][1],
            stats.cell(mp, "mean_2d_error_px"),
        ]
    )
    rep.table(
        [
            "law",
            "mean 3-D error [m]",
            "variance [m^2]",
            "paper mean [m]",
            "paper variance [m^2]",
            "mean 2-D error [px]",
        ],
        rows,
        3,
    )
    rep.text(
        f"**Ratio mono / stereo = {stats.cell(mp, 'ratio_to_stereo')}** (paper {PAPER_RATIO:.2f} = "
        f"0.0108 / 0.0047), at goal noise {summary['goal_noise_px']:g} px with a "
        f"{geometry.baseline_m:g} m baseline at {geometry.distance_m:g} m. " + sent["ratio"]
    )
    rep.text(sent["2d"] + " " + sent["pair"] + " " + sent["left_right"])
    _report_outcomes(summary, rep)
    _report_ratios(summary, rep)
    rep.heading("Fitted distributions", 3)
    frows = []
    for name, f in fits.items():
        for fit in (f.maxwell_norm, f.chi2_squared, f.chi2_norm, f.chi_free_norm):
            frows.append(
                [
                    name,
                    fit.name,
                    ", ".join(f"{v:.3g}" for v in fit.params),
                    fit.ks_statistic,
                    fit.ks_pvalue,
                    "yes" if fit.accepted else "no",
                ]
            )
    rep.table(
        ["sample", "fit", "params (shape, loc, scale)", "KS D", "KS p", "not rejected"], frows, 3
    )
    rep.text(
        "Which fits: "
        + " ".join(f"*{n}*: {f.verdict()}" for n, f in fits.items())
        + " The norm of an isotropic 3-D Gaussian error is Maxwell (chi, 3 DOF) and its square is "
        'sigma^2 chi2(3), so the paper\'s "chi2(3)" for the norm is, strictly, the law of the '
        "squared norm. The free-DOF chi measures anisotropy: when one direction of the error "
        "dominates (e.g. depth), the effective DOF falls from 3 toward 1. With such errors a "
        "chi2(3) density on the norm itself (a gamma of shape 1.5) can fit the sample "
        "empirically while the isotropic model behind it (Maxwell) is rejected. KS p-values "
        "use parameters fitted on the same data and are optimistic."
    )
    _report_fit_tests(summary, rep)
    _report_isotropy(summary, rep)
    rep.figure(
        figures.error_histograms(
            {k: errors[k] for k in ("left", "right", "stereo")},
            fits,
            "3-D error at convergence (Figure 6)",
        ),
        "fig6_error_3d_histograms.png",
        "Figure 6: 3-D error at convergence per law, |e| in mm (top) and |e|^2 in mm^2 "
        "(bottom), with the fitted Maxwell, chi2(3)-on-|e| and free-chi densities. Look at "
        "the spread of each law (the x scale) and at which curve follows the histogram",
    )
    rep.figure(
        figures.error_histograms(
            {"mono (left+right)": mono, "stereo": errors["stereo"]},
            fits,
            "pooled mono vs stereo (Figure 7)",
        ),
        "fig7_mono_pooled_vs_stereo.png",
        "Figure 7: pooled mono (left and right runs) against stereo, in mm and mm^2. Look "
        "at the mean in each title: their ratio is the paper's 2.3",
    )
    rep.figure(
        figures.per_position(
            {k: errors[k] for k in ("left", "right", "stereo")},
            "3-D error [mm]",
            "3-D error per rig position",
            scale=1e3,
        ),
        "error_3d_per_position.png",
        "3-D error per rig position, one line per law: look for positions where stereo is "
        "not the lowest",
    )
    rep.heading("2-D error at convergence (Figure 5)")
    panels = {
        "left image (left law)": residuals["left"],
        "right image (right law)": residuals["right"],
        "mono pooled": np.vstack([residuals["left"], residuals["right"]]),
        "stereo (both images)": residuals["stereo"],
    }
    rep.table(
        ["sample", "RMS [px]", "mean du [px]", "mean dv [px]", "std du [px]", "std dv [px]"],
        [
            [
                k,
                float(np.sqrt(np.mean(np.sum(v * v, 1)))),
                float(v[:, 0].mean()),
                float(v[:, 1].mean()),
                float(v[:, 0].std()),
                float(v[:, 1].std()),
            ]
            for k, v in panels.items()
        ],
        3,
    )
    rep.figure(
        figures.residual_densities(panels, "residual s - s* at convergence (Figure 5)"),
        "fig5_error_2d_densities.png",
        "Figure 5: 2-D residual densities",
    )
    r2 = summary["rms_2d"]
    rep.text(
        f"Root-mean-square residual over positions: stereo {r2['stereo_px']:.3f} px, mono "
        f"{r2['mono_px']:.3f} px, ratio {stats.cell(r2, 'ratio_stereo_over_mono')}. Least "
        f"squares predicts it from the setup: with {r2['control_points']} points and "
        f"{r2['dof']} controlled DOF the residual is the goal noise projected onto "
        f"4m - {r2['dof']} = {4 * r2['control_points'] - r2['dof']} (stereo, over 2m "
        f"point-images) or 2m - {r2['dof']} = {2 * r2['control_points'] - r2['dof']} (mono, "
        "over m) dimensions (the DOF: the rank of one camera's Jacobian at the goal): ratio "
        f"{r2['predicted_ratio']:.3f}. The interval "
        + (
            "contains"
            if _iv(r2, "ratio_stereo_over_mono").low
            <= r2["predicted_ratio"]
            <= _iv(r2, "ratio_stereo_over_mono").high
            else "does not contain"
        )
        + " it: the paper's 2-D observation is a consequence of the setup, a check."
    )
    rep.heading("Trajectories (Figure 4) and straightness")
    rep.table(
        [
            "law",
            "image straightness left",
            "image straightness right",
            "3-D path straightness",
            "mean iterations",
            "converged",
        ],
        [
            [
                law,
                laws[law]["image_straightness_left"],
                laws[law]["image_straightness_right"],
                laws[law]["path_straightness"],
                laws[law]["mean_iterations"],
                laws[law]["converged_fraction"],
            ]
            for law in LAWS
        ],
        5,
    )
    st_l, st_r = (
        laws["stereo"]["image_straightness_left"],
        laws["stereo"]["image_straightness_right"],
    )
    rep.text(
        "Straightness = chord / length of each point's image path (1 = straight), averaged "
        "over points and positions; 3-D: of the control points' centroid. "
        f"Left law: {laws['left']['image_straightness_left']:.5f} in its own image, "
        f"{laws['left']['image_straightness_right']:.5f} in the other; right law: "
        f"{laws['right']['image_straightness_right']:.5f} in its own, "
        f"{laws['right']['image_straightness_left']:.5f} in the other; stereo: {st_l:.5f} / "
        f"{st_r:.5f}. "
        "(Figure 4 of the paper has the Jacobian re-estimated from the images: see the "
        "smoothness study.)"
    )
    s3 = summary["straightness_3d"]
    rep.text(
        f"3-D path straightness (Remark 2): stereo {stats.cell(s3, 'stereo', 4)}, mono (mean of "
        f"left and right per position) {stats.cell(s3, 'mono', 4)}; stereo - mono "
        f"{stats.cell(s3, 'stereo_minus_mono', 3)}, paired by position. "
        + (
            "Stereo's 3-D paths are the straighter."
            if _iv(s3, "stereo_minus_mono").low > 0
            else "Monocular 3-D paths are the straighter."
            if _iv(s3, "stereo_minus_mono").high < 0
            else "No difference is shown."
        )
        + " (1 = straight; the image paths of the "
        "same runs are in the table above.)"
    )
    example = next((r for r in results if r.traces), None)
    if example is not None and example.traces:
        tr = {
            f"{law} (S={image_straightness(t.features).mean():.4f})": t
            for law, t in example.traces.items()
            if law != "constrained"
        }
        rig = next(t.rig for t in tasks(ctx) if t.position == example.position)
        path = plot_image_trajectories(tr, rig, out / "fig4_image_trajectories.png")
        rep.link(
            path,
            f"Figure 4: image trajectories at rig position {example.position} "
            "(S = mean image straightness)",
        )
        path = plot_tool_paths(dict(example.traces), out / "tool_paths.png")
        rep.link(path, f"3-D paths of the tool at rig position {example.position}")
    if sweep:
        rep.heading("How the ratio moves: noise, baseline, distance")
        rep.text(
            f"Each point: {summary['sweep_positions']} rig positions (same seed), one parameter "
            "changed from the default. " + _sweep_text(sweep)
        )
        srows = [[p, x["value"], stats.cell(x, "ratio")] for p, pts in sweep.items() for x in pts]
        rep.table(["parameter", "value", "ratio mono / stereo [95 % CI]"], srows, 3)
        pts = {p: [(x["value"], x["ratio"], *x["ratio_ci95"]) for x in v] for p, v in sweep.items()}
        rep.figure(
            figures.sweep_plot(
                pts,
                SWEEP_UNITS,
                PAPER_RATIO,
                {
                    "goal noise": summary["goal_noise_px"],
                    "baseline": geometry.baseline_m,
                    "distance": geometry.distance_m,
                },
            ),
            "ratio_sweep.png",
            "Ratio mono / stereo against noise, baseline and distance",
        )
    _report_bias(summary, rep)
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- position {k}: {v}" for k, v in summary["failures"].items()))


def _report_outcomes(summary: dict[str, Any], rep: Report) -> None:
    laws = summary["laws"]
    tol = summary["reached_tolerance"]
    rows = []
    for law in LAWS:
        o = laws[law]["outcomes"]

        def sub(k: str, o: dict[str, Any] = o) -> str:
            r = o[f"{k}_runs"]
            return f"{stats.cell(r, 'mean_3d_error_m', 3, 1e3)} (n = {r['n']})"

        rows.append(
            [law]
            + [stats.cell(o, k.replace(" ", "_"), 2) for k in OUTCOMES]
            + [sub("all"), sub("settled"), sub("reached")]
        )
    rep.table(
        [
            "law",
            *(str(k) for k in OUTCOMES),
            "3-D error, all runs [mm]",
            "settled runs [mm]",
            "reached runs [mm]",
        ],
        rows,
    )
    settled = {law: laws[law]["outcomes"]["settled_runs"]["n"] for law in LAWS}
    n = laws["stereo"]["outcomes"]["n"]
    m, sigma = summary["rms_2d"]["control_points"], summary["goal_noise_px"]
    ls = {
        law: sigma * np.sqrt((k - 6) / (k / 2))
        for law, k in (("left", 2 * m), ("right", 2 * m), ("stereo", 4 * m))
    }
    stalled = [
        f"{law} {laws[law]['outcomes']['stalled_runs']['rms_2d_px']:.2f} px (least "
        f"squares {ls[law]:.2f} px)"
        for law in ("left", "right", "stereo")
        if laws[law]["outcomes"]["stalled_runs"]["n"]
    ]
    rep.text(
        "Outcome of each run (fractions with 95 % Wilson intervals): *reached* = final 3-D "
        f"error <= {1e3 * tol['error_3d_m']:g} mm and RMS image error to s* (both images) <= "
        f"{tol['error_px']:g} px; *stalled* = the controller's stall report at the end (the "
        "law at rest with its image error above the floor); *settled elsewhere* = at rest, "
        f"but neither; *unsettled* = still moving after {summary['steps_max']} cycles. Settled "
        "runs per law: "
        + ", ".join(f"{law} {k} of {n}" for law, k in settled.items())
        + ". The errors at convergence above are those of all runs; the settled runs are the "
        "ones at convergence. With noisy goals s* is attainable by no pose (8 coordinates per "
        "image, 6 DOF), so a law at rest keeps a residual and is reported stalled; the RMS "
        "image residual of the stalled runs is " + (", ".join(stalled) or "-") + ", against "
        f"the least-squares residual of {sigma:g} px goal noise in brackets: "
        + (
            "these stalls are the least-squares compromise, not local minima. "
            if stalled
            and all(
                laws[law]["outcomes"]["stalled_runs"]["rms_2d_px"] < 1.5 * ls[law]
                for law in ("left", "right", "stereo")
                if laws[law]["outcomes"]["stalled_runs"]["n"]
            )
            else "some stalls leave more than 1.5 times that residual (local minima?). "
        )
        + "The reached runs are cut at the tolerance, so their mean is truncated: it is shown, "
        "not compared."
    )


def _report_ratios(summary: dict[str, Any], rep: Report) -> None:
    rt = summary["ratios_to_stereo"]
    rows = []
    for law in ("left", "right", "mono"):
        r = rt[law]
        mean = (
            stats.cell(summary["mono_pooled"], "ratio_to_stereo")
            if law == "mono"
            else stats.cell(r, "mean_ratio")
        )
        pm = PAPER_RATIO if law == "mono" else r["paper_mean_ratio"]
        rows.append(
            [
                law,
                mean,
                f"{pm:.2f}",
                paper_ratio_band(law).text(),
                stats.cell(r, "var_ratio"),
                f"{r['paper_var_ratio']:.2f}",
                variance_band(r["paper_var_ratio"]).text(),
            ]
        )
    rep.heading("Against the paper's table, as ratios to stereo", 3)
    rep.table(
        [
            "law",
            "mean / stereo mean",
            "paper",
            "band",
            "variance / stereo variance",
            "paper",
            "band",
        ],
        rows,
    )
    rep.text(
        "The paper's means and variances are in metres for its rig and detector; a simulation's "
        "millimetres scale with the pixel noise, the focal length and the distance, so the "
        "verdicts judge each law's mean and variance as a ratio to stereo's on the same "
        "positions (paired bootstrap), which those factors cancel from to first order. Bands: "
        "the paper's own 95 % sampling interval of its ratio of means (the delta method on its "
        f"means and variances); for variances ±{100 * MEAN_BAND:.0f} % of the mean ratio, "
        "squared." + _paper_variance_note()
    )


def _paper_variance_note() -> str:
    """Whether the paper's variances exceed its squared means (no chi law with df >= 1 can)."""
    big = [k for k, (m, v) in PAPER.items() if v > m * m]
    if not big:
        return ""
    return (
        f" The paper's variance exceeds its squared mean for {', '.join(big)} (e.g. left "
        f"{PAPER['left'][1]:.2g} m^2 against {PAPER['left'][0] ** 2:.2g} m^2), which no chi "
        "law with df >= 1 allows (variance / mean^2 <= 0.57): its table may mix variances "
        "and deviations. The ratios are judged as printed."
    )


def _report_fit_tests(summary: dict[str, Any], rep: Report) -> None:
    rows = []
    for key, ft in summary["fit_tests"].items():
        for reading, model in (
            ("model", "Maxwell on |e| (= chi2(3) on |e|^2)"),
            ("literal", "chi2(3) on |e|"),
        ):
            if reading in ft:
                f = ft[reading]
                rows.append(
                    [
                        key,
                        model,
                        f"{f['ks_statistic']:.3f}",
                        f"{f['ks_pvalue_parametric']:.3g}",
                        stats.cell(f, "free_shape"),
                        f"{f['model_shape']:g}",
                        str(ft["n"]),
                    ]
                )
    rep.table(
        [
            "sample",
            "model",
            "KS D",
            "p (parametric bootstrap)",
            "free shape [95 % CI]",
            "model's shape",
            "n",
        ],
        rows,
    )
    mo = summary["fit_tests"].get("stereo", {}).get("model")
    if mo:
        rep.text(
            "The p-values above come from a parametric bootstrap (Lilliefors: the scale is "
            "refitted on each simulated sample), so unlike the plain KS p-values of the table "
            "before they are not optimistic. The free shape is the df of a free chi "
            "(Maxwell: 3) or the shape of a free gamma (chi2(3) on the norm: 1.5), with a "
            f"bootstrap interval; stereo's chi df {stats.cell(mo, 'free_shape')} "
            + (
                "excludes"
                if _iv(mo, "free_shape").high < 3 or _iv(mo, "free_shape").low > 3
                else "contains"
            )
            + " 3."
        )


def _report_isotropy(summary: dict[str, Any], rep: Report) -> None:
    rows = []
    for key, iso in summary["isotropy"].items():
        if "eigenvalues_m2" not in iso:
            continue
        ev = ", ".join(f"{1e6 * v:.3g}" for v in iso["eigenvalues_m2"])
        rows.append(
            [
                key,
                ev,
                stats.cell(iso, "eig_ratio_max_min"),
                f"{iso['eig_ratio_mid_min']:.3g}",
                f"{iso['principal_axis_to_optical_axis_deg']:.0f}",
                str(iso["n"]),
            ]
        )
    if not rows:
        return
    rep.heading("Isotropy of the 3-D error", 3)
    rep.table(
        [
            "sample",
            "eigenvalues [mm^2]",
            "largest / smallest",
            "middle / smallest",
            "principal axis to optical axis [deg]",
            "n",
        ],
        rows,
    )
    st = summary["isotropy"].get("stereo", {})
    if "eigenvalues_m2" in st:
        rep.text(
            "Eigenvalues of the covariance of the final centroid error, expressed in the left "
            "camera's frame of each position (z = optical axis), with a bootstrap interval of "
            f"their spread. Stereo: {stats.cell(st, 'eig_ratio_max_min')}, principal axis "
            f"{st['principal_axis_to_optical_axis_deg']:.0f} deg from the optical axis: "
            + (
                "the error is elongated along the line of sight (depth), so it is not isotropic "
                "and its norm cannot be Maxwell / chi with 3 DOF. "
                if _iv(st, "eig_ratio_max_min").low > ISOTROPY_BAND.high
                else "no anisotropy beyond the band is shown. "
            )
            + "Isotropy would need the largest / smallest ratio inside "
            f"{ISOTROPY_BAND.text()} (per-axis deviations within a factor 2)."
        )


def _report_bias(summary: dict[str, Any], rep: Report) -> None:
    b = summary.get("bias", {})
    if not b.get("positions"):
        return
    f = b["factor"]
    rep.heading("Per-camera bias: a worse right camera")
    rep.text(
        f"The first {b['positions']} positions again, with the same s* draws, but the right "
        f"image's goal error multiplied by {f:g} (a camera with worse detection: blur, "
        "specularity). Measurements stay noiseless."
    )
    rows = [
        [law, stats.cell(b, f"{law}_biased_over_unbiased")] for law in ("left", "right", "stereo")
    ]
    rep.table(["law", "3-D error with the bias / without"], rows)
    rep.text(
        f"Right / left = {stats.cell(b, 'right_over_left')} with the bias, "
        f"{stats.cell(b, 'right_over_left_unbiased')} without (the paper: "
        f"{PAPER['right'][0] / PAPER['left'][0]:.2f}); mono / stereo with the bias "
        f"{stats.cell(b, 'mono_over_stereo')}. A monocular law sees only its own camera, so "
        f"the left law is unchanged and the right law's error scales by {f:g} (linear error "
        "propagation); stereo averages both images and grows by less."
    )


def _iv(d: dict[str, Any], key: str) -> stats.Interval:
    lo, hi = d.get(key + "_ci95") or (float("nan"), float("nan"))
    nan = float("nan")
    return stats.Interval(
        nan if d.get(key) is None else float(d[key]),
        nan if lo is None else float(lo),
        nan if hi is None else float(hi),
    )


def _isotropy_ruling(iso: dict[str, Any]) -> Ruling:
    """:func:`value_verdict` of the eigenvalue spread against isotropy's 1 (not a number of
    the paper: what its chi2(3) model assumes)."""
    r = value_verdict(_iv(iso, "eig_ratio_max_min"), 1.0, ISOTROPY_BAND, n=iso["n"])
    return r._replace(evidence=r.evidence.replace("the paper's 1", "isotropy's 1"))


def claims(s: dict[str, Any]) -> list[Claim]:
    """The section 5.2 claims, each judged from an interval with its sample size."""
    n = int(s.get("paired_positions", s["positions"]))
    geo = s["rig_geometry"]
    rig = (
        f"{s['goal_noise_px']:g} px goal noise, {geo['baseline_m']:g} m baseline at "
        f"{geo['distance_m']:g} m; the ratio depends on the rig (see the sweep)"
    )
    out = [
        Claim.ruled(
            "Stereo is about 2.3 times more accurate in 3-D than one camera (section 5.2.3)",
            value_verdict(
                _iv(s["mono_pooled"], "ratio_to_stereo"),
                PAPER_RATIO,
                paper_ratio_band("mono"),
                null=1.0,
                n=n,
            ),
            f"mono / stereo mean 3-D error; band: the paper's sampling interval; {rig}",
            section="5.2.3",
            paper=paper_ratio_text("mono"),
            figure="fig7_mono_pooled_vs_stereo.png",
        )
    ]
    r2 = s["rms_2d"]
    out.append(
        Claim.ruled(
            "2-D error at convergence is larger for stereo than for mono (section 5.2.2)",
            check_verdict(
                _iv(r2, "ratio_stereo_over_mono"),
                r2["predicted_ratio"],
                relative_band(r2["predicted_ratio"], CHECK_BAND),
                f"least squares under i.i.d. goal noise, {r2['control_points']} points, "
                f"{r2['dof']} DOF",
                n=n,
            ),
            f"stereo / mono root-mean-square image residual ({r2['stereo_px']:.3f} / "
            f"{r2['mono_px']:.3f} px); follows from the setup, band ±{100 * CHECK_BAND:.0f} %",
            kind=CHECK_KIND,
            section="5.2.2",
            figure="fig5_error_2d_densities.png",
            why="least squares: with i.i.d. goal noise the residual of a fit with more "
            "equations per DOF is larger, by the predicted ratio",
        )
    )
    rt = s["ratios_to_stereo"]
    for law in ("left", "right"):
        out.append(
            Claim.ruled(
                f"Mean 3-D error {law} / stereo = {rt[law]['paper_mean_ratio']:.2f} (table of "
                "section 5.2.3, as a ratio to stereo)",
                value_verdict(
                    _iv(rt[law], "mean_ratio"),
                    rt[law]["paper_mean_ratio"],
                    paper_ratio_band(law),
                    null=1.0,
                    n=n,
                ),
                "band: the paper's sampling interval; ratios, not mm: absolute errors scale "
                "with the rig and the pixel noise",
                section="5.2.3",
                paper=paper_ratio_text(law),
                figure="fig6_error_3d_histograms.png",
            )
        )
    for law in ("left", "right", "mono"):
        pv = rt[law]["paper_var_ratio"]
        mean = rt[law].get("mean_ratio", s["mono_pooled"].get("ratio_to_stereo", math.nan))
        pred = float(mean) ** 2
        ok = math.isfinite(pred) and pred > 0
        out.append(
            Claim.ruled(
                f"Variance of the 3-D error {law} / stereo = {pv:.2f} (tables of section "
                "5.2.3): about the squared mean ratio",
                check_verdict(
                    _iv(rt[law], "var_ratio"),
                    pred if ok else math.nan,
                    variance_band(pred) if ok else Band(math.nan, math.nan),
                    f"the measured mean ratio {mean:.3g}, squared",
                    n=n,
                ),
                f"band: the ±{100 * MEAN_BAND:.0f} % band of a mean, squared; the paper's "
                f"{pv:.2f} against its squared mean ratio "
                f"{(PAPER[law][0] / PAPER['stereo'][0]) ** 2:.2f}",
                kind=CHECK_KIND,
                section="5.2.3",
                paper=f"{pv:.2f}",
                figure="fig6_error_3d_histograms.png",
                why="errors of one shape scaled by the mean ratio: the variance ratio is "
                "the mean ratio squared, no independent information",
            )
        )
    for key, name in (("mono", "mono (left+right)"), ("stereo", "stereo")):
        ft = s["fit_tests"][key]
        if "model" not in ft:
            continue
        mo, li = ft["model"], ft["literal"]
        out.append(
            Claim.ruled(
                f"The 3-D error norm is chi2(3) (section 5.2.3): the Gaussian model (norm chi with "
                f"3 DOF = Maxwell, squared norm chi2(3)), {name}",
                fit_verdict(
                    mo["ks_pvalue_parametric"],
                    _iv(mo, "free_shape"),
                    relative_band(3.0, SHAPE_BAND),
                    "Maxwell, KS with the scale refitted (parametric bootstrap)",
                    n=ft["n"],
                ),
                "free shape = df of a free chi",
                section="5.2.3",
                paper="chi2(3)",
                figure="fig6_error_3d_histograms.png",
            )
        )
        out.append(
            Claim.ruled(
                f"The 3-D error norm is chi2(3) (section 5.2.3): the literal reading, a chi2(3) "
                f"density on the norm itself, {name}",
                fit_verdict(
                    li["ks_pvalue_parametric"],
                    _iv(li, "free_shape"),
                    relative_band(1.5, SHAPE_BAND),
                    "chi2(3) on |e|, KS with the scale refitted (parametric bootstrap)",
                    n=ft["n"],
                ),
                "free shape = shape of a free gamma (chi2(3) = gamma of shape 1.5)",
                section="5.2.3",
                paper="chi2(3)",
                figure="fig6_error_3d_histograms.png",
            )
        )
    for key, name in (("mono", "mono (left+right)"), ("stereo", "stereo")):
        iso = s["isotropy"][key]
        out.append(
            Claim.ruled(
                f"The 3-D error is isotropic, as a chi2(3) model of its norm requires, {name}",
                _isotropy_ruling(iso),
                "largest / smallest eigenvalue of the covariance of the centroid error in the left "
                "camera's frame; band: per-axis "
                "deviations within a factor 2"
                + (
                    f"; principal axis {iso['principal_axis_to_optical_axis_deg']:.0f} deg from "
                    "the "
                    "optical axis"
                    if "principal_axis_to_optical_axis_deg" in iso
                    else ""
                ),
                section="5.2.3 (implied)",
                paper="isotropic",
                figure="fig6_error_3d_histograms.png",
            )
        )
    s3 = s["straightness_3d"]
    out.append(
        Claim.ruled(
            "Stereo forces a straight 3-D path, a straight line in one image does not (Remark 2)",
            direction_verdict(
                _iv(s3, "stereo_minus_mono"),
                0.0,
                +1,
                "3-D path straightness stereo - mono (chord / length)",
                margin=STRAIGHTNESS_MARGIN,
                n=n,
                digits=3,
            ),
            f"stereo {stats.cell(s3, 'stereo', 4)}, mono {stats.cell(s3, 'mono', 4)}",
            section="Remark 2",
            paper="straight (no number)",
            figure="tool_paths.png",
        )
    )
    b = s.get("bias", {})
    out.append(
        Claim.ruled(
            "The right camera is about twice as bad as the left (0.0142 vs 0.0074 m, "
            "section 5.2.3)",
            direction_verdict(
                _iv(s, "right_over_left"),
                1.0,
                +1,
                "right / left mean 3-D error",
                margin=CAMERA_RATIO_MARGIN,
                n=n,
            ),
            "no per-camera bias in this condition (the paper blames lighting and specularity), so "
            "a difference can only come from the rig geometry",
            section="5.2.3",
            paper=paper_ratio_text("right", "left"),
            figure="fig6_error_3d_histograms.png",
        )
    )
    if b.get("positions"):
        f = b["factor"]
        out.append(
            Claim.ruled(
                f"With a worse right camera (goal error x{f:g} in its image), right / left follows "
                "(the paper's explanation of its asymmetry)",
                direction_verdict(
                    _iv(b, "right_over_left"),
                    1.0,
                    +1,
                    "right / left mean 3-D error",
                    margin=CAMERA_RATIO_MARGIN,
                    n=b["positions"],
                ),
                f"same positions without the bias: {stats.cell(b, 'right_over_left_unbiased')}",
                kind=CHECK_KIND,
                section="5.2.3",
                holds=(QUALITATIVE,),
                why="linear propagation: a goal error x f in the right image makes the right "
                "law's 3-D error x f, the left law's unchanged",
            )
        )
        out.append(
            Claim.ruled(
                f"With the right goal error x{f:g}, the right law's 3-D error grows x{f:g}",
                check_verdict(
                    _iv(b, "right_biased_over_unbiased"),
                    f,
                    relative_band(f, CHECK_BAND),
                    "linear propagation of the right image's goal error",
                    n=b["positions"],
                ),
                f"stereo grows x{stats.cell(b, 'stereo_biased_over_unbiased')}, left "
                f"x{stats.cell(b, 'left_biased_over_unbiased')}",
                kind=CHECK_KIND,
                section="5.2.3",
                why="linear propagation of the right image's goal error",
            )
        )
    return out


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    mp = s["mono_pooled"]
    return (
        f"stereo {1e3 * s['laws']['stereo']['mean_3d_error_m']:.2f} mm, mono pooled "
        f"{1e3 * mp['mean_3d_error_m']:.2f} mm, ratio {stats.cell(mp, 'ratio_to_stereo')} "
        f"(paper {PAPER_RATIO:.2f})"
    )


STUDY = declare(
    __name__,
    name=NAME,
    title="Mono vs stereo servoing (paper, section 5.2)",
    positions=99,
    quick_positions=4,
    trial=run_trial,
    options=(
        goal_noise_option(DEFAULT_GOAL_NOISE),
        Option(
            "--distance",
            float,
            DEFAULT_GEOMETRY.distance_m,
            "rig distance to the workspace [m]",
            low=0.1,
            high=10.0,
        ),
        Option(
            "--baseline", float, DEFAULT_GEOMETRY.baseline_m, "rig baseline [m]", low=0.01, high=5.0
        ),
        steps_option(60, 40),
        Option(
            "--sweep-positions",
            int,
            30,
            "rig positions per sweep point (capped at --positions)",
            low=1,
            high=100000,
        ),
        Option("--no-sweep", bool, False, "skip the noise/baseline/distance sweep"),
        Option(
            "--right-noise-factor",
            float,
            2.0,
            "per-camera bias: the right image's goal error times this (1: no bias runs)",
            low=1.0,
            high=10.0,
        ),
        Option(
            "--bias-positions",
            int,
            30,
            "rig positions of the per-camera bias runs (capped at --positions)",
            low=1,
            high=100000,
        ),
    ),
)
main, build_parser = STUDY.main, STUDY.parser
if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
