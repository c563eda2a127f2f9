"""What the ``constrained-servo`` subcommands do: one ``cmd_<name>(args) -> int`` each.

Each subcommand is one ``add_<name>_parser(sub)`` function that builds its parser and sets
``func`` to its ``cmd_<name>(args) -> int``; :func:`main` turns every project error into
one line on stderr and exit status 2 (argparse's own usage errors exit 2 too).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .._paths import check_output_dir, check_output_file
from ..exceptions import InvalidInputError
from ..geometry.perturb import apply_rig_error
from ..laws.reference import CLOSED_FORM_LAWS, Law
from ..loops.simulation import (
    Scenario,
    Trace,
    limit_violations,
    make_controller,
    simulate,
)
from ..loops.world_run import run_in_world, run_kinematic_target, with_rig
from ..robot.setup import RobotSetup, load_robot
from .common import KINEMATIC_STEPS, WORLD_STEPS, warn
from .tables import TABLE_LEGEND, format_table, markdown_table
from .target import (
    TargetChoice,
    describe_rig_error,
    no_feedforward_ignored,
    parse_rig_error_option,
    parse_target_options,
    target_header,
)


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
WORLD_FLAGS = (
    ("rig", "--rig"),
    ("camera_rate", "--camera-rate"),
    ("latency", "--latency"),
    ("predict", "--predict"),
    ("fundamental", "--fundamental"),
    ("sensor_noise", "--sensor-noise"),
    ("detector", "--detector"),
    ("no_gate", "--no-gate"),
)

#: QP options: (dest, flag); given with another law they are ignored, with a warning.
QP_FLAGS = (
    ("backend", "--backend"),
    ("objective", "--objective"),
    ("secondary", "--secondary"),
    ("visibility_margin", "--visibility-margin"),
    ("priority", "--priority"),
    ("velocity_scale", "--velocity-scale"),
    ("limit_margin", "--limit-margin"),
    ("strict", "--strict"),
)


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
        flags = [
            flag
            for dest, flag in (("noise", "--noise"), ("goal_noise", "--goal-noise"))
            if given(dest)
        ]
        if flags:
            out.append(
                f"{', '.join(flags)}: kinematic-world noise, ignored with --world mujoco "
                "(the images carry their own; see --sensor-noise)"
            )
    if not getattr(args, "meshcat", False):
        flags = [
            flag
            for dest, flag in (("meshcat_url", "--meshcat-url"), ("no_wait", "--no-wait"))
            if given(dest)
        ]
        if flags:
            out.append(f"{', '.join(flags)}: ignored without --meshcat")
    return out


def _check_joint_option(value: np.ndarray | None, flag: str, setup: RobotSetup) -> None:
    if value is not None and value.shape != (setup.model.nv,):
        raise InvalidInputError(
            f"{flag}: expected {setup.model.nv} comma-separated joint angles [rad] for "
            f"{setup.name} ({setup.joint_names[0]} .. {setup.joint_names[-1]}), got {value.size}"
        )


def _scenario(args: argparse.Namespace, setup: RobotSetup) -> Scenario:
    _check_joint_option(args.start, "--start", setup)
    _check_joint_option(args.goal, "--goal", setup)
    # angles on the command line (nv), configurations (nq) from here on
    return Scenario.from_setup(
        setup,
        None if args.start is None else setup.configuration(args.start),
        None if args.goal is None else setup.configuration(args.goal),
        goal_noise_px=args.goal_noise,
        noise_px=args.noise,
        seed=args.seed,
    )


def _limit_action(law: str) -> str:
    if law == Law.QP.value:
        return "the qp law relaxes its bounds so that it moves back toward the limits"
    return (
        f"the {law} law clips the joint velocities so that it can only move back toward the limits"
    )


def warn_start_outside_limits(
    setup: RobotSetup,
    scenario: Scenario,
    laws: Sequence[str],
    given: bool = True,
    goal_given: bool | None = None,
) -> None:
    """One warning line per joint of the start outside its limits, saying what the laws do
    (a goal outside them is :func:`check_goal`'s: an error, or a warning when allowed).

    Args:
        given: The start came from ``--start`` (else from the robot file).
        goal_given: Unused (kept for callers of the earlier signature).
    """
    where = "--start" if given else f"start of {setup.name}"
    action = (
        _limit_action(laws[0])
        if len(laws) == 1
        else "every closed-form law clips the joint velocities so that it can only move back "
        "toward the limits"
    )
    for v in limit_violations(setup, scenario.q_start):
        warn(
            f"{where}: joint {v.name} = {v.value:.4g} rad is outside its limits "
            f"[{v.lower:.4g}, {v.upper:.4g}] rad; {action}"
        )


def check_goal(
    args: argparse.Namespace, setup: RobotSetup, q_goal: np.ndarray, rig: Any = None
) -> None:
    """The unreachable-goal rule (:func:`~constrained_servo.setup.reachable.check_goal_reachable`)
    for a command's goal: an error before any output, or warnings with ``--allow-unreachable``."""
    from ..setup.reachable import check_goal_reachable

    given = getattr(args, "goal", None) is not None
    where = "--goal" if given else f"goal of {setup.name}"
    for line in check_goal_reachable(
        setup, q_goal, rig, allow=getattr(args, "allow_unreachable", False), where=where
    ):
        warn(line)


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

    return WorldRun(
        camera_rate_hz=args.camera_rate,
        latency_s=args.latency,
        predict=args.predict,
        rig_file=args.rig,
        fundamental=args.fundamental,
        noise_std=args.sensor_noise,
        seed=args.seed,
        detector=args.detector,
        gate=not args.no_gate,
    )


def world_header(args: argparse.Namespace) -> str:
    """The image-loop line of the run header."""
    latency = f"{args.latency:g} s" if args.latency is not None else "one camera period"
    rig = f"believed rig {args.rig}" if args.rig is not None else "believed rig = true rig"
    return (
        f"world mujoco: camera {args.camera_rate:g} Hz, latency {latency}, "
        f"{'predicted' if args.predict else 'held'} features, {rig}, F from "
        f"{args.fundamental}, sensor noise {args.sensor_noise:g} grey levels, detector "
        f"{args.detector}, gate {'off' if args.no_gate else 'on'}"
    )


def _controller_options(args: argparse.Namespace, qp: Any) -> dict[str, Any]:
    return {
        "jacobian": args.jacobian,
        "posture_gain": args.posture_gain,
        "qp": qp,
        "accelerate": args.accelerate,
    }


def run_header(
    setup: RobotSetup,
    scenario: Scenario,
    law: str,
    steps: int,
    dt: float,
    gain: float,
    jacobian: str,
    world: str = "kinematic",
) -> str:
    """The line printed before a run: robot, law, rig, noise, steps."""
    rig = setup.rig
    baseline = float(np.linalg.norm(rig.left.center - rig.right.center))
    noise = (
        f"goal noise {scenario.goal_noise_px:g} px, measurement noise {scenario.noise_px:g} px"
        if world == "kinematic"
        else "features detected in the rendered images"
    )
    return (
        f"robot {setup.name}; {'laws' if ',' in law else 'law'} {law}; rig: 2 cameras "
        f"{rig.left.width}x{rig.left.height} px, "
        f"baseline {baseline:.3g} m; {noise}; {steps} steps of {dt:g} s, gain {gain:g} 1/s, "
        f"Jacobian {jacobian}"
    )


@contextlib.contextmanager
def one_line_warnings() -> Iterator[None]:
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
        warnings.filterwarnings(
            "ignore", message=r"QP law: joints .* outside their position limits"
        )
        warnings.showwarning = show  # type: ignore[assignment]
        yield


def _target_kwargs(choice: TargetChoice | None) -> dict[str, Any]:
    """The target keywords of :func:`run_in_world`."""
    if choice is None:
        return {}
    return {
        "target": choice.spec,
        "motion": choice.motion,
        "target_goal": choice.mode,
        "feedforward": choice.feedforward,
    }


# -- run ------------------------------------------------------------------------------
def cmd_run(args: argparse.Namespace) -> int:
    """``constrained-servo run``."""
    if args.json is not None:
        check_output_file(args.json, "--json")
    if args.html is not None:
        check_output_file(args.html, "--html")
    if args.target_plot is not None:
        check_output_file(args.target_plot, "--target-plot")
    setup = load_robot(args.robot)
    scenario = _scenario(args, setup)
    _resolve_world_defaults(args)
    choice = parse_target_options(args, setup)  # every spec checked before anything moves
    rig_error = parse_rig_error_option(args)
    if choice is None:  # a goal configuration (a target's goal comes from its tags)
        check_goal(args, setup, scenario.q_goal)
    for line in ignored_options(args, args.parser):
        warn(line)
    gated = args.world == "mujoco" and not args.no_gate and args.fundamental == "rig"
    if rig_error is not None and gated:
        warn(
            "--rig-error: the measurement gate tests the pairs against the believed rig's F, "
            "which the error moves too (1 deg already refuses every pair): add --fundamental "
            "estimated (F from the images) or --no-gate"
        )
    if choice is not None and no_feedforward_ignored(args):
        warn("--no-feedforward: ignored with --target-goal once (its goal has no rate)")
    if choice is not None and args.world == "kinematic" and args.goal_noise:
        warn("--goal-noise: ignored with --target (s* comes from the target's noisy tags)")
    believed = (
        setup if rig_error is None else with_rig(setup, apply_rig_error(setup.rig, rig_error))
    )
    controller = make_controller(
        believed,
        args.law,
        args.gain,
        args.dt,
        args.jacobian,
        args.posture_gain,
        qp_options(args),
        accelerate=args.accelerate,
    )
    print(
        run_header(
            setup,
            scenario,
            args.law,
            args.steps,
            controller.dt,
            controller.gain,
            args.jacobian,
            args.world,
        )
    )
    if args.world == "mujoco":
        print(world_header(args))
    if choice is not None:
        print(target_header(choice, rig_error))
    elif rig_error is not None:
        print(f"believed rig off by {describe_rig_error(rig_error)}; the world's rig is true")
    warn_start_outside_limits(
        setup, scenario, [args.law], args.start is not None, args.goal is not None
    )
    viewer = None
    on_step = None
    on_frame = None
    live = start_live(args, setup, scenario.q_goal)  # before meshcat: a port in use fails first
    if args.meshcat:
        from ..viz import LiveViewer

        viewer = LiveViewer(setup, scenario, zmq_url=args.meshcat_url, dt=controller.dt)
        print(f"meshcat: {viewer.url}", flush=True)
        on_step = viewer.on_step
    if live is not None:
        from ..runtime.live import LiveRun

        stream = LiveRun(live, controller.dt, realtime=viewer is None)
        on_step = _both(on_step, stream.on_step)
        on_frame = stream.on_frame
    try:
        if args.world == "mujoco":
            settings = dataclasses.replace(world_settings(args), rig_error=rig_error)
            trace = run_in_world(
                setup,
                args.law,
                args.steps,
                settings,
                scenario.q_start,
                scenario.q_goal,
                args.gain,
                args.dt,
                _controller_options(args, qp_options(args)),
                progress=sys.stderr.isatty(),
                on_step=on_step,
                on_frame=on_frame,
                **_target_kwargs(choice),
            )
        elif choice is not None:
            trace = run_kinematic_target(
                setup,
                controller,
                args.steps,
                choice.spec,
                choice.motion,
                choice.mode,  # type: ignore[arg-type]
                choice.feedforward,
                scenario.q_start,
                scenario.q_goal,
                args.noise,
                args.seed,
                on_step=on_step,
                rig_error=rig_error,
            )
        else:
            if rig_error is not None:  # the world projects with the true rig
                scenario = dataclasses.replace(scenario, true_rig=setup.rig)
            trace = simulate(scenario, controller, args.steps, on_step=on_step, goal_in_view=True)
        if rig_error is not None:
            trace.extra["rig_error"] = list(rig_error)
        if viewer is not None:
            viewer.finish()
        print(format_table({args.law: trace}))
        if choice is not None:
            err = float(trace.extra["final_target_error_3d_m"])
            print(
                f"final target error {1000 * err:.4g} mm (the control points to their places "
                f"relative to the true target; the table's 3D error is to the robot file's goal)"
            )
        if args.json is not None:
            trace.write_json(args.json)
            print(f"trace written to {args.json}")
        if args.target_plot is not None:
            from ..viz.plots import plot_target_tracks

            plot_target_tracks(trace, setup.rig, args.target_plot)
            print(f"target plot written to {args.target_plot}")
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
        if live is not None:
            live.close()
    return 0


def _both(first: Any, second: Any) -> Any:
    """One on_step callback calling ``first`` (if any) then ``second``."""
    if first is None:
        return second

    def both(k: int, q: Any, out: Any) -> None:
        first(k, q, out)
        second(k, q, out)

    return both


def start_live(args: argparse.Namespace, setup: Any, q_goal: Any) -> Any:
    """The Foxglove live view of ``--live`` (None without it), its URL printed.

    Raises:
        ViewerError: The port is in use (one line, before any motion).
    """
    if not getattr(args, "live", False):
        return None
    from ..robot.kinematics import KinematicState
    from ..runtime.live import LiveView

    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(q_goal)
    s_goal = setup.rig.features(kin.points_world(setup.points_tool), check=False)
    view = LiveView(setup.joint_names, s_goal, setup=setup, port=args.live_port)
    print(f"live view: {view.url} (Foxglove: Open connection, Foxglove WebSocket)", flush=True)
    return view


def cmd_demo(args: argparse.Namespace) -> int:
    """``constrained-servo demo``: every closed-form law on one scenario."""
    out: Path = check_output_dir(args.out, "--out")
    from ..viz.plots import plot_all

    setup = load_robot(args.robot)
    scenario = _scenario(args, setup)
    _resolve_world_defaults(args)
    check_goal(args, setup, scenario.q_goal)
    for line in ignored_options(args, args.parser):
        warn(line)
    laws = [law.value for law in CLOSED_FORM_LAWS]
    controllers = {
        law: make_controller(
            setup,
            law,
            args.gain,
            args.dt,
            args.jacobian,
            args.posture_gain,
            accelerate=args.accelerate,
        )
        for law in laws
    }
    first = controllers[laws[0]]
    print(
        run_header(
            setup,
            scenario,
            ", ".join(laws),
            args.steps,
            first.dt,
            first.gain,
            args.jacobian,
            args.world,
        )
        + "\n"
    )
    if args.world == "mujoco":
        print(world_header(args) + "\n")
    warn_start_outside_limits(setup, scenario, laws, args.start is not None, args.goal is not None)
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    if args.world == "mujoco":
        traces, frames = _demo_in_world(args, setup, scenario, laws, out)
        written += frames
    else:
        traces = {
            law: simulate(scenario, c, args.steps, record_measured=True, goal_in_view=True)
            for law, c in controllers.items()
        }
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


def _demo_in_world(
    args: argparse.Namespace, setup: RobotSetup, scenario: Scenario, laws: Sequence[str], out: Path
) -> tuple[dict[str, Trace], list[Path]]:
    """Every law servoed from the rendered images of one world; frames of the last law."""
    from ..loops.world_run import FrameRecorder, believed_rig, write_frames
    from ..world import MujocoWorld, WorldOptions

    settings = world_settings(args)
    recorder = FrameRecorder()
    traces: dict[str, Trace] = {}
    with MujocoWorld(setup, options=WorldOptions(noise_std=args.sensor_noise, seed=args.seed)) as w:
        for law in laws:
            traces[law] = run_in_world(
                setup,
                law,
                args.steps,
                settings,
                scenario.q_start,
                scenario.q_goal,
                args.gain,
                args.dt,
                _controller_options(args, None),
                world=w,
                progress=sys.stderr.isatty(),
                on_frame=recorder if law == laws[-1] else None,
            )
    rig = believed_rig(setup, args.rig)
    family = setup.tags.family if setup.tags is not None else "tag36h11"
    frames = write_frames(
        recorder,
        rig,
        traces[laws[-1]].goal_features,
        family,
        out,
        fps=args.camera_rate / recorder.every,
        detector=args.detector,
    )
    return traces, frames


# -- screenshot -----------------------------------------------------------------------
def cmd_screenshot(args: argparse.Namespace) -> int:
    """``constrained-servo screenshot HTML --out PNG``: the replay rendered by headless
    Chromium (the positional PNG of earlier versions still works, with a warning)."""
    if args.png is not None and args.out is not None:
        args.parser.error("give the output PNG once: --out PNG (the positional PNG is deprecated)")
    if args.png is not None:
        warn("screenshot HTML PNG is deprecated: use screenshot HTML --out PNG, as every command")
        args.out = args.png
    if args.out is None:
        args.parser.error("the output PNG is required: --out PNG")
    check_output_file(args.out, "--out")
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

    png = screenshot_html(args.html, args.out, width=args.width, height=args.height, at=at)
    print(f"screenshot written to {png}")
    return 0


# -- calibrate ------------------------------------------------------------------------
def cmd_calibrate(args: argparse.Namespace) -> int:
    """``constrained-servo calibrate``: ChArUco views in the simulated world, or a folder of
    your own image pairs -> rig TOML."""
    check_output_file(args.out, "--out")
    from ..setup.calibration import run_calibration, write_rig_toml

    if args.images is not None:
        return _calibrate_images(args)
    for flag in ("--board", "--tool-poses", "--intrinsics"):
        if getattr(args, flag[2:].replace("-", "_")) is not None:
            args.parser.error(f"{flag} needs --images (a folder of your own image pairs)")
    if args.save_images is not None:
        check_output_dir(args.save_images, "--save-images")
    setup = load_robot(args.robot)
    report = run_calibration(
        setup,
        views=args.views,
        seed=args.seed,
        fix_distortion=args.fix_distortion,
        k3=args.k3,
        save_images=args.save_images,
    )
    print(report.table())
    path = write_rig_toml(
        args.out,
        report.calibration,
        report.F_estimated,
        header=f"robot {setup.name}, {args.views} views ({report.views_used} calibrated, "
        f"{report.views_held_out} held out), seed {args.seed}",
    )
    if args.save_images is not None:
        print(
            f"{report.views_used} calibration views written to {args.save_images} (the "
            f"{report.views_held_out} held-out views that measured the calibration are not "
            "saved: calibrating from the folder gives the same rig)"
        )
    print(f"rig written to {path}")
    return 0


def _calibrate_images(args: argparse.Namespace) -> int:
    from ..setup.calibration import write_rig_toml
    from ..setup.calibration_images import calibrate_from_images
    from ..vision.calibration import parse_board_spec

    if args.save_images is not None:
        args.parser.error("--save-images writes the simulated views; it does not go with --images")
    if args.board is None:
        args.parser.error("--images needs --board (e.g. charuco:7x5:0.04:0.03:DICT_4X4_50)")
    board = parse_board_spec(args.board)
    intrinsics = None
    if args.intrinsics is not None:
        from .desk import split_intrinsics

        for flag in ("--fix-distortion", "--k3"):
            if getattr(args, flag[2:].replace("-", "_")):
                args.parser.error(f"{flag} estimates the lens; --intrinsics keeps it fixed")
        intrinsics = split_intrinsics(args.intrinsics)
    report = calibrate_from_images(
        args.images,
        board,
        args.tool_poses,
        fix_distortion=args.fix_distortion,
        k3=args.k3,
        intrinsics=intrinsics,
    )
    print(report.table())
    poses = f", tool poses {args.tool_poses}" if args.tool_poses is not None else ""
    if intrinsics is not None:
        poses += f", intrinsics fixed from {intrinsics[0]} and {intrinsics[1]}"
    path = write_rig_toml(
        args.out,
        report.calibration,
        report.F_estimated,
        header=f"images {args.images}, board {board.text()}{poses}, "
        f"{len(report.views)} views" + ("" if report.hand_eye else "; world frame = left camera"),
    )
    print(f"rig written to {path}")
    return 0


# -- study ----------------------------------------------------------------------------
def cmd_study(args: argparse.Namespace) -> int:
    """``constrained-servo study NAME ...``: forwards to the study's own parser."""
    from ..studies import STUDIES, run_study

    if args.name is None:
        args.parser.error(f"a study NAME is required; valid choices: {', '.join(STUDIES)}")
    return run_study(args.name, args.args)
