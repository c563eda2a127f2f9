"""Benchmark one QP-law step (build + solve) for every installed backend.

Replays the states of a closed-loop run (the robot's start to goal) and times
``QPLaw.compute`` for each; prints a Markdown table of the median and p99 [us] beside
the closed-form constrained law (screw + damped least squares + limit clipping).

Example:
    python studies/bench_qp.py --robot panda --steps 3000
"""

from __future__ import annotations

import argparse
import gc
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np

from constrained_servo import KinematicState, load_robot, make_controller
from constrained_servo.qp import QPLaw, QPOptions, available_backends
from constrained_servo.robot.joint_mapping import limit_joint_velocity, screw_to_joint_velocity


def _states(setup, steps: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(q, J, e, s) along a closed-form run from the start to the goal."""
    ctrl = make_controller(setup, "constrained")
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    q, out = setup.q_start.copy(), []
    for _ in range(steps):
        kin.update(q)
        s = setup.rig.features(kin.points_world(setup.points_tool))
        ctrl.kin.update(q)
        out.append((q.copy(), ctrl.image_jacobian(s, s_goal).copy(), s - s_goal, s))
        q = kin.integrate(q, ctrl.compute(q, s, s_goal).qdot, ctrl.dt)
    return out


def _time(fn: Callable[[int], object], n: int) -> np.ndarray:
    for k in range(min(n, 50)):  # warm-up: setups, caches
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
    backends: Sequence[str],
    visibility: float | None,
    secondary: Sequence[str],
) -> str:
    """The Markdown table."""
    setup = load_robot(robot)
    states = _states(setup, 300)
    ctrl = make_controller(setup, "constrained")
    kins = []
    for q, *_ in states:
        k = KinematicState(setup.model, setup.tool_frame)
        k.update(q)
        kins.append(k)
    ns = len(states)
    rows = []

    def closed(k: int) -> None:
        kin = kins[k % ns]
        _, J, e, s = states[k % ns]
        screw = ctrl.closed_form_screw(J, e, s)
        qd = screw_to_joint_velocity(kin.tool_jacobian, screw, ctrl.damping)
        limit_joint_velocity(kin.q, qd, ctrl.dt, kin.lower, kin.upper, kin.velocity_limit)

    ts = _time(closed, steps)
    rows.append(("closed form (eq. 9 + DLS + clipping)", ts))
    for spec in backends:
        opts = QPOptions(backend=spec, visibility_margin=visibility, secondary=tuple(secondary))
        law = QPLaw.for_controller(ctrl, opts)

        def qp(k: int, law: QPLaw = law) -> None:
            _, J, e, s = states[k % ns]
            law.compute(kins[k % ns], J, e, s)

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ts = _time(qp, steps)
        rows.append((f"QP `{spec}`", ts))
    head = (
        f"{robot}, m = {len(setup.points_tool)}, joint limits on"
        + (f", visibility {visibility:g} px" if visibility is not None else "")
        + (f", secondary {','.join(secondary)}" if secondary else "")
        + f", {steps} steps\n\n"
    )
    lines = ["| law / backend | median [us] | p99 [us] |", "|---|---:|---:|"]
    lines += [f"| {name} | {np.median(t):.1f} | {np.percentile(t, 99):.1f} |" for name, t in rows]
    return head + "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Command line of the benchmark."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robot", default="panda", help="robot name (default panda)")
    p.add_argument("--steps", type=int, default=3000, help="timed steps per backend")
    p.add_argument(
        "--backends",
        default=None,
        help="comma-separated backend specs (default: every installed one)",
    )
    p.add_argument("--visibility-margin", type=float, default=None, help="visibility margin [px]")
    p.add_argument("--secondary", default="", help="comma-separated secondary tasks")
    args = p.parse_args(argv)
    backends = args.backends.split(",") if args.backends else available_backends()
    secondary = [x for x in args.secondary.split(",") if x]
    print(run(args.robot, args.steps, backends, args.visibility_margin, secondary))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
