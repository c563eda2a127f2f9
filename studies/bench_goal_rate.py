"""Benchmark the compiled step with and without the goal's rate fed forward (``s_goal_rate``).

Run: ``python studies/bench_goal_rate.py [--rounds 10] [--steps 500]``. Times
``StereoServoController.compute`` on the Panda (m = 4, the robot file's points), compiled, for
the closed-form constrained law and the QP law (daqp), with ``s_goal_rate=None`` and with a
goal rate (a target moving at about 30 mm/s), in interleaved rounds so that a load change on the
machine hits every case alike. Prints a Markdown table of the median and p99 [us] and each
median with the rate relative to the one without.

The rows belong beside ``studies/bench_step.py``'s table; :func:`goal_rate_cases` gives them
as ``{name: closure}`` for a caller that times its own cases.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np

from constrained_servo import KinematicState, load_robot, make_controller

LAWS = ("constrained", "qp")


def goal_rate_cases(setup, accelerate: str = "compiled") -> dict[str, Callable[[], None]]:
    """{name: one ``compute``} for each law, without and with ``s_goal_rate``."""
    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool))
    q = setup.q_start.copy()
    kin.update(q)
    s = setup.rig.features(kin.points_world(setup.points_tool))
    s += np.random.default_rng(0).normal(0, 0.05, s.size)
    # the goal's image velocity of a target moving at 30 mm/s (a rigid motion: the rate keeps
    # the epipolar constraint, as a tracked target's does; a random rate would not)
    goal_points = setup.rig.triangulate(s_goal)
    v = 0.03 * np.array([0.6, 0.0, 0.8])  # [m/s]
    dt = 1e-4
    rate = (setup.rig.features(goal_points + v * dt) - s_goal) / dt
    cases: dict[str, Callable[[], None]] = {}
    for law in LAWS:
        qp = {"backend": "daqp"} if law == "qp" else None
        for with_rate in (False, True):
            c = make_controller(setup, law, qp=qp, accelerate=accelerate)
            r = rate if with_rate else None

            def step(c=c, r=r) -> None:
                c.compute(q, s, s_goal, now=0.0, s_goal_rate=r)

            name = f"{law}, {c.implementation}, {'with' if with_rate else 'no'} s_goal_rate"
            cases[name] = step
    return cases


def timed(fn: Callable[[], None], steps: int) -> np.ndarray:
    """Per-call times [ns] of ``steps`` calls."""
    out = np.empty(steps, dtype=np.int64)
    clock = time.perf_counter_ns
    for k in range(steps):
        t0 = clock()
        fn()
        out[k] = clock() - t0
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=500, help="calls per case and round")
    args = parser.parse_args(argv)
    setup = load_robot("panda")
    cases = goal_rate_cases(setup)
    for fn in cases.values():  # warm-up
        timed(fn, 200)
    times: dict[str, list[np.ndarray]] = {k: [] for k in cases}
    for _ in range(args.rounds):
        for key, fn in cases.items():
            times[key].append(timed(fn, args.steps))
    print(
        f"\nOne step on the Panda, m = {len(setup.points_tool)}, {args.rounds} interleaved "
        f"rounds x {args.steps} calls:\n"
    )
    print("| step | median [us] | p99 [us] | median / without the rate |")
    print("|---|---|---|---|")
    base = 0.0
    for name, t in times.items():
        us = np.concatenate(t) / 1e3
        med = float(np.median(us))
        if name.endswith("no s_goal_rate"):
            base = med
        print(f"| {name} | {med:.1f} | {np.percentile(us, 99):.1f} | {med / base:.2f} |")


if __name__ == "__main__":
    main()
