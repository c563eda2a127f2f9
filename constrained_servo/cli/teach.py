"""``constrained-servo teach``: record the tool's placement relative to a target by showing.

The tool stands at the desired placement relative to the target; both cameras see the tool's
control points and the target's tags; the tool's pose (triangulation and a rigid fit of its
features) relative to the target's pose
(:class:`~constrained_servo.vision.target.TargetEstimator`), both as the rig sees them,
averaged over the frames, is written to a taught goal file
(:mod:`constrained_servo.robot.taught`) that a target's ``taught = "goal.toml"`` names.

Sources: the kinematic world at the robot file's goal configuration (default; exact
projections plus ``--noise``), the MuJoCo world there (``--world mujoco``: both cameras
rendered, the tags detected in the images), a camera pair (``--camera opencv:LEFT,RIGHT``:
devices, video files or URLs; ``--frames`` pairs) or one stereo pair on disk (``--images
LEFT.png,RIGHT.png``). In the images the tool's and the target's tags are found in one
detector call per image, as in a run.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pinocchio as pin
from numpy.typing import NDArray

from .._paths import check_output_file
from ..exceptions import DeviceError, InvalidInputError
from .target import parse_target_options

#: Where the pairs come from (the kinematic world's are projections, the others images).
WORLDS = ("kinematic", "mujoco")
#: How long a camera pair may take to deliver the frames asked for [s].
CAMERA_TIMEOUT_S = 10.0


def add_teach_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo teach --robot R [--target FILE] --out goal.toml``."""
    from .common import DETECTORS
    from .options import HelpFormatter

    p = sub.add_parser(
        "teach",
        help="record the tool's placement relative to a target (a taught goal file)",
        description=(__doc__ or "").split("\n\n", 1)[1],
        formatter_class=HelpFormatter,
    )
    p.add_argument("--robot", default="panda", help="robot name or TOML path (default panda)")
    p.add_argument(
        "--target",
        nargs="?",
        const="",
        default="",
        metavar="FILE",
        help="the target's file (default: the robot file's [target])",
    )
    p.add_argument(
        "--target-pose",
        default=None,
        metavar="X,Y,Z,RX,RY,RZ",
        help="place the target here instead (world frame [m], rotation vector [rad]; the "
        "worlds only)",
    )
    p.add_argument("--out", type=Path, required=True, help="the taught goal file to write")
    src = p.add_mutually_exclusive_group()
    src.add_argument(
        "--world",
        choices=WORLDS,
        default="kinematic",
        help="the simulated world, the tool at the robot file's goal (default kinematic)",
    )
    src.add_argument(
        "--camera",
        default=None,
        metavar="opencv:LEFT,RIGHT",
        help="a camera pair (two cv2.VideoCapture sources: device indices, video files or "
        "URLs), the tool held at the placement to teach",
    )
    src.add_argument(
        "--images",
        default=None,
        metavar="LEFT,RIGHT",
        help="one stereo pair on disk (image files of the rig's sizes)",
    )
    p.add_argument(
        "--detector",
        choices=DETECTORS,
        default=None,
        help="tag detector for images (default: the family's)",
    )
    p.add_argument(
        "--noise", type=float, default=0.0, help="feature noise [px] (kinematic world; default 0)"
    )
    p.add_argument(
        "--frames",
        type=int,
        default=10,
        help="frames averaged (default 10; the MuJoCo world renders one, --images has one)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.set_defaults(func=cmd_teach, parser=p)
    return p


def _mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    """The mean of nearby rigid transforms (translations averaged, rotations by their mean
    log about the first)."""
    R0 = Ts[0][:3, :3]
    w = np.mean([pin.log3(R0.T @ T[:3, :3]) for T in Ts], axis=0)
    out = np.eye(4)
    out[:3, :3] = R0 @ pin.exp3(w)
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    return out


def cmd_teach(args: argparse.Namespace) -> int:
    """Teach the goal; returns the exit status."""
    from ..robot import load_robot
    from ..robot.taught import rig_digest, write_taught_goal

    if not (np.isfinite(args.noise) and args.noise >= 0):
        raise InvalidInputError(f"--noise must be finite and >= 0 [px], got {args.noise}")
    if args.frames < 1:
        raise InvalidInputError(f"--frames must be >= 1, got {args.frames}")
    images = args.images is not None or args.camera is not None
    if images and args.noise > 0:
        raise InvalidInputError("--noise goes with the kinematic world (images have their own)")
    if images and args.target_pose is not None:
        raise InvalidInputError(
            "--target-pose goes with a world (in real images the target is where it is)"
        )
    out = check_output_file(args.out, "--out")
    setup = load_robot(args.robot)
    args.target_goal, args.no_feedforward = "live", False
    choice = parse_target_options(args, setup)
    assert choice is not None
    target = choice.spec
    if args.images is not None or args.camera is not None or args.world == "mujoco":
        placements, source = _teach_from_images(args, setup, target)
    else:
        placements, source = _teach_kinematic(args, setup, target)
    T = _mean_pose(placements)
    write_taught_goal(out, setup.name, setup.rig, target.ids, T, source)
    print(
        f"taught goal written to {out}: robot {setup.name}, rig {rig_digest(setup.rig)}, "
        f"target ids {list(target.ids)}, from {source}; name it with "
        f'taught = "{out.name}" in a [target]'
    )
    return 0


def _teach_kinematic(args: argparse.Namespace, setup: Any, target: Any) -> tuple[list[Any], str]:
    """Placements from the kinematic world's frames at the goal configuration."""
    from ..geometry.target_goal import taught_tool_in_target
    from ..vision.target import TargetEstimator
    from ..world.kinematic import KinematicWorld

    world = KinematicWorld(setup, noise_px=args.noise, seed=args.seed, target=target)
    world.reset(setup.q_goal)
    estimate = TargetEstimator(target, setup.rig)
    placements = []
    for _ in range(args.frames):
        frame = world.render()
        if frame.target_tags is None:
            raise InvalidInputError("teach: the world gives no target detections")
        pose = estimate(*frame.target_tags)
        if not pose.seen:
            raise InvalidInputError(
                f"teach: the target ({target.source}) is not seen at the goal configuration"
            )
        if not np.all(np.isfinite(frame.features)):
            raise InvalidInputError("teach: the tool is not seen by both cameras at its goal")
        placements.append(
            taught_tool_in_target(setup.rig, frame.features, setup.points_tool, pose.world_T_target)
        )
        world.advance(setup.dt)
    source = (
        f"kinematic world, {setup.name}'s goal configuration, {args.frames} frames, "
        f"noise {args.noise:g} px"
    )
    return placements, source


class PairTeacher:
    """The taught placement target_T_tool from stereo images, pair after pair.

    The tool's and the target's tags are detected in one call per image
    (:class:`~constrained_servo.servo.Measurement` with the target's ids), the tool's pose from
    its stereo features, the target's from its tags (both through ``setup.rig``).

    Args:
        setup: The robot setup (its rig, tags and control points).
        target: The target (its ids, family and tags).
        detector: Tag detection backend (None: the family's default).
    """

    def __init__(self, setup: Any, target: Any, detector: str | None = None) -> None:
        from ..servo.measurement import Measurement
        from ..vision.target import TargetEstimator

        self.setup, self.target = setup, target
        self.measure = Measurement(
            setup,
            detector,
            full_budget_s=float("inf"),
            target_ids=target.ids,
            target_family=target.family,
        )
        self.estimate = TargetEstimator(target, setup.rig)

    def __call__(
        self, left: NDArray[np.uint8], right: NDArray[np.uint8], names: tuple[str, str]
    ) -> np.ndarray:
        """target_T_tool (4, 4) [m] from one pair; ``names`` name the images in errors.

        Raises:
            InvalidInputError: an image whose size is not its camera's, a target with fewer
                than three tags seen in an image (or no pose from them), a tool not seen in
                both images.
        """
        from ..geometry.target_goal import taught_tool_in_target
        from ..vision.target import MIN_TAGS

        rig = self.setup.rig
        for cam, img, name in zip((rig.left, rig.right), (left, right), names):
            shape = getattr(img, "shape", ())
            if len(shape) not in (2, 3) or shape[:2] != (cam.height, cam.width):
                raise InvalidInputError(
                    f"teach: {name} is {'x'.join(map(str, shape[1::-1])) or 'not an image'}, "
                    f"its camera's images are {cam.width}x{cam.height} [px]"
                )
        self.measure.reset()
        s, valid = self.measure(SimpleNamespace(left=left, right=right))
        assert self.measure.last_tags is not None
        tags = self.measure.last_tags
        for side, name in zip(tags, names):
            seen = sorted(i for i in self.target.ids if i in side)
            if len(seen) < MIN_TAGS:
                raise InvalidInputError(
                    f"teach: the target ({self.target.source}) is not seen in {name}: "
                    f"{len(seen)} of its tags {list(self.target.ids)} found, {MIN_TAGS} needed"
                )
        pose = self.estimate(*tags)
        if not pose.seen:
            raise InvalidInputError(
                f"teach: the target's tags in {names[0]} and {names[1]} give no pose "
                f"(fit residual {1e3 * pose.rms_m:.3g} mm; a rig that does not match the images?)"
            )
        if not valid.all():
            lost = [i for i, ok in zip(self.measure.ids, valid) if not ok]
            raise InvalidInputError(
                f"teach: the tool's tags {lost} are not seen in both {names[0]} and {names[1]}"
            )
        return taught_tool_in_target(rig, s, self.setup.points_tool, pose.world_T_target)


def _teach_from_images(args: argparse.Namespace, setup: Any, target: Any) -> tuple[list[Any], str]:
    """Placements from image pairs: the MuJoCo world's, a camera pair's or the files'."""
    teacher = PairTeacher(setup, target, args.detector)
    if args.images is not None:
        from ..runtime.opencv_camera import read_image_pair
        from .serve import _pair

        pair = _pair(args.images, "--images")
        left, right = read_image_pair(*pair, what="image (--images)")
        return [teacher(left, right, pair)], f"images {pair[0]}, {pair[1]}"
    if args.camera is not None:
        pairs = grab_pairs(args.camera, args.frames)
        names = (f"the left camera's frame ({args.camera})", "the right camera's frame")
        placements = [teacher(a, b, names) for a, b in pairs]
        return placements, f"camera {args.camera}, {len(pairs)} pairs"
    from ..world import MujocoWorld

    world = MujocoWorld(setup, target=target)
    try:
        world.reset(setup.q_goal)
        frame = world.render()
    finally:
        world.close()
    names = ("the MuJoCo world's left image", "the MuJoCo world's right image")
    source = f"MuJoCo world, {setup.name}'s goal configuration, rendered"
    return [teacher(frame.left, frame.right, names)], source


def grab_pairs(
    spec: str, count: int, flag: str = "--camera", timeout_s: float = CAMERA_TIMEOUT_S
) -> list[tuple[Any, Any]]:
    """``count`` successive stereo pairs (new frames each) from ``opencv:LEFT,RIGHT``.

    Raises:
        DeviceError: a source that does not open, or fewer pairs within ``timeout_s`` [s]
            (a video file that ends first: those it gave are kept if there is one).
        UnknownNameError: a camera kind other than ``opencv``.
    """
    import time

    from ..runtime import OpenCVStereoCamera
    from .serve import parse_camera_spec

    camera = OpenCVStereoCamera(*parse_camera_spec(spec, flag))
    camera.start()
    pairs: list[tuple[Any, Any]] = []
    last = -1
    try:
        t0 = time.monotonic()
        while len(pairs) < count and time.monotonic() - t0 < timeout_s:
            frame = camera.latest()
            if frame is not None and frame.seq != last:
                last = frame.seq
                pairs.append((frame.left, frame.right))
                continue
            if camera.ended:
                break
            time.sleep(0.005)
    finally:
        camera.stop()
    if not pairs:
        raise DeviceError(f"{flag}: no stereo pair from {spec!r} within {timeout_s:g} s")
    return pairs
