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
    from .options import HelpFormatter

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
    p.set_defaults(func=cmd_check_setup, parser=p)
    return p


def cmd_check_setup(args: argparse.Namespace) -> int:
    """``constrained-servo check-setup``."""
    from ..robot.setup import load_robot

    out = args.out if args.out is not None else Path("check_setup_output") / Path(args.robot).stem
    check_output_dir(out, "--out")
    from ..setup.setup_check import check_setup

    setup = load_robot(args.robot)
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


def add_new_robot_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo new-robot``."""
    from .options import HelpFormatter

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
