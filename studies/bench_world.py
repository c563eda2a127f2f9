"""Benchmark the simulated world: rendering a stereo frame, tag detection, physics.

Run: ``python studies/bench_world.py [--robot panda] [--frames 100]``. Prints a Markdown
table of the median and p99 times [ms] of: one stereo frame (two full-resolution images),
its parts (scene update, GL draw + read-back), AprilTag detection of both images, and the
physics per 1 ms of simulated time, for a few rendering variants.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from constrained_servo import load_robot
from constrained_servo.world import MujocoWorld, WorldOptions
from constrained_servo.world._gl import BACKEND, make_renderer, mujoco


def _stats(times: list[float]) -> tuple[float, float]:
    t = np.asarray(times) * 1e3
    return float(np.median(t)), float(np.percentile(t, 99))


def _time(fn: Callable[[], object], n: int) -> list[float]:
    fn()  # warm-up (texture upload, first context switch)
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_variant(
    robot: str, frames: int, floor: bool, offsamples: int | None
) -> dict[str, list[float]]:
    """Per-frame times [s] of the parts of a stereo frame for one rendering variant."""
    setup = load_robot(robot)
    world = MujocoWorld(setup, options=WorldOptions(floor=floor))
    if offsamples is not None:  # multisampling is fixed when the GL buffers are made
        world.model.vis.quality.offsamples = offsamples
        for r in world._renderers.values():
            r.close()
        world._renderers = {
            (c.width, c.height): make_renderer(world.model, c.height, c.width)
            for c in (world.rig.left, world.rig.right)
        }
    world.reset(setup.q_start)
    renderer = next(iter(world._renderers.values()))
    cams = world._cam_ids

    def update() -> None:
        for c in cams:
            renderer.update_scene(world.data, camera=c)

    def draw() -> None:
        renderer.update_scene(world.data, camera=cams[0])
        renderer.render()
        renderer.update_scene(world.data, camera=cams[1])
        renderer.render()

    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11))
    params = det.getDetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
    det.setDetectorParameters(params)
    frame = world.render()
    greys = [cv2.cvtColor(i, cv2.COLOR_RGB2GRAY) for i in (frame.left, frame.right)]

    def detect() -> None:
        for g in greys:
            det.detectMarkers(g)

    def render_and_detect() -> None:
        f = world.render()
        for img in (f.left, f.right):
            det.detectMarkers(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY))

    world.command(np.full(world.nv, 0.1))
    out = {
        "stereo frame (render)": _time(world.render, frames),
        "  scene update x2": _time(update, frames),
        "  update + GL draw + read-back x2": _time(draw, frames),
        "detection x2 (CORNER_REFINE_APRILTAG)": _time(detect, frames),
        "render + detection": _time(render_and_detect, frames),
        "physics per 1 ms": [
            t / 100 for t in _time(lambda: world.advance(0.1), max(frames // 10, 5))
        ],
    }
    world.close()
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="panda")
    parser.add_argument("--frames", type=int, default=100, help="timed frames per case")
    args = parser.parse_args(argv)
    variants = [
        ("default (floor, no multisampling)", True, None),
        ("no floor", False, None),
        ("floor, 4x multisampling (MuJoCo's default)", True, 4),
    ]
    print(
        f"MUJOCO_GL={BACKEND}, GL renderer: see `eglinfo`; mujoco {mujoco.__version__}; "
        f"{args.frames} frames of 2 x 640x480\n"
    )
    print("| variant | measure | median [ms] | p99 [ms] |")
    print("|---|---|---|---|")
    for name, floor, ms in variants:
        for measure, times in bench_variant(args.robot, args.frames, floor, ms).items():
            med, p99 = _stats(times)
            print(f"| {name} | {measure} | {med:.3f} | {p99:.3f} |")


if __name__ == "__main__":
    main()
