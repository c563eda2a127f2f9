"""Command line: ``constrained-servo run | demo | screenshot | study``.

Each subcommand is one ``add_<name>_parser(sub)`` function that builds its parser and sets
``func`` to its ``cmd_<name>(args) -> int``; :func:`main` turns every project error into
one line on stderr and exit status 2 (argparse's own usage errors exit 2 too).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
import textwrap
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from .._paths import check_output_dir, check_output_file
from ..exceptions import ConstrainedServoError, InvalidInputError
from ..laws.reference import CLOSED_FORM_LAWS, Law
from ..loops.world_run import FUNDAMENTAL_SOURCES, run_in_world
from ..robot.setup import RobotSetup, load_robot
from ..loops.simulation import (
    REACHED_3D_M,
    REACHED_PX,
    Scenario,
    Trace,
    limit_violations,
    make_controller,
    simulate,
)

PROG = "constrained-servo"
#: Worlds a run can take place in.
WORLDS = ("kinematic", "mujoco")
#: Tag detectors of the image loop (constrained_servo.vision.BACKENDS, without importing cv2).
DETECTORS = ("opencv", "apriltag")
#: Default control cycles in the kinematic world, and in the MuJoCo world (10 s of 2 ms).
KINEMATIC_STEPS = 400
WORLD_STEPS = 5000

#: One line per law for ``--help``.
LAW_HELP = {
    "left": "left camera only (eq. 2)",
    "right": "right camera only (eq. 2)",
    "stereo": "both cameras, stacked (eq. 4)",
    "constrained": "both cameras, epipolar-constrained (eq. 9)",
    "qp": "constrained task as a QP over the joint velocities, with limits",
}

#: What each column of the results table means (printed under it, and in the README).
COLUMNS = {
    "iterations": "control cycles until every control point stays within 1 % of its "
                  "start-to-final distance of its final position (where it settles, at the goal "
                  "or not)",
    "settled": "the points' net speed over the last tenth of the run is below 1 mm/s (at the "
               "goal or not; the trace's 'converged' is the same)",
    "reached": f"final 3D error <= {1e3 * REACHED_3D_M:g} mm and final pixel error <= "
               f"{REACHED_PX:g} px",
    "final 3D error": "mean distance of the control points to their goal positions",
    "final pixel error": "RMS image distance to the goal features (with their noise) over the "
                         "points and both images",
    "path straightness": "chord / length of the control points' centroid path (1 = straight)",
}


def table_legend(width: int = 88) -> str:
    """The column legend, one wrapped entry per column."""
    pad = max(len(k) for k in COLUMNS) + 2
    lines = []
    for key, text in COLUMNS.items():
        wrapped = textwrap.wrap(text, width - pad) or [""]
        lines.append(f"{key:<{pad}}{wrapped[0]}")
        lines += [" " * pad + w for w in wrapped[1:]]
    return "\n".join(lines)


TABLE_LEGEND = table_legend()


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line usage errors (the full usage is in ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows defaults (except None and off switches) and keeps descriptions as written."""

    def _get_help_string(self, action: argparse.Action) -> str:
        d = action.default
        if d is None or d is False or d == "" or d == argparse.SUPPRESS:
            return action.help or ""
        return super()._get_help_string(action)


# -- option types: errors name the flag (argparse adds "argument --flag:") ---------------
def _joint_list(text: str) -> np.ndarray:
    try:
        q = np.array([float(x) for x in text.split(",")])
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated joint angles [rad], got {text!r}") from e
    if not np.all(np.isfinite(q)):
        raise argparse.ArgumentTypeError(f"joint angles must be finite, got {text!r}")
    return q


def _number(kind: str, low: float, high: float = math.inf, low_open: bool = False,
            unit: str = "") -> Callable[[str], float]:
    """An argparse type: a finite float in [low, high] (or (low, high])."""
    unit_s = f" [{unit}]" if unit else ""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"expected a number{unit_s}, got {text!r}") from e
        ok = math.isfinite(v) and (v > low if low_open else v >= low) and v <= high
        if not ok:
            rng = f"{'>' if low_open else '>='} {low:g}" + ("" if high == math.inf else f" and <= {high:g}")
            raise argparse.ArgumentTypeError(f"must be finite and {rng}{unit_s}, got {text}")
        return v

    parse.__name__ = kind
    return parse


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from e
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


_px = _number("pixels", 0.0, unit="px")
_positive = _number("positive", 0.0, low_open=True)
_nonnegative = _number("non-negative", 0.0)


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
    p.add_argument("--steps", type=_positive_int, default=None,
                   help=f"control cycles (default: {KINEMATIC_STEPS}; {WORLD_STEPS} with --world "
                        "mujoco, i.e. 10 s of 2 ms)")
    p.add_argument("--dt", type=_positive, default=None,
                   help="control period [s] (default: the robot file's; 0.002 with --world mujoco)")
    p.add_argument("--gain", type=_positive, default=None,
                   help="task gain [1/s] (default: the robot file's)")
    p.add_argument("--start", type=_joint_list, default=None,
                   help="start q, comma-separated [rad] (default: the robot file's)")
    p.add_argument("--goal", type=_joint_list, default=None,
                   help="goal q, comma-separated [rad] (default: the robot file's)")
    p.add_argument("--goal-noise", type=_px, default=0.0, help="Gaussian noise on s* [px]")
    p.add_argument("--noise", type=_px, default=0.0, help="measurement noise on s [px]")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--jacobian", choices=("current", "desired", "estimated"), default="current",
                   help="where the image Jacobian is evaluated: the current pose, the goal pose "
                        "estimated from s*, or a pose re-estimated from the images each cycle")
    p.add_argument("--posture-gain", type=_nonnegative, default=0.0,
                   help="null-space pull toward the rest posture [1/s] (closed-form laws)")
    p.add_argument("--accelerate", choices=("numpy", "compiled", "auto"), default="auto",
                   help="control step compiled to C where possible (auto), in numpy (the "
                        "readable reference) or compiled only (CasADi codegen; error if unsupported)")


def _add_world_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("images in the loop (--world mujoco)")
    g.add_argument("--world", choices=WORLDS, default="kinematic",
                   help="kinematic: exact projections of an arm that integrates qdot exactly; "
                        "mujoco: a dynamic arm whose two cameras render images, tracked by the "
                        "AprilTag detector")
    g.add_argument("--rig", type=Path, default=None,
                   help="the rig the controller believes (a TOML from 'calibrate'; default: the "
                        "robot file's, i.e. a perfect calibration); the world renders with the "
                        "robot file's rig")
    g.add_argument("--camera-rate", type=_positive, default=30.0, help="camera frame rate [Hz]")
    g.add_argument("--latency", type=_nonnegative, default=None,
                   help="delay from capture to the controller [s] (default: one camera period)")
    g.add_argument("--predict", action="store_true",
                   help="advance the held features with the commanded motion since capture")
    g.add_argument("--fundamental", choices=FUNDAMENTAL_SOURCES, default="rig",
                   help="F from the believed rig, or estimated from tag correspondences of a "
                        "short calibration run")
    g.add_argument("--sensor-noise", type=_nonnegative, default=0.0,
                   help="Gaussian noise of the rendered images [grey levels]")
    g.add_argument("--detector", choices=DETECTORS, default="opencv",
                   help="tag detector: OpenCV's cv2.aruco, or the AprilTag library "
                        "(pupil-apriltags: faster and more accurate)")


def _add_qp_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("QP law (only with --law qp)")
    g.add_argument("--backend", type=_backend, default="daqp",
                   help="QP solver: " + " | ".join(backend_specs()))
    g.add_argument("--objective", choices=("constrained", "stacked"), default="constrained",
                   help="primary cost: epipolar-projected (eq. 9) or stacked (eq. 4) error")
    from ..qp import task_names

    g.add_argument("--secondary", default="",
                   help=f"comma-separated secondary tasks: {', '.join(task_names())} "
                        "(default: none)")
    g.add_argument("--visibility-margin", type=_px, default=None,
                   help="keep points this far inside both images [px] (default: no visibility rows)")
    g.add_argument("--priority", choices=("strict", "weighted"), default="strict",
                   help="secondary tasks in the primary task's null space, or weighted")
    g.add_argument("--velocity-scale", type=_number("fraction", 0.0, 1.0, low_open=True),
                   default=1.0, help="fraction of the URDF velocity limits allowed, in (0, 1]")
    g.add_argument("--limit-margin", type=_nonnegative, default=1e-3,
                   help="distance kept from the joint position limits [rad]")
    g.add_argument("--strict", action="store_true",
                   help="raise on solver failure instead of commanding zero velocity")


def _add_view_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("meshcat")
    g.add_argument("--meshcat", action="store_true", help="animate live in meshcat (loopback)")
    g.add_argument("--no-wait", action="store_true",
                   help="with --meshcat: stop the viewer when the run ends, without waiting for Enter")
    g.add_argument("--html", type=Path, default=None, help="write a static HTML replay here")
    g.add_argument("--meshcat-url", default=None,
                   help="with --meshcat: use a running meshcat-server (loopback), e.g. "
                        "tcp://127.0.0.1:6000")


def add_run_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo run``."""
    laws = "\n".join(f"  {k:<12} {v}" for k, v in LAW_HELP.items())
    run = sub.add_parser(
        "run", help="servo one robot under one law, optionally write a JSON trace",
        description=f"Servo one robot from its start to its goal under one law.\n\nlaws:\n{laws}",
        epilog="columns of the results table:\n" + TABLE_LEGEND, formatter_class=HelpFormatter,
    )
    _add_run_options(run)
    _add_world_options(run)
    run.add_argument("--law", default="constrained", choices=[x.value for x in Law],
                     help="control law (see the list above)")
    run.add_argument("--json", type=Path, default=None, help="write the trace as JSON here")
    _add_qp_options(run)
    _add_view_options(run)
    run.set_defaults(func=cmd_run, parser=run)
    return run


def add_demo_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo demo``."""
    demo = sub.add_parser(
        "demo", help="compare the laws on the Panda: table, plots, traces, replay",
        description="Servo the robot under every closed-form law on one scenario; print a "
                    "comparison table, write plots, JSON traces, comparison.md and a replay.",
        epilog="columns of the results table:\n" + TABLE_LEGEND, formatter_class=HelpFormatter,
    )
    _add_run_options(demo)
    _add_world_options(demo)
    demo.set_defaults(goal_noise=1.0, noise=0.1)
    demo.add_argument("--out", type=Path, default=Path("demo_output"),
                      help="output folder (its files of the same names are overwritten)")
    demo.add_argument("--no-html", action="store_true", help="skip the meshcat HTML replay")
    demo.set_defaults(func=cmd_demo, parser=demo)
    return demo


def add_screenshot_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo screenshot``."""
    shot = sub.add_parser("screenshot", help="render a replay HTML to a PNG in headless Chromium",
                          formatter_class=HelpFormatter)
    shot.add_argument("html", type=Path, help="the replay HTML (from run --html or demo)")
    shot.add_argument("png", type=Path, help="output PNG")
    shot.add_argument("--width", type=_positive_int, default=1280, help="window width [px]")
    shot.add_argument("--height", type=_positive_int, default=800, help="window height [px]")
    shot.add_argument("--at", default="end", help="replay time [s] to show, or 'end'")
    shot.set_defaults(func=cmd_screenshot, parser=shot)
    return shot


def add_calibrate_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo calibrate``."""
    cal = sub.add_parser("calibrate", help="calibrate the stereo rig from rendered ChArUco views",
                         formatter_class=HelpFormatter)
    cal.add_argument("--robot", default="panda", help="robot name or TOML path")
    cal.add_argument("--out", type=Path, required=True, help="write the calibrated rig (TOML) here")
    cal.add_argument("--views", type=_positive_int, default=20, help="arm poses showing the board")
    cal.add_argument("--seed", type=int, default=0, help="seed of the poses and the sensor noise")
    cal.set_defaults(func=cmd_calibrate, parser=cal)
    return cal


def add_study_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo study NAME [options]``: the options belong to the study."""
    from ..studies import study_summaries

    listing = "\n".join(f"  {k:<24} {v}" for k, v in study_summaries().items())
    study = sub.add_parser(
        "study", help="run one of the paper's experiments (study --help lists them)",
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
    add_run_parser, add_demo_parser, add_screenshot_parser, add_calibrate_parser, add_study_parser,
]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``constrained-servo`` command."""
    from .. import __version__

    parser = ArgumentParser(
        prog=PROG, description="Epipolar-constrained stereo visual servoing of URDF arms.",
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(sub)
    return parser


# -- shared pieces --------------------------------------------------------------------
def warn(message: str) -> None:
    """One warning line on stderr."""
    print(f"{PROG}: warning: {' '.join(message.split())}", file=sys.stderr)


def qp_options(args: argparse.Namespace) -> dict[str, Any] | None:
    """The QP options given on the command line, for ``--law qp``."""
    if getattr(args, "law", None) != Law.QP.value:
        return None
    return {
        "backend": args.backend,
        "objective": args.objective,
        "secondary": [s for s in args.secondary.split(",") if s],
        "visibility_margin": args.visibility_margin,
        "priority": args.priority,
        "velocity_scale": args.velocity_scale,
        "limit_margin": args.limit_margin,
        "on_failure": "raise" if args.strict else "zero",
    }


#: Image-loop options: (dest, flag); ignored, with a warning, unless --world mujoco.
WORLD_FLAGS = (("rig", "--rig"), ("camera_rate", "--camera-rate"), ("latency", "--latency"),
               ("predict", "--predict"), ("fundamental", "--fundamental"),
               ("sensor_noise", "--sensor-noise"), ("detector", "--detector"))

#: QP options: (dest, flag); given with another law they are ignored, with a warning.
QP_FLAGS = (("backend", "--backend"), ("objective", "--objective"), ("secondary", "--secondary"),
            ("visibility_margin", "--visibility-margin"), ("priority", "--priority"),
            ("velocity_scale", "--velocity-scale"), ("limit_margin", "--limit-margin"),
            ("strict", "--strict"))


def ignored_options(args: argparse.Namespace, parser: argparse.ArgumentParser) -> list[str]:
    """Flags given on the command line (or, from Python, with a value other than their
    default) that the chosen law or view does not use."""
    flags_given: set[str] | None = getattr(args, "given_flags", None)
    by_dest = {a.dest: a.option_strings for a in parser._actions}

    def given(dest: str) -> bool:
        if flags_given is not None:
            return any(f in flags_given for f in by_dest.get(dest, ()))
        return bool(getattr(args, dest, None) != parser.get_default(dest))

    out = []
    law = getattr(args, "law", None)
    if law is None:
        pass  # demo: no QP options
    elif law != Law.QP.value:
        flags = [flag for dest, flag in QP_FLAGS if given(dest)]
        if flags:
            out.append(f"{', '.join(flags)}: QP options, ignored unless --law qp")
    elif given("posture_gain"):
        out.append("--posture-gain: ignored with --law qp (use --secondary posture)")
    if getattr(args, "world", "kinematic") != "mujoco":
        flags = [flag for dest, flag in WORLD_FLAGS if given(dest)]
        if flags:
            out.append(f"{', '.join(flags)}: image-loop options, ignored unless --world mujoco")
    else:
        flags = [flag for dest, flag in (("noise", "--noise"), ("goal_noise", "--goal-noise"))
                 if given(dest)]
        if flags:
            out.append(f"{', '.join(flags)}: kinematic-world noise, ignored with --world mujoco "
                       "(the images carry their own; see --sensor-noise)")
    if not getattr(args, "meshcat", False):
        flags = [flag for dest, flag in (("meshcat_url", "--meshcat-url"), ("no_wait", "--no-wait"))
                 if given(dest)]
        if flags:
            out.append(f"{', '.join(flags)}: ignored without --meshcat")
    return out


def _check_joint_option(value: np.ndarray | None, flag: str, setup: RobotSetup) -> None:
    if value is not None and value.shape != (setup.model.nq,):
        raise InvalidInputError(
            f"{flag}: expected {setup.model.nq} comma-separated joint angles [rad] for "
            f"{setup.name} ({setup.joint_names[0]} .. {setup.joint_names[-1]}), got {value.size}"
        )


def _scenario(args: argparse.Namespace, setup: RobotSetup) -> Scenario:
    _check_joint_option(args.start, "--start", setup)
    _check_joint_option(args.goal, "--goal", setup)
    return Scenario.from_setup(
        setup, args.start, args.goal, goal_noise_px=args.goal_noise, noise_px=args.noise,
        seed=args.seed,
    )


def _limit_action(law: str) -> str:
    if law == Law.QP.value:
        return "the qp law relaxes its bounds so that it moves back toward the limits"
    return f"the {law} law clips the joint velocities so that it can only move back toward the limits"


def warn_start_outside_limits(setup: RobotSetup, scenario: Scenario, laws: Sequence[str],
                              given: bool = True) -> None:
    """One warning line per joint of the start outside its limits, saying what the laws do.

    Args:
        given: The start came from ``--start`` (else from the robot file).
    """
    where = "--start" if given else f"start of {setup.name}"
    action = (_limit_action(laws[0]) if len(laws) == 1 else
              "every closed-form law clips the joint velocities so that it can only move back "
              "toward the limits")
    for v in limit_violations(setup, scenario.q_start):
        warn(f"{where}: joint {v.name} = {v.value:.4g} rad is outside its limits "
             f"[{v.lower:.4g}, {v.upper:.4g}] rad; {action}")


def _resolve_world_defaults(args: argparse.Namespace) -> None:
    """Fill the defaults that depend on the world: steps and period."""
    world = getattr(args, "world", "kinematic")
    if args.steps is None:
        args.steps = WORLD_STEPS if world == "mujoco" else KINEMATIC_STEPS
    if world == "mujoco" and args.dt is None:
        from ..loops.image_loop import DEFAULT_WORLD_DT

        args.dt = DEFAULT_WORLD_DT
    if world == "mujoco" and args.rig is not None and not args.rig.is_file():
        raise InvalidInputError(f"--rig: no such file: {args.rig}")


def world_settings(args: argparse.Namespace) -> Any:
    """The image-loop settings of the command line."""
    from ..loops.world_run import WorldRun

    return WorldRun(camera_rate_hz=args.camera_rate, latency_s=args.latency, predict=args.predict,
                    rig_file=args.rig, fundamental=args.fundamental,
                    noise_std=args.sensor_noise, seed=args.seed, detector=args.detector)


def world_header(args: argparse.Namespace) -> str:
    """The image-loop line of the run header."""
    latency = f"{args.latency:g} s" if args.latency is not None else "one camera period"
    rig = f"believed rig {args.rig}" if args.rig is not None else "believed rig = true rig"
    return (f"world mujoco: camera {args.camera_rate:g} Hz, latency {latency}, "
            f"{'predicted' if args.predict else 'held'} features, {rig}, F from "
            f"{args.fundamental}, sensor noise {args.sensor_noise:g} grey levels, detector "
            f"{args.detector}")


def _controller_options(args: argparse.Namespace, qp: Any) -> dict[str, Any]:
    return {"jacobian": args.jacobian, "posture_gain": args.posture_gain, "qp": qp,
            "accelerate": args.accelerate}


def run_header(setup: RobotSetup, scenario: Scenario, law: str, steps: int, dt: float,
               gain: float, jacobian: str, world: str = "kinematic") -> str:
    """The line printed before a run: robot, law, rig, noise, steps."""
    rig = setup.rig
    baseline = float(np.linalg.norm(rig.left.center - rig.right.center))
    noise = (
        f"goal noise {scenario.goal_noise_px:g} px, measurement noise {scenario.noise_px:g} px"
        if world == "kinematic" else "features detected in the rendered images"
    )
    return (
        f"robot {setup.name}; {'laws' if ',' in law else 'law'} {law}; rig: 2 cameras "
        f"{rig.left.width}x{rig.left.height} px, "
        f"baseline {baseline:.3g} m; {noise}; {steps} steps of {dt:g} s, gain {gain:g} 1/s, "
        f"Jacobian {jacobian}"
    )


@contextlib.contextmanager
def _one_line_warnings() -> Iterator[None]:
    """Python warnings (e.g. the QP law's) as one line each on stderr, each message once."""
    seen: set[str] = set()

    def show(message: Warning | str, category: type[Warning], *args: Any, **kwargs: Any) -> None:
        text = str(message)
        if text not in seen:
            seen.add(text)
            warn(text)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)  # third-party import noise
        # Said once before the run by warn_start_outside_limits.
        warnings.filterwarnings("ignore", message=r"QP law: joints .* outside their position limits")
        warnings.showwarning = show  # type: ignore[assignment]
        yield


# -- run ------------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace) -> int:
    """``constrained-servo run``."""
    if args.json is not None:
        check_output_file(args.json, "--json")
    if args.html is not None:
        check_output_file(args.html, "--html")
    for line in ignored_options(args, args.parser):
        warn(line)
    setup = load_robot(args.robot)
    scenario = _scenario(args, setup)
    _resolve_world_defaults(args)
    controller = make_controller(
        setup, args.law, args.gain, args.dt, args.jacobian, args.posture_gain, qp_options(args),
        accelerate=args.accelerate,
    )
    print(run_header(setup, scenario, args.law, args.steps, controller.dt, controller.gain,
                     args.jacobian, args.world))
    if args.world == "mujoco":
        print(world_header(args))
    warn_start_outside_limits(setup, scenario, [args.law], args.start is not None)
    viewer = None
    on_step = None
    if args.meshcat:
        from ..viz import LiveViewer

        viewer = LiveViewer(setup, scenario, zmq_url=args.meshcat_url, dt=controller.dt)
        print(f"meshcat: {viewer.url}", flush=True)
        on_step = viewer.on_step
    try:
        if args.world == "mujoco":
            trace = run_in_world(setup, args.law, args.steps, world_settings(args),
                                 scenario.q_start, scenario.q_goal, args.gain, args.dt,
                                 _controller_options(args, qp_options(args)),
                                 progress=sys.stderr.isatty(), on_step=on_step)
        else:
            trace = simulate(scenario, controller, args.steps, on_step=on_step)
        if viewer is not None:
            viewer.finish()
        print(format_table({args.law: trace}))
        if args.json is not None:
            trace.write_json(args.json)
            print(f"trace written to {args.json}")
        if args.html is not None:
            from ..viz import write_replay_html

            write_replay_html(setup, {args.law: trace}, args.html)
            print(f"replay written to {args.html}")
        if viewer is not None and not args.no_wait:
            sys.stdout.flush()
            viewer.hold()
    finally:
        if viewer is not None:
            viewer.close()
    return 0


def comparison_rows(traces: dict[str, Trace]) -> list[dict[str, Any]]:
    """One row of comparison measures per law (columns explained by :data:`TABLE_LEGEND`)."""
    rows = []
    for name, tr in traces.items():
        rows.append({
            "law": name,
            "iterations": tr.iterations_to_converge,
            "settled": tr.settled,
            "reached": tr.reached,
            "final 3D error [mm]": 1e3 * tr.final_error_3d_m,
            "final pixel error [px]": tr.final_error_px,
            "path straightness": tr.path_straightness,
        })
    return rows


def markdown_table(traces: dict[str, Trace]) -> str:
    """The comparison table as Markdown (no legend)."""
    rows = comparison_rows(traces)
    head = list(rows[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_table(traces: dict[str, Trace]) -> str:
    """The comparison table followed by its column legend."""
    return markdown_table(traces) + "\n\n" + TABLE_LEGEND


# -- demo -----------------------------------------------------------------------------
def cmd_demo(args: argparse.Namespace) -> int:
    """``constrained-servo demo``: every closed-form law on one scenario."""
    out: Path = check_output_dir(args.out, "--out")
    from ..viz.plots import plot_all

    setup = load_robot(args.robot)
    scenario = _scenario(args, setup)
    _resolve_world_defaults(args)
    for line in ignored_options(args, args.parser):
        warn(line)
    laws = [law.value for law in CLOSED_FORM_LAWS]
    controllers = {law: make_controller(setup, law, args.gain, args.dt, args.jacobian,
                                        args.posture_gain, accelerate=args.accelerate)
                   for law in laws}
    first = controllers[laws[0]]
    print(run_header(setup, scenario, ", ".join(laws), args.steps, first.dt, first.gain,
                     args.jacobian, args.world) + "\n")
    if args.world == "mujoco":
        print(world_header(args) + "\n")
    warn_start_outside_limits(setup, scenario, laws, args.start is not None)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if args.world == "mujoco":
        traces, frames = _demo_in_world(args, setup, scenario, laws, out)
        written += frames
    else:
        traces = {law: simulate(scenario, c, args.steps, record_measured=True)
                  for law, c in controllers.items()}
    print(format_table(traces))
    written += list(plot_all(traces, setup.rig, out, setup.joint_names))
    comparison = out / "comparison.md"
    comparison.write_text(markdown_table(traces) + "\n\n" + TABLE_LEGEND + "\n")
    written.append(comparison)
    for law, tr in traces.items():
        path = out / f"trace_{law}.json"
        tr.write_json(path)
        written.append(path)
    if not args.no_html:
        try:
            from ..viz import write_replay_html
        except ImportError as e:
            warn(f"no replay written: {e}")
        else:
            written.append(write_replay_html(setup, traces, out / "replay.html"))
    print(f"\noutput folder: {out.resolve()}")
    for f in written:
        print(f"  {f.name}")
    return 0


def _demo_in_world(args: argparse.Namespace, setup: RobotSetup, scenario: Scenario,
                   laws: Sequence[str], out: Path) -> tuple[dict[str, Trace], list[Path]]:
    """Every law servoed from the rendered images of one world; frames of the last law."""
    from ..world import MujocoWorld, WorldOptions
    from ..loops.world_run import FrameRecorder, believed_rig, write_frames

    settings = world_settings(args)
    recorder = FrameRecorder()
    traces: dict[str, Trace] = {}
    with MujocoWorld(setup, options=WorldOptions(noise_std=args.sensor_noise, seed=args.seed)) as w:
        for law in laws:
            traces[law] = run_in_world(
                setup, law, args.steps, settings, scenario.q_start, scenario.q_goal, args.gain,
                args.dt, _controller_options(args, None), world=w,
                progress=sys.stderr.isatty(), on_frame=recorder if law == laws[-1] else None,
            )
    rig = believed_rig(setup, args.rig)
    family = setup.tags.family if setup.tags is not None else "tag36h11"
    frames = write_frames(recorder, rig, traces[laws[-1]].goal_features, family, out,
                          fps=args.camera_rate / recorder.every, detector=args.detector)
    return traces, frames


# -- screenshot -----------------------------------------------------------------------
def cmd_screenshot(args: argparse.Namespace) -> int:
    """``constrained-servo screenshot HTML PNG``: the replay rendered by headless Chromium."""
    check_output_file(args.png, "PNG")
    if not args.html.is_file():
        raise InvalidInputError(f"HTML: no such file: {args.html}")
    if args.at != "end":
        try:
            at: str | float = float(args.at)
        except ValueError as e:
            raise InvalidInputError(f"--at: expected a time [s] or 'end', got {args.at!r}") from e
    else:
        at = "end"
    from ..viz import screenshot_html

    png = screenshot_html(args.html, args.png, width=args.width, height=args.height, at=at)
    print(f"screenshot written to {png}")
    return 0


# -- calibrate ------------------------------------------------------------------------
def cmd_calibrate(args: argparse.Namespace) -> int:
    """``constrained-servo calibrate``: ChArUco views in the simulated world -> rig TOML."""
    check_output_file(args.out, "--out")
    from ..loops.calibration import run_calibration, write_rig_toml

    setup = load_robot(args.robot)
    report = run_calibration(setup, views=args.views, seed=args.seed)
    print(report.table())
    path = write_rig_toml(args.out, report.calibration, report.F_estimated,
                          header=f"robot {setup.name}, {args.views} views, seed {args.seed}")
    print(f"rig written to {path}")
    return 0


# -- study ----------------------------------------------------------------------------
def cmd_study(args: argparse.Namespace) -> int:
    """``constrained-servo study NAME ...``: forwards to the study's own parser."""
    from ..studies import STUDIES, run_study

    if args.name is None:
        args.parser.error(f"a study NAME is required; valid choices: {', '.join(STUDIES)}")
    return run_study(args.name, args.args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``constrained-servo`` console script."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        args.given_flags = {a.split("=", 1)[0] for a in (sys.argv[1:] if argv is None else argv)
                            if a.startswith("-")}
    except SystemExit as e:  # --help, --version (0) and usage errors (2): a status, not an exit
        return e.code if isinstance(e.code, int) else 2
    try:
        with _one_line_warnings():
            return int(args.func(args))
    except SystemExit as e:  # a usage error raised by a subcommand's parser
        return e.code if isinstance(e.code, int) else 2
    except (ConstrainedServoError, ValueError, OSError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
