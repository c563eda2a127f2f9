"""Study ``mono-vs-stereo`` (paper, section 5.2): 3-D and 2-D convergence quality.

N rig positions around the robot (deterministic from ``--seed``); for each, the robot
is servoed from S to S* with s* computed with Gaussian pixel error, under the left,
right, stacked-stereo and constrained laws (all with the Jacobian at the current pose).
Outputs the paper's table beside ours, fitted error distributions (Figures 6 and 7),
2-D residual densities (Figure 5), image trajectories (Figure 4), straightness, and a
sweep of the mono / stereo ratio over noise, baseline and distance.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from ..loops.metrics import image_straightness
from ..viz.plots import plot_image_trajectories, plot_tool_paths
from . import figures, stats
from .common import robot, trial_seed
from .fitting import fit_error_distributions
from .framework import Claim, Context, Option, declare, goal_noise_option, steps_option
from .report import Report
from .rigs import RigGeometry, generate_rigs
from .trials import LawRun, TrialOutcome, TrialTask, run_trial

NAME = "mono-vs-stereo"
LAWS = ("left", "right", "stereo", "constrained")
#: Paper, section 5.2.3: mean [m] and variance [m^2] of the 3-D error at convergence.
PAPER = {"left": (0.0074, 1.1e-4), "right": (0.0142, 3.6e-4), "stereo": (0.0047, 2.9e-5),
         "mono": (0.0108, 2.5e-4)}
PAPER_RATIO = PAPER["mono"][0] / PAPER["stereo"][0]
DEFAULT_GOAL_NOISE = 1.0
DEFAULT_GEOMETRY = RigGeometry(distance_m=1.0, baseline_m=0.15)
SWEEP = {
    "goal noise": [0.25, 0.5, 1.0, 2.0, 4.0],
    "baseline": [0.075, 0.15, 0.3, 0.6],
    "distance": [0.7, 1.0, 1.4, 2.0],
}
SWEEP_UNITS = {"goal noise": "px", "baseline": "m", "distance": "m"}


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
    return [TrialTask(i, robot_name, r.rig, trial_seed(seed, i), runs, goal_noise_px=noise,
                      steps=steps, keep_traces=keep_first and i == 0, tags=dict(tags or {}))
            for i, r in enumerate(rigs)]


def _geometry(ctx: Context) -> RigGeometry:
    return dataclasses.replace(DEFAULT_GEOMETRY, distance_m=ctx.distance, baseline_m=ctx.baseline)


def _sweep_positions(ctx: Context) -> int:
    return 0 if ctx.no_sweep else min(ctx.sweep_positions, ctx.positions)


def tasks(ctx: Context) -> list[TrialTask]:
    """The positions (every law), then the sweep points (left, right, stereo), tagged."""
    geometry = _geometry(ctx)
    out = _tasks(ctx.robot, geometry, ctx.positions, ctx.seed, ctx.goal_noise, ctx.steps, LAWS,
                 keep_first=True)
    k = _sweep_positions(ctx)
    for param, values in (SWEEP.items() if k else ()):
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
    return stats.bootstrap_ci([errors["left"], errors["right"], errors["stereo"]],
                              stats.mono_ratio, seed, paired=True)


def error_statistics(x: np.ndarray, seed: int) -> dict[str, Any]:
    """Mean and variance of 3-D errors [m, m^2] with their intervals."""
    d: dict[str, Any] = {}
    stats.with_ci(d, "mean_3d_error_m", stats.mean_ci(x, seed))
    stats.with_ci(d, "var_3d_error_m2", stats.var_ci(x, seed + 1))
    return d


def summarize(ctx: Context, results: list[TrialOutcome]) -> dict[str, Any]:
    """Per law: errors, means and variances with intervals, fits; the ratio; the sweep."""
    main_runs = [r for r in results if "param" not in r.tags]
    sweep_runs = [r for r in results if "param" in r.tags]
    ok = [r for r in main_runs if all(law in r.outcomes for law in LAWS)]
    errors = paired_errors(main_runs, LAWS)
    mono = np.concatenate([errors["left"], errors["right"]])
    ratio = ratio_interval(errors, ctx.seed)
    laws_summary: dict[str, Any] = {}
    for k, law in enumerate(LAWS):
        o = [r.outcomes[law] for r in ok]
        d = error_statistics(errors[law], ctx.seed + 10 * k + 1)
        d["errors_3d_m"] = [r.outcomes[law].error_3d_m if law in r.outcomes else None
                            for r in main_runs]
        stats.put_means(d, ctx.seed + 10 * k + 3,
               mean_2d_error_px=[x.rms_2d_px for x in o],
               path_straightness=[x.path_straightness for x in o],
               image_straightness_left=[x.image_straightness[:, 0].mean() for x in o],
               image_straightness_right=[x.image_straightness[:, 1].mean() for x in o],
               mean_iterations=[x.iterations for x in o],
               converged_fraction=[x.converged for x in o])
        d["fits"] = fit_error_distributions(errors[law]).as_dict()
        d["paper_mean_3d_error_m"] = PAPER.get(law, (None, None))[0]
        d["paper_var_3d_error_m2"] = PAPER.get(law, (None, None))[1]
        laws_summary[law] = d
    pooled = error_statistics(mono, ctx.seed + 100)
    stats.with_ci(pooled, "ratio_to_stereo", ratio)
    stats.put_means(pooled, ctx.seed + 102, mean_2d_error_px=[
        r.outcomes[c].rms_2d_px for r in ok for c in ("left", "right")])
    pooled["fits"] = fit_error_distributions(mono).as_dict()
    pooled["paper_mean_3d_error_m"], pooled["paper_var_3d_error_m2"] = PAPER["mono"]
    sweep: dict[str, list[dict[str, Any]]] = {}
    for param, values in SWEEP.items():
        for j, v in enumerate(values):
            group = [r for r in sweep_runs if r.tags["param"] == param and r.tags["value"] == v]
            if group:
                iv = ratio_interval(paired_errors(group, ("left", "right", "stereo")),
                                    ctx.seed + 200 + j)
                sweep.setdefault(param, []).append(
                    stats.with_ci({"value": v}, "ratio", iv))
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
    }
    s["sentences"] = _sentences(s, errors, ok, ctx.seed)
    return s


def _sentences(s: dict[str, Any], errors: dict[str, np.ndarray], ok: Sequence[TrialOutcome],
               seed: int) -> dict[str, str]:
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
    out["2d"] = stats.compare_sentence("stereo", "mono (mean of left and right)",
                                       stats.difference_ci(st2d, mono2d, seed + 300),
                                       "2-D error at convergence", unit="px").sentence
    diff = np.abs(errors["constrained"] - errors["stereo"])
    out["pair"] = (f"Stacked and constrained final 3-D errors differ by at most "
                   f"{diff.max(initial=0.0):.2g} m over {len(diff)} positions (noiseless "
                   "measurements: G J = 0 makes the laws identical up to rounding).")
    out["left_right"] = stats.compare_sentence(
        "the right law", "the left law",
        stats.ratio_of_means_ci(errors["right"], errors["left"], seed + 301, paired=True),
        "3-D error", ratio=True).sentence + (
        f" (paper: right / left = {PAPER['right'][0] / PAPER['left'][0]:.2f}; this simulation "
        "has no per-camera bias, so a difference can only come from the rig geometry.)")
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
        parts.append(f"{param} {a['value']:g} -> {b['value']:g} {SWEEP_UNITS[param]}: ratio "
                     f"{a['ratio']:.2f} -> {b['ratio']:.2f} (range {min(rs):.2f}..{max(rs):.2f}; "
                     f"the end points' intervals {'do not overlap' if excl else 'overlap'})")
    if not spans:
        return ""
    top = max(spans, key=spans.get)  # type: ignore[arg-type]
    low = min(spans, key=spans.get)  # type: ignore[arg-type]
    return ("; ".join(parts) + f". The ratio depends most on the {top} (max / min "
            f"{spans[top]:.2f}) and least on the {low} ({spans[low]:.2f}).")


def report(ctx: Context, summary: dict[str, Any], results: list[TrialOutcome], rep: Report) -> None:
    """Tables, figures and sentences."""
    out = ctx.out
    main_runs = [r for r in results if "param" not in r.tags]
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
        rows.append([law, stats.cell(p, "mean_3d_error_m"), stats.cell(p, "var_3d_error_m2"),
                     p["paper_mean_3d_error_m"] if p["paper_mean_3d_error_m"] else "-",
                     p["paper_var_3d_error_m2"] if p["paper_var_3d_error_m2"] else "-",
                     stats.cell(p, "mean_2d_error_px")])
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
    rep.table(["law", "mean 3-D error [m]", "variance [m^2]", "paper mean [m]",
               "paper variance [m^2]", "mean 2-D error [px]"], rows, 3)
    rep.text(
        f"**Ratio mono / stereo = {stats.cell(mp, 'ratio_to_stereo')}** (paper {PAPER_RATIO:.2f} = "
        f"0.0108 / 0.0047), at goal noise {summary['goal_noise_px']:g} px with a "
        f"{geometry.baseline_m:g} m baseline at {geometry.distance_m:g} m. " + sent["ratio"]
    )
    rep.text(sent["2d"] + " " + sent["pair"] + " " + sent["left_right"])
    rep.heading("Fitted distributions", 3)
    frows = []
    for name, f in fits.items():
        for fit in (f.maxwell_norm, f.chi2_squared, f.chi2_norm, f.chi_free_norm):
            frows.append([name, fit.name, ", ".join(f"{v:.3g}" for v in fit.params),
                          fit.ks_statistic, fit.ks_pvalue, "yes" if fit.accepted else "no"])
    rep.table(["sample", "fit", "params (shape, loc, scale)", "KS D", "KS p", "not rejected"],
              frows, 3)
    rep.text(
        "Which fits: " + " ".join(f"*{n}*: {f.verdict()}" for n, f in fits.items()) +
        " The norm of an isotropic 3-D Gaussian error is Maxwell (chi, 3 DOF) and its square is "
        "sigma^2 chi2(3), so the paper's \"chi2(3)\" for the norm is, strictly, the law of the "
        "squared norm. The free-DOF chi measures anisotropy: when one direction of the error "
        "dominates (e.g. depth), the effective DOF falls from 3 toward 1. With such errors a "
        "chi2(3) density on the norm itself (a gamma of shape 1.5) can fit the sample "
        "empirically while the isotropic model behind it (Maxwell) is rejected. KS p-values "
        "use parameters fitted on the same data and are optimistic."
    )
    rep.figure(figures.error_histograms({k: errors[k] for k in ("left", "right", "stereo")},
                                        fits, "3-D error at convergence (Figure 6)"),
               "fig6_error_3d_histograms.png", "Figure 6: 3-D error histograms with fits")
    rep.figure(figures.error_histograms({"mono (left+right)": mono, "stereo": errors["stereo"]},
                                        fits, "pooled mono vs stereo (Figure 7)"),
               "fig7_mono_pooled_vs_stereo.png", "Figure 7: pooled mono vs stereo")
    rep.figure(figures.per_position({k: errors[k] for k in ("left", "right", "stereo")},
                                    "3-D error [m]", "3-D error per rig position"),
               "error_3d_per_position.png", "3-D error per rig position")
    rep.heading("2-D error at convergence (Figure 5)")
    panels = {"left image (left law)": residuals["left"],
              "right image (right law)": residuals["right"],
              "mono pooled": np.vstack([residuals["left"], residuals["right"]]),
              "stereo (both images)": residuals["stereo"]}
    rep.table(["sample", "RMS [px]", "mean du [px]", "mean dv [px]", "std du [px]", "std dv [px]"],
              [[k, float(np.sqrt(np.mean(np.sum(v * v, 1)))), float(v[:, 0].mean()),
                float(v[:, 1].mean()), float(v[:, 0].std()), float(v[:, 1].std())]
               for k, v in panels.items()], 3)
    rep.figure(figures.residual_densities(panels, "residual s - s* at convergence (Figure 5)"),
               "fig5_error_2d_densities.png", "Figure 5: 2-D residual densities")
    rep.heading("Trajectories (Figure 4) and straightness")
    rep.table(["law", "image straightness left", "image straightness right",
               "3-D path straightness", "mean iterations", "converged"],
              [[law, laws[law]["image_straightness_left"], laws[law]["image_straightness_right"],
                laws[law]["path_straightness"], laws[law]["mean_iterations"],
                laws[law]["converged_fraction"]] for law in LAWS], 5)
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
    example = next((r for r in results if r.traces), None)
    if example is not None and example.traces:
        tr = {f"{law} (S={image_straightness(t.features).mean():.4f})": t
              for law, t in example.traces.items() if law != "constrained"}
        rig = next(t.rig for t in tasks(ctx) if t.position == example.position)
        path = plot_image_trajectories(tr, rig,
                                       out / "fig4_image_trajectories.png")
        rep.link(path, f"Figure 4: image trajectories at rig position {example.position} "
                 "(S = mean image straightness)")
        path = plot_tool_paths(dict(example.traces), out / "tool_paths.png")
        rep.link(path, f"3-D paths of the tool at rig position {example.position}")
    if sweep:
        rep.heading("How the ratio moves: noise, baseline, distance")
        rep.text(
            f"Each point: {summary['sweep_positions']} rig positions (same seed), one parameter "
            "changed from the default. " + _sweep_text(sweep))
        srows = [[p, x["value"], stats.cell(x, "ratio")] for p, pts in sweep.items() for x in pts]
        rep.table(["parameter", "value", "ratio mono / stereo [95 % CI]"], srows, 3)
        pts = {p: [(x["value"], x["ratio"]) for x in v] for p, v in sweep.items()}
        rep.figure(figures.sweep_plot(pts, SWEEP_UNITS, PAPER_RATIO,
                                      {"goal noise": summary["goal_noise_px"],
                                       "baseline": geometry.baseline_m,
                                       "distance": geometry.distance_m}),
                   "ratio_sweep.png", "Ratio mono / stereo against noise, baseline and distance")
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- position {k}: {v}" for k, v in summary["failures"].items()))


def claims(s: dict[str, Any]) -> list[Claim]:
    """None here: ``study all`` reads the paper's section 5.2 claims from the summary."""
    return []


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    mp = s["mono_pooled"]
    return (f"stereo {1e3 * s['laws']['stereo']['mean_3d_error_m']:.2f} mm, mono pooled "
            f"{1e3 * mp['mean_3d_error_m']:.2f} mm, ratio {stats.cell(mp, 'ratio_to_stereo')} "
            f"(paper {PAPER_RATIO:.2f})")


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
    ),
)
main, build_parser = STUDY.main, STUDY.parser
if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
