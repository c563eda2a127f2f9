"""``constrained-servo serve`` (the wall-clock runtime) and ``constrained-servo replay LOG``."""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from .._paths import check_output_file
from ..controller.law_steps import ACCELERATIONS
from ..exceptions import InvalidInputError, OutputPathError, UnknownNameError, VisibilityError
from ..laws.reference import Law
from .target import parse_rig_error_option, parse_target_options, target_header

#: Simulated worlds ``serve --world`` runs in.
SERVE_WORLDS = ("mujoco-realtime",)
#: Where ``serve --detection`` runs the tag tracker.
DETECTION_MODES = ("process", "thread")
#: Camera kinds of ``serve --camera KIND:SPEC``.
CAMERA_KINDS = ("opencv",)
#: Exit status of a ``serve`` whose log could not be written (e.g. a full disk): the arm was
#: stopped ('stopped-log-failed'), the summary printed, the bag keeps what was written. Not 2,
#: which means refused before any motion.
LOG_FAILED_EXIT = 3


def add_serve_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo serve``."""
    from .common import DEFAULT_DETECTOR, DEFAULT_GAIN, DETECTORS, GAIN_HELP
    from .options import HelpFormatter, add_allow_unreachable, joint_list, nonnegative, positive

    p = sub.add_parser(
        "serve",
        help="servo in wall-clock time: simulated world, or your cameras and robot",
        description="Servo in wall-clock time: a detection thread, control at a fixed rate, "
        "the feature-age, skew and camera-fault stops.\n\n"
        "  serve --world mujoco-realtime --seconds 5\n"
        "  serve --camera opencv:0,1 --robot-driver my_arm:Arm\n\n"
        "Ctrl-C stops the arm (zero velocity), prints the summary and exits 0; a --log "
        "that cannot be written (a full disk) stops the arm (status stopped-log-failed), "
        "keeps what was written and exits 3. Drivers: docs/runtime.md.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--robot", default="panda", help="robot name (robots/NAME.toml) or TOML path")
    p.add_argument(
        "--world",
        choices=SERVE_WORLDS,
        default=None,
        help="simulated world (MuJoCo physics and rendering in wall-clock time)",
    )
    p.add_argument(
        "--camera",
        default=None,
        help="opencv:LEFT,RIGHT: two cv2.VideoCapture sources (device indices, video "
        "files played at their frame rate, or URLs)",
    )
    p.add_argument(
        "--camera-driver",
        default=None,
        metavar="MODULE:CLASS",
        help="your StereoCamera class, constructed with the robot setup",
    )
    p.add_argument(
        "--robot-driver",
        default=None,
        metavar="MODULE:CLASS",
        help="your Robot class, constructed with the robot setup",
    )
    p.add_argument(
        "--goal-images",
        default=None,
        metavar="LEFT,RIGHT",
        help="goal image files (real cameras; default: the believed rig's projection "
        "of the control points at the robot file's goal)",
    )
    p.add_argument(
        "--seconds", type=positive, default=None, help="run this long [s] (default: until Ctrl-C)"
    )
    p.add_argument(
        "--law", default="constrained", choices=[x.value for x in Law], help="control law"
    )
    p.add_argument("--gain", type=positive, default=DEFAULT_GAIN, help=GAIN_HELP)
    p.add_argument("--rate", type=positive, default=250.0, help="control rate [Hz]")
    p.add_argument(
        "--camera-rate",
        type=positive,
        default=None,
        help="camera frame rate [Hz] (default: 30; a video file's own rate)",
    )
    p.add_argument(
        "--latency",
        type=nonnegative,
        default=None,
        help="simulated cameras: transport latency [s] (default 0.005); real cameras: "
        "expected capture-to-features delay [s] (default one camera period)",
    )
    p.add_argument(
        "--max-feature-age",
        type=positive,
        default=None,
        help="oldest features obeyed [s] (default 3 camera periods + the latency)",
    )
    p.add_argument(
        "--max-skew",
        type=positive,
        default=None,
        help="largest |t_left - t_right| of a usable pair [s] (default half a period)",
    )
    p.add_argument(
        "--no-predict",
        action="store_true",
        help="do not advance the features by the commanded motion since capture",
    )
    p.add_argument(
        "--rig",
        type=Path,
        default=None,
        help="the rig the controller believes (TOML from 'calibrate'; default the robot file's)",
    )
    p.add_argument(
        "--detector",
        choices=DETECTORS,
        default=DEFAULT_DETECTOR,
        help="tag detector (the same default as run's)",
    )
    p.add_argument(
        "--accelerate",
        choices=ACCELERATIONS,
        default="auto",
        help="control step compiled to C where possible (auto), numpy or compiled",
    )
    p.add_argument(
        "--detection",
        choices=DETECTION_MODES,
        default="process",
        help="run the tag tracker in a process of its own (off the control loop's "
        "interpreter lock) or in the detection thread",
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=None,
        metavar="N",
        help="SCHED_FIFO priority 1-99 of the control thread (needs root or "
        "CAP_SYS_NICE; refused, the normal scheduler and a note in the summary)",
    )
    p.add_argument(
        "--log",
        type=Path,
        default=None,
        help="record the run as a ROS 2 bag (MCAP) in this new folder",
    )
    p.add_argument("--json", type=Path, default=None, help="write the summary as JSON here")
    from .options import add_live_options

    dry = p.add_argument_group("cameras without an arm")
    dry.add_argument(
        "--dry-run",
        "--no-robot",
        dest="dry_run",
        action="store_true",
        help="with --camera or --camera-driver and no --robot-driver: detect, compute the "
        "command the law would send and the gate's verdict, print them about twice a second "
        "(and log them with --log); nothing is commanded, a stand-in robot holds --start",
    )
    dry.add_argument(
        "--start",
        type=joint_list,
        default=None,
        metavar="Q",
        help="with --dry-run: the configuration the stand-in robot holds, comma-separated "
        "[rad] (default: the robot file's start)",
    )
    add_allow_unreachable(p)
    from .target import add_target_options

    add_target_options(p, moving=False)
    add_live_options(p)
    p.set_defaults(func=cmd_serve, parser=p)
    return p


def add_replay_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo replay LOG``."""
    from .options import HelpFormatter

    p = sub.add_parser(
        "replay",
        help="rerun tracker and controller on a 'serve --log' bag, compare commands",
        description="Rerun the tag tracker on the logged images and the controller on the "
        "logged encoders and clock; compare the recomputed commands with the "
        "recorded ones (identical for the recorded settings) and plot both.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("log", type=Path, metavar="LOG", help="the bag folder 'serve --log' wrote")
    p.add_argument(
        "--law",
        default=None,
        choices=[x.value for x in Law],
        help="replay under another law (default: the recorded one)",
    )
    p.add_argument(
        "--robot",
        type=Path,
        default=None,
        metavar="FILE",
        help="replay against this robot file (default: the copy embedded in the log)",
    )
    p.add_argument(
        "--rig",
        type=Path,
        default=None,
        metavar="FILE",
        help="replay against this rig file, e.g. a new calibration (default: the log's)",
    )
    p.add_argument(
        "--plot",
        type=Path,
        default=None,
        help="write the comparison plot (PNG) here (default: LOG_replay.png beside the bag)",
    )
    p.set_defaults(func=cmd_replay, parser=p)
    return p


def _pair(text: str, flag: str) -> tuple[str, str]:
    parts = text.split(",")
    if len(parts) != 2 or not all(x.strip() for x in parts):
        raise InvalidInputError(f"{flag}: expected LEFT,RIGHT, got {text!r}")
    return parts[0].strip(), parts[1].strip()


def parse_camera_spec(text: str, flag: str = "--camera") -> tuple[str, str]:
    """``opencv:LEFT,RIGHT`` -> (LEFT, RIGHT).

    Raises:
        UnknownNameError: another camera kind; InvalidInputError: not two sources.
    """
    kind, sep, spec = text.partition(":")
    if not sep or kind not in CAMERA_KINDS:
        raise UnknownNameError(
            f"{flag}: unknown camera {text!r}; valid choices: "
            + ", ".join(f"{k}:LEFT,RIGHT" for k in CAMERA_KINDS)
        )
    return _pair(spec, flag)


def _goal_from_rig(setup: Any) -> np.ndarray:
    from ..robot.kinematics import KinematicState

    kin = KinematicState(setup.model, setup.tool_frame)
    kin.update(setup.q_goal)
    return setup.rig.features(kin.points_world(setup.points_tool))


def _check_goal(valid: np.ndarray, what: str) -> None:
    if not np.all(valid):
        raise VisibilityError(
            f"{what} do not show every tag in both cameras (missing points "
            f"{np.flatnonzero(~valid).tolist()})"
        )


def cmd_serve(args: argparse.Namespace) -> int:
    """``constrained-servo serve``: everything that can fail is checked before any motion."""
    try:
        return _serve(args)
    except KeyboardInterrupt:  # Ctrl-C outside the loop (inside it, run() handles it)
        print(
            "interrupted (Ctrl-C) outside the servo loop: nothing was commanded before it, "
            "and the loop stops the arm when it ends"
        )
        return 0


def _serve(args: argparse.Namespace) -> int:
    from ..loops.image_loop import Measurement
    from ..loops.simulation import make_controller
    from ..loops.world_run import believed_rig, with_rig
    from ..robot.setup import load_robot
    from ..runtime import MujocoRealtime, OpenCVStereoCamera, ServoRunner
    from ..runtime.drivers import check_reading, load_driver, load_driver_class
    from ..runtime.mujoco_realtime import DEFAULT_LATENCY_S
    from ..runtime.opencv_camera import read_image_pair

    if args.json is not None:
        check_output_file(args.json, "--json")
    if args.log is not None and args.log.exists():
        raise OutputPathError(f"--log: {args.log} exists; a bag is written to a new folder")
    if args.world is not None and args.world not in SERVE_WORLDS:
        raise UnknownNameError(
            f"--world: unknown world {args.world!r}; valid choices: {', '.join(SERVE_WORLDS)}"
        )
    hardware = [
        f
        for f, v in (
            ("--camera", args.camera),
            ("--camera-driver", args.camera_driver),
            ("--robot-driver", args.robot_driver),
        )
        if v is not None
    ]
    if args.world is not None and hardware:
        raise InvalidInputError(
            f"{', '.join(hardware)}: not with --world {args.world} (the "
            "simulated world is both camera and robot)"
        )
    if args.dry_run:
        if args.world is not None:
            raise InvalidInputError(
                f"--dry-run: not with --world {args.world} (a dry run checks real cameras; the "
                "simulated world has no arm to spare)"
            )
        if args.robot_driver is not None:
            raise InvalidInputError(
                "--dry-run commands nothing: not with --robot-driver (a stand-in robot holds "
                "--start)"
            )
        if (args.camera is None) == (args.camera_driver is None):
            raise InvalidInputError(
                "--dry-run needs one of --camera opencv:LEFT,RIGHT / --camera-driver MODULE:CLASS"
            )
    elif args.start is not None:
        raise InvalidInputError("--start goes with --dry-run (a real robot reports its own q)")
    elif args.world is None and (
        args.robot_driver is None or (args.camera is None) == (args.camera_driver is None)
    ):
        raise InvalidInputError(
            "serve needs --world mujoco-realtime, or one of --camera opencv:LEFT,RIGHT / "
            "--camera-driver MODULE:CLASS together with --robot-driver MODULE:CLASS (or "
            "--dry-run: the cameras without an arm)"
        )
    camera_spec = None if args.camera is None else parse_camera_spec(args.camera)
    goal_images = None if args.goal_images is None else _pair(args.goal_images, "--goal-images")
    if args.rig is not None and not args.rig.is_file():
        raise InvalidInputError(f"--rig: no such file: {args.rig}")
    setup = load_robot(args.robot)
    choice = parse_target_options(args, setup)  # every target spec checked first
    rig_error = parse_rig_error_option(args)
    believed = with_rig(setup, believed_rig(setup, args.rig, rig_error))
    q_held = setup.q_start
    if args.start is not None:
        if args.start.shape != (setup.model.nq,):
            raise InvalidInputError(
                f"--start: expected {setup.model.nq} comma-separated joint angles [rad] for "
                f"{setup.name}, got {args.start.size}"
            )
        q_held = args.start
    if goal_images is None and choice is None:  # the robot file's goal configuration
        from .commands import check_goal

        check_goal(args, setup, setup.q_goal, setup.rig if args.world else believed.rig)
    controller = make_controller(
        believed, args.law, args.gain, 1.0 / args.rate, accelerate=args.accelerate
    )
    target = None if choice is None else choice.spec
    source = None
    if choice is not None:
        from ..servo import TargetGoalSource
        from ..servo.target import fit_bound

        source = TargetGoalSource(
            choice.spec,
            controller.rig,
            setup.points_tool,
            mode=choice.mode,  # type: ignore[arg-type]
            feedforward=choice.feedforward,
            max_rms_m=fit_bound(rig_error),
        )
    make_measure = functools.partial(
        Measurement,
        setup,
        args.detector,
        target_ids=() if target is None else target.ids,
        target_family=None if target is None else target.family,
    )
    measure = make_measure()
    live = None
    if args.live:  # before any device: a port in use fails first
        from ..runtime.live import LiveView

        goal = _goal_from_rig(believed)  # the served goal replaces it below
        live = LiveView(
            setup.joint_names, goal, setup=setup, rig=controller.rig, port=args.live_port
        )

    sim = None
    worker = None
    started = False
    camera: Any = None
    robot: Any = None
    truth = None
    try:
        if args.detection == "process":
            # before any device (a worker that cannot start fails first); a fresh tracker, as
            # measure is after its reset()
            from ..runtime.detection_process import ProcessMeasure

            rig = controller.rig
            worker = ProcessMeasure(
                make_measure,
                ((rig.left.width, rig.left.height), (rig.right.width, rig.right.height)),
            )
        if args.world is not None:
            camera_rate = 30.0 if args.camera_rate is None else args.camera_rate
            transport = DEFAULT_LATENCY_S if args.latency is None else args.latency
            sim = MujocoRealtime(
                setup, camera_rate_hz=camera_rate, latency_s=transport, target=target
            )
            if source is None:
                s_goal, valid = measure(sim.render_at(setup.q_goal))
                _check_goal(valid, "the goal images rendered at the robot file's goal")
                goal_points = sim.points_world()
            else:
                _check_target_seen(source, measure, sim.render_at(setup.q_start))
                s_goal = None
                goal_points = _target_goal_points(source)
            sim.reset(setup.q_start)
            measure.reset()
            camera, robot = sim.camera, sim.robot
            # expected capture-to-features delay: transport, rendering and detection
            latency = transport + 2.0 / camera_rate

            def truth() -> float:
                return float(np.linalg.norm(sim.points_world() - goal_points, axis=1).mean())
        else:
            # every check that needs no device first, the robot last: nothing that can still
            # fail comes after it is connected
            if not args.dry_run:
                load_driver_class(args.robot_driver, "robot")
            if source is not None:
                if goal_images is not None:
                    raise InvalidInputError(
                        "--goal-images: not with --target (the goal comes from the target)"
                    )
                s_goal = None
            elif goal_images is not None:
                left, right = read_image_pair(*goal_images)
                s_goal, valid = measure(_GoalFrame(left, right))
                _check_goal(valid, "the goal images")
                measure.reset()
            else:
                s_goal = _goal_from_rig(believed)
            if camera_spec is not None:
                camera = OpenCVStereoCamera(*camera_spec)
                camera_rate = camera.fps if args.camera_rate is None else args.camera_rate
            else:
                camera = load_driver(args.camera_driver, "camera", setup)
                camera_rate = 30.0 if args.camera_rate is None else args.camera_rate
            latency = args.latency
            if args.dry_run:
                from ..runtime.dry_run import HeldRobot

                robot = HeldRobot(q_held)
            else:
                robot = load_driver(args.robot_driver, "robot", setup)
                check_reading(robot, args.robot_driver, setup.model.nq)
        recorder = None
        runner = ServoRunner(
            controller,
            camera,
            robot,
            s_goal,
            measure=measure if worker is None else worker,
            camera_rate_hz=camera_rate,
            latency_s=latency,
            max_feature_age=args.max_feature_age,
            max_skew_s=args.max_skew,
            predict=not (args.no_predict or args.dry_run),  # a held arm: no motion to predict
            truth=truth,
            realtime_priority=args.rt_priority,
            goal_source=source,
        )
        if args.log is not None:
            from ..runtime.log import BagRecorder, embedded_files

            recorder = BagRecorder(
                args.log,
                setup.joint_names,
                runner.s_goal,
                {
                    # a robot file by absolute path, so that a replay elsewhere finds it
                    "robot": str(Path(args.robot).resolve())
                    if Path(args.robot).is_file()
                    else str(args.robot),
                    "law": args.law,
                    "gain": controller.gain,
                    "dt": controller.dt,
                    "accelerate": args.accelerate,
                    "camera_rate_hz": camera_rate,
                    "latency_s": runner.latency_s,
                    "max_feature_age": runner.max_feature_age,
                    "max_skew_s": runner.monitor.max_skew_s,
                    "predict": runner.predict,
                    "detector": args.detector,
                    # a target's tags, which the tracker detects in the same call
                    "target_ids": [] if target is None else [int(i) for i in target.ids],
                    "target_family": None if target is None else target.family,
                    "goal": "fixed" if choice is None else f"target ({choice.mode})",
                    "rig_file": None if args.rig is None else str(args.rig.resolve()),
                    "source": args.world or args.camera or args.camera_driver,
                    # the files themselves, so that a replay runs anywhere
                    "embedded": embedded_files(args.robot, args.rig, setup.urdf_path),
                },
                setup=setup,
                rig=controller.rig,
            )
            runner.recorder = recorder
        if live is not None:
            from ..runtime.live import RecorderTee

            if s_goal is not None:  # a target's goal changes every frame: the cycle has it
                live.s_goal = np.asarray(s_goal, float).reshape(-1)
            runner.recorder = RecorderTee(recorder, live)
            print(
                f"live view: {live.url} (Foxglove: Open connection, Foxglove WebSocket; "
                f"{live.app_url()})",
                flush=True,
            )
        source = args.world or args.camera or args.camera_driver
        reporter = None
        if args.dry_run:
            from ..runtime.dry_run import DryRunReporter, hold_still

            ids = tuple(setup.tags.ids) if setup.tags is not None else tuple(range(controller.m))
            reporter = DryRunReporter(runner, robot, controller.rig, ids)
            hold_still(runner)
        print(
            (
                "serve (dry run: nothing is commanded, the stand-in robot holds q): "
                if reporter
                else "serve: "
            )
            + f"robot {setup.name}, law {args.law}, gain {controller.gain:g} 1/s, "
            f"control {args.rate:g} Hz, camera {camera_rate:g} Hz ({source}), max feature age "
            f"{runner.max_feature_age:.3f} s, "
            + (f"{args.seconds:g} s" if args.seconds else "until Ctrl-C"),
            flush=True,
        )
        if choice is not None:
            print(target_header(choice, rig_error), flush=True)
        started = True  # from here on, run() stops the robot and the camera itself
        if reporter is not None:
            reporter.start()
        try:
            summary = runner.run(args.seconds)
        finally:
            if reporter is not None:
                reporter.stop()
            if recorder is not None:
                recorder.close(check=False)  # a failure: one line and LOG_FAILED_EXIT below
        if sim is not None:
            summary.extra.update(
                physics_max_lag_s=sim.max_lag_s, missed_captures=sim.missed_captures
            )
        if live is not None:
            summary.extra.update(live_dropped=live.dropped)
    finally:
        if not started:  # a failure after a device was opened: release it, hold the arm
            for device in (robot, camera):
                if device is not None and sim is None:
                    with contextlib.suppress(Exception):
                        device.stop()
        if sim is not None:
            sim.close()
        if worker is not None:
            worker.close()
        if live is not None:
            live.close()
            if live.dropped or live.error is not None:
                summary_note = f"live view: {live.dropped} frames or cycles not sent" + (
                    "" if live.error is None else f"; it failed: {live.error}"
                )
                print(summary_note)
    if summary.interrupted:
        print(
            "interrupted (Ctrl-C): "
            + ("end of the dry run" if args.dry_run else "the arm was stopped")
        )
    print(summary.table())
    advice = summary.advice()
    if advice is not None:
        print(advice)
    if args.dry_run:
        held = robot
        print(
            f"dry run: nothing was commanded; the law computed {held.commands} commands "
            f"(largest |qdot| {held.largest_speed:.4f} rad/s) for the held configuration"
        )
    log_failed = None if recorder is None else recorder.failure_message()
    if args.log is not None and recorder is not None and log_failed is None:
        counts = recorder.counts
        print(
            f"log written to {args.log} ({counts['/servo/cycle']} cycles, "
            f"{counts['/camera/left/image_raw']} stereo pairs)"
        )
    if args.json is not None:
        data = summary.to_dict()
        data.update(robot=setup.name, law=args.law, source=source, dry_run=bool(args.dry_run))
        data.update(log_failed=log_failed)
        args.json.write_text(json.dumps(data, indent=2, default=float) + "\n")
        print(f"summary written to {args.json}")
    if log_failed is not None:
        from .common import PROG

        stopped = (
            "the arm was stopped (status stopped-log-failed)"
            if summary.log_error is not None
            else "after the run had ended"
        )
        print(f"{PROG}: error: {log_failed}; {stopped}", file=sys.stderr, flush=True)
        return LOG_FAILED_EXIT
    return 0


def _check_target_seen(source: Any, measure: Any, frame: Any) -> None:
    """Raise unless the target gives a pose in ``frame`` (the start), before any motion."""
    from ..servo import frame_target_tags

    measure(frame)
    tags = frame_target_tags(frame, measure)
    pose = None if tags is None else source.estimator(tags[0], tags[1])
    if pose is None or not pose.seen:
        ids = set(source.spec.ids)
        seen = [sorted(ids & set(tags[c])) if tags is not None else [] for c in (0, 1)]
        raise VisibilityError(
            f"{source.spec.source or 'the target'}: the cameras do not see the target at the "
            f"start (left camera sees its tags {seen[0]}, right {seen[1]}; a pose needs at "
            "least three in both images)"
        )


def _target_goal_points(source: Any) -> np.ndarray:
    """Where the control points belong relative to the (static) target [m]."""
    from ..geometry.target_goal import goal_points

    goal = source.goal
    return goal_points(source.spec.world_T_target, goal.tool_in_target, goal.points_tool)


class _GoalFrame:
    """A stereo frame of goal images for the tracker."""

    def __init__(self, left: Any, right: Any) -> None:
        self.left, self.right = left, right


def cmd_replay(args: argparse.Namespace) -> int:
    """``constrained-servo replay LOG [--robot FILE] [--rig FILE]``."""
    from ..runtime.log import plot_replay, read_log, replay
    from .common import warn

    for flag, f in (("--robot", args.robot), ("--rig", args.rig)):
        if f is not None and not f.is_file():
            raise InvalidInputError(f"{flag}: no such file: {f}")
    run = read_log(args.log)
    plot = args.plot if args.plot is not None else args.log.with_name(args.log.name + "_replay.png")
    check_output_file(plot, "--plot")
    result = replay(run, law=args.law, robot=args.robot, rig=args.rig)
    for line in result.warnings:
        warn(line)
    plot_replay(result, plot)
    n = len(result.now)
    print(
        f"replay of {args.log}: {n} cycles, {len(run.frames)} stereo pairs; law "
        f"{result.law} (recorded {result.recorded_law}); robot {result.files['robot']}, "
        f"rig {result.files['rig']}"
    )
    print(f"| commands identical | {'yes' if result.identical else 'no'} |")
    print(f"| max abs difference [rad/s] | {result.max_abs_diff:.3g} |")
    print(f"| RMS difference [rad/s] | {result.rms_diff:.3g} |")
    print(f"| statuses equal | {result.statuses_equal} of {n} |")
    print(f"| max feature difference [px] | {result.features_max_diff_px:.3g} |")
    print(f"plot written to {plot}")
    return 0
