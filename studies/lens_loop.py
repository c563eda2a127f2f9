"""Servoing through a distorting lens: the image loop with and without undistortion.

The MuJoCo world renders both cameras through a lens (OpenCV's model, remapped from a
pinhole render); the controller believes the true rig (a perfect calibration, lens
included). Three measurements of the same frames: a pinhole world (the reference), the lens
world with the corners undistorted before the law (``Measurement(undistort=True)``), and the
lens world with the distorted corners fed to the law as they are. Two kinds of goal:

* taught: the goal images rendered at the goal configuration, measured like every frame;
* model: the goal features computed from the model, the rig's pinhole projection of the
  control points at the goal (what a goal from CAD or from another rig gives).

Prints a Markdown table: final 3-D error [mm], final image error [px] (true pinhole features
against the goal), and the largest epipolar residual of the measured features over the run
(pinhole F, [px]); then the cost of the lens in the world (building the maps, the remap per
frame; CPU time of this process).

    python studies/lens_loop.py [--steps 500] [--law constrained] [--frames 20]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from constrained_servo import StereoRig, load_robot, make_controller
from constrained_servo.loops.image_loop import Measurement, simulate_images
from constrained_servo.world import MujocoWorld

#: The lenses of the study (k1, k2, p1, p2, k3) [-]: a barrel and a pincushion.
LENS_LEFT = (-0.25, 0.08, 1e-3, -1e-3, 0.0)
LENS_RIGHT = (0.15, -0.05, -5e-4, 5e-4, 0.0)


def lens_rig(rig: StereoRig) -> StereoRig:
    """The rig with the study's lenses."""
    return StereoRig(rig.left.with_distortion(LENS_LEFT), rig.right.with_distortion(LENS_RIGHT))


class ModelGoal:
    """A measurement whose first frame after each reset (the goal) is replaced by the
    model's goal: the rig's pinhole projection of the true control points."""

    def __init__(self, inner: Measurement, world: MujocoWorld, rig: StereoRig) -> None:
        self.inner, self.world, self.rig = inner, world, rig
        self._goal_next = True
        self.residual_px: list[float] = []

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, frame):
        s, valid = self.inner(frame)
        if self._goal_next:
            self._goal_next = False
            return self.rig.features(self.world.points_world()), np.ones(len(valid), bool)
        return s, valid


def epipolar_px(F: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Per point, the distance [px] of the left pixel to the epipolar line F s_r."""
    uv = s.reshape(-1, 2, 2)
    hl = np.column_stack([uv[:, 0], np.ones(len(uv))])
    hr = np.column_stack([uv[:, 1], np.ones(len(uv))])
    line = hr @ F.T
    return np.abs(np.einsum("ni,ni->n", hl, line)) / np.hypot(line[:, 0], line[:, 1])


class Residuals:
    """Wraps a measurement and records the largest epipolar residual of its features."""

    def __init__(self, inner, F: np.ndarray) -> None:
        self.inner, self.F = inner, F
        self.worst_px = 0.0

    def reset(self) -> None:
        self.inner.reset()

    def __call__(self, frame):
        s, valid = self.inner(frame)
        if np.all(np.isfinite(s)):
            self.worst_px = max(self.worst_px, float(epipolar_px(self.F, s).max()))
        return s, valid


def run(setup, rig: StereoRig, undistort: bool, goal: str, steps: int, law: str) -> dict:
    """One image-loop run; returns its numbers."""
    believed = dataclasses.replace(setup, rig=rig)
    world = MujocoWorld(setup, rig=rig)
    try:
        measure = Measurement(believed, rig=rig, undistort=undistort)
        if goal == "model":
            measure = ModelGoal(measure, world, rig)
        rec = Residuals(measure, rig.F)
        c = make_controller(believed, law, gain=3.0, dt=0.004)
        t0 = time.perf_counter()
        tr = simulate_images(believed, c, world, steps, measure=rec)
        wall = time.perf_counter() - t0
    finally:
        world.close()
    return {
        "err_mm": 1e3 * tr.final_error_3d_m,
        "err_px": tr.final_error_px,
        "epi_px": rec.worst_px,
        "wall_s": wall,
    }


def render_cost(setup, frames: int) -> list[tuple[str, float, float]]:
    """(world, build [s], render per stereo frame [ms]) for the pinhole and the lens rig."""
    rows = []
    for name, rig in (("pinhole", setup.rig), ("lens", lens_rig(setup.rig))):
        t0 = time.process_time()
        world = MujocoWorld(setup, rig=rig)
        build = time.process_time() - t0
        try:
            world.render()
            t0 = time.process_time()
            for _ in range(frames):
                world.render()
            per = 1e3 * (time.process_time() - t0) / frames
        finally:
            world.close()
        rows.append((name, build, per))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=500, help="control cycles of 4 ms")
    parser.add_argument("--law", default="constrained", help="control law")
    parser.add_argument("--frames", type=int, default=20, help="frames timed per world")
    args = parser.parse_args(argv)
    setup = load_robot("panda")
    lens = lens_rig(setup.rig)
    cases = [
        ("pinhole world", setup.rig, True),
        ("lens, undistorted", lens, True),
        ("lens, not undistorted", lens, False),
    ]
    print(
        f"law {args.law}, {args.steps} cycles of 4 ms, 30 Hz camera; lenses left {LENS_LEFT}, "
        f"right {LENS_RIGHT}\n"
    )
    print(
        "| goal | world and measurement | 3-D error [mm] | image error [px] | "
        "max epipolar residual [px] |"
    )
    print("|---|---|---:|---:|---:|")
    for goal in ("taught", "model"):
        for name, rig, undistort in cases:
            r = run(setup, rig, undistort, goal, args.steps, args.law)
            print(
                f"| {goal} | {name} | {r['err_mm']:.3f} | {r['err_px']:.3f} | {r['epi_px']:.3f} |",
                flush=True,
            )
    print("\n| world | build [s] | render per stereo frame [ms] |")
    print("|---|---:|---:|")
    for name, build, per in render_cost(setup, args.frames):
        print(f"| {name} | {build:.2f} | {per:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
