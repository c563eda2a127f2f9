"""Study ``closed-form-vs-qp``: the closed-form constrained law against the QP law.

Over a few rig positions and three tasks, limits inactive (the setup's goal), active
(a goal with one wrist joint near its position limit) and infeasible as posed (that
joint's goal beyond its limit), the closed-form constrained law (eq. 9, joint limits
by clipping the joint velocities) and the QP law (``law="qp"``, limits as hard
constraints) are run, each with and without secondary tasks (posture; joint-limit
avoidance), and, when pink is installed, our stereo task in ``pink.solve_ik`` (daqp,
pink's configuration and velocity limits: the "pink" column). Outputs the final 3-D error, the joint-limit margin, the iterations to
converge and the time per control cycle.
"""

from __future__ import annotations

import argparse
import dataclasses
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from ..exceptions import BackendNotInstalledError, ConstrainedServoError
from . import figures
from .common import (
    STUDY_GAIN,
    Stopwatch,
    add_common_arguments,
    common_options,
    parse,
    robot,
    runner,
    trial_seed,
    write_json,
)
from .loop import servo
from .mono_vs_stereo import DEFAULT_GEOMETRY
from .report import Report
from .rigs import generate_rigs
from .trials import LawOutcome, LawRun, TrialTask, outcome_of, run_trial

NAME = "closed-form-vs-qp"
FloatArray = NDArray[np.float64]


class Case(NamedTuple):
    """A start and goal configuration [rad]."""

    name: str
    q_start: FloatArray
    q_goal: FloatArray
    note: str


def cases(robot_name: str, joint: int, near: float, beyond: float, start_offset: float) -> list[Case]:
    """Free goal; goal ``near`` [rad] inside joint ``joint``'s upper limit; goal ``beyond``
    [rad] past it; both limit cases start ``start_offset`` [rad] below that goal."""
    setup = robot(robot_name)
    hi = float(setup.model.upperPositionLimit[joint])

    def with_joint(q: FloatArray, v: float) -> FloatArray:
        q = q.copy()
        q[joint] = v
        return q

    qs = with_joint(setup.q_start, hi - near - start_offset)
    return [
        Case("limits inactive", setup.q_start, setup.q_goal, "the setup's start and goal"),
        Case("goal near a limit", qs, with_joint(setup.q_goal, hi - near),
             f"joint {joint + 1} goal {near:g} rad inside its upper limit {hi:g} rad"),
        Case("goal beyond a limit", qs, with_joint(setup.q_goal, hi + beyond),
             f"joint {joint + 1} goal {beyond:g} rad past its upper limit: the goal images "
             "come from a configuration the arm may not take"),
    ]


def law_runs(backend: str, posture_gain: float) -> list[LawRun]:
    """The laws compared (QP options as the CLI gives them)."""

    def qp(secondary: list[str]) -> dict[str, Any]:
        return {"backend": backend, "objective": "constrained", "secondary": secondary,
                "visibility_margin": None}

    return [
        LawRun("closed-form", "constrained"),
        LawRun("closed-form + posture", "constrained", posture_gain=posture_gain),
        LawRun("qp", "qp", qp=qp([])),
        LawRun("qp + posture", "qp", qp=qp(["posture"])),
        LawRun("qp + joint-limits", "qp", qp=qp(["joint-limits"])),
    ]


class QPTrialOutcome(NamedTuple):
    """All laws of one case at one position."""

    position: int
    case: str
    outcomes: dict[str, LawOutcome]
    fallbacks: dict[str, int]
    failures: dict[str, str]


#: Name of the pink column (our stereo task in ``pink.solve_ik``).
PINK = "pink"


def pink_available() -> bool:
    """Whether pink (PyPI pin-pink) is installed, for the pink column."""
    try:
        import constrained_servo.pink  # noqa: F401
    except BackendNotInstalledError:
        return False
    return True


def run_pink(task: TrialTask, q_goal: FloatArray | None) -> LawOutcome:
    """Our constrained task in ``pink.solve_ik`` (daqp; pink's default configuration and
    velocity limits), gain and period as the other laws, through the same loop."""
    from ..pink import PinkServoController

    setup = robot(task.robot)
    ctrl = PinkServoController(setup.model, setup.tool_frame, task.rig, setup.points_tool,
                               STUDY_GAIN, task.dt, solver="daqp", name=PINK)
    tr = servo(setup, ctrl, task.steps, q_start=task.q_start, q_goal=q_goal,  # type: ignore[arg-type]
               true_rig=task.rig, seed=task.seed, stop_joint_step=1e-7)
    return outcome_of(tr, "constrained")


def run_qp_trial(task: TrialTask) -> QPTrialOutcome:
    """Run the laws (and pink's, if installed); count the QP fallbacks (zero velocity
    after a solver failure)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # relaxed bounds / fallbacks: counted
        res = run_trial(dataclasses.replace(task, keep_traces=True))
    fb = {k: int(np.sum(tr.extra.get("qp_fallback", []))) for k, tr in (res.traces or {}).items()}
    if pink_available():
        try:
            res.outcomes[PINK] = run_pink(task, task.runs[0].q_goal)
        except ConstrainedServoError as e:
            res.failures[PINK] = f"{type(e).__name__}: {e}"
    return QPTrialOutcome(res.position, task.tags["case"], res.outcomes, fb, res.failures)


def build_parser() -> argparse.ArgumentParser:
    """Options of the study."""
    p = argparse.ArgumentParser(prog=f"constrained-servo study {NAME}", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_arguments(p, "study_output/closed_form_vs_qp", 10)
    p.add_argument("--backend", default="osqp", help="QP backend (default osqp)")
    p.add_argument("--steps", type=int, default=300, help="max control cycles (default 300)")
    p.add_argument("--joint", type=int, default=7,
                   help="joint (1-based) driven to its upper limit (default 7, the wrist)")
    p.add_argument("--near", type=float, default=0.03,
                   help="goal distance inside the limit [rad] (default 0.03)")
    p.add_argument("--beyond", type=float, default=0.15,
                   help="goal distance past the limit [rad] (default 0.15)")
    p.add_argument("--posture-gain", type=float, default=1.0,
                   help="closed-form null-space posture gain [1/s] (default 1)")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study; returns the exit status."""
    args = parse(build_parser(), argv)
    opts = common_options(args)
    clock = Stopwatch()
    out: Path = opts.out
    out.mkdir(parents=True, exist_ok=True)
    cs = cases(opts.robot, args.joint - 1, args.near, args.beyond, 0.45)
    setup = robot(opts.robot)
    configs = [q for c in cs for q in (c.q_start, c.q_goal)]
    rigs = generate_rigs(setup, opts.positions, opts.seed, DEFAULT_GEOMETRY, configurations=configs)
    runs = law_runs(args.backend, args.posture_gain)
    names = [r.name for r in runs] + ([PINK] if pink_available() else [])
    tasks = []
    for case in cs:
        case_runs = tuple(dataclasses.replace(r, q_goal=case.q_goal) for r in runs)
        for i, r in enumerate(rigs):
            tasks.append(TrialTask(i, opts.robot, r.rig, trial_seed(opts.seed, i), case_runs,
                                   steps=args.steps, q_start=case.q_start,
                                   tags={"case": case.name}))
    with runner(opts) as run:
        results = run.map(run_qp_trial, tasks, desc=f"{NAME}: trials")
        where = run.description
    t_trials = clock.elapsed

    table: dict[str, Any] = {}
    for case in cs:
        rs = [r for r in results if r.case == case.name]
        table[case.name] = {"note": case.note, "laws": {}}
        for name in names:
            os_ = [r.outcomes[name] for r in rs if name in r.outcomes]
            if not os_:
                continue
            table[case.name]["laws"][name] = {
                "mean_final_3d_error_m": float(np.mean([o.error_3d_m for o in os_])),
                "max_final_3d_error_m": float(np.max([o.error_3d_m for o in os_])),
                "min_joint_limit_margin_rad": float(np.min([o.min_limit_margin_rad for o in os_])),
                "mean_final_margin_driven_joint_rad": float(np.mean(
                    [o.final_limit_margins_rad[args.joint - 1] for o in os_])),
                "mean_iterations": float(np.mean([o.iterations for o in os_])),
                "converged_fraction": float(np.mean([o.converged for o in os_])),
                "median_step_time_ms": float(1e3 * np.median([o.mean_step_time_s for o in os_])),
                "qp_fallbacks": int(sum(r.fallbacks.get(name, 0) for r in rs)),
                "failures": int(sum(name in r.failures for r in rs)),
                "runs": len(os_),
            }
    summary: dict[str, Any] = {
        "study": NAME, "positions": opts.positions, "seed": opts.seed, "backend": args.backend,
        "steps_max": args.steps, "joint": args.joint, "near_rad": args.near,
        "beyond_rad": args.beyond, "cases": table,
        "failures": {f"{r.case}/{r.position}": r.failures for r in results if r.failures},
        "executor": where,
    }
    _report(out, summary)
    summary["timing_s"] = {"trials": t_trials, "total": clock.elapsed}
    write_json(out / "summary.json", summary)
    b = table["goal beyond a limit"]["laws"]
    print(f"{NAME}: goal beyond a limit: closed-form {1e3 * b['closed-form']['mean_final_3d_error_m']:.2f} mm, "
          f"qp {1e3 * b['qp']['mean_final_3d_error_m']:.2f} mm, qp + joint-limits "
          f"{1e3 * b['qp + joint-limits']['mean_final_3d_error_m']:.2f} mm; {clock.elapsed:.1f} s; "
          f"report: {out / 'report.md'}")
    return 0


def _report(out: Path, summary: dict[str, Any]) -> None:
    """Figures and report.md."""
    rep = Report(out, "Closed-form constrained law vs QP law")
    rep.text(
        f"{summary['positions']} rig positions (mono-vs-stereo geometry, seed {summary['seed']}), "
        f"noiseless, exact goal, Jacobian at the current pose, gain x dt = 0.3, at most "
        f"{summary['steps_max']} cycles. QP backend {summary['backend']}, objective 'constrained' "
        f"(the same task as the closed form), joint position and velocity limits as hard "
        f"constraints. The closed form respects the limits by clipping each joint's velocity "
        f"(limit_joint_velocity). Margin: smallest distance of any joint to its limits over the "
        f"run. Column 'pink': our constrained task in pink.solve_ik (daqp, pink's configuration "
        f"and velocity limits, gain x dt per step), when pink is installed. Step time: wall clock of one controller cycle (median over runs of the mean), on "
        f"this shared machine with trials running in parallel, so indicative only."
    )
    for case, c in summary["cases"].items():
        rep.heading(f"{case}", 3)
        rep.text(c["note"] + ".")
        rep.table(["law", "mean final 3-D error [m]", "max [m]", "min limit margin [rad]",
                   f"final margin joint {summary['joint']} [rad]", "mean iterations", "settled",
                   "step time [ms]", "QP fallbacks"],
                  [[k, v["mean_final_3d_error_m"], v["max_final_3d_error_m"],
                    v["min_joint_limit_margin_rad"], v["mean_final_margin_driven_joint_rad"],
                    v["mean_iterations"], v["converged_fraction"],
                    v["median_step_time_ms"], v["qp_fallbacks"]] for k, v in c["laws"].items()], 3)
    rep.text(_reading(summary))
    names = list(next(iter(summary["cases"].values()))["laws"])
    fig = figures.grouped_bars(
        {case: [c["laws"][n]["mean_final_3d_error_m"] for n in names]
         for case, c in summary["cases"].items()}, names, "mean final 3-D error [m]",
        "final error per case and law")
    rep.figure(fig, "final_error.png", "Mean final 3-D error per case and law")
    fig = figures.grouped_bars(
        {case: [c["laws"][n]["median_step_time_ms"] for n in names]
         for case, c in summary["cases"].items()}, names, "step time [ms]", "time per control cycle",
        log=False)
    rep.figure(fig, "step_time.png", "Time per control cycle")
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- {k}: {v}" for k, v in summary["failures"].items()))
    rep.text(f"Trials ran on: {summary['executor']}.")
    rep.write()


def _reading(summary: dict[str, Any]) -> str:
    """What the tables say, with their numbers."""
    c = summary["cases"]
    free, near, bey = (c[k]["laws"] for k in ("limits inactive", "goal near a limit",
                                               "goal beyond a limit"))
    jn = summary["joint"]

    def mm(d: dict[str, Any], k: str) -> float:
        return 1e3 * d[k]["mean_final_3d_error_m"]

    def ms(d: dict[str, Any], k: str) -> float:
        return d[k]["median_step_time_ms"]

    def fm(d: dict[str, Any], k: str) -> float:
        return d[k]["mean_final_margin_driven_joint_rad"]

    fallbacks = ", ".join(f"{case} / {k}: {v['qp_fallbacks']}" for case, d in c.items()
                          for k, v in d["laws"].items() if v["qp_fallbacks"]) or "none"
    qp_vs_cf = "closer than" if mm(bey, "qp") < mm(bey, "closed-form") else "farther than"
    return (
        f"Limits inactive: the QP law without secondary tasks matches the closed form "
        f"({mm(free, 'qp'):.2g} vs {mm(free, 'closed-form'):.2g} mm, "
        f"{free['qp']['mean_iterations']:.1f} vs {free['closed-form']['mean_iterations']:.1f} "
        f"iterations) at {ms(free, 'qp') / max(ms(free, 'closed-form'), 1e-9):.1f} times the cost "
        f"per cycle ({ms(free, 'qp'):.2f} vs {ms(free, 'closed-form'):.2f} ms). "
        f"Goal near a limit: closed form {mm(near, 'closed-form'):.2g} mm with joint {jn} ending "
        f"{fm(near, 'closed-form'):.3g} rad from its limit; the QP with the joint-limit task "
        f"ends {mm(near, 'qp + joint-limits'):.2g} mm off with joint {jn} "
        f"{fm(near, 'qp + joint-limits'):.3g} rad from it: it reaches the same tool pose through "
        f"the arm's redundancy ({near['qp + joint-limits']['mean_iterations']:.0f} iterations "
        f"against {near['closed-form']['mean_iterations']:.0f}). "
        f"Goal beyond a limit: clipping stops joint {jn} at its bound and the closed form ends "
        f"{mm(bey, 'closed-form'):.3g} mm off (the clipped velocity is not redistributed to the "
        f"other joints; it settles there in {bey['closed-form']['converged_fraction']:.0%} of the runs). The plain QP, "
        f"which solves the task under the bound, ends {mm(bey, 'qp'):.3g} mm off, {qp_vs_cf} the "
        f"closed form after {summary['steps_max']} cycles: it gets there through a large "
        f"reconfiguration of the arm, slowly ({bey['qp']['mean_iterations']:.0f} iterations on "
        f"average, settled in {bey['qp']['converged_fraction']:.0%} of the runs); with the joint-limit task it reaches the goal "
        f"tool pose ({mm(bey, 'qp + joint-limits'):.2g} mm, joint {jn} "
        f"{fm(bey, 'qp + joint-limits'):.3g} rad inside its limit, "
        f"{bey['qp + joint-limits']['mean_iterations']:.0f} iterations). QP fallbacks (solver "
        f"failure, zero velocity, cycles summed over runs): {fallbacks}."
    ) + (_reading_pink(c) if PINK in free else "")


def _reading_pink(c: dict[str, Any]) -> str:
    """What the pink column says."""
    parts = []
    for case, d in c.items():
        p, q = d["laws"][PINK], d["laws"]["qp"]
        parts.append(
            f"{case}: {1e3 * p['mean_final_3d_error_m']:.3g} mm (qp {1e3 * q['mean_final_3d_error_m']:.3g}"
            f" mm), margin {p['min_joint_limit_margin_rad']:.3g} rad, "
            f"{p['median_step_time_ms']:.2f} ms per cycle"
        )
    return (" Pink (our task in pink.solve_ik, pink's limits): " + "; ".join(parts) + ". "
            "Pink's configuration limit lets a joint close half its remaining distance to a "
            "bound per cycle, so it approaches a bound geometrically instead of stopping at it.")


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
