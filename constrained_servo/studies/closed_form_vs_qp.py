"""Study ``closed-form-vs-qp``: the closed-form constrained law against the QP law.

Over a few rig positions and three tasks, limits inactive (the setup's goal), active
(a goal with one wrist joint near its position limit) and infeasible as posed (that
joint's goal beyond its limit), the closed-form constrained law (eq. 9, joint limits
by clipping the joint velocities) and the QP law (``law="qp"``, limits as hard
constraints) are run, each with and without secondary tasks (posture; joint-limit
avoidance), and, when pink is installed, our stereo task in ``pink.solve_ik`` (daqp,
pink's configuration and velocity limits: the "pink" column). Outputs the final 3-D error,
the joint-limit margin, the iterations to converge and the time per control cycle.

Verdict (not a claim of the paper): with the limits inactive the QP law solves the closed
form's task, so "QP = closed form" is an equivalence, two one-sided tests of the paired
final 3-D errors against ``--margin`` (0.1 mm).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Any, NamedTuple

import numpy as np

from .._types import FloatArray
from ..exceptions import BackendNotInstalledError, ConstrainedServoError
from . import figures, stats
from . import verdicts as vd
from .common import STUDY_GAIN, robot
from .framework import OWN, Claim, Context, Option, declare, steps_option
from .loop import servo
from .mono_vs_stereo import DEFAULT_GEOMETRY
from .report import Report
from .rigs import generate_rigs
from .trials import (
    LawOutcome,
    LawRun,
    TrialTask,
    outcome_cell,
    outcome_fractions,
    outcome_of,
    outcome_of_run,
    run_trial,
)

NAME = "closed-form-vs-qp"
#: Default equivalence margin of "QP = closed form" [m].
MARGIN_M = 1e-4


class Case(NamedTuple):
    """A start and goal configuration [rad]."""

    name: str
    q_start: FloatArray
    q_goal: FloatArray
    note: str


def cases(
    robot_name: str, joint: int, near: float, beyond: float, start_offset: float
) -> list[Case]:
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
        Case(
            "goal near a limit",
            qs,
            with_joint(setup.q_goal, hi - near),
            f"joint {joint + 1} goal {near:g} rad inside its upper limit {hi:g} rad",
        ),
        Case(
            "goal beyond a limit",
            qs,
            with_joint(setup.q_goal, hi + beyond),
            f"joint {joint + 1} goal {beyond:g} rad past its upper limit: the goal images "
            "come from a configuration the arm may not take",
        ),
    ]


def law_runs(backend: str, posture_gain: float) -> list[LawRun]:
    """The laws compared (QP options as the CLI gives them)."""

    def qp(secondary: list[str]) -> dict[str, Any]:
        return {
            "backend": backend,
            "objective": "constrained",
            "secondary": secondary,
            "visibility_margin": None,
        }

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
        import constrained_servo.interop.pink  # noqa: F401
    except BackendNotInstalledError:
        return False
    return True


def run_pink(task: TrialTask, q_goal: FloatArray | None) -> LawOutcome:
    """Our constrained task in ``pink.solve_ik`` (daqp; pink's default configuration and
    velocity limits), gain and period as the other laws, through the same loop."""
    from ..interop.pink import PinkServoController

    setup = robot(task.robot)
    ctrl = PinkServoController(
        setup.model,
        setup.tool_frame,
        task.rig,
        setup.points_tool,
        STUDY_GAIN,
        task.dt,
        solver="daqp",
        name=PINK,
    )
    tr = servo(
        setup,
        ctrl,  # type: ignore[arg-type]
        task.steps,
        q_start=task.q_start,
        q_goal=q_goal,
        true_rig=task.rig,
        seed=task.seed,
        stop_joint_step=1e-7,
    )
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


def tasks(ctx: Context) -> list[TrialTask]:
    """Every case at every position (rigs that see the points in every start and goal)."""
    vd.check_band(ctx.margin, f"{NAME}: --margin (equivalence margin)")
    cs = cases(ctx.robot, ctx.joint - 1, ctx.near, ctx.beyond, 0.45)
    configs = [q for c in cs for q in (c.q_start, c.q_goal)]
    rigs = generate_rigs(
        robot(ctx.robot), ctx.positions, ctx.seed, DEFAULT_GEOMETRY, configurations=configs
    )
    runs = law_runs(ctx.backend, ctx.posture_gain)
    out = []
    for case in cs:
        case_runs = tuple(dataclasses.replace(r, q_goal=case.q_goal) for r in runs)
        out += [
            TrialTask(
                i,
                ctx.robot,
                r.rig,
                ctx.seed_of(i),
                case_runs,
                steps=ctx.steps,
                q_start=case.q_start,
                tags={"case": case.name},
            )
            for i, r in enumerate(rigs)
        ]
    return out


def summarize(ctx: Context, results: list[QPTrialOutcome]) -> dict[str, Any]:
    """Per case and law: errors, margins, iterations, step times, means with intervals."""
    cs = cases(ctx.robot, ctx.joint - 1, ctx.near, ctx.beyond, 0.45)
    names = [r.name for r in law_runs(ctx.backend, ctx.posture_gain)]
    names += [PINK] if pink_available() else []
    table: dict[str, Any] = {}
    for ci, case in enumerate(cs):
        rs = [r for r in results if r.case == case.name]
        table[case.name] = {"note": case.note, "laws": {}}
        for li, name in enumerate(names):
            with_name = [r for r in rs if name in r.outcomes]
            os_ = [r.outcomes[name] for r in with_name]
            if not os_:
                continue
            d: dict[str, Any] = {}
            stats.put_means(
                d,
                ctx.seed + 100 * ci + 10 * li,
                mean_final_3d_error_m=[o.error_3d_m for o in os_],
                mean_final_margin_driven_joint_rad=[
                    o.final_limit_margins_rad[ctx.joint - 1] for o in os_
                ],
                mean_iterations=[o.iterations for o in os_],
                converged_fraction=[o.converged for o in os_],
            )
            d.update(
                {
                    "max_final_3d_error_m": float(np.max([o.error_3d_m for o in os_])),
                    "min_joint_limit_margin_rad": float(
                        np.min([o.min_limit_margin_rad for o in os_])
                    ),
                    "median_step_time_ms": float(
                        1e3 * np.median([o.mean_step_time_s for o in os_])
                    ),
                    "qp_fallbacks": int(sum(r.fallbacks.get(name, 0) for r in rs)),
                    "failures": int(sum(name in r.failures for r in rs)),
                    "runs": len(os_),
                    "final_3d_errors_m": [o.error_3d_m for o in os_],
                    "position_ids": [r.position for r in with_name],
                    "outcomes": outcome_fractions(
                        [outcome_of_run(o) for o in os_],
                        [o.error_3d_m for o in os_],
                        ctx.seed + 100 * ci + 10 * li + 5,
                    ),
                }
            )
            table[case.name]["laws"][name] = d
    s: dict[str, Any] = {
        "backend": ctx.backend,
        "steps_max": ctx.steps,
        "joint": ctx.joint,
        "near_rad": ctx.near,
        "beyond_rad": ctx.beyond,
        "equivalence_margin_m": ctx.margin,
        "cases": table,
        "failures": {f"{r.case}/{r.position}": r.failures for r in results if r.failures},
    }
    s["sentences"] = {"reading": _reading(s)}
    return s


def equality(
    summary: dict[str, Any], case: str = "limits inactive", a: str = "qp", b: str = "closed-form"
) -> vd.Ruling:
    """The claim "law a = law b" in one case: TOST of the paired final 3-D errors."""
    laws = summary["cases"][case]["laws"]
    xa = dict(zip(laws[a]["position_ids"], laws[a]["final_3d_errors_m"]))
    xb = dict(zip(laws[b]["position_ids"], laws[b]["final_3d_errors_m"]))
    common = sorted(set(xa) & set(xb))
    d = np.array([xa[i] for i in common], float) - np.array([xb[i] for i in common], float)
    return vd.equality_verdict(d, summary["equivalence_margin_m"], digits=2, scale=1e3, unit="mm")


def claims(s: dict[str, Any]) -> list[Claim]:
    """Not a claim of the paper: the QP law equals the closed form while no limit is active."""
    return [
        Claim.ruled(
            "(not a claim of the paper) with the joint limits inactive the QP law "
            "equals the closed form (the same task)",
            equality(s),
            f"final 3-D error qp - closed-form, margin {1e3 * s['equivalence_margin_m']:g} mm",
            kind=OWN,
            figure="final_error.png",
        )
    ]


def report(
    ctx: Context, summary: dict[str, Any], results: list[QPTrialOutcome], rep: Report
) -> None:
    """Tables, figures and sentences."""
    rep.text(
        f"{summary['positions']} rig positions (mono-vs-stereo geometry, seed {summary['seed']}), "
        f"noiseless, exact goal, Jacobian at the current pose, gain x dt = 0.3, at most "
        f"{summary['steps_max']} cycles. QP backend {summary['backend']}, objective 'constrained' "
        f"(the same task as the closed form), joint position and velocity limits as hard "
        f"constraints. The closed form respects the limits by clipping each joint's velocity "
        f"(limit_joint_velocity). Margin: smallest distance of any joint to its limits over the "
        f"run. Column 'pink': our constrained task in pink.solve_ik (daqp, pink's configuration "
        f"and velocity limits, gain x dt per step), when pink is installed. Step time: wall clock "
        f"of one controller cycle (median over runs of the mean), on this shared machine with "
        f"trials running in parallel, so indicative only. [low, high]: 95 % bootstrap intervals."
    )
    for case, c in summary["cases"].items():
        rep.heading(f"{case}", 3)
        rep.text(c["note"] + ".")
        rep.table(
            [
                "law",
                "mean final 3-D error [m]",
                "max [m]",
                "min limit margin [rad]",
                f"final margin joint {summary['joint']} [rad]",
                "mean iterations",
                "settled",
                "step time [ms]",
                "QP fallbacks",
                "reached / stalled / settled elsewhere / unsettled",
            ],
            [
                [
                    k,
                    stats.cell(v, "mean_final_3d_error_m"),
                    v["max_final_3d_error_m"],
                    v["min_joint_limit_margin_rad"],
                    stats.cell(v, "mean_final_margin_driven_joint_rad"),
                    stats.cell(v, "mean_iterations"),
                    stats.cell(v, "converged_fraction"),
                    v["median_step_time_ms"],
                    v["qp_fallbacks"],
                    outcome_cell(v["outcomes"]),
                ]
                for k, v in c["laws"].items()
            ],
            3,
        )
    rep.text(summary["sentences"]["reading"])
    names = list(next(iter(summary["cases"].values()))["laws"])
    fig = figures.grouped_bars(
        {
            case: [c["laws"][n]["mean_final_3d_error_m"] for n in names]
            for case, c in summary["cases"].items()
        },
        names,
        "mean final 3-D error [m]",
        "final error per case and law",
    )
    rep.figure(
        fig,
        "final_error.png",
        "Mean final 3-D error per case and law: with no limit active the QP and the "
        "closed form should give the same bar",
    )
    fig = figures.grouped_bars(
        {
            case: [c["laws"][n]["median_step_time_ms"] for n in names]
            for case, c in summary["cases"].items()
        },
        names,
        "step time [ms]",
        "time per control cycle",
        log=False,
    )
    rep.figure(
        fig,
        "step_time.png",
        "Time per control cycle per law: look at the QP's cost against the closed form's",
    )
    if summary["failures"]:
        rep.heading("Failures")
        rep.text("\n".join(f"- {k}: {v}" for k, v in summary["failures"].items()))


def _reading(summary: dict[str, Any]) -> str:
    """What the tables say, with their numbers."""
    c = summary["cases"]
    free, near, bey = (
        c[k]["laws"] for k in ("limits inactive", "goal near a limit", "goal beyond a limit")
    )
    jn = summary["joint"]

    def mm(d: dict[str, Any], k: str) -> float:
        return 1e3 * d[k]["mean_final_3d_error_m"]

    def ms(d: dict[str, Any], k: str) -> float:
        return d[k]["median_step_time_ms"]

    def fm(d: dict[str, Any], k: str) -> float:
        return d[k]["mean_final_margin_driven_joint_rad"]

    fallbacks = (
        ", ".join(
            f"{case} / {k}: {v['qp_fallbacks']}"
            for case, d in c.items()
            for k, v in d["laws"].items()
            if v["qp_fallbacks"]
        )
        or "none"
    )
    qp_vs_cf = "closer than" if mm(bey, "qp") < mm(bey, "closed-form") else "farther than"
    eq = equality(summary)
    same = {vd.REPRODUCED: "matches (TOST)", vd.CONTRADICTED: "differs from"}.get(
        eq.verdict, "is not shown to match"
    )
    return (
        f"Limits inactive: the QP law without secondary tasks {same} the closed form "
        f"({mm(free, 'qp'):.2g} vs {mm(free, 'closed-form'):.2g} mm, "
        f"{free['qp']['mean_iterations']:.1f} vs {free['closed-form']['mean_iterations']:.1f} "
        f"iterations) at {ms(free, 'qp') / max(ms(free, 'closed-form'), 1e-9):.1f} times the cost "
        f"per cycle ({ms(free, 'qp'):.2f} vs {ms(free, 'closed-form'):.2f} ms). "
        f"Goal near a limit: closed form {mm(near, 'closed-form'):.2g} mm with joint {jn} ending "
        f"{fm(near, 'closed-form'):.3g} rad from its limit; the QP with the joint-limit task "
        f"ends {mm(near, 'qp + joint-limits'):.2g} mm off with joint {jn} "
        f"{fm(near, 'qp + joint-limits'):.3g} rad from it "
        f"({near['qp + joint-limits']['mean_iterations']:.0f} iterations "
        f"against {near['closed-form']['mean_iterations']:.0f}). "
        f"Goal beyond a limit: clipping stops joint {jn} at its bound and the closed form ends "
        f"{mm(bey, 'closed-form'):.3g} mm off (it settles there in "
        f"{bey['closed-form']['converged_fraction']:.0%} of the runs). The plain QP, "
        f"which solves the task under the bound, ends {mm(bey, 'qp'):.3g} mm off, {qp_vs_cf} the "
        f"closed form after {summary['steps_max']} cycles ({bey['qp']['mean_iterations']:.0f} "
        "iterations on "
        f"average, settled in {bey['qp']['converged_fraction']:.0%} of the runs); with the "
        "joint-limit task it ends "
        f"({mm(bey, 'qp + joint-limits'):.2g} mm, joint {jn} "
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
            f"{case}: {1e3 * p['mean_final_3d_error_m']:.3g} mm (qp "
            f"{1e3 * q['mean_final_3d_error_m']:.3g}"
            f" mm), margin {p['min_joint_limit_margin_rad']:.3g} rad, "
            f"{p['median_step_time_ms']:.2f} ms per cycle"
        )
    return (
        " Pink (our task in pink.solve_ik, pink's limits): " + "; ".join(parts) + ". "
        "Pink's configuration limit lets a joint close half its remaining distance to a "
        "bound per cycle, so it approaches a bound geometrically instead of stopping at it."
    )


def headline(s: dict[str, Any]) -> str:
    """Printed at the end."""
    b = s["cases"]["goal beyond a limit"]["laws"]
    return (
        f"goal beyond a limit: closed-form {1e3 * b['closed-form']['mean_final_3d_error_m']:.2f} "
        "mm, "
        f"qp {1e3 * b['qp']['mean_final_3d_error_m']:.2f} mm, qp + joint-limits "
        f"{1e3 * b['qp + joint-limits']['mean_final_3d_error_m']:.2f} mm"
    )


STUDY = declare(
    __name__,
    name=NAME,
    positions=10,
    quick_positions=2,
    trial=run_qp_trial,
    title="Closed-form constrained law vs QP law",
    options=(
        Option("--backend", str, "osqp", "QP backend"),
        steps_option(300, 150),
        Option(
            "--joint",
            int,
            7,
            "joint (1-based) driven to its upper limit (7: the wrist)",
            low=1,
            high=100,
        ),
        Option("--near", float, 0.03, "goal distance inside the limit [rad]", low=0.0, high=3.0),
        Option("--beyond", float, 0.15, "goal distance past the limit [rad]", low=0.0, high=3.0),
        Option(
            "--posture-gain",
            float,
            1.0,
            "closed-form null-space posture gain [1/s]",
            low=0.0,
            high=100.0,
        ),
        Option("--margin", float, MARGIN_M, "equivalence margin of QP = closed form [m]", high=1.0),
    ),
)
main, build_parser = STUDY.main, STUDY.parser


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
