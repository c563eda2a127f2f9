"""Benchmark the lens undistortion of the vision layer: time per stereo frame and accuracy.

Timing: :func:`~constrained_servo.vision.stereo_features` with and without the cameras' lens
(``cv2.undistortImagePoints``, one call per camera) for four tags in each of two cameras,
i.e. the extra cost of undistortion per frame. Accuracy: undistorted corners against the
pinhole projections of the same points, over the whole image, for a few lenses. Prints
Markdown tables.

    python studies/bench_undistort.py [--repeats 20000]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from constrained_servo import Camera
from constrained_servo.vision import (
    stereo_features,
    undistort_corners,
    undistort_pixels,
    undistort_tags,
)

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])
LENSES = {
    "mild barrel (-0.1, 0.02)": [-0.1, 0.02, 0.0, 0.0, 0.0],
    "strong barrel (-0.25, 0.08, tangential)": [-0.25, 0.08, 1e-3, -1e-3, 0.0],
    "pincushion (0.15, -0.05)": [0.15, -0.05, 0.0, 0.0, 0.0],
}


def _tags(rng: np.random.Generator) -> dict[int, np.ndarray]:
    out = {}
    for i, (cx, cy) in enumerate(((200, 160), (440, 160), (440, 330), (200, 330))):
        a = rng.uniform(0, 2 * np.pi)
        out[i] = np.array(
            [
                [cx + 45 * np.cos(a + k * np.pi / 2), cy + 45 * np.sin(a + k * np.pi / 2)]
                for k in range(4)
            ]
        )
    return out


def _time(fn, repeats: int) -> float:
    """CPU time per call [us] of this process (best of 5 batches): on a shared machine the
    wall clock also counts the other processes' turns."""
    fn()
    best = np.inf
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(repeats // 5):
            fn()
        best = min(best, (time.process_time() - t0) / (repeats // 5))
    return 1e6 * best


def bench_timing(repeats: int) -> list[tuple[str, float]]:
    rng = np.random.default_rng(0)
    left, right = _tags(rng), _tags(rng)
    ids = [0, 1, 2, 3]
    pin = (Camera(K, np.eye(4), 640, 480), Camera(K, np.eye(4), 640, 480))
    lens = tuple(c.with_distortion(LENSES["strong barrel (-0.25, 0.08, tangential)"]) for c in pin)
    few = max(repeats // 20, 5)
    base = _time(lambda: stereo_features(left, right, ids), few)
    zero = _time(lambda: stereo_features(left, right, ids, cameras=pin), few)
    full = _time(lambda: stereo_features(left, right, ids, cameras=lens), few)
    sl = np.array([left[i] for i in ids])
    sr = np.array([right[i] for i in ids])
    inside = _time(
        lambda: (undistort_corners(sl, lens[0]), undistort_corners(sr, lens[1])), repeats
    )
    step = _time(
        lambda: (undistort_tags(left, lens[0], ids), undistort_tags(right, lens[1], ids)), repeats
    )
    pts = np.concatenate([left[i] for i in ids]).reshape(-1, 1, 2)
    raw = _time(
        lambda: (
            cv2.undistortImagePoints(pts, K, lens[0].distortion),
            cv2.undistortImagePoints(pts, K, lens[1].distortion),
        ),
        repeats,
    )
    return [
        ("stereo_features, no cameras", base),
        ("stereo_features, pinhole cameras (zero distortion: skipped)", zero),
        ("stereo_features, cameras with a lens", full),
        ("undistortion in stereo_features per frame (4 tags x 2 cameras)", inside),
        ("cv2.undistortImagePoints alone, 2 calls of 16 points", raw),
        ("undistort_tags (dict in, dict out), 4 tags x 2 cameras", step),
    ]


def bench_accuracy() -> list[tuple[str, float, float]]:
    u, v = np.meshgrid(np.linspace(0, 639, 33), np.linspace(0, 479, 25))
    grid = np.column_stack([u.ravel(), v.ravel()])
    rows = []
    for name, d in LENSES.items():
        cam = Camera(K, np.eye(4), 640, 480, d)
        # Rays through pinhole pixels spread beyond the image, projected through the lens.
        xy = (grid - K[:2, 2]) / K[0, 0] * 1.1
        pts = np.column_stack([xy, np.ones(len(xy))])
        distorted = cam.project(pts).pixels
        inside = cam.in_image(distorted)
        pinhole = cam.pinhole().project(pts).pixels
        err = np.linalg.norm(undistort_pixels(distorted[inside], cam) - pinhole[inside], axis=1)
        rows.append((name, float(np.median(err)), float(err.max())))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=20000, help="timed calls per case")
    args = parser.parse_args(argv)
    print("CPU time per stereo frame, four tags in each of two cameras (best of 5 batches)\n")
    print("| case | time [us] |")
    print("|---|---:|")
    for name, us in bench_timing(args.repeats):
        print(f"| {name} | {us:.1f} |")
    print(
        "\nundistortImagePoints (5 iterations) against the exact pinhole pixel, "
        "points over the whole 640x480 image (f = 600 px)\n"
    )
    print("| lens (k1, k2, ...) | median [px] | max [px] |")
    print("|---|---:|---:|")
    for name, med, mx in bench_accuracy():
        print(f"| {name} | {med:.2e} | {mx:.2e} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
