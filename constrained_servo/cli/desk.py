"""From your desk to a real rig: ``constrained-servo print`` and ``export-rig``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np

from .._paths import check_output_dir, check_output_file
from ..exceptions import InvalidInputError

#: Paper names of ``print --paper`` (constrained_servo.setup.printing.PAPERS, without
#: importing matplotlib to build the parser).
PAPER_CHOICES = ("a4", "letter", "a3")


def _pdf(text: str) -> Path:
    p = Path(text)
    if p.suffix.lower() != ".pdf":
        raise argparse.ArgumentTypeError(f"the output must be a .pdf file, got {text!r}")
    return p


def add_print_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo print plate|board``."""
    from .options import HelpFormatter

    p = sub.add_parser(
        "print",
        help="write the tag plate or a calibration board as a true-size PDF",
        description="Write a PDF to print at 100 % (actual size): the robot file's tag plate "
        "(tags, ids, cut marks, the plate frame's axes and how to mount it) or a calibration "
        "board (the spec calibrate --board takes). A 10 cm scale bar checks the printer.",
        formatter_class=HelpFormatter,
    )
    what = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    for name, help_text in (
        ("plate", "the robot file's four-tag plate"),
        ("board", "a ChArUco board or a chessboard"),
    ):
        q = what.add_parser(
            name, help=help_text, description=help_text, formatter_class=HelpFormatter
        )
        if name == "plate":
            q.add_argument(
                "--robot", default="panda", help="robot name (robots/NAME.toml) or TOML path"
            )
        else:
            q.add_argument(
                "--board",
                required=True,
                metavar="SPEC",
                help="charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares) or "
                "chessboard:COLSxROWS:SQUARE_M (inner corners), e.g. "
                "charuco:6x4:0.04:0.03:DICT_4X4_50",
            )
        q.add_argument("--out", type=_pdf, required=True, metavar="FILE", help="the PDF to write")
        q.add_argument(
            "--paper",
            default="a4",
            choices=PAPER_CHOICES,
            help="paper size (portrait, or landscape when that is what fits)",
        )
        q.set_defaults(func=cmd_print, parser=q)
    p.set_defaults(func=cmd_print, parser=p)
    return p


def cmd_print(args: argparse.Namespace) -> int:
    """``constrained-servo print``: every input checked, then the PDF written."""
    check_output_file(args.out, "--out")
    from ..setup import printing

    if args.what == "board":
        from ..vision.calibration import parse_board_spec

        try:
            spec = parse_board_spec(args.board)
        except InvalidInputError as e:
            raise InvalidInputError(f"--board: {e}") from None
        layout = printing.write_board_pdf(spec, args.out, args.paper)
        what = f"board {spec.text()}"
    else:
        from ..robot.setup import load_robot

        setup = load_robot(args.robot)
        layout = printing.write_plate_pdf(setup, args.out, args.paper)
        tags = setup.tags
        assert tags is not None
        what = (
            f"plate of {setup.name}: {tags.family} ids {', '.join(map(str, tags.ids))}, "
            f"{1e3 * tags.size_m:g} mm tags"
        )
    w, h = layout.page_mm
    orientation = "portrait" if w <= h else "landscape"
    iw, ih = layout.item_mm[2:]
    print(f"{what}, {iw:.1f} x {ih:.1f} mm, on {args.paper} {orientation}: {args.out}")
    print("print it at 100 % (actual size, not 'fit to page') and measure the 10 cm scale bar")
    return 0


def add_export_rig_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo export-rig RIG --out DIR``."""
    from .options import HelpFormatter

    p = sub.add_parser(
        "export-rig",
        help="write a rig as ROS camera_info YAML files and static transforms",
        description="Write a rig file (calibrate's output) or a robot file's cameras as one "
        "ROS camera_info YAML per camera (left.yaml, right.yaml), a URDF snippet with a fixed "
        "joint per camera optical frame (left_camera_optical_frame, right_camera_optical_frame) "
        "and the ros2 run tf2_ros static_transform_publisher commands of the same transforms.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("rig", metavar="RIG", help="rig TOML, or a robot name or TOML path")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="folder to write into")
    p.add_argument(
        "--base-frame",
        default=None,
        metavar="FRAME",
        help="the robot's base frame, parent of the cameras (default: a robot file's URDF "
        "root link; base_link for a rig file)",
    )
    p.set_defaults(func=cmd_export_rig, parser=p)
    return p


def _base_frame(path: Path) -> str | None:
    """The URDF root link of a robot file, None for a rig file (no [urdf])."""
    from .. import toml_io
    from ..exceptions import RobotConfigError
    from ..robot.schema import ROBOT_SCHEMA
    from ..robot.setup import load_robot

    raw, _ = toml_io.read(
        path, ROBOT_SCHEMA, error=RobotConfigError, required=False, what="rig file"
    )
    if "urdf" not in raw:
        return None
    model = load_robot(path).model
    return str(model.frames[1].name) if len(model.frames) > 1 else None


def cmd_export_rig(args: argparse.Namespace) -> int:
    """``constrained-servo export-rig``."""
    from ..robot.setup import load_rig, robot_file
    from ..setup.rig_files import export_rig

    path = Path(args.rig)
    if not path.is_file():
        if path.suffix == ".toml" or "/" in args.rig:
            raise InvalidInputError(f"{path}: no such rig or robot file")
        path = robot_file(args.rig)  # a robot name
    check_output_dir(args.out, "--out")
    rig = load_rig(path)
    base = args.base_frame or _base_frame(path) or "base_link"
    if np.allclose(rig.left.world_T_camera, np.eye(4), atol=1e-12):
        from .common import warn

        warn(
            f"{path}: the left camera is at the origin (a rig calibrated without tool poses is "
            f"in the left camera's frame); the transforms take {base!r} to be that frame"
        )
    files = export_rig(rig, args.out, base)
    print(f"rig {path} exported to {Path(args.out)} (cameras in {base!r}):")
    for f in (*files.camera_info.values(), files.urdf, files.static_transforms):
        print(f"  {f.name}")
    return 0


def split_intrinsics(text: str) -> tuple[Path, Path]:
    """``--intrinsics LEFT,RIGHT``: two file paths."""
    parts = [t.strip() for t in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise InvalidInputError(
            f"--intrinsics: expected two files LEFT,RIGHT (camera_info YAML or OpenCV "
            f"FileStorage), got {text!r}"
        )
    return Path(parts[0]), Path(parts[1])


__all__ = [
    "PAPER_CHOICES",
    "add_export_rig_parser",
    "add_print_parser",
    "cmd_export_rig",
    "cmd_print",
    "split_intrinsics",
]
