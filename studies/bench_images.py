"""Benchmark images in the loop: a stereo frame rendered and tracked, and a 10 s run.

Run: ``python studies/bench_images.py [--frames 200] [--seconds 10]``. Prints two Markdown
tables: the median and p99 times [ms] of one stereo frame (render both 640x480 images,
detect the tags in both, assemble the features) per tag detector, measured along the
Panda's path from start to goal; and the wall time of a ``--seconds`` image-in-the-loop
run (2 ms control period, 30 Hz camera, constrained law) per detector.
"""

from __future__ import annotations

import argparse
import time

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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200, help="stereo frames per detector")
    parser.add_argument("--seconds", type=float, default=10.0, help="simulated run length [s]")
    args = parser.parse_args(argv)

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
