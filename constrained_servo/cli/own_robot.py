"""Bring your own robot: ``constrained-servo new-robot`` and ``constrained-servo check-setup``."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from .._paths import check_output_dir, check_output_file
from ..exceptions import InvalidInputError
from .common import PROG


def _joints(text: str) -> Any:
    from .options import joint_list

    return joint_list(text)


def _wrap(text: str) -> str:
    import textwrap

    return textwrap.fill(text, 88)


def _names(text: str) -> tuple[str, ...]:
    return tuple(n.strip() for n in text.split(",") if n.strip())


def add_check_setup_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo check-setup ROBOT [--out DIR]``."""
    from .common import DEFAULT_DETECTOR, DETECTORS
    from .options import HelpFormatter, add_allow_unreachable

    p = sub.add_parser(
        "check-setup",
        help="check that a robot file can work: views, conditioning, limits",
        description=_wrap(
            "Render both cameras at the start and goal configurations, detect the tags "
            "and report, per camera: tags seen of those expected, the smallest margin of "
            "a control point to the image border [px], tag sizes [px], depths [m]; the "
            "conditioning of the stereo and monocular image Jacobians and the joint-"
            "limit margins. Writes the annotated frames. Exit status 0 when a run can "
            "work, 1 with one line per problem."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument("robot", metavar="ROBOT", help="robot name (robots/NAME.toml) or TOML path")
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="folder for the annotated frames (default: check_setup_output/ROBOT)",
    )
    real = p.add_argument_group(
        "real cameras, no arm (the tool's pose is estimated from the frames)"
    )
    src = real.add_mutually_exclusive_group()
    src.add_argument(
        "--images",
        default=None,
        metavar="LEFT,RIGHT",
        help="check one pair of real frames (image files) instead of rendered views: tags "
        "seen, their reprojection through the believed rig, the pair's epipolar residual",
    )
    src.add_argument(
        "--camera",
        default=None,
        metavar="opencv:LEFT,RIGHT",
        help="the same on one pair grabbed from two cv2.VideoCapture sources (device "
        "indices, video files or URLs)",
    )
    real.add_argument(
        "--rig",
        type=Path,
        default=None,
        help="the rig to believe (a TOML from 'calibrate'; default the robot file's)",
    )
    real.add_argument(
        "--detector",
        choices=DETECTORS,
        default=DEFAULT_DETECTOR,
        help="tag detector for the real frames",
    )
    add_allow_unreachable(p)
    p.set_defaults(func=cmd_check_setup, parser=p)
    return p


def cmd_check_setup(args: argparse.Namespace) -> int:
    """``constrained-servo check-setup``."""
    from ..robot.setup import load_robot

    out = args.out if args.out is not None else Path("check_setup_output") / Path(args.robot).stem
    check_output_dir(out, "--out")
    if args.images is not None or args.camera is not None:
        return _check_real_frames(args, out)
    if args.rig is not None or "--detector" in getattr(args, "given_flags", set()):
        args.parser.error("--rig and --detector go with --images or --camera (real frames)")
    from ..setup.setup_check import check_setup

    setup = load_robot(args.robot)
    from .commands import check_goal

    check_goal(args, setup, setup.q_goal)
    report = check_setup(setup, out)
    print(
        f"robot {setup.name}: {len(setup.points_tool)} control points, tags "
        f"{', '.join(map(str, setup.tags.ids)) if setup.tags else '-'}; checked in "
        f"{report.elapsed_s:.1f} s\n"
    )
    print(report.table())
    print(f"\nframes (detections green, expected points red) in {out.resolve()}:")
    for f in report.frames:
        print(f"  {f.name}")
    if report.ok:
        print("\nno problem found: a run can work")
        return 0
    sys.stdout.flush()
    for line in report.problems:
        print(f"{PROG}: problem: {line}", file=sys.stderr)
    return 1


def grab_pair(spec: str, flag: str = "--camera", timeout_s: float = 5.0) -> tuple[Any, Any]:
    """One stereo pair from ``opencv:LEFT,RIGHT`` (devices, video files or URLs).

    Raises:
        DeviceError: a source that does not open, or no pair within ``timeout_s`` [s].
        UnknownNameError: a camera kind other than ``opencv``.
    """
    import time

    from ..exceptions import DeviceError
    from ..runtime import OpenCVStereoCamera
    from .serve import parse_camera_spec

    camera = OpenCVStereoCamera(*parse_camera_spec(spec, flag))
    camera.start()
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            frame = camera.latest()
            if frame is not None:
                return frame.left, frame.right
            time.sleep(0.01)
    finally:
        camera.stop()
    raise DeviceError(f"{flag}: no stereo pair from {spec!r} within {timeout_s:g} s")


def _check_real_frames(args: argparse.Namespace, out: Path) -> int:
    """``check-setup ROBOT --images L,R | --camera opencv:L,R``: real frames, no arm."""
    from ..loops.world_run import believed_rig, with_rig
    from ..robot.setup import load_robot
    from ..runtime.opencv_camera import read_image_pair
    from ..setup.frames_check import check_frames
    from .serve import _pair

    if args.rig is not None and not args.rig.is_file():
        raise InvalidInputError(f"--rig: no such file: {args.rig}")
    pair = None if args.images is None else _pair(args.images, "--images")
    setup = load_robot(args.robot)
    setup = with_rig(setup, believed_rig(setup, args.rig))
    if pair is not None:
        left, right = read_image_pair(*pair, what="image (--images)")
        source = f"images {pair[0]}, {pair[1]}"
    else:
        left, right = grab_pair(args.camera)
        source = f"camera {args.camera}"
    report = check_frames(setup, left, right, out, args.detector)
    rig = f"rig {args.rig}" if args.rig is not None else "the robot file's rig"
    print(
        f"robot {setup.name}: tags {', '.join(map(str, setup.tags.ids)) if setup.tags else '-'}; "
        f"{source}, through {rig}, no arm (the plate's pose estimated from the frames); "
        f"checked in {report.elapsed_s:.1f} s\n"
    )
    print(report.table())
    print(f"\nframes (detections green, reprojected tag centres red) in {out.resolve()}:")
    for f in report.frames:
        print(f"  {f.name}")
    if report.ok:
        print("\nno problem found: these cameras see the plate as the rig believes")
        return 0
    sys.stdout.flush()
    for line in report.problems:
        print(f"{PROG}: problem: {line}", file=sys.stderr)
    return 1


def add_new_robot_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo new-robot``."""
    from .options import HelpFormatter, add_allow_unreachable

    p = sub.add_parser(
        "new-robot",
        help="write a starter robot file for a URDF arm (plate, cameras, start, goal)",
        description=_wrap(
            "Write a robot TOML for a URDF arm: a four-tag plate on the tool facing the "
            "cameras, two cameras placed by a search over candidate poses (every tag "
            "seen at start and goal with a margin, tags of a useful size, a baseline "
            "that triangulates well), start and goal picked when not given. The file is "
            "checked as check-setup checks it before it is kept."
        ),
        formatter_class=HelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--urdf", type=Path, default=None, metavar="PATH", help="the URDF file")
    src.add_argument(
        "--erd",
        default=None,
        metavar="NAME",
        help="an example-robot-data robot by name (ur10, z1, ...)",
    )
    p.add_argument("--tool", required=True, metavar="FRAME", help="the tool frame (link name)")
    p.add_argument(
        "--out", type=Path, required=True, metavar="FILE", help="the robot file to write (.toml)"
    )
    p.add_argument(
        "--start",
        type=_joints,
        default=None,
        metavar="Q",
        help="start q, comma-separated [rad] (default: picked)",
    )
    p.add_argument(
        "--goal",
        type=_joints,
        default=None,
        metavar="Q",
        help="goal q, comma-separated [rad] (default: picked near the start)",
    )
    p.add_argument(
        "--locked",
        type=_names,
        default=(),
        metavar="J,...",
        help="joints frozen at 0, comma-separated (grippers, fingers)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the searches")
    add_allow_unreachable(p)
    p.set_defaults(func=cmd_new_robot, parser=p)
    return p


def cmd_new_robot(args: argparse.Namespace) -> int:
    """``constrained-servo new-robot``."""
    if args.out.suffix != ".toml":
        raise InvalidInputError(f"--out: the robot file must end in .toml, got {args.out}")
    check_output_file(args.out, "--out")
    from ..setup.new_robot import new_robot

    r = new_robot(
        args.out,
        args.tool,
        urdf=args.urdf,
        erd=args.erd,
        q_start=args.start,
        q_goal=args.goal,
        locked=args.locked,
        seed=args.seed,
        allow_unreachable=args.allow_unreachable,
    )
    fmt = ", ".join
    print(f"robot file written to {r.path} in {r.elapsed_s:.1f} s")
    print(f"  start [rad]: {fmt(f'{x:.4f}' for x in r.q_start)}")
    print(f"  goal  [rad]: {fmt(f'{x:.4f}' for x in r.q_goal)}")
    print(
        f"  cameras: baseline {r.rig.baseline:.3f} m, {r.candidates} placements met the "
        f"geometric requirements, {r.verified} rendered and checked"
    )
    print(f"next: {PROG} check-setup {r.path}   then   {PROG} run --robot {r.path} --world mujoco")
    return 0


def add_frames_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo frames URDF``."""
    from .options import HelpFormatter

    p = sub.add_parser(
        "frames",
        help="list a URDF's links, joints and frames with their parents (tool frames)",
        description=_wrap(
            "List every frame Pinocchio makes of a URDF: its links, its joints (with their "
            "kind: revolute, continuous, prismatic), its fixed joints and extra frames, each "
            "with its parent frame. Any of them can be new-robot's --tool."
        ),
        formatter_class=HelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("urdf", nargs="?", type=Path, default=None, help="the URDF file")
    src.add_argument(
        "--erd", default=None, metavar="NAME", help="an example-robot-data robot by name"
    )
    p.set_defaults(func=cmd_frames, parser=p)
    return p


def cmd_frames(args: argparse.Namespace) -> int:
    """``constrained-servo frames``."""
    from ..setup.frames import format_frames, urdf_frames

    path = args.urdf
    if path is None:
        from ..setup.new_robot import urdf_source

        path = urdf_source(None, args.erd, Path.cwd() / "robot.toml").path
    print(format_frames(urdf_frames(path)))
    return 0
