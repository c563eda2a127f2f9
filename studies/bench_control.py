"""Benchmark one control step (kinematics, features, Jacobians, P, law, joints).

Run: ``python studies/bench_control.py [--steps N] [--points 4 16 50]``. Prints a Markdown
table of the median and p99 time per step [us] for each law and number of points.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
from tqdm import tqdm

from constrained_servo import KinematicState, load_robot, make_controller


def grid_points(m: int, half: float = 0.04) -> np.ndarray:
    """m coplanar tool points on a square grid of side 2*half [m] (m = 4 is the corners)."""
    n = int(np.ceil(np.sqrt(m)))
    u = np.linspace(-half, half, n)
    pts = np.array([[x, y, 0.02] for x in u for y in u])[:m]
    return pts


def time_law(robot: str, law: str, m: int, steps: int, accelerate: str = "numpy") -> np.ndarray:
    """Per-step times [s] of ``controller.compute`` along a closed-loop run."""
    setup = load_robot(robot)
    setup = dataclasses.replace(setup, points_tool=grid_points(m))
    if law.startswith("qp"):  # "qp:BACKEND": the full controller step with the QP law
        backend = law.partition(":")[2] or "daqp"
        if backend != "daqp" and accelerate == "compiled":
            return np.full(steps, np.nan)  # the compiled QP step is daqp's
        controller = make_controller(setup, "qp", qp={"backend": backend}, accelerate=accelerate)
    else:
        controller = make_controller(setup, law, accelerate=accelerate)
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    q = setup.q_start.copy()
    rng = np.random.default_rng(0)
    times = np.empty(steps)
    for k in range(steps):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool)) + rng.normal(
            0, 0.05, s_goal.size
        )
        t0 = time.perf_counter()
        out = controller.compute(q, s, s_goal)
        times[k] = time.perf_counter() - t0
        q = q + out.qdot * controller.dt
        if k % 500 == 499:  # restart the run so every step is a realistic one
            q = setup.q_start.copy()
    return times


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--steps", type=int, default=5000, help="timed steps per case")
    parser.add_argument("--points", type=int, nargs="+", default=[4, 16, 50, 200, 500])
    parser.add_argument(
        "--laws",
        nargs="+",
        default=["constrained", "stereo", "left"],
        help="closed-form laws, or qp:BACKEND for the full step with the QP law",
    )
    parser.add_argument(
        "--accelerate",
        nargs="+",
        default=["numpy", "compiled"],
        choices=["numpy", "compiled"],
        help="implementations to time",
    )
    args = parser.parse_args(argv)
    rows = []
    cases = [(law, m, acc) for m in args.points for law in args.laws for acc in args.accelerate]
    for law, m, acc in tqdm(cases, desc="benchmark"):
        t = time_law(args.robot, law, m, args.steps, acc) * 1e6
        rows.append((law, m, acc, np.median(t), np.percentile(t, 99)))
    print(f"\nOne control step on {args.robot}, {args.steps} steps per case:\n")
    print("| law | points m | implementation | median [us] | p99 [us] |")
    print("|---|---|---|---|---|")
    for law, m, acc, med, p99 in rows:
        print(f"| {law} | {m} | {acc} | {med:.1f} | {p99:.1f} |")


if __name__ == "__main__":
    main()
