"""The ``constrained-servo`` argument parser: one ``add_<name>_parser(sub)`` per subcommand,
each setting ``func`` to its ``cmd_<name>(args) -> int`` (:mod:`.commands`)."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..controller.config import JACOBIAN_MODES
from ..controller.law_steps import ACCELERATIONS
from ..laws.reference import Law
from ..loops.world_run import FUNDAMENTAL_SOURCES
from .commands import cmd_calibrate, cmd_demo, cmd_run, cmd_screenshot, cmd_study
from .common import (
    DEFAULT_DETECTOR,
    DEFAULT_GAIN,
    DETECTORS,
    GAIN_HELP,
    KINEMATIC_STEPS,
    PROG,
    WORLD_STEPS,
    WORLDS,
)
from .desk import add_export_rig_parser, add_print_parser
from .options import (
    ArgumentParser,
    HelpFormatter,
    add_allow_unreachable,
    add_live_options,
    joint_list,
    nonnegative,
    number,
    positive,
    positive_int,
    px,
)
from .own_robot import add_check_setup_parser, add_frames_parser, add_new_robot_parser
from .serve import add_replay_parser, add_serve_parser
from .tables import TABLE_LEGEND
from .target import add_target_options
from .teach import add_teach_parser

LAW_HELP = {
    "left": "left camera only (eq. 2)",
    "right": "right camera only (eq. 2)",
    "stereo": "both cameras, stacked (eq. 4)",
    "constrained": "both cameras, epipolar-constrained (eq. 9)",
    "qp": "constrained task as a QP over the joint velocities, with limits",
}


#: What each column of the results table means (printed under it, and in the README).
def backend_specs() -> list[str]:
    """The QP backend specs for help texts: ``daqp``, ``qpsolvers[:SOLVER]``, ..."""
    from ..qp.backends import registry

    out = []
    for name, cls in sorted(registry().items()):
        sub = "" if cls.default_solver is None else (":PLUGIN" if name == "casadi" else ":SOLVER")
        out.append(f"{name}[{sub}]" if sub else name)
    return out


def _backend(text: str) -> str:
    from ..qp.backends import registry

    name = text.strip().partition(":")[0].lower()
    if name not in registry():
        raise argparse.ArgumentTypeError(
            f"unknown QP backend {text!r}; valid choices: {', '.join(backend_specs())}"
        )
    return text


# -- parsers --------------------------------------------------------------------------
def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="panda", help="robot name (robots/NAME.toml) or TOML path")
    p.add_argument(
        "--steps",
        type=positive_int,
        default=None,
        help=f"control cycles (default: {KINEMATIC_STEPS}; {WORLD_STEPS} with --world "
        "mujoco, i.e. 10 s of 2 ms)",
    )
    p.add_argument(
        "--dt",
        type=positive,
        default=None,
        help="control period [s] (default: the robot file's; 0.002 with --world mujoco)",
    )
    p.add_argument("--gain", type=positive, default=DEFAULT_GAIN, help=GAIN_HELP)
    p.add_argument(
        "--start",
        type=joint_list,
        default=None,
        help="start q, comma-separated [rad] (default: the robot file's)",
    )
    p.add_argument(
        "--goal",
        type=joint_list,
        default=None,
        help="goal q, comma-separated [rad] (default: the robot file's)",
    )
    add_allow_unreachable(p)
    p.add_argument("--goal-noise", type=px, default=0.0, help="Gaussian noise on s* [px]")
    p.add_argument("--noise", type=px, default=0.0, help="measurement noise on s [px]")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument(
        "--jacobian",
        choices=JACOBIAN_MODES,
        default="current",
        help="where the image Jacobian is evaluated: the current pose, the goal pose "
        "estimated from s*, a pose re-estimated from the images each cycle, "
        "the mean of current and goal, or estimated online from the motion "
        "(broyden)",
    )
    p.add_argument(
        "--posture-gain",
        type=nonnegative,
        default=0.0,
        help="null-space pull toward the rest posture [1/s] (closed-form laws)",
    )
    p.add_argument(
        "--accelerate",
        choices=ACCELERATIONS,
        default="auto",
        help="control step compiled to C where possible (auto), in numpy (the "
        "readable reference) or compiled only (CasADi codegen; error if unsupported)",
    )


def _add_world_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("images in the loop (--world mujoco)")
    g.add_argument(
        "--world",
        choices=WORLDS,
        default="kinematic",
        help="kinematic: exact projections of an arm that integrates qdot exactly; "
        "mujoco: a dynamic arm whose two cameras render images, tracked by the "
        "AprilTag detector",
    )
    g.add_argument(
        "--rig",
        type=Path,
        default=None,
        help="the rig the controller believes (a TOML from 'calibrate'; default: the "
        "robot file's, i.e. a perfect calibration); the world renders with the "
        "robot file's rig",
    )
    g.add_argument("--camera-rate", type=positive, default=30.0, help="camera frame rate [Hz]")
    g.add_argument(
        "--latency",
        type=nonnegative,
        default=None,
        help="delay from capture to the controller [s] (default: one camera period)",
    )
    g.add_argument(
        "--predict",
        action="store_true",
        help="advance the held features with the commanded motion since capture",
    )
    g.add_argument(
        "--fundamental",
        choices=FUNDAMENTAL_SOURCES,
        default="rig",
        help="F from the believed rig, or estimated from tag correspondences of a "
        "short calibration run",
    )
    g.add_argument(
        "--sensor-noise",
        type=nonnegative,
        default=0.0,
        help="Gaussian noise of the rendered images [grey levels]",
    )
    g.add_argument(
        "--detector",
        choices=DETECTORS,
        default=DEFAULT_DETECTOR,
        help="tag detector: the AprilTag library (pupil-apriltags: the more accurate, "
        "AprilTag families only), or OpenCV's cv2.aruco (every family)",
    )
    g.add_argument(
        "--no-gate",
        action="store_true",
        help="obey every detected feature: switch off the measurement gate, on by "
        "default in the image loop (drops features outside the image, stereo "
        "pairs off their epipolar lines by > 3 px, and jumps the commands since "
        "the last frame do not explain)",
    )


def _add_qp_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("QP law (only with --law qp)")
    g.add_argument(
        "--backend", type=_backend, default="daqp", help="QP solver: " + " | ".join(backend_specs())
    )
    g.add_argument(
        "--objective",
        choices=("constrained", "stacked"),
        default="constrained",
        help="primary cost: epipolar-projected (eq. 9) or stacked (eq. 4) error",
    )
    from ..qp import task_names

    g.add_argument(
        "--secondary",
        default="",
        help=f"comma-separated secondary tasks: {', '.join(task_names())} (default: none)",
    )
    g.add_argument(
        "--visibility-margin",
        type=px,
        default=None,
        help="keep points this far inside both images [px] (default: no visibility rows)",
    )
    g.add_argument(
        "--priority",
        choices=("strict", "weighted"),
        default="strict",
        help="secondary tasks in the primary task's null space, or weighted",
    )
    g.add_argument(
        "--velocity-scale",
        type=number("fraction", 0.0, 1.0, low_open=True),
        default=1.0,
        help="fraction of the URDF velocity limits allowed, in (0, 1]",
    )
    g.add_argument(
        "--limit-margin",
        type=nonnegative,
        default=1e-3,
        help="distance kept from the joint position limits [rad]",
    )
    g.add_argument(
        "--strict",
        action="store_true",
        help="raise on solver failure instead of commanding zero velocity",
    )


def _add_view_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("meshcat")
    g.add_argument("--meshcat", action="store_true", help="animate live in meshcat (loopback)")
    g.add_argument(
        "--no-wait",
        action="store_true",
        help="with --meshcat: stop the viewer when the run ends, without waiting for Enter",
    )
    g.add_argument("--html", type=Path, default=None, help="write a static HTML replay here")
    g.add_argument(
        "--meshcat-url",
        default=None,
        help="with --meshcat: use a running meshcat-server (loopback), e.g. tcp://127.0.0.1:6000",
    )


def add_run_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo run``."""
    laws = "\n".join(f"  {k:<12} {v}" for k, v in LAW_HELP.items())
    run = sub.add_parser(
        "run",
        help="servo one robot under one law, optionally write a JSON trace",
        description=f"Servo one robot from its start to its goal under one law.\n\nlaws:\n{laws}",
        epilog="columns of the results table:\n" + TABLE_LEGEND,
        formatter_class=HelpFormatter,
    )
    _add_run_options(run)
    _add_world_options(run)
    add_live_options(run)
    run.add_argument(
        "--law",
        default="constrained",
        choices=[x.value for x in Law],
        help="control law (see the list above)",
    )
    run.add_argument("--json", type=Path, default=None, help="write the trace as JSON here")
    add_target_options(run)
    _add_qp_options(run)
    _add_view_options(run)
    run.set_defaults(func=cmd_run, parser=run)
    return run


def add_demo_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo demo``."""
    demo = sub.add_parser(
        "demo",
        help="compare the laws on the Panda: table, plots, traces, replay",
        description="Servo the robot under every closed-form law on one scenario; print a "
        "comparison table, write plots, JSON traces, comparison.md and a replay.",
        epilog="columns of the results table:\n" + TABLE_LEGEND,
        formatter_class=HelpFormatter,
    )
    _add_run_options(demo)
    _add_world_options(demo)
    demo.set_defaults(goal_noise=1.0, noise=0.1)
    demo.add_argument(
        "--out",
        type=Path,
        default=Path("demo_output"),
        help="output folder (its files of the same names are overwritten)",
    )
    demo.add_argument("--no-html", action="store_true", help="skip the meshcat HTML replay")
    demo.set_defaults(func=cmd_demo, parser=demo)
    return demo


def add_screenshot_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo screenshot``."""
    shot = sub.add_parser(
        "screenshot",
        help="render a replay HTML to a PNG in headless Chromium",
        formatter_class=HelpFormatter,
    )
    shot.add_argument("html", type=Path, help="the replay HTML (from run --html or demo)")
    shot.add_argument(
        "png", type=Path, nargs="?", default=None, help="output PNG (deprecated: use --out)"
    )
    shot.add_argument("--out", type=Path, default=None, metavar="PNG", help="output PNG")
    shot.add_argument("--width", type=positive_int, default=1280, help="window width [px]")
    shot.add_argument("--height", type=positive_int, default=800, help="window height [px]")
    shot.add_argument("--at", default="end", help="replay time [s] to show, or 'end'")
    shot.set_defaults(func=cmd_screenshot, parser=shot)
    return shot


def add_calibrate_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo calibrate``."""
    cal = sub.add_parser(
        "calibrate",
        help="calibrate the stereo rig from rendered ChArUco views or your own images",
        formatter_class=HelpFormatter,
        description="Calibrate the stereo rig: intrinsics, lens distortion, the pair, and (with "
        "tool poses) both cameras in the robot's base frame. Without --images the "
        "arm shows a ChArUco board in the simulated world; with --images DIR the "
        "views are your own left_NNN.png/right_NNN.png pairs (docs/calibration.md).",
    )
    cal.add_argument("--robot", default="panda", help="robot name or TOML path (simulated views)")
    cal.add_argument("--out", type=Path, required=True, help="write the calibrated rig (TOML) here")
    cal.add_argument(
        "--views",
        type=positive_int,
        default=20,
        help="arm poses showing the board (simulated views); a quarter of them (at least "
        "one) are held out of the calibration to measure it, the rest calibrate",
    )
    cal.add_argument("--seed", type=int, default=0, help="seed of the poses and the sensor noise")
    cal.add_argument(
        "--images",
        type=Path,
        default=None,
        help="calibrate from this folder of left_NNN.png/right_NNN.png pairs "
        "instead of the simulated world",
    )
    cal.add_argument(
        "--board",
        default=None,
        help="the board in --images: charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT "
        "(squares) or chessboard:COLSxROWS:SQUARE_M (inner corners), e.g. "
        "charuco:7x5:0.04:0.03:DICT_4X4_50",
    )
    cal.add_argument(
        "--tool-poses",
        type=Path,
        default=None,
        help="JSON or CSV file of the robot's base-to-tool pose (4x4) per view, for "
        "the eye-to-hand step (default: the rig in the left camera's frame)",
    )
    cal.add_argument(
        "--save-images",
        type=Path,
        default=None,
        help="simulated views: also write them here as an --images folder "
        "(with tool_poses.json and board.txt)",
    )
    cal.add_argument(
        "--fix-distortion",
        action="store_true",
        help="keep the lens distortion at zero (an ideal pinhole)",
    )
    cal.add_argument(
        "--k3", action="store_true", help="also estimate the third radial coefficient k3"
    )
    cal.add_argument(
        "--intrinsics",
        default=None,
        metavar="LEFT,RIGHT",
        help="with --images: keep these intrinsics fixed (camera_info YAML or OpenCV "
        "FileStorage YAML/XML per camera), solve the pair and the eye-to-hand pose only",
    )
    cal.set_defaults(func=cmd_calibrate, parser=cal)
    return cal


def add_study_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo study NAME [options]``: the options belong to the study."""
    from ..studies import study_summaries

    listing = "\n".join(f"  {k:<24} {v}" for k, v in study_summaries().items())
    listing += f"\n  {'all':<24} every study into DIR/NAME/, one index.md and one report.html"
    study = sub.add_parser(
        "study",
        help="run one of the paper's experiments (study --help lists them)",
        usage=f"{PROG} study NAME [options]",
        description=f"Run a study. 'study NAME --help' shows its options.\n\nstudies:\n{listing}",
        formatter_class=HelpFormatter,
    )
    study.add_argument("name", nargs="?", default=None, metavar="NAME", help="the study")
    study.add_argument("args", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    study.set_defaults(func=cmd_study, parser=study)
    return study


#: The subcommands, in the order ``--help`` lists them; add yours here.
SUBCOMMANDS: list[Callable[[Any], argparse.ArgumentParser]] = [
    add_run_parser,
    add_demo_parser,
    add_screenshot_parser,
    add_calibrate_parser,
    add_study_parser,
    add_serve_parser,
    add_replay_parser,
    add_new_robot_parser,
    add_check_setup_parser,
    add_print_parser,
    add_export_rig_parser,
    add_frames_parser,
    add_teach_parser,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``constrained-servo`` command."""
    from .. import __version__

    parser = ArgumentParser(
        prog=PROG,
        description="Epipolar-constrained stereo visual servoing of URDF arms.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(sub)
    return parser
