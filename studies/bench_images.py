"""Benchmark images in the loop: a stereo frame rendered and tracked, a target's tags and goal,
and a 10 s run.

Run: ``python studies/bench_images.py [--frames 200] [--seconds 10] [--only target]``. Prints
Markdown tables: the median and p99 times [ms] of one stereo frame (render both 640x480
images, detect the tags in both, assemble the features) per tag detector, measured along the
Panda's path from start to goal; the tool's detection alone (no target in the scene) against
the tool's and the target's (the Panda's default target in view, its tags tracked:
:class:`~constrained_servo.vision.target.TargetTagTracker`) per stereo pair, wall and CPU
time; where the target's share goes (the target tracker's edge fit,
``vision.tags.refine_quads_in``, compiled and in numpy, and the rest of the tracker); the
target's tracked corners against their true projections; the goal update per frame (the
target's pose, then s* and its rate through the pose filter); and the wall time of a
``--seconds`` image-in-the-loop run (2 ms control period, 30 Hz camera, constrained law) per
detector. ``--only target`` prints the target's tables only.

CPU times (``time.thread_time``) are given beside the wall times because the machine these
run on is shared: a process waiting for a core adds to the wall time, not to the CPU time. A
reference operation (a (24, 2) numpy addition) is timed in the same process, for scale.
"""

from __future__ import annotations

import argparse
import time
from functools import partial
from typing import Any

import numpy as np

from constrained_servo import load_robot
from constrained_servo.loops.image_loop import Measurement
from constrained_servo.loops.world_run import WorldRun, run_in_world
from constrained_servo.world import MujocoWorld, WorldOptions

DETECTORS = ("opencv", "apriltag")


def frame_times(frames: int, floor: bool = True) -> dict[str, dict[str, list[float]]]:
    """Per-frame render, detection and total times [s] per detector, interleaved."""
    setup = load_robot("panda")
    world = MujocoWorld(setup, options=WorldOptions(floor=floor))
    measures = {d: Measurement(setup, d) for d in DETECTORS}
    out = {d: {"render": [], "detect": [], "total": []} for d in DETECTORS}
    path = np.linspace(0.0, 1.0, frames)
    for k, a in enumerate(path):
        world.reset((1 - a) * setup.q_start + a * setup.q_goal)
        for d in DETECTORS if k % 2 else DETECTORS[::-1]:
            t0 = time.perf_counter()
            frame = world.render()
            t1 = time.perf_counter()
            _, valid = measures[d](frame)
            t2 = time.perf_counter()
            if k > 2:  # warm-up
                out[d]["render"].append(t1 - t0)
                out[d]["detect"].append(t2 - t1)
                out[d]["total"].append(t2 - t0)
    world.close()
    return out


def _ms(values: list[float]) -> str:
    t = np.asarray(values) * 1e3
    return f"{np.median(t):.2f} | {np.percentile(t, 99):.2f}"


def target_detection_times(frames: int) -> tuple[dict[str, dict[str, list[float]]], str]:
    """Per stereo pair, interleaved along the Panda's path: the detection and the features of
    the tool alone (a world without the target) and of the tool and the target (the default
    target in view, its tags from the shared detector call or tracked), wall and CPU [s]; and
    how the target's tags were found."""
    setup = load_robot("panda")
    target = setup.target
    alone, seen = MujocoWorld(setup), MujocoWorld(setup, target=target)
    tool = Measurement(setup)
    both = Measurement(setup, target_ids=target.ids)
    out = {k: {"wall": [], "cpu": []} for k in ("tool only", "tool + target")}
    for k, a in enumerate(np.linspace(0.0, 1.0, frames)):
        q = (1 - a) * setup.q_start + a * setup.q_goal
        alone.reset(q)
        seen.reset(q)
        pairs = (("tool only", tool, alone.render()), ("tool + target", both, seen.render()))
        for name, measure, frame in pairs if k % 2 else pairs[::-1]:
            w0, c0 = time.perf_counter(), time.thread_time()
            measure(frame)
            c1, w1 = time.thread_time(), time.perf_counter()
            if k > 2:  # warm-up
                out[name]["wall"].append(w1 - w0)
                out[name]["cpu"].append(c1 - c0)
    alone.close()
    seen.close()
    tracker = both.target_tracker
    assert tracker is not None
    how = (
        f"{tracker.refined} tags found by the edge fit, {tracker.detections} detector calls "
        f"for lost ones, {both.trackers[0].full_searches + both.trackers[1].full_searches} "
        "whole-image searches of the tool's trackers"
    )
    return out, how


def _seen_frames(frames: int) -> tuple[Any, list[Any]]:
    """The Panda and its default target's rendered stereo pairs along its path."""
    setup = load_robot("panda")
    world = MujocoWorld(setup, target=setup.target)
    out = []
    for a in np.linspace(0.0, 1.0, frames):
        world.reset((1 - a) * setup.q_start + a * setup.q_goal)
        out.append(world.render())
    world.close()
    return setup, out


def target_split_times(setup: Any, pairs: list[Any]) -> dict[str, list[float]]:
    """Per stereo pair [s, CPU], the frames replayed through the target's measurement three
    times, once with the compiled edge fit and once with numpy's (interleaved): the tool's
    trackers, the target tracker, and inside it ``refine_quads_in`` (timed through a wrapper of
    the module's function, which the tracker looks up at every call)."""
    from constrained_servo.vision import tags

    real = tags.refine_quads_in
    runs = {"compiled": Measurement(setup, target_ids=setup.target.ids)}
    if tags.prepare_refine():
        runs["numpy"] = Measurement(setup, target_ids=setup.target.ids)
    else:
        runs = {"numpy": runs["compiled"]}
    names = ("tool trackers", "target tracker", "refine_quads_in")
    out: dict[str, list[float]] = {f"{path}: {n}": [] for path in runs for n in names}
    inside: list[float] = []

    def timed(*args: Any, **kwargs: Any) -> Any:
        c0 = time.thread_time()
        try:
            return real(*args, **kwargs)
        finally:
            inside.append(time.thread_time() - c0)

    try:
        for _ in range(3):
            for m in runs.values():
                m.reset()
            for k, frame in enumerate(pairs):
                order = list(runs) if k % 2 else list(runs)[::-1]
                for path in order:
                    m = runs[path]
                    tags.refine_quads_in = (  # type: ignore[assignment]
                        timed if path == "compiled" else partial(timed, compiled=False)
                    )
                    inside.clear()
                    c0 = time.thread_time()
                    left, right = m.trackers[0](frame.left), m.trackers[1](frame.right)
                    c1 = time.thread_time()
                    assert m.target_tracker is not None
                    m.target_tracker(frame.left, frame.right, (left, right))
                    c2 = time.thread_time()
                    if k > 2:
                        out[f"{path}: tool trackers"].append(c1 - c0)
                        out[f"{path}: target tracker"].append(c2 - c1)
                        out[f"{path}: refine_quads_in"].append(sum(inside))
    finally:
        tags.refine_quads_in = real  # type: ignore[assignment]
    return out


def target_corner_errors(setup: Any, pairs: list[Any]) -> dict[str, Any]:
    """Distances [px] of the target's corners from their true projections (the target at rest
    along the Panda's path, every corner of both images): as the measurement tracks them (the
    shared detector call's, else the edge fit's) and as the AprilTag library detects them in
    the whole image."""
    from constrained_servo.vision import detect_tags

    target = setup.target
    T = target.world_T_target
    model = target.tag_corners()
    cams = (setup.rig.left, setup.rig.right)
    truth = [
        {i: c.project(model[i] @ T[:3, :3].T + T[:3, 3]).pixels for i in target.ids} for c in cams
    ]
    m = Measurement(setup, target_ids=target.ids)
    tracked: list[Any] = []
    detected: list[Any] = []
    for frame in pairs:
        m(frame)
        assert m.last_tags is not None
        for c, (img, seen) in enumerate(zip((frame.left, frame.right), m.last_tags)):
            found = detect_tags(img)
            for i, true in truth[c].items():
                if i in seen:
                    tracked.append(np.linalg.norm(seen[i] - true, axis=1))
                if i in found:
                    detected.append(np.linalg.norm(found[i] - true, axis=1))
    return {"tracked": np.concatenate(tracked), "detected": np.concatenate(detected)}


def goal_update_times(frames: int) -> tuple[dict[str, dict[str, list[float]]], str]:
    """Per frame, the goal update of :class:`~constrained_servo.servo.TargetGoalSource` from
    the kinematic world's target corners (0.2 px noise, the target on a circle of 2 cm in 4 s,
    every tag in view, 50 Hz):
    the pose, the goal (projection and filter), and ``observe`` (both, and the snapshot the
    cycle uses), wall and CPU [s]; and the pose's implementation."""
    from constrained_servo.robot.target import parse_motion
    from constrained_servo.servo.target import TargetGoalSource
    from constrained_servo.vision.target import TargetEstimator
    from constrained_servo.world.kinematic import KinematicWorld

    setup = load_robot("panda")
    target = setup.target
    motion = parse_motion("circle:0.02,4", target.world_T_target)
    world = KinematicWorld(setup, noise_px=0.2, seed=0, target=target, motion=motion)
    tags = []
    for _ in range(frames):
        frame = world.render()
        tags.append((frame.target_tags, frame.time_s))
        world.advance(0.02)
    estimate = TargetEstimator(target, setup.rig)
    source = TargetGoalSource(target, setup.rig, setup.points_tool)
    # the goal alone as the source runs it (generated C where a compiler is, else numpy)
    goal = TargetGoalSource(target, setup.rig, setup.points_tool).goal
    out = {k: {"wall": [], "cpu": []} for k in ("pose", "goal", "observe")}
    for rep in range(3):
        goal.reset()
        source.reset()
        for k, (pair, t) in enumerate(tags):
            stamp = t + rep * frames * 0.02
            w0, c0 = time.perf_counter(), time.thread_time()
            pose = estimate(*pair)
            c1, w1 = time.thread_time(), time.perf_counter()
            goal.update(pose, stamp)
            c2, w2 = time.thread_time(), time.perf_counter()
            source.observe(pair, stamp)
            c3, w3 = time.thread_time(), time.perf_counter()
            if k > 2:
                for name, w, c in (
                    ("pose", w1 - w0, c1 - c0),
                    ("goal", w2 - w1, c2 - c1),
                    ("observe", w3 - w2, c3 - c2),
                ):
                    out[name]["wall"].append(w)
                    out[name]["cpu"].append(c)
    return out, estimate.implementation


def reference_op_us(calls: int = 20000) -> float:
    """Median CPU time of a (24, 2) numpy addition [us]: the machine's speed, for scale."""
    a = np.random.default_rng(0).random((24, 2))
    t = np.empty(calls)
    for k in range(calls):
        c0 = time.thread_time()
        _ = a + a
        t[k] = time.thread_time() - c0
    return float(np.median(t)) * 1e6


def _us(values: list[float]) -> str:
    t = np.asarray(values) * 1e6
    return f"{np.median(t):.1f} | {np.percentile(t, 99):.1f}"


def print_target_tables(frames: int) -> None:
    """The target's tables (see the module)."""
    times, how = target_detection_times(frames)
    print(
        f"\nTarget detection per stereo pair (2 x 640x480, Panda, {frames} frames along the "
        f"path, AprilTag library; {how}):\n"
    )
    print("| tags | wall median [ms] | wall p99 [ms] | CPU median [ms] | CPU p99 [ms] |")
    print("|---|---|---|---|---|")
    for name, t in times.items():
        print(f"| {name} | {_ms(t['wall'])} | {_ms(t['cpu'])} |")
    extra = {
        k: float(np.median(times["tool + target"][k]) - np.median(times["tool only"][k])) * 1e3
        for k in ("wall", "cpu")
    }
    print(
        f"| target's share (difference of the medians) | {extra['wall']:.2f} | - | "
        f"{extra['cpu']:.2f} | - |"
    )
    setup, pairs = _seen_frames(frames)
    split = target_split_times(setup, pairs)
    print(
        f"\nWhere the target's share goes (the same {frames} pairs replayed 3 times, the "
        "compiled edge fit and numpy's interleaved; CPU per pair):\n"
    )
    print("| part | CPU median [ms] | CPU p99 [ms] |")
    print("|---|---|---|")
    for name, t in split.items():
        print(f"| {name} | {_ms(t)} |")
    for path in ("compiled", "numpy"):
        if f"{path}: target tracker" in split:
            rest = np.median(split[f"{path}: target tracker"]) - np.median(
                split[f"{path}: refine_quads_in"]
            )
            print(
                f"| {path}: the target tracker's own work (difference of the medians) | "
                f"{1e3 * rest:.2f} | - |"
            )
    errors = target_corner_errors(setup, pairs)
    print(
        f"\nThe target's corners against their true projections ({frames} pairs, target at "
        "rest; distance per corner):\n"
    )
    print("| corners | n | median [px] | p95 [px] | max [px] |")
    print("|---|---|---|---|---|")
    names = {
        "tracked": "tracked (the measurement: edge fit between the detector's)",
        "detected": "detected in the whole image (AprilTag library)",
    }
    for name, e in errors.items():
        print(
            f"| {names[name]} | {e.size} | {np.median(e):.4f} | {np.percentile(e, 95):.4f} | "
            f"{e.max():.4f} |"
        )
    goal, impl = goal_update_times(frames)
    print(
        f"\nGoal update per frame (Panda's target, 0.2 px noise, on a circle, {frames} frames "
        f"x 3; pose: {impl}; "
        f"a (24, 2) numpy addition took {reference_op_us():.2f} us CPU here):\n"
    )
    print("| step | wall median [us] | wall p99 [us] | CPU median [us] | CPU p99 [us] |")
    print("|---|---|---|---|---|")
    names = {
        "pose": "pose (correction, triangulation, rigid fit)",
        "goal": "goal (filter, projection and rate)",
        "observe": "TargetGoalSource.observe (both, and the cycle's snapshot)",
    }
    for name, t in goal.items():
        print(f"| {names[name]} | {_us(t['wall'])} | {_us(t['cpu'])} |")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="stereo frames per detector")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated run length [s]")
    parser.add_argument(
        "--only", choices=("target",), default=None, help="the target's tables only"
    )
    args = parser.parse_args(argv)
    if args.only == "target":
        print_target_tables(args.frames)
        return

    print(
        f"\nOne stereo frame (2 x 640x480), Panda, {args.frames} frames along the path "
        "(tags tracked):\n"
    )
    print(
        "| scene | detector | render median [ms] | render p99 [ms] | detect both + features "
        "median [ms] | p99 [ms] | total median [ms] | total p99 [ms] |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for floor in (True, False):
        times = frame_times(args.frames, floor)
        for d in DETECTORS:
            t = times[d]
            scene = "with floor (default)" if floor else "no floor"
            print(
                f"| {scene} | {d} | {_ms(t['render'])} | {_ms(t['detect'])} | {_ms(t['total'])} |"
            )

    print_target_tables(args.frames)

    setup = load_robot("panda")
    steps = int(round(args.seconds / 0.002))
    print(
        f"\nImage-in-the-loop run, {args.seconds:g} s simulated ({steps} cycles of 2 ms, "
        "30 Hz camera, constrained law):\n"
    )
    print("| detector | wall [s] | wall / simulated | final 3D error [mm] |")
    print("|---|---|---|---|")
    for d in DETECTORS:
        t0 = time.perf_counter()
        tr = run_in_world(setup, "constrained", steps, WorldRun(detector=d))
        wall = time.perf_counter() - t0
        print(f"| {d} | {wall:.1f} | {wall / args.seconds:.2f} | {1e3 * tr.final_error_3d_m:.3f} |")


if __name__ == "__main__":
    main()
