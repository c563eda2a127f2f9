"""Benchmark the tag detectors: time, recall, corner accuracy, decision margins. Markdown tables.

Sections (the numbers behind docs/vision.md and the settings in constrained_servo/vision/tags.py):

* ``settings``: the AprilTag library's quad_decimate, refine_edges and nthreads, on rendered
  MuJoCo frames of the Panda's tag plate (if offscreen GL works), on synthetic photograph-like
  scenes (``vision.synthetic.photo_scene``) and on real photographs (``--photos DIR``: JPEGs
  with the AprilTag library's reference files ``NAME.txt`` beside them, as in its repository's
  test/data): recall, false detections, corner error, median time per image.
* ``full``: a whole-image search, ``detect_all`` against the library's own ``Detector.detect``
  at the same settings, on a 640x480 frame: median and p99 over many calls.
* ``tracked``: ``TagTracker`` on a stereo pair of 640x480 frames with four tags, frame after
  frame: median and p99, wall clock and CPU time of the calling thread (the machine may be
  shared: CPU time leaves out the waits for a core).
* ``margins``: decision margins of true and false detections.
* ``opencv``: OpenCV's corner refinements (time per frame, corner error).

    python studies/bench_vision.py [--photos DIR] [--frames 300] [--only tracked,full]
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import cv2
import pinocchio as pin

from constrained_servo import Camera
from constrained_servo.vision import (
    FULL_SEARCH,
    REFINEMENTS,
    AprilTagSettings,
    TagTracker,
    detect_all,
    detect_tags,
)
from constrained_servo.vision.synthetic import (
    homography,
    match_detections,
    photo_scene,
    render_textures,
    tag_texture,
)
from constrained_servo.vision.tags import _apriltag_detector

CAMERA = Camera.from_fov(45.0, 640, 480, np.eye(4))
SCENE_IDS = [0, 0, 0, 5, 7, 7, 11, 12, 13, 14]
#: (name, image, truth [(id, (4, 2) corners in OpenCV's order and pixel convention)]).
Case = tuple[str, np.ndarray, list[tuple[int, np.ndarray]]]


def stats_ms(times: list[float]) -> tuple[float, float]:
    ms = 1e3 * np.asarray(times)
    return float(np.median(ms)), float(np.percentile(ms, 99))


# -- data -------------------------------------------------------------------------------------


def world_frames(count: int) -> list[tuple[np.ndarray, np.ndarray, dict, dict]] | None:
    """(left RGB, right RGB, true corners left, right) of the Panda moving start -> goal."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        from constrained_servo import load_robot
        from constrained_servo.world import MujocoWorld, WorldOptions
        from constrained_servo.world.plate import tag_corners

        setup = load_robot("panda")
        world = MujocoWorld(setup, options=WorldOptions(noise_std=2.0))
    except Exception as e:  # noqa: BLE001  no GL, no MuJoCo: the sections say so
        print(f"(no rendered frames: {type(e).__name__}: {e})\n")
        return None
    out = []
    for a in np.linspace(0.0, 1.0, count):
        world.reset((1 - a) * setup.q_start + a * setup.q_goal)
        T = world.tool_pose()
        truth = [
            {
                i: cam.project(c @ T.rotation.T + T.translation).pixels
                for i, c in tag_corners(setup).items()
            }
            for cam in (setup.rig.left, setup.rig.right)
        ]
        f = world.render()
        out.append((f.left, f.right, truth[0], truth[1]))
    world.close()
    return out


def read_reference(path: str) -> list[tuple[int, np.ndarray]]:
    """The AprilTag library's reference detections (its test/data/*.txt), in OpenCV's corner
    order and pixel convention (the library's corners are reversed, rolled by two, +0.5 px)."""
    out = []
    for line in Path(path).read_text().splitlines():
        nums = [float(x) for x in re.findall(r"-?\d+(?:\.\d+)?", line)]
        if len(nums) == 9:
            out.append((int(nums[0]), np.array(nums[1:]).reshape(4, 2)[[1, 0, 3, 2]] - 0.5))
    return out


def photographs(folder: str | None) -> list[Case]:
    if folder is None:
        return []
    cases = []
    for jpg in sorted(glob.glob(os.path.join(folder, "*.jpg"))):
        ref = jpg[:-4] + ".txt"
        if os.path.exists(ref):
            cases.append(
                (Path(jpg).name, cv2.imread(jpg, cv2.IMREAD_GRAYSCALE), read_reference(ref))
            )
    return cases


def scenes(count: int) -> list[Case]:
    return [(f"scene {k}", *photo_scene(np.random.default_rng(k), SCENE_IDS)) for k in range(count)]


def world_cases(frames: list | None) -> list[Case]:
    if not frames:
        return []
    return [
        (f"frame {k}", cv2.cvtColor(f[0], cv2.COLOR_RGB2GRAY), sorted(f[2].items()))
        for k, f in enumerate(frames)
    ]


# -- evaluation -------------------------------------------------------------------------------


def match(found: list, truth: list[tuple[int, np.ndarray]], tol_px: float = 3.0):
    """(matched (detection, true corners) pairs, false detections, missed true tags)."""
    return tuple(match_detections(found, truth, tol_px))


def evaluate(cases: list[Case], detect: Callable[[np.ndarray], list]) -> dict:
    found = total = n_false = 0
    errors, times = [], []
    for _, img, truth in cases:
        t0 = time.perf_counter()
        dets = detect(img)
        times.append(time.perf_counter() - t0)
        pairs, false, _ = match(dets, truth)
        found += len(pairs)
        total += len(truth)
        n_false += len(false)
        errors += [np.linalg.norm(d.corners - uv, axis=1) for d, uv in pairs]
    e = np.concatenate(errors) if errors else np.full(1, np.nan)
    return {
        "found": found,
        "total": total,
        "false": n_false,
        "median_px": float(np.median(e)),
        "max_px": float(e.max()),
        "ms": stats_ms(times)[0],
    }


def section_settings(data: dict[str, list[Case]]) -> None:
    print("## AprilTag library settings (recall, false detections, corner error, time)\n")
    print(
        "Photographs: corner error against the library's reference file (its own output at "
        "quad_decimate 1 without edge refinement), not against a truth.\n"
    )
    print(
        "| data | quad_decimate | refine_edges | nthreads | found | false | median err [px] "
        "| max err [px] | median [ms/image] |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, cases in data.items():
        if not cases:
            continue
        for dec in (1.0, 1.5, 2.0, 3.0):
            for refine in (False, True):
                for threads in (1, 2):
                    st = AprilTagSettings(dec, refine, threads)
                    r = evaluate(cases, lambda img, st=st: detect_all(img, settings=st))
                    print(
                        f"| {name} | {dec:g} | {int(refine)} | {threads} "
                        f"| {r['found']}/{r['total']} | {r['false']} | {r['median_px']:.3f} "
                        f"| {r['max_px']:.3f} | {r['ms']:.1f} |"
                    )
    print()


def section_full(frame: np.ndarray, repeats: int) -> None:
    print(f"## Whole-image search of one 640x480 frame, {repeats} calls\n")
    print("| call | settings | median [ms] | p99 [ms] |")
    print("|---|---|---:|---:|")
    grey = cv2.cvtColor(frame, cv2.COLOR_RGB2GRAY) if frame.ndim == 3 else frame
    lib = _apriltag_detector("tag36h11", FULL_SEARCH)
    st = (
        f"decimate {FULL_SEARCH.quad_decimate:g}, refine {int(FULL_SEARCH.refine_edges)}, "
        f"{FULL_SEARCH.nthreads} thread"
    )
    calls = (
        ("pupil_apriltags Detector.detect (grey)", lambda: lib.detect(grey)),
        ("detect_all (grey)", lambda: detect_all(grey)),
        ("detect_all (RGB)", lambda: detect_all(frame)),
        ("detect_tags (RGB)", lambda: detect_tags(frame)),
    )
    times: dict[str, list[float]] = {name: [] for name, _ in calls}
    for _ in range(repeats):  # interleaved: the same load on every call
        for name, f in calls:
            t0 = time.perf_counter()
            f()
            times[name].append(time.perf_counter() - t0)
    for name, _ in calls:
        med, p99 = stats_ms(times[name])
        print(f"| {name} | {st} | {med:.2f} | {p99:.2f} |")
    print()


def tracked_sequence(
    frames: list | None, count: int
) -> tuple[str, list[tuple[np.ndarray, np.ndarray]]]:
    if frames:
        k = len(frames)
        seq = list(range(k)) + list(range(k - 2, 0, -1))
        return "rendered Panda plate, start <-> goal", [
            frames[seq[i % len(seq)]][:2] for i in range(count)
        ]
    rng = np.random.default_rng(0)
    out = []
    for i in range(count):
        shift = 30 * np.sin(i / 15)
        out.append((four_tag_frame(rng, shift), four_tag_frame(rng, shift + 40)))
    return "synthetic four-tag frames, moving", out


def section_tracked(frames: list | None, count: int, budget: float) -> None:
    name, seq = tracked_sequence(frames, count)
    print(f"## Tracked stereo pair (two TagTrackers, default backend), {name}, {count} frames\n")
    print(
        "| full_every | median wall [ms] | p99 wall [ms] | median CPU [ms] | p99 CPU [ms] "
        "| full searches | tags found |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for every in (0, 30):
        pair = (
            TagTracker(full_every=every, full_budget_s=budget),
            TagTracker(full_every=every, full_budget_s=budget),
        )
        pair[0](seq[0][0])
        pair[1](seq[0][1])
        wall, cpu, found = [], [], []
        for left, right in seq[1:]:
            t0, c0 = time.perf_counter(), time.thread_time()
            a, b = pair[0](left), pair[1](right)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - t0)
            found.append(len(a) + len(b))
        (wm, wp), (cm, cp) = stats_ms(wall), stats_ms(cpu)
        print(
            f"| {every} | {wm:.2f} | {wp:.2f} | {cm:.2f} | {cp:.2f} | "
            f"{pair[0].full_searches + pair[1].full_searches} | {np.mean(found):.2f} of 8 |"
        )
    print(f"\nload average while measuring: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")


def section_margins(data: dict[str, list[Case]], photos: list[Case]) -> None:
    print("## Decision margins (AprilTag library, full-search settings)\n")
    print(
        "| family | data | true: n | true: min | true: p5 | true: median | false: n | false: max |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    rng = np.random.default_rng(0)
    clutter = [
        (
            f"noise {k}",
            cv2.resize(
                (rng.random((48, 64)) * 255).astype(np.uint8),
                (640, 480),
                interpolation=cv2.INTER_NEAREST,
            ),
            [],
        )
        for k in range(20)
    ]
    others = other_family_cases(rng, 40)
    n_others = 6 * len(others)

    def row(family: str, name: str, cases: list[Case]) -> None:
        true, false = [], []
        for _, img, truth in cases:
            pairs, fl, _ = match(detect_all(img, family), truth)
            true += [d.decision_margin for d, _ in pairs]
            false += [d.decision_margin for d in fl]
        t = np.asarray(true) if true else np.full(1, np.nan)
        print(
            f"| {family} | {name} | {len(true)} | {t.min():.1f} | {np.percentile(t, 5):.1f} | "
            f"{np.median(t):.1f} | {len(false)} | {max(false) if false else float('nan'):.1f} |"
        )

    for name, cases in data.items():
        if cases:
            row("tag36h11", name, cases)
    row("tag36h11", "noise images", clutter)
    row("tag36h11", f"tags of other families ({n_others})", others)
    for family in ("tag25h9", "tag16h5"):
        row(family, "own tags, synthetic", family_cases(np.random.default_rng(1), family, 60))
        blank = [(n, img, []) for n, img, _ in photos] + clutter
        row(family, "photographs (tag36h11 only) and noise", blank)
    print()


def family_cases(rng: np.random.Generator, family: str, count: int) -> list[Case]:
    n_ids = {"tag16h5": 30, "tag25h9": 35, "tag36h11": 587}[family]
    out = []
    for k in range(count):
        textures, truth = [], []
        for tid, (cx, cy) in zip(
            rng.choice(n_ids, 4, replace=False), ((160, 120), (480, 120), (160, 360), (480, 360))
        ):
            tex = tag_texture(family, int(tid))
            uv = rotated_square(rng, cx, cy, rng.uniform(25, 70))
            textures.append((tex.image, homography(tex.corners, uv)))
            truth.append((int(tid), uv))
        img = render_textures(
            textures,
            (640, 480),
            blur_sigma=rng.uniform(0, 1.5),
            noise_sigma=rng.uniform(0, 6),
            rng=rng,
        )
        out.append((f"{family} {k}", img, truth))
    return out


def other_family_cases(rng: np.random.Generator, per_family: int) -> list[Case]:
    """``per_family`` images of six tags of each of seven families other than tag36h11: any
    tag36h11 detection there is false."""
    sizes = {
        "tag36h10": 2320,
        "aruco_mip_36h12": 250,
        "6x6_1000": 1000,
        "tag25h9": 35,
        "5x5_1000": 1000,
        "7x7_1000": 1000,
        "4x4_1000": 1000,
    }
    out = []
    for family, n_ids in sizes.items():
        for k in range(per_family):
            textures = []
            for cx, cy in ((110, 110), (320, 110), (530, 110), (110, 360), (320, 360), (530, 360)):
                tex = tag_texture(family, int(rng.integers(n_ids)))
                textures.append(
                    (
                        tex.image,
                        homography(tex.corners, rotated_square(rng, cx, cy, rng.uniform(35, 100))),
                    )
                )
            img = render_textures(
                textures,
                (640, 480),
                blur_sigma=rng.uniform(0, 1.5),
                noise_sigma=rng.uniform(0, 6),
                rng=rng,
            )
            out.append((f"{family} {k}", img, []))
    return out


def rotated_square(rng: np.random.Generator, cx: float, cy: float, side: float) -> np.ndarray:
    a = rng.uniform(0, 2 * np.pi)
    r = side / np.sqrt(2)
    return np.array(
        [[cx + r * np.cos(a + q * np.pi / 2), cy + r * np.sin(a + q * np.pi / 2)] for q in range(4)]
    )


# -- OpenCV's refinements (the earlier benchmark) ---------------------------------------------


def random_tag_corners(rng: np.random.Generator, size: float = 0.06) -> np.ndarray:
    """Image corners of a tag of side ``size`` [m], random pose facing the camera."""
    h = 0.5 * size
    square = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    while True:
        t = rng.normal(0.0, 0.45, 2)
        R = pin.exp3(np.array([t[0], t[1], 0.0])) @ pin.exp3(
            np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
        )
        z = rng.uniform(0.5, 0.9)
        c = np.array([rng.uniform(-0.3, 0.3) * z, rng.uniform(-0.22, 0.22) * z, z])
        uv = CAMERA.project(square @ R.T + c).pixels
        if CAMERA.in_image(uv, 15.0).all():
            return uv


def four_tag_frame(rng: np.random.Generator, shift: float = 0.0) -> np.ndarray:
    """A 640x480 RGB frame with tags 0-3 (64 px a side), moved ``shift`` px to the right."""
    textures = []
    for tag_id, (cx, cy) in zip(range(4), ((200, 160), (440, 160), (440, 330), (200, 330))):
        tex = tag_texture("tag36h11", tag_id)
        a = rng.uniform(0, 2 * np.pi)
        uv = np.array(
            [
                [cx + shift + 45 * np.cos(a + k * np.pi / 2), cy + 45 * np.sin(a + k * np.pi / 2)]
                for k in range(4)
            ]
        )
        textures.append((tex.image, homography(tex.corners, uv)))
    grey = render_textures(textures, (640, 480), blur_sigma=0.7, noise_sigma=2.0, rng=rng)
    return np.repeat(grey[:, :, None], 3, axis=2)


def section_opencv(repeats: int, trials: int) -> None:
    frame = four_tag_frame(np.random.default_rng(0))
    print("## OpenCV backend: detect_tags(backend='opencv') per corner refinement\n")
    print("| refinement | median [ms] | p99 [ms] | tags found |")
    print("|---|---:|---:|---:|")
    for ref in REFINEMENTS:
        detect_tags(frame, refinement=ref, backend="opencv")
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            tags = detect_tags(frame, refinement=ref, backend="opencv")
            times.append(time.perf_counter() - t0)
        med, p99 = stats_ms(times)
        print(f"| {ref} | {med:.2f} | {p99:.2f} | {len(tags)} |")
    print(
        f"\ncorner error against the truth, {trials} random views of a 6 cm tag at 0.5-0.9 m "
        "(f = 773 px)\n"
    )
    print(
        "| backend / refinement | median [px] | p95 [px] | max [px] | mean du [px] "
        "| mean dv [px] | missed |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|")
    tex = tag_texture("tag36h11", 7)
    for blur, noise in ((0.0, 0.0), (0.7, 2.0), (1.5, 4.0)):
        rng = np.random.default_rng(1)
        cases = []
        for _ in range(trials):
            uv = random_tag_corners(rng)
            cases.append(
                (
                    render_textures(
                        [(tex.image, homography(tex.corners, uv))],
                        (640, 480),
                        blur_sigma=blur,
                        noise_sigma=noise,
                        rng=rng,
                    ),
                    uv,
                )
            )
        for backend, ref in [("apriltag", "-")] + [("opencv", r) for r in REFINEMENTS]:
            err, signed, missed = [], [], 0
            for img, uv in cases:
                tags = detect_tags(
                    img, refinement="apriltag" if ref == "-" else ref, backend=backend
                )
                if 7 not in tags:
                    missed += 1
                    continue
                err.append(np.linalg.norm(tags[7] - uv, axis=1))
                signed.append(tags[7] - uv)
            e, bias = np.concatenate(err), np.concatenate(signed).mean(axis=0)
            print(
                f"| {backend} / {ref} (blur {blur} px, noise {noise}) | {np.median(e):.3f} | "
                f"{np.percentile(e, 95):.3f} | {e.max():.3f} | {bias[0]:+.3f} | {bias[1]:+.3f} "
                f"| {missed} |"
            )
    print(
        "\nOpenCV's 'apriltag' refinement includes the -0.5 px shift to the pixel-centre "
        "convention.\n"
    )


SECTIONS = ("settings", "full", "tracked", "margins", "opencv")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--photos", default=None, help="folder of JPEGs with the AprilTag library's reference files"
    )
    parser.add_argument("--frames", type=int, default=300, help="frames of the tracked section")
    parser.add_argument("--repeats", type=int, default=200, help="calls of the full section")
    parser.add_argument("--trials", type=int, default=60, help="random views (opencv section)")
    parser.add_argument("--scenes", type=int, default=12, help="photograph-like scenes")
    parser.add_argument(
        "--budget",
        type=float,
        default=0.01,
        help="TagTracker full_budget_s of the tracked section [s per frame]",
    )
    parser.add_argument(
        "--only",
        default=",".join(SECTIONS),
        help="comma-separated sections: " + ", ".join(SECTIONS),
    )
    args = parser.parse_args(argv)
    only = set(args.only.split(","))
    unknown = only - set(SECTIONS)
    if unknown:
        parser.error(f"unknown sections {sorted(unknown)}; valid choices: {', '.join(SECTIONS)}")
    frames = world_frames(40) if only & {"settings", "tracked", "margins", "full"} else None
    photos = photographs(args.photos)
    data = {
        "rendered frames (left)": world_cases(frames),
        "photograph-like scenes": scenes(args.scenes),
        "photographs": photos,
    }
    if "settings" in only:
        section_settings(data)
    if "full" in only:
        section_full(
            frames[0][0] if frames else four_tag_frame(np.random.default_rng(0)), args.repeats
        )
    if "tracked" in only:
        section_tracked(frames, args.frames, args.budget)
    if "margins" in only:
        section_margins(data, photos)
    if "opencv" in only:
        section_opencv(args.repeats, args.trials)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
