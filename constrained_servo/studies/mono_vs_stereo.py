"""Study ``mono-vs-stereo`` (paper, section 5.2): 3-D and 2-D convergence quality.

N rig positions around the robot (deterministic from ``--seed``); for each, the robot
is servoed from S to S* with s* computed with Gaussian pixel error, under the left,
right, stacked-stereo and constrained laws (all with the Jacobian at the current pose).
Outputs the paper's table beside ours, fitted error distributions (Figures 6 and 7),
2-D residual densities (Figure 5), image trajectories (Figure 4), straightness, and a
sweep of the mono / stereo ratio over noise, baseline and distance.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..metrics import image_straightness
from ..plots import plot_image_trajectories, plot_tool_paths
from ..stereo import StereoRig
from . import figures
from . import stats
from .common import (
    Stopwatch,
    add_common_arguments,
    default_out,
    common_options,
    parse,
    robot,
    runner,
    trial_seed,
    write_json,
)
from .fitting import ErrorFits, fit_error_distributions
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


def build_parser() -> argparse.ArgumentParser:
    """Options of the study."""
    p = argparse.ArgumentParser(prog=f"constrained-servo study {NAME}", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p, str(default_out(NAME)), 99)
    p.add_argument("--goal-noise", type=float, default=DEFAULT_GOAL_NOISE,
                   help=f"Gaussian error on s* [px] (default {DEFAULT_GOAL_NOISE})")
    p.add_argument("--distance", type=float, default=DEFAULT_GEOMETRY.distance_m,
                   help=f"rig distance to the workspace [m] (default {DEFAULT_GEOMETRY.distance_m})")
    p.add_argument("--baseline", type=float, default=DEFAULT_GEOMETRY.baseline_m,
                   help=f"rig baseline [m] (default {DEFAULT_GEOMETRY.baseline_m})")
    p.add_argument("--steps", type=int, default=60, help="max control cycles per run (default 60)")
    p.add_argument("--sweep-positions", type=int, default=30,
                   help="rig positions per sweep point (default 30, capped at --positions)")
    p.add_argument("--no-sweep", action="store_true", help="skip the noise/baseline/distance sweep")
    return p


def _tasks(robot_name: str, geometry: RigGeometry, n: int, seed: int, noise: float, steps: int,
           laws: Sequence[str], keep_first: bool, tags: dict[str, Any] | None = None) -> list[TrialTask]:
    rigs = generate_rigs(robot(robot_name), n, seed, geometry)
    runs = tuple(LawRun(law, law) for law in laws)
    return [TrialTask(i, robot_name, r.rig, trial_seed(seed, i), runs, goal_noise_px=noise,
                      steps=steps, keep_traces=keep_first and i == 0, tags=dict(tags or {}))
            for i, r in enumerate(rigs)]


def _ratio(results: Sequence[TrialOutcome]) -> float:
    mono = [r.outcomes[c].error_3d_m for r in results for c in ("left", "right") if c in r.outcomes]
    st = [r.outcomes["stereo"].error_3d_m for r in results if "stereo" in r.outcomes]
    return float(np.mean(mono) / np.mean(st))


def _stats(x: np.ndarray) -> tuple[float, float]:
    return float(np.mean(x)), float(np.var(x, ddof=1)) if len(x) > 1 else 0.0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; returns the exit status."""
    args = parse(build_parser(), argv)
    opts = common_options(args)
    clock = Stopwatch()
    out = opts.out
    out.mkdir(parents=True, exist_ok=True)
    geometry = dataclasses.replace(DEFAULT_GEOMETRY, distance_m=args.distance,
                                   baseline_m=args.baseline)
    tasks = _tasks(opts.robot, geometry, opts.positions, opts.seed, args.goal_noise, args.steps,
                   LAWS, keep_first=True)
    sweep_tasks: list[TrialTask] = []
    if not args.no_sweep:
        k = min(args.sweep_positions, opts.positions)
        for param, values in SWEEP.items():
            for v in values:
                geo, noise = geometry, args.goal_noise
                if param == "goal noise":
                    noise = v
                elif param == "baseline":
                    geo = dataclasses.replace(geometry, baseline_m=v)
                else:
                    geo = dataclasses.replace(geometry, distance_m=v)
                sweep_tasks += _tasks(opts.robot, geo, k, opts.seed, noise, args.steps,
                                      ("left", "right", "stereo"), False, {"param": param, "value": v})
    with runner(opts) as run:
        results = run.map(run_trial, tasks, desc=f"{NAME}: positions")
        sweep_results = run.map(run_trial, sweep_tasks, desc=f"{NAME}: sweep") if sweep_tasks else []
        where = run.description
    t_trials = clock.elapsed

    failures = {r.position: r.failures for r in results if r.failures}
    ok = [r for r in results if all(law in r.outcomes for law in LAWS)]
    errors = {law: np.array([r.outcomes[law].error_3d_m for r in ok]) for law in LAWS}
    mono = np.concatenate([errors["left"], errors["right"]])
    residuals = {law: np.vstack([r.outcomes[law].residual_px for r in ok]) for law in LAWS}
    fits = {law: fit_error_distributions(errors[law]) for law in LAWS}
    fits["mono (left+right)"] = fit_error_distributions(mono)
    ratio = float(mono.mean() / errors["stereo"].mean())
    # paired by rig position: left, right and stereo of one position share its rig and s*
    ratio_ci = stats.bootstrap_ci([errors["left"], errors["right"], errors["stereo"]],
                                  stats.mono_ratio, opts.seed, paired=True)

    sweep: dict[str, list[tuple[float, float]]] = {}
    for param, values in SWEEP.items():
        for v in values:
            group = [r for r in sweep_results if r.tags["param"] == param and r.tags["value"] == v]
            if group:
                sweep.setdefault(param, []).append((v, _ratio(group)))

    laws_summary: dict[str, Any] = {}
    for law in LAWS:
        mean, var = _stats(errors[law])
        laws_summary[law] = {
            "mean_3d_error_m": mean,
            "var_3d_error_m2": var,
            "errors_3d_m": [r.outcomes[law].error_3d_m if law in r.outcomes else None
                            for r in results],
            "mean_2d_error_px": float(np.mean([r.outcomes[law].rms_2d_px for r in ok])),
            "path_straightness": float(np.mean([r.outcomes[law].path_straightness for r in ok])),
            "image_straightness_left": float(np.mean(
                [r.outcomes[law].image_straightness[:, 0].mean() for r in ok])),
            "image_straightness_right": float(np.mean(
                [r.outcomes[law].image_straightness[:, 1].mean() for r in ok])),
            "mean_iterations": float(np.mean([r.outcomes[law].iterations for r in ok])),
            "converged_fraction": float(np.mean([r.outcomes[law].converged for r in ok])),
            "fits": fits[law].as_dict(),
            "mean_3d_error_m_ci95": stats.mean_ci(errors[law], opts.seed + 1).ci,
            "var_3d_error_m2_ci95": stats.var_ci(errors[law], opts.seed + 2).ci,
            "paper_mean_3d_error_m": PAPER.get(law, (None, None))[0],
            "paper_var_3d_error_m2": PAPER.get(law, (None, None))[1],
        }
    mono_mean, mono_var = _stats(mono)
    summary: dict[str, Any] = {
        "study": NAME,
        "positions": opts.positions,
        "goal_noise_px": args.goal_noise,
        "seed": opts.seed,
        "laws": laws_summary,
        "mono_pooled": {
            "mean_3d_error_m": mono_mean, "var_3d_error_m2": mono_var,
            "mean_3d_error_m_ci95": stats.mean_ci(mono, opts.seed + 3).ci,
            "var_3d_error_m2_ci95": stats.var_ci(mono, opts.seed + 4).ci,
            "ratio_to_stereo": ratio, "ratio_to_stereo_ci95": ratio_ci.ci,
            "mean_2d_error_px": float(np.mean(
                [r.outcomes[c].rms_2d_px for r in ok for c in ("left", "right")])),
            "fits": fits["mono (left+right)"].as_dict(),
            "paper_mean_3d_error_m": PAPER["mono"][0], "paper_var_3d_error_m2": PAPER["mono"][1],
        },
        "ratio_mono_over_stereo": ratio,
        "paper_ratio_mono_over_stereo": PAPER_RATIO,
        "rig_geometry": dataclasses.asdict(geometry),
        "robot": opts.robot,
        "steps_max": args.steps,
        "sweep": {p: [{"value": v, "ratio": r} for v, r in pts] for p, pts in sweep.items()},
        "sweep_positions": min(args.sweep_positions, opts.positions) if sweep else 0,
        "failures": {str(k): v for k, v in failures.items()},
        "executor": where,
    }
    _write_report(out, summary, errors, mono, residuals, fits, results,
                  {t.position: t.rig for t in tasks}, sweep, geometry, args)
    summary["timing_s"] = {"trials": t_trials, "total": clock.elapsed}
    write_json(out / "summary.json", summary)
    print(f"{NAME}: stereo {1e3 * laws_summary['stereo']['mean_3d_error_m']:.2f} mm, mono pooled "
          f"{1e3 * mono_mean:.2f} mm, ratio {ratio:.2f} (paper {PAPER_RATIO:.2f}); "
          f"{clock.elapsed:.1f} s; report: {out / 'report.md'}")
    return 0


def _write_report(out: Path, summary: dict[str, Any], errors: dict[str, np.ndarray],
                  mono: np.ndarray, residuals: dict[str, np.ndarray], fits: dict[str, ErrorFits],
                  results: Sequence[TrialOutcome], rigs: dict[int, StereoRig],
                  sweep: dict[str, list[tuple[float, float]]], geometry: RigGeometry,
                  args: argparse.Namespace) -> None:
    """Figures and report.md."""
    rep = Report(out, "Mono vs stereo servoing (paper, section 5.2)")
    laws = summary["laws"]
    rep.text(
        f"{summary['positions']} rig positions around the {summary['robot']} robot (seed "
        f"{summary['seed']}; {geometry.describe()}). The robot is servoed from S to S* with "
        f"s* drawn with a Gaussian error of {summary['goal_noise_px']:g} px per coordinate; "
        f"noiseless measurements, Jacobian at the current pose, gain x dt = 0.3, at most "
        f"{args.steps} cycles (stopping once still). The 3-D error is the mean distance of the "
        f"4 control points to their true goal positions; the 2-D error is the RMS residual "
        f"s - s* in the images the law servoes. Variances are sample variances (ddof = 1)."
    )
    rep.heading("3-D positioning error at convergence (Figures 6 and 7)")
    rows = []
    for law in ("left", "right", "stereo", "constrained"):
        p = laws[law]
        rows.append([law, p["mean_3d_error_m"], p["var_3d_error_m2"],
                     p["paper_mean_3d_error_m"] if p["paper_mean_3d_error_m"] else "-",
                     p["paper_var_3d_error_m2"] if p["paper_var_3d_error_m2"] else "-",
                     p["mean_2d_error_px"]])
    mp = summary["mono_pooled"]
    rows.append(["mono (left+right pooled)", mp["mean_3d_error_m"], mp["var_3d_error_m2"],
                 PAPER["mono"][0], PAPER["mono"][1], mp["mean_2d_error_px"]])
    rep.table(["law", "mean 3-D error [m]", "variance [m^2]", "paper mean [m]",
               "paper variance [m^2]", "mean 2-D error [px]"], rows, 3)
    rci = mp["ratio_to_stereo_ci95"]
    rep.text(stats.compare_sentence(
        "pooled mono", "stereo", stats.Interval(summary["ratio_mono_over_stereo"], rci[0], rci[1]),
        "3-D error", ratio=True).sentence + " The paper's ratio "
        f"{PAPER_RATIO:.2f} is {'inside' if rci[0] <= PAPER_RATIO <= rci[1] else 'outside'} "
        "this interval.")
    rep.text(
        f"**Ratio mono / stereo = {summary['ratio_mono_over_stereo']:.2f}** (paper "
        f"{PAPER_RATIO:.2f} = 0.0108 / 0.0047), at goal noise {summary['goal_noise_px']:g} px "
        f"with a {geometry.baseline_m:g} m baseline at {geometry.distance_m:g} m. Stereo's 2-D "
        f"error is {'larger' if laws['stereo']['mean_2d_error_px'] > mp['mean_2d_error_px'] else 'not larger'} "
        f"than mono's ({laws['stereo']['mean_2d_error_px']:.2f} vs "
        f"{mp['mean_2d_error_px']:.2f} px) while its 3-D error is "
        f"{'smaller' if laws['stereo']['mean_3d_error_m'] < mp['mean_3d_error_m'] else 'not smaller'}"
        f": a noisy s* is "
        f"reachable in one image, not in both at once, and stereo compromises (paper, 5.2.2). "
        f"Stacked and constrained coincide to rounding (noiseless measurements: G J = 0). "
        f"Left and right are alike here: the simulation has no lighting or specularity bias, "
        f"which the paper blames for its left/right difference."
    )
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
    rep.text(
        "Straightness = chord / length of each point's image path (1 = straight), averaged "
        "over points and positions; 3-D: of the control points' centroid. With the exact "
        "Jacobian a monocular law draws straight lines in its own image only; in the other "
        "image and in 3-D the path bends. The stereo law keeps both images (nearly) straight, "
        "which forces a straight 3-D path. (Figure 4 of the paper has the Jacobian "
        "re-estimated from the images: see the smoothness study.)"
    )
    example = next((r for r in results if r.traces), None)
    if example is not None and example.traces:
        tr = {f"{law} (S={image_straightness(t.features).mean():.4f})": t
              for law, t in example.traces.items() if law != "constrained"}
        path = plot_image_trajectories(tr, rigs[example.position],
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
        srows = [[p, v, r] for p, pts in sweep.items() for v, r in pts]
        rep.table(["parameter", "value", "ratio mono / stereo"], srows, 3)
        rep.figure(figures.sweep_plot(sweep, SWEEP_UNITS, PAPER_RATIO,
                                      {"goal noise": summary["goal_noise_px"],
                                       "baseline": geometry.baseline_m,
                                       "distance": geometry.distance_m}),
                   "ratio_sweep.png", "Ratio mono / stereo against noise, baseline and distance")
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- position {k}: {v}" for k, v in summary["failures"].items()))
    rep.text(f"Trials ran on: {summary['executor']}.")
    rep.write()


def _sweep_text(sweep: dict[str, list[tuple[float, float]]]) -> str:
    """What the sweep shows, with its numbers."""
    parts = []
    for param, pts in sweep.items():
        (x0, r0), (x1, r1) = pts[0], pts[-1]
        lo, hi = min(r for _, r in pts), max(r for _, r in pts)
        parts.append(f"{param} {x0:g} -> {x1:g} {SWEEP_UNITS[param]}: ratio {r0:.2f} -> {r1:.2f} "
                     f"(range {lo:.2f}..{hi:.2f})")
    return (
        "; ".join(parts) + ". Reading: in the linear regime both errors scale with the pixel "
        "noise, so the ratio hardly moves with it. Monocular depth comes from the apparent size "
        "of the 8 cm plate (error ~ Z^2 sigma / (f L)), stereo depth from the disparity (error "
        "~ Z^2 sigma / (f b)): both grow as Z^2, so the ratio depends little on the distance "
        "and mostly on the baseline b against the plate size L. The paper's 2.3 is matched by "
        "a short baseline (0.15 m at 1 m); wider rigs make stereo much better still."
    )


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
