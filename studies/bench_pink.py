"""Benchmark the pink task: our StereoServoTask against pink's own FrameTask.

Along a closed-loop run of the Panda (start to goal), each state gets a fresh
``pink.Configuration`` (pink's forward kinematics, not timed: every task of a stack
shares it). Times ``compute_error`` + ``compute_jacobian`` of our task (each law) and of
pink's ``FrameTask`` on the tool frame, (numpy and compiled), then one full ``pink.solve_ik`` (daqp,
configuration and velocity limits) with either task. Prints a Markdown table of the
median and p99 [us].

Example:
    python studies/bench_pink.py --steps 3000
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

try:
    import constrained_servo  # noqa: F401
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np

from constrained_servo import KinematicState, load_robot, make_controller


def _time(fn: Callable[[int], object], n: int) -> np.ndarray:
    for k in range(min(n, 50)):  # warm-up
        fn(k)
    ts = np.empty(n)
    gc.disable()
    try:
        for k in range(n):
            t0 = time.perf_counter()
            fn(k)
            ts[k] = time.perf_counter() - t0
    finally:
        gc.enable()
    return ts * 1e6


def run(
    robot: str,
    steps: int,
    laws: Sequence[str],
    solver: str,
    accelerations: Sequence[str] = ("numpy", "compiled"),
) -> str:
    """The Markdown table."""
    import pink

    from constrained_servo.interop.pink import StereoServoTask

    setup = load_robot(robot)
    model = setup.model
    kin = KinematicState(model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    goal_pose = kin.data.oMf[kin.frame_id].copy()
    ctrl = make_controller(setup, "constrained")
    q, qs = setup.q_start.copy(), []
    for _ in range(steps):
        qs.append(q.copy())
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        q = kin.integrate(q, ctrl.compute(q, s, s_goal).qdot, ctrl.dt)
    confs = [pink.Configuration(model, model.createData(), q) for q in qs]
    n = len(confs)
    rows: list[tuple[str, np.ndarray]] = []

    def error_and_jacobian(task: object) -> Callable[[int], object]:
        def fn(k: int) -> object:
            c = confs[k % n]
            task._cache = None  # type: ignore[attr-defined]  # a new cycle for the task...
            task.points._key = None  # type: ignore[attr-defined]  # ...and its kinematics
            return task.compute_error(c), task.compute_jacobian(c)  # type: ignore[attr-defined]

        return fn

    tasks = {}
    for law in laws:
        for accelerate in accelerations:
            task = StereoServoTask(
                setup.rig,
                setup.tool_frame,
                setup.points_tool,
                law=law,
                gain=ctrl.gain * ctrl.dt,
                accelerate=accelerate,
            )
            task.set_target(s_goal)
            tasks[law, accelerate] = task
            rows.append(
                (
                    f"StereoServoTask '{law}' ({accelerate}): error + Jacobian",
                    _time(error_and_jacobian(task), steps),
                )
            )
    frame = pink.FrameTask(
        setup.tool_frame, position_cost=1.0, orientation_cost=1.0, gain=ctrl.gain * ctrl.dt
    )
    frame.set_target(goal_pose)
    rows.append(
        (
            "pink FrameTask: error + Jacobian",
            _time(
                lambda k: (frame.compute_error(confs[k % n]), frame.compute_jacobian(confs[k % n])),
                steps,
            ),
        )
    )
    solved = [
        (f"StereoServoTask 'constrained' ({a})", tasks.get(("constrained", a)))
        for a in accelerations
    ]
    for name, task in (*solved, ("pink FrameTask", frame)):
        if task is None:
            continue

        def solve(k: int, task: object = task) -> object:
            c = confs[k % n]
            if hasattr(task, "_cache"):
                task._cache = None  # type: ignore[attr-defined]
                task.points._key = None  # type: ignore[attr-defined]
            return pink.solve_ik(c, [task], ctrl.dt, solver=solver)

        rows.append((f"solve_ik ({solver}, limits) with {name}", _time(solve, steps)))
    lines = [
        f"{setup.name}, m = {len(setup.points_tool)}, {steps} states",
        "",
        "| step | median [us] | p99 [us] |",
        "|---|---:|---:|",
    ]
    lines += [f"| {name} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} |" for name, t in rows]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit status."""
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--robot", default="panda", help="robot name or TOML path (default panda)")
    p.add_argument("--steps", type=int, default=3000, help="states timed (default 3000)")
    p.add_argument(
        "--laws",
        nargs="+",
        default=["constrained", "stereo", "left"],
        help="task laws (default constrained stereo left)",
    )
    p.add_argument("--solver", default="daqp", help="qpsolvers solver (default daqp)")
    p.add_argument(
        "--accelerate",
        nargs="+",
        default=["numpy", "compiled"],
        help="task implementations (default numpy compiled; compiled needs a C compiler)",
    )
    args = p.parse_args(argv)
    print(run(args.robot, args.steps, args.laws, args.solver, args.accelerate))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
