"""Study ``constrained-vs-stacked`` (paper, section 5.3): when do the two stereo laws differ?

Over the mono-vs-stereo rig positions, with precise detection (measurement noise
``--noise``, default 0.05 px), the stacked law (eq. 4) and the constrained law (eq. 9)
are run from the same start to the same noisy goal with the same noise draws: the
per-position 3-D errors and their difference (Figure 9) and the screws of one run
(Figure 10). Then the cases where they really differ (conventions note: they are
identical when G J = 0): no noise (control), the desired Jacobian, a miscalibrated rig
(the controller's right-camera extrinsics off), larger noise, and the goal corrected
onto the epipolar manifold beforehand (Sampson step, ``correct_goal``).
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..epipolar import epipolar_gradient_rows, epipolar_residual
from ..simulation import Trace
from . import figures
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
from .mono_vs_stereo import DEFAULT_GEOMETRY, DEFAULT_GOAL_NOISE
from .report import Report
from .rigs import generate_rigs, perturb_rig
from .trials import LawRun, TrialTask, build_controller, run_trial

NAME = "constrained-vs-stacked"
FloatArray = NDArray[np.float64]
PAIR = ("stereo", "constrained")


@dataclasses.dataclass(frozen=True)
class Variant:
    """One condition under which both laws run.

    Attributes:
        name: Label.
        noise_px: Measurement noise [px] (None: the study's ``--noise``).
        jacobian: 'current', 'desired' or 'estimated'.
        miscalibrated: Give the controller a perturbed rig.
        correct_goal: Correct s* onto the controller rig's epipolar manifold first.
        why: What makes G J non-zero here (for the report).
    """

    name: str
    noise_px: float | None = None
    jacobian: str = "current"
    miscalibrated: bool = False
    correct_goal: bool = False
    why: str = ""

    @property
    def miscalibration_scale(self) -> float:
        """Factor on the study's miscalibration (1 unless the name says 'xN')."""
        tail = self.name.rsplit(" x", 1)
        return float(tail[1]) if self.miscalibrated and len(tail) == 2 else 1.0


def variants(noise: float, large: Sequence[float], gross: float = 4.0) -> list[Variant]:
    """The conditions of the study, the paper's first; ``gross`` scales the miscalibration
    of the second miscalibrated variant."""
    out = [
        Variant("paper (noise)", why="G taken at noisy s: G J = O(noise)"),
        Variant("noiseless", noise_px=0.0, why="G J = 0 exactly: identical laws (control)"),
        Variant("desired J", jacobian="desired",
                why="J evaluated at the (noisy, inconsistent) goal, G at the current s"),
        Variant("miscalibrated rig", miscalibrated=True,
                why="F and J of the wrong rig: true features violate the assumed constraint"),
        Variant(f"miscalibrated x{gross:g}", miscalibrated=True,
                why=f"the same, with a {gross:g} times larger extrinsics error"),
    ]
    out += [Variant(f"noise {v:g} px", noise_px=v, why="G J grows with the noise") for v in large]
    # the paper's Figures 9-10 condition: J re-estimated every cycle from the measured images
    out += [Variant(f"estimated J, {v:g} px", noise_px=v, jacobian="estimated",
                    why="depths triangulated from the noisy images every cycle")
            for v in dict.fromkeys((noise, 0.05, 0.5))]
    out += [
        Variant("goal corrected", correct_goal=True,
                why="s* moved onto h = 0 first; G J still O(noise)"),
        Variant("miscalibrated, goal corrected", miscalibrated=True, correct_goal=True,
                why="goal consistent with the wrong F; features are not"),
    ]
    return out


class PairOutcome(NamedTuple):
    """Both laws under one variant at one position."""

    position: int
    variant: str
    error_3d_m: dict[str, float]
    screw_rel_diff: float
    """Mean over cycles of |T_c - T_s| / |T_s| [-]."""
    gj_ratio: float
    """|G_n J|_F / |J|_F at the start (G at the measured s, unit rows; 0: identical laws) [-]."""
    goal_sampson_px: float
    """RMS Sampson distance of s* to the controller's epipolar manifold [px]."""
    failures: dict[str, str]
    traces: dict[str, Trace] | None


@dataclasses.dataclass(frozen=True)
class PairTask:
    """A trial of both laws plus its variant."""

    trial: TrialTask
    variant: str
    jacobian: str


def run_pair(task: PairTask) -> PairOutcome:
    """Run both laws; measure their difference and how far G J is from zero."""
    res = run_trial(dataclasses.replace(task.trial, keep_traces=True, record_measured=True))
    traces = res.traces or {}
    err = {k: o.error_3d_m for k, o in res.outcomes.items()}
    rel, gj, samp = float("nan"), float("nan"), float("nan")
    if all(k in traces for k in PAIR):
        a, b = traces["stereo"].screw, traces["constrained"].screw
        n = min(len(a), len(b))
        rel = float(np.mean(np.linalg.norm(a[:n] - b[:n], axis=1)
                            / np.maximum(np.linalg.norm(a[:n], axis=1), 1e-12)))
        ctrl = build_controller(task.trial, task.trial.runs[0])
        tr = traces["stereo"]
        ctrl.kin.update(tr.q[0])
        s0 = tr.extra["measured"][0] if "measured" in tr.extra else tr.features[0]
        J = ctrl.image_jacobian(s0, tr.goal_features)
        g = epipolar_gradient_rows(ctrl.F, s0)
        gn = g / np.linalg.norm(g, axis=1, keepdims=True)
        m = g.shape[0]
        GJ = np.einsum("mi,mij->mj", gn, J.reshape(m, 4, 6))
        gj = float(np.linalg.norm(GJ) / np.linalg.norm(J))
        gs = epipolar_gradient_rows(ctrl.F, tr.goal_features)
        h = epipolar_residual(ctrl.F, tr.goal_features)
        samp = float(np.sqrt(np.mean(h**2 / np.sum(gs**2, axis=1))))
    keep = traces if task.trial.keep_traces else None
    for tr in traces.values():
        tr.extra.pop("measured", None)
    return PairOutcome(res.position, task.variant, err, rel, gj, samp, res.failures, keep)


def build_parser() -> argparse.ArgumentParser:
    """Options of the study."""
    p = argparse.ArgumentParser(prog=f"constrained-servo study {NAME}", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p, str(default_out(NAME)), 99)
    p.add_argument("--noise", type=float, default=0.05,
                   help="measurement noise on s [px] (default 0.05)")
    p.add_argument("--goal-noise", type=float, default=DEFAULT_GOAL_NOISE,
                   help=f"Gaussian error on s* [px] (default {DEFAULT_GOAL_NOISE})")
    p.add_argument("--large-noise", type=float, nargs="*", default=[0.5, 2.0],
                   help="larger measurement noises to compare [px] (default 0.5 2)")
    p.add_argument("--miscalibration", type=float, nargs=2, default=(0.5, 0.005),
                   metavar=("DEG", "M"),
                   help="right-camera extrinsics error of the miscalibrated rig: rotation [deg] "
                        "and translation [m] (default 0.5 0.005)")
    p.add_argument("--steps", type=int, default=60, help="control cycles (default 60)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; returns the exit status."""
    args = parse(build_parser(), argv)
    opts = common_options(args)
    clock = Stopwatch()
    out: Path = opts.out
    out.mkdir(parents=True, exist_ok=True)
    rigs = generate_rigs(robot(opts.robot), opts.positions, opts.seed, DEFAULT_GEOMETRY)
    vs = variants(args.noise, args.large_noise)
    tasks: list[PairTask] = []
    for vi, v in enumerate(vs):
        for i, r in enumerate(rigs):
            wrong = None
            if v.miscalibrated:
                rng = np.random.default_rng(trial_seed(opts.seed, i, 777))
                k = v.miscalibration_scale
                wrong = perturb_rig(r.rig, k * args.miscalibration[0], k * args.miscalibration[1], rng)
            runs = tuple(LawRun(law, law, jacobian=v.jacobian, controller_rig=wrong,
                                correct_goal=v.correct_goal) for law in PAIR)
            noise = args.noise if v.noise_px is None else v.noise_px
            trial = TrialTask(i, opts.robot, r.rig, trial_seed(opts.seed, i), runs,
                              goal_noise_px=args.goal_noise, noise_px=noise, steps=args.steps,
                              keep_traces=(vi == 0 and i == 0))
            tasks.append(PairTask(trial, v.name, v.jacobian))
    with runner(opts) as run:
        results = run.map(run_pair, tasks, desc=f"{NAME}: trials")
        where = run.description
    t_trials = clock.elapsed

    table: dict[str, Any] = {}
    for v in vs:
        rs = [r for r in results if r.variant == v.name and all(k in r.error_3d_m for k in PAIR)]
        es = np.array([r.error_3d_m["stereo"] for r in rs])
        ec = np.array([r.error_3d_m["constrained"] for r in rs])
        d = ec - es
        table[v.name] = {
            "noise_px": args.noise if v.noise_px is None else v.noise_px,
            "jacobian": v.jacobian, "miscalibrated": v.miscalibrated,
            "goal_corrected": v.correct_goal, "why": v.why,
            "mean_3d_error_stacked_m": float(es.mean()),
            "mean_3d_error_constrained_m": float(ec.mean()),
            "mean_abs_difference_m": float(np.abs(d).mean()),
            "max_abs_difference_m": float(np.abs(d).max()),
            "mean_difference_m": float(d.mean()),
            "mean_screw_rel_difference": float(np.nanmean([r.screw_rel_diff for r in rs])),
            "mean_gj_ratio": float(np.nanmean([r.gj_ratio for r in rs])),
            "goal_sampson_rms_px": float(np.nanmean([r.goal_sampson_px for r in rs])),
            "errors_3d_stacked_m": es.tolist(),
            "errors_3d_constrained_m": ec.tolist(),
            "positions_ok": len(rs),
        }
    base = table[vs[0].name]
    summary: dict[str, Any] = {
        "study": NAME, "positions": opts.positions, "seed": opts.seed, "noise_px": args.noise,
        "goal_noise_px": args.goal_noise, "steps": args.steps,
        "miscalibration": {"rotation_deg": args.miscalibration[0],
                           "translation_m": args.miscalibration[1]},
        "variants": table,
        "max_abs_difference_m": base["max_abs_difference_m"],
        "well_under_1mm": bool(base["max_abs_difference_m"] < 1e-4),
        "rig_geometry": dataclasses.asdict(DEFAULT_GEOMETRY),
        "failures": {f"{r.variant}/{r.position}": r.failures for r in results if r.failures},
        "executor": where,
    }
    _report(out, summary, vs, results)
    summary["timing_s"] = {"trials": t_trials, "total": clock.elapsed}
    write_json(out / "summary.json", summary)
    print(f"{NAME}: at {args.noise:g} px the laws differ by at most "
          f"{1e3 * base['max_abs_difference_m']:.2g} mm; {clock.elapsed:.1f} s; "
          f"report: {out / 'report.md'}")
    return 0


def _report(out: Path, summary: dict[str, Any], vs: Sequence[Variant],
            results: Sequence[PairOutcome]) -> None:
    """Figures and report.md."""
    rep = Report(out, "Constrained vs stacked stereo servoing (paper, section 5.3)")
    t = summary["variants"]
    base = t[vs[0].name]
    rep.text(
        f"{summary['positions']} rig positions (as mono-vs-stereo, seed {summary['seed']}), goal "
        f"noise {summary['goal_noise_px']:g} px, measurement noise {summary['noise_px']:g} px "
        f"unless the variant says otherwise; both laws see the same goal and the same noise "
        f"draws. The difference is constrained minus stacked final 3-D error per position."
    )
    rep.heading("Precise detection: the paper's result (Figures 9 and 10)")
    rep.text(
        f"At {summary['noise_px']:g} px the two laws differ by {1e3 * base['mean_abs_difference_m']:.2g} mm "
        f"on average and {1e3 * base['max_abs_difference_m']:.2g} mm at most (paper: 'below the "
        f"millimetre'); mean 3-D errors {1e3 * base['mean_3d_error_stacked_m']:.3f} mm (stacked) and "
        f"{1e3 * base['mean_3d_error_constrained_m']:.3f} mm (constrained)."
    )
    rep.figure(figures.per_position({"stacked": np.array(base["errors_3d_stacked_m"]),
                                     "constrained": np.array(base["errors_3d_constrained_m"])},
                                    "3-D error [m]", "3-D error at convergence (Figure 9)",
                                    difference=("constrained", "stacked")),
               "fig9_errors_and_difference.png", "Figure 9: 3-D errors of both laws, and their difference")
    ex = next((r for r in results if r.traces), None)
    if ex is not None and ex.traces:
        rep.figure(figures.screws({"stacked": ex.traces["stereo"].screw,
                                   "constrained": ex.traces["constrained"].screw},
                                  ex.traces["stereo"].dt,
                                  f"screws at rig position {ex.position} (Figure 10)", overlay=True),
                   "fig10_screws.png", "Figure 10: screws of both laws over one run (superposed)")
    rep.heading("Where they really differ")
    rep.text(
        "The conventions note: if the features come from real rigid points seen by the rig the "
        "controller models, h(s) = 0, so G J = 0, P J = J and the laws are identical for any "
        "error, even an inconsistent s*. They differ only where G J != 0. The column |G J|/|J| "
        "(unit-normalised gradient rows, at the start) measures that, the Sampson column how "
        "far s* is from the controller's epipolar manifold."
    )
    rows = [[name, v["noise_px"], v["mean_3d_error_stacked_m"], v["mean_3d_error_constrained_m"],
             v["mean_abs_difference_m"], v["max_abs_difference_m"], v["mean_screw_rel_difference"],
             v["mean_gj_ratio"], v["goal_sampson_rms_px"], v["why"]] for name, v in t.items()]
    rep.table(["variant", "noise [px]", "stacked 3-D err [m]", "constrained 3-D err [m]",
               "mean abs diff [m]", "max abs diff [m]", "screw rel. diff", "|G J|/|J|",
               "s* Sampson [px]", "why G J != 0"], rows, 3)
    rep.text(_reading(summary))
    rep.figure(figures.boxes({k: np.abs(np.array(v["errors_3d_constrained_m"])
                                        - np.array(v["errors_3d_stacked_m"])) for k, v in t.items()},
                             "|constrained - stacked| [m]", "difference per variant",
                             reference=1e-3),
               "difference_per_variant.png", "Difference of the final 3-D errors per variant (1 mm dashed)")
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- {k}: {v}" for k, v in summary["failures"].items()))
    rep.text(f"Trials ran on: {summary['executor']}.")
    rep.write()


def _reading(summary: dict[str, Any]) -> str:
    """What the variant table says, with its numbers."""
    t = summary["variants"]
    names = list(t)
    base, nl = t[names[0]], t["noiseless"]
    des, mis = t["desired J"], t["miscalibrated rig"]
    gross = next(n for n in names if n.startswith("miscalibrated x"))
    cor, mcor = t["goal corrected"], t["miscalibrated, goal corrected"]
    big = [n for n in names if n.startswith("noise ")]
    parts = [
        (
            f"Noiseless, the laws agree to rounding (max {nl['max_abs_difference_m']:.1g} m, "
            f"|G J|/|J| = {nl['mean_gj_ratio']:.1g}). With {summary['noise_px']:g} px noise, "
            f"|G J|/|J| = {base['mean_gj_ratio']:.2g} and the difference stays far below a "
            f"millimetre."
        ),
        (
            f"Desired Jacobian: |G J|/|J| = {des['mean_gj_ratio']:.2g}; the laws differ by "
            f"{1e3 * des['mean_abs_difference_m']:.3g} mm on average (max "
            f"{1e3 * des['max_abs_difference_m']:.3g} mm): J at s* is not tangent to the manifold "
            f"at the current s, so P changes what J^T sees."
        ),
        (
            f"Miscalibrated rig ({summary['miscalibration']['rotation_deg']:g} deg, "
            f"{1e3 * summary['miscalibration']['translation_m']:g} mm on the right camera): |G J|/|J| = "
            f"{mis['mean_gj_ratio']:.2g}, difference {1e3 * mis['mean_abs_difference_m']:.3g} mm on "
            f"average (max {1e3 * mis['max_abs_difference_m']:.3g} mm); {gross}: |G J|/|J| = "
            f"{t[gross]['mean_gj_ratio']:.2g}, difference {1e3 * t[gross]['mean_abs_difference_m']:.3g} mm "
            f"(max {1e3 * t[gross]['max_abs_difference_m']:.3g} mm). The controller's J is the wrong "
            f"rig's Jacobian at the true points, consistent with the wrong F; G is taken at the true "
            f"features, which violate it by a few pixels, so G J stays small. (3-D errors: "
            f"{1e3 * mis['mean_3d_error_stacked_m']:.3g} mm stacked, "
            f"{1e3 * t[gross]['mean_3d_error_stacked_m']:.3g} mm grossly miscalibrated, vs "
            f"{1e3 * base['mean_3d_error_stacked_m']:.3g} mm calibrated.)"
        ),
    ]
    for n in big:
        parts.append(f"{n}: difference {1e3 * t[n]['mean_abs_difference_m']:.3g} mm on average "
                     f"(max {1e3 * t[n]['max_abs_difference_m']:.3g} mm), |G J|/|J| = "
                     f"{t[n]['mean_gj_ratio']:.2g}: the difference grows with the noise.")
    parts.append(
        f"Goal corrected onto h = 0 (Sampson distance of s* "
        f"{base['goal_sampson_rms_px']:.2g} -> {cor['goal_sampson_rms_px']:.1g} px): the laws "
        f"still coincide ({1e3 * cor['mean_abs_difference_m']:.2g} mm): equivalence never needed "
        f"a consistent goal. Nor does the correction change where they converge (3-D error "
        f"{1e3 * base['mean_3d_error_stacked_m']:.4g} -> {1e3 * cor['mean_3d_error_stacked_m']:.4g} mm): "
        f"the Sampson step moves s* along G^T, and J^T G^T = (G J)^T = 0, so J^T (s - s*), "
        f"whose zero is the fixed point, does not see it to first order. With the miscalibrated "
        f"rig, correcting the goal onto the wrong manifold gives a difference of "
        f"{1e3 * mcor['mean_abs_difference_m']:.3g} mm.")
    parts.append(
        "Summary: every realistic source of G J != 0 tested here leaves the laws within "
        f"{1e3 * max(v['max_abs_difference_m'] for v in t.values()):.2g} mm of each other; the "
        "difference scales with |G J| times the part of the error the projector removes, both "
        "small near convergence. The third case of the note, an under-constrained task (too "
        "few points), is not run here: there J^T P J is singular and the constrained form "
        "needs the QP law's secondary tasks.")
    return " ".join(parts)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
