"""Image compression for runtime logs: size and CPU per 640x480 frame, PNG against MCAP chunks.

The frames are the simulated world's renderings (grey, as the log stores them) along the
path from start to goal, and the same frames with Gaussian pixel noise (sigma 2 grey
levels: a real sensor's noise floor, which no lossless coder removes). Each is coded as a
``sensor_msgs/CompressedImage`` PNG would be (``cv2.imencode``, levels 1 and 3) and as the
raw ``sensor_msgs/Image`` bytes in 1 MiB MCAP chunks compressed with zstd (levels 1 and 3;
level 3 is what ``rosbags``' MCAP writer uses) and lz4. CPU is process time per frame;
MB/min is for two cameras at 30 Hz. Prints a Markdown table.

``--bag-seconds S`` then writes a whole log with
:class:`~constrained_servo.runtime.log.BagRecorder`
(the rendered pairs in turn at 30 Hz, cycles at 250 Hz with the path's joint angles, every
topic of a run) and prints its size per minute and the writer's CPU time.

    MUJOCO_GL=egl python studies/bench_bag_images.py [--frames 30] [--bag-seconds 60]
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import lz4.frame
import numpy as np

try:
    from compression import zstd  # type: ignore[import-not-found]
except ImportError:  # Python < 3.14: the backport rosbags uses
    from backports import zstd  # type: ignore[no-redef]

from constrained_servo.robot.setup import load_robot
from constrained_servo.vision import as_grey_image
from constrained_servo.world import MujocoWorld

CHUNK = 2**20  # rosbags closes an MCAP chunk past 1 MiB


def frames(robot: str, n: int) -> list[np.ndarray]:
    """``n`` stereo pairs rendered along the straight joint path, as 2n grey images."""
    setup = load_robot(robot)
    out = []
    with MujocoWorld(setup) as w:
        for a in np.linspace(0.0, 1.0, n):
            w.reset((1 - a) * setup.q_start + a * setup.q_goal)
            f = w.render()
            out += [as_grey_image(f.left), as_grey_image(f.right)]
    return out


def _per_frame(images: list[np.ndarray], code: Callable[[list[np.ndarray]], list[bytes]]):
    t = time.process_time()
    coded = code(images)
    cpu = time.process_time() - t
    n = len(images)
    return sum(len(c) for c in coded) / n, cpu / n


def _chunks(images: list[np.ndarray], fn: Callable[[bytes], bytes]) -> list[bytes]:
    blob = b"".join(i.tobytes() for i in images)
    return [fn(blob[i : i + CHUNK]) for i in range(0, len(blob), CHUNK)]


CODERS: dict[str, Callable[[list[np.ndarray]], list[bytes]]] = {
    "raw Image": lambda ims: [i.tobytes() for i in ims],
    "CompressedImage PNG level 1": lambda ims: [
        cv2.imencode(".png", i, [cv2.IMWRITE_PNG_COMPRESSION, 1])[1].tobytes() for i in ims
    ],
    "CompressedImage PNG level 3": lambda ims: [
        cv2.imencode(".png", i, [cv2.IMWRITE_PNG_COMPRESSION, 3])[1].tobytes() for i in ims
    ],
    "MCAP chunks zstd level 1": lambda ims: _chunks(ims, lambda b: zstd.compress(b, level=1)),
    "MCAP chunks zstd level 3": lambda ims: _chunks(ims, zstd.compress),
    "MCAP chunks lz4": lambda ims: _chunks(ims, lz4.frame.compress),
}


def write_bag(robot: str, images: list[np.ndarray], seconds: float, path: str) -> None:
    """A log of ``seconds`` of run: pairs at 30 Hz, cycles at 250 Hz; its size and CPU."""
    import tempfile
    from pathlib import Path

    from constrained_servo.runtime import CycleRecord, Features, StampedStereoFrame
    from constrained_servo.runtime.log import BagRecorder

    setup = load_robot(robot)
    m = len(setup.points_tool)
    folder = Path(path or tempfile.mkdtemp(prefix="bench-bag-")) / "bag"
    # the writer in a thread of this process, so that process_time() counts its CPU
    rec = BagRecorder(folder, setup.joint_names, np.zeros(4 * m), {}, setup=setup, in_process=True)
    t0 = time.monotonic()
    cpu0 = time.process_time()
    pairs = int(seconds * 30)
    cycles_per_pair = 250 // 30
    s = np.full(4 * m, 320.0)
    valid = np.ones(m, bool)
    k = 0
    for p in range(pairs):
        t = t0 + p / 30.0
        left, right = images[(2 * p) % len(images)], images[(2 * p + 1) % len(images)]
        rec.frame(StampedStereoFrame(left, right, t, t, p), Features(s, valid, t, p, t))
        for c in range(cycles_per_pair):
            a = (k % 2000) / 2000.0
            q = (1 - a) * setup.q_start + a * setup.q_goal
            now = t + c / 250.0
            rec.cycle(CycleRecord(now, q, now, np.zeros(setup.model.nv), s, valid, p, t, "ok"))
            k += 1
        while rec._queue.qsize() > 2000:  # stay below MAX_QUEUED: a run paces itself
            time.sleep(0.01)
    rec.close()
    cpu = time.process_time() - cpu0
    size = sum(f.stat().st_size for f in folder.iterdir())
    print()
    print(
        f"log of {seconds:g} s ({pairs} pairs, {k} cycles): {size / 1e6:.1f} MB = "
        f"{size / 1e6 * 60 / seconds:.0f} MB/min; writer CPU {cpu:.1f} s "
        f"({cpu / (2 * pairs) * 1e3:.2f} ms per image with everything else); "
        f"counts {sum(rec.counts.values())} messages, restamped {sum(rec.restamped.values())}"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30, help="stereo pairs rendered")
    ap.add_argument("--robot", default="panda")
    ap.add_argument("--bag-seconds", type=float, default=0.0, help="also write a log this long")
    ap.add_argument("--bag-folder", default="", help="where (default: a temporary folder)")
    args = ap.parse_args()
    rendered = frames(args.robot, args.frames)
    rng = np.random.default_rng(0)
    noisy = [
        np.clip(i + rng.normal(0.0, 2.0, i.shape).round(), 0, 255).astype(np.uint8)
        for i in rendered
    ]
    print("| images | coding | kB/frame | CPU ms/frame | MB/min (2 x 30 Hz) |")
    print("|---|---|---:|---:|---:|")
    for label, images in (("rendered", rendered), ("rendered + noise (sigma 2)", noisy)):
        for name, code in CODERS.items():
            size, cpu = _per_frame(images, code)
            print(
                f"| {label} | {name} | {size / 1e3:.1f} | {cpu * 1e3:.2f} | "
                f"{size * 60 * 60 / 1e6:.0f} |"
            )
    if args.bag_seconds > 0:
        write_bag(args.robot, rendered, args.bag_seconds, args.bag_folder)


if __name__ == "__main__":
    main()
