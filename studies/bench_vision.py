"""Benchmark the tag detector: time per 640x480 frame and corner accuracy per refinement.

Timing: ``detect_tags`` on a synthetic 640x480 frame holding four tag36h11 tags (a stereo
frame is two such calls). Accuracy: tags warped by known homographies (supersampled,
box-filtered, blurred, noisy), detected corners against the true ones, for each of
OpenCV's corner refinements. Prints Markdown tables.

    python studies/bench_vision.py [--repeats 300] [--trials 60]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pinocchio as pin

from constrained_servo import Camera
from constrained_servo.vision import REFINEMENTS, detect_tags
from constrained_servo.vision.synthetic import homography, render_textures, tag_texture

CAMERA = Camera.from_fov(45.0, 640, 480, np.eye(4))


def random_tag_corners(rng: np.random.Generator, size: float = 0.06) -> np.ndarray:
    """Image corners of a tag of side ``size`` [m], random pose facing the camera."""
    h = 0.5 * size
    square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    while True:
        t = rng.normal(0.0, 0.45, 2)
        R = pin.exp3(np.array([t[0], t[1], 0.0])) @ pin.exp3(np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)]))
        z = rng.uniform(0.5, 0.9)
        c = np.array([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.22, 0.22) * z, z])
        uv = CAMERA.project(square @ R.T + c).pixels
        if CAMERA.in_image(uv, 15.0).all():
            return uv


def four_tag_frame(rng: np.random.Generator) -> np.ndarray:
    textures = []
    for tag_id, (cx, cy) in zip(range(4), ((200, 160), (440, 160), (440, 330), (200, 330))):
        tex = tag_texture("tag36h11", tag_id)
        a = rng.uniform(0, 2 * np.pi)
        uv = np.array([[cx + 45 * np.cos(a + k * np.pi / 2), cy + 45 * np.sin(a + k * np.pi / 2)]
                       for k in range(4)])
        textures.append((tex.image, homography(tex.corners, uv)))
    return render_textures(textures, (640, 480), blur_sigma=0.7, noise_sigma=2.0, rng=rng)


def bench_timing(repeats: int) -> list[tuple[str, float, float, int]]:
    rng = np.random.default_rng(0)
    frame = np.repeat(four_tag_frame(rng)[:, :, None], 3, axis=2)
    rows = []
    for ref in REFINEMENTS:
        detect_tags(frame, refinement=ref)  # build and cache the detector
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            tags = detect_tags(frame, refinement=ref)
            times.append(time.perf_counter() - t0)
        ms = 1e3 * np.asarray(times)
        rows.append((ref, float(np.median(ms)), float(np.percentile(ms, 99)), len(tags)))
    return rows


def bench_accuracy(trials: int) -> list[tuple[str, float, float, float, float, float, int]]:
    tex = tag_texture("tag36h11", 7)
    rows = []
    for blur, noise in ((0.0, 0.0), (0.7, 2.0), (1.5, 4.0)):
        rng = np.random.default_rng(1)
        cases = []
        for _ in range(trials):
            uv = random_tag_corners(rng)
            img = render_textures([(tex.image, homography(tex.corners, uv))], (640, 480),
                                  blur_sigma=blur, noise_sigma=noise, rng=rng)
            cases.append((img, uv))
        for ref in REFINEMENTS:
            err, signed, missed = [], [], 0
            for img, uv in cases:
                tags = detect_tags(img, refinement=ref)
                if 7 not in tags:
                    missed += 1
                    continue
                err.append(np.linalg.norm(tags[7] - uv, axis=1))
                signed.append(tags[7] - uv)
            e = np.concatenate(err)
            bias = np.concatenate(signed).mean(axis=0)
            rows.append((f"{ref} (blur {blur} px, noise {noise})", float(np.median(e)),
                         float(np.percentile(e, 95)), float(e.max()), float(bias[0]),
                         float(bias[1]), missed))
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=300, help="timed calls per refinement")
    parser.add_argument("--trials", type=int, default=60, help="random tag views per case")
    args = parser.parse_args(argv)
    print("detect_tags on one 640x480 RGB frame with four tag36h11 tags "
          "(a stereo frame is two calls)\n")
    print("| refinement | median [ms] | p99 [ms] | tags found |")
    print("|---|---:|---:|---:|")
    for ref, med, p99, n in bench_timing(args.repeats):
        print(f"| {ref} | {med:.2f} | {p99:.2f} | {n} |")
    print(f"\ncorner error against the truth, {args.trials} random views of a 6 cm tag "
          "at 0.5-0.9 m (f = 773 px)\n")
    print("| refinement | median [px] | p95 [px] | max [px] | mean du [px] | mean dv [px] | missed |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, med, p95, mx, bu, bv, missed in bench_accuracy(args.trials):
        print(f"| {name} | {med:.3f} | {p95:.3f} | {mx:.3f} | {bu:+.3f} | {bv:+.3f} | {missed} |")
    print("\n'apriltag' includes the -0.5 px shift to OpenCV's pixel-centre convention.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
