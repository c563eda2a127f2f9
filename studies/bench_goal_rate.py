"""Benchmark the goal of a moving target: its update per frame, and the step with its rate.

Run: ``python studies/bench_goal_rate.py [--rounds 10] [--steps 500] [--frames 200]``.

The goal update per frame (:func:`goal_update_split`):
:meth:`~constrained_servo.servo.TargetGoalSource.observe` on the kinematic world's target
corners (the Panda's target on a 2 cm circle in 4 s, 0.2 px noise, every tag in view, 50 Hz),
split into its parts: the pose (correction, triangulation, rigid fit), the goal (the pose
filter, the projection of the control points and the rate), the predictor's snapshot, and
``observe`` whole, each with the C paths and with numpy, in interleaved rounds, wall and CPU
(thread) time. Issue 25's budget for the whole: 50 us.

The step: times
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
from typing import Any

import numpy as np
from bench_step import controller_case

from constrained_servo import load_robot

LAWS = ("constrained", "qp")


def goal_rate_cases(setup, accelerate: str = "compiled") -> dict[str, Callable[[], None]]:
    """{name: one ``compute``} for each law, without and with ``s_goal_rate`` (the robot
    file's points; ``bench_step.controller_case``)."""
    cases: dict[str, Callable[[], None]] = {}
    for law in LAWS:
        for with_rate in (False, True):
            step, impl = controller_case(setup, None, law, accelerate, rate=with_rate)
            cases[f"{law}, {impl}, {'with' if with_rate else 'no'} s_goal_rate"] = step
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


GOAL_PARTS = ("pose", "goal", "snapshot", "observe")


def _target_frames(setup: Any, frames: int) -> list[tuple[Any, float]]:
    """The target's corners of ``frames`` frames of the kinematic world (see the module)."""
    from constrained_servo.robot.target import parse_motion
    from constrained_servo.world.kinematic import KinematicWorld

    target = setup.target
    motion = parse_motion("circle:0.02,4", target.world_T_target)
    world = KinematicWorld(setup, noise_px=0.2, seed=0, target=target, motion=motion)
    out = []
    for _ in range(frames):
        frame = world.render()
        out.append(((frame.target_tags[0], frame.target_tags[1]), frame.time_s))
        world.advance(0.02)
    return out


def goal_update_split(
    setup: Any, frames: int = 200, rounds: int = 5
) -> tuple[dict[str, dict[str, dict[str, list[float]]]], dict[str, str]]:
    """Per frame and part (:data:`GOAL_PARTS`) the times [s] ``{impl: {part: {"wall",
    "cpu"}}}`` of the C paths (``"compiled"``) and numpy's, and what each implementation
    ran (the pose's and the goal's)."""
    from constrained_servo.servo.target import TargetGoalSource

    tags = _target_frames(setup, frames)
    target = setup.target
    impls = {"compiled": None, "numpy": False}
    sources = {
        k: (
            TargetGoalSource(target, setup.rig, setup.points_tool, compiled=c),
            TargetGoalSource(target, setup.rig, setup.points_tool, compiled=c),
        )
        for k, c in impls.items()
    }
    ran = {
        k: f"pose {a.estimator.implementation}, goal {a.goal.implementation}"
        for k, (a, _) in sources.items()
    }
    out = {k: {p: {"wall": [], "cpu": []} for p in GOAL_PARTS} for k in impls}
    wall, cpu = time.perf_counter, time.thread_time
    period = frames * 0.02
    for rnd in range(rounds):
        for key, (parts, whole) in sources.items():
            parts.reset()
            whole.reset()
            est, goal = parts.estimator, parts.goal
            rec = out[key]
            for k, (pair, t) in enumerate(tags):
                stamp = t + rnd * period
                w0, c0 = wall(), cpu()
                pose = est(*pair)
                w1, c1 = wall(), cpu()
                goal.update(pose, stamp)
                w2, c2 = wall(), cpu()
                goal.snapshot()
                w3, c3 = wall(), cpu()
                whole.observe(pair, stamp)
                w4, c4 = wall(), cpu()
                if k < 3:  # the filter's start
                    continue
                for part, w, c in (
                    ("pose", w1 - w0, c1 - c0),
                    ("goal", w2 - w1, c2 - c1),
                    ("snapshot", w3 - w2, c3 - c2),
                    ("observe", w4 - w3, c4 - c3),
                ):
                    rec[part]["wall"].append(w)
                    rec[part]["cpu"].append(c)
    return out, ran


def _us(values: list[float]) -> str:
    t = np.asarray(values) * 1e6
    return f"{np.median(t):.1f} | {np.percentile(t, 99):.1f}"


def print_goal_update(setup: Any, frames: int, rounds: int) -> None:
    """The goal update's table (see the module)."""
    times, ran = goal_update_split(setup, frames, rounds)
    print(
        f"\nGoal update per frame (Panda's target on a 2 cm circle, 0.2 px noise, every tag "
        f"in view; {frames} frames x {rounds} interleaved rounds; "
        + "; ".join(f"{k}: {v}" for k, v in ran.items())
        + "):\n"
    )
    head = ("part", "implementation", "wall median [us]", "wall p99 [us]", "CPU median [us]")
    print("| " + " | ".join(head) + " | CPU p99 [us] |")
    print("|---|---|---|---|---|---|")
    names = {
        "pose": "pose (correction, triangulation, rigid fit)",
        "goal": "goal (filter, projection and rate)",
        "snapshot": "the predictor's snapshot",
        "observe": "`TargetGoalSource.observe` (all of it)",
    }
    for part in GOAL_PARTS:
        for impl, t in times.items():
            print(f"| {names[part]} | {impl} | {_us(t[part]['wall'])} | {_us(t[part]['cpu'])} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=10, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=500, help="calls per case and round")
    parser.add_argument("--frames", type=int, default=200, help="target frames per round")
    parser.add_argument(
        "--only", choices=("goal", "step"), default=None, help="one of the two tables"
    )
    args = parser.parse_args(argv)
    setup = load_robot("panda")
    if args.only != "step":
        print_goal_update(setup, args.frames, args.rounds)
    if args.only == "goal":
        return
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
