"""The Panda servoed by pink: our stereo task in a pink stack, beside our own laws.

The stack: :class:`~constrained_servo.interop.pink.StereoServoTask` (epipolar-constrained),
pink's ``PostureTask`` (toward the rest posture, a small cost: it shapes the redundant
DOF), ``ConfigurationLimit`` and ``VelocityLimit``, and the
:class:`~constrained_servo.interop.pink.VisibilityBarrier`, solved by ``pink.solve_ik`` with
daqp every cycle. The same scenario runs the task alone in pink and our closed-form
and QP laws; prints the convergence table of ``constrained-servo demo`` and, with
``--html``, writes the meshcat replay of all runs.

Example:
    python studies/pink_stack.py --steps 400 --goal-noise 1 --noise 0.1 --html pink.html
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

try:
    import constrained_servo  # noqa: F401
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from constrained_servo import Scenario, Trace, load_robot, make_controller, simulate
from constrained_servo.cli.tables import comparison_rows
from constrained_servo.qp import QPOptions


def build_parser() -> argparse.ArgumentParser:
    """Options of the script."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--robot", default="panda", help="robot name or TOML path (default panda)")
    p.add_argument("--steps", type=int, default=400, help="control cycles (default 400)")
    p.add_argument("--gain", type=float, default=None, help="task gain g [1/s] (default: setup's)")
    p.add_argument("--goal-noise", type=float, default=1.0, help="goal noise [px] (default 1)")
    p.add_argument("--noise", type=float, default=0.1, help="measurement noise [px] (default 0.1)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--posture-cost",
        type=float,
        default=1e-2,
        help="pink PostureTask cost [cost/rad] (default 1e-2)",
    )
    p.add_argument(
        "--margin", type=float, default=10.0, help="visibility barrier margin [px] (default 10)"
    )
    p.add_argument(
        "--barrier-gain", type=float, default=5.0, help="visibility barrier gain [1/s] (default 5)"
    )
    p.add_argument("--solver", default="daqp", help="qpsolvers solver (default daqp)")
    p.add_argument("--html", type=Path, default=None, help="write the meshcat replay here")
    return p


def pink_controllers(setup, gain: float, args: argparse.Namespace) -> dict[str, object]:
    """The pink stack and the task alone, as controllers for :func:`simulate`."""
    import pink
    from pink.limits import ConfigurationLimit, VelocityLimit

    from constrained_servo.interop.pink import PinkServoController, VisibilityBarrier

    posture = pink.tasks.PostureTask(cost=args.posture_cost)
    posture.set_target(setup.q_rest)
    barrier = VisibilityBarrier(
        setup.rig, setup.tool_frame, setup.points_tool, args.margin, gain=args.barrier_gain
    )
    common = (setup.model, setup.tool_frame, setup.rig, setup.points_tool, gain, setup.dt)
    return {
        "pink stack": PinkServoController(
            *common,
            tasks=[posture],
            limits=[ConfigurationLimit(setup.model), VelocityLimit(setup.model)],
            barriers=[barrier],
            solver=args.solver,
            name="pink stack",
        ),
        "pink task": PinkServoController(*common, limits=[], solver=args.solver, name="pink task"),
    }


def markdown_table(traces: dict[str, Trace]) -> str:
    """The demo's comparison table, plus the median time per cycle."""
    rows = comparison_rows(traces)
    for row, tr in zip(rows, traces.values()):
        row["median step [us]"] = 1e6 * float(np.median(tr.extra["step_time_s"]))
    head = list(rows[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            "| "
            + " | ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values())
            + " |"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the comparison; returns the exit status."""
    args = build_parser().parse_args(argv)
    setup = load_robot(args.robot)
    gain = setup.gain if args.gain is None else args.gain
    scenario = Scenario.from_setup(
        setup, goal_noise_px=args.goal_noise, noise_px=args.noise, seed=args.seed
    )
    # The replay's robot follows the last run: the pink stack.
    pinks = pink_controllers(setup, gain, args)
    controllers: dict[str, object] = {
        "closed-form constrained": make_controller(setup, "constrained", gain),
        "qp": make_controller(
            setup,
            "qp",
            gain,
            qp=QPOptions(backend="daqp", secondary=("posture",), visibility_margin=args.margin),
        ),
        "pink task": pinks["pink task"],
        "pink stack": pinks["pink stack"],
    }
    traces = {
        name: simulate(scenario, ctrl, args.steps)  # type: ignore[arg-type]
        for name, ctrl in controllers.items()
    }
    print(
        f"robot {setup.name}: goal noise {args.goal_noise} px, measurement noise "
        f"{args.noise} px, {args.steps} steps of {setup.dt} s, gain {gain} 1/s "
        f"(pink task gain {gain * setup.dt:g} per step)\n"
    )
    print(markdown_table(traces))
    if args.html is not None:
        from constrained_servo.viz import write_replay_html

        path = write_replay_html(setup, traces, args.html)
        print(f"\nreplay: {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
