"""Command line: ``constrained-servo run | demo | study``."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .exceptions import ConstrainedServoError, InvalidInputError
from .laws import CLOSED_FORM_LAWS, Law
from .robot import RobotSetup, load_robot
from .simulation import Scenario, Trace, make_controller, simulate


def _joint_list(text: str) -> np.ndarray:
    try:
        return np.array([float(x) for x in text.split(",")])
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected comma-separated joint angles, got {text!r}") from e


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--robot", default="panda", help="robot name (robots/NAME.toml) or TOML path")
    p.add_argument("--steps", type=int, default=400, help="control cycles")
    p.add_argument("--dt", type=float, default=None, help="control period [s] (robot file)")
    p.add_argument("--gain", type=float, default=None, help="task gain [1/s] (robot file)")
    p.add_argument("--start", type=_joint_list, default=None, help="start q, comma-separated [rad]")
    p.add_argument("--goal", type=_joint_list, default=None, help="goal q, comma-separated [rad]")
    p.add_argument("--goal-noise", type=float, default=0.0, help="Gaussian noise on s* [px]")
    p.add_argument("--noise", type=float, default=0.0, help="measurement noise on s [px]")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--jacobian", choices=("current", "desired", "estimated"), default="current",
                   help="where the image Jacobian is evaluated")
    p.add_argument("--posture-gain", type=float, default=0.0,
                   help="null-space pull toward the rest posture [1/s] (closed-form laws)")
    p.add_argument("--accelerate", choices=("numpy", "compiled", "auto"), default="auto",
                   help="control step compiled to C where possible (auto, the default), in "
                        "numpy (the reference) or compiled only (CasADi codegen)")


def _add_qp_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("QP law (--law qp)")
    g.add_argument("--backend", default="daqp",
                   help="daqp | qpsolvers[:SOLVER] | osqp | proxsuite | casadi[:PLUGIN] (default daqp)")
    g.add_argument("--objective", choices=("constrained", "stacked"), default="constrained")
    g.add_argument("--secondary", default="",
                   help="comma-separated secondary tasks, e.g. posture,joint-limits")
    g.add_argument("--visibility-margin", type=float, default=None,
                   help="keep points this far inside both images [px]")
    g.add_argument("--priority", choices=("strict", "weighted"), default="strict",
                   help="secondary tasks in the primary task's null space, or weighted")
    g.add_argument("--velocity-scale", type=float, default=1.0,
                   help="fraction of the URDF velocity limits allowed, in (0, 1]")
    g.add_argument("--limit-margin", type=float, default=1e-3,
                   help="distance kept from the joint position limits [rad]")
    g.add_argument("--strict", action="store_true",
                   help="raise on solver failure instead of commanding zero velocity")


def _add_view_options(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("meshcat")
    g.add_argument("--meshcat", action="store_true", help="animate live in meshcat (loopback)")
    g.add_argument("--html", type=Path, default=None, help="write a static HTML replay here")
    g.add_argument("--meshcat-url", default=None,
                   help="connect to a running meshcat-server (loopback), e.g. tcp://127.0.0.1:6000")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``constrained-servo`` command."""
    parser = argparse.ArgumentParser(
        prog="constrained-servo",
        description="Epipolar-constrained stereo visual servoing of URDF arms.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="servo one robot under one law, optionally write a JSON trace")
    _add_run_options(run)
    run.add_argument("--law", default="constrained", choices=[x.value for x in Law])
    run.add_argument("--json", type=Path, default=None, help="write the trace as JSON here")
    _add_qp_options(run)
    _add_view_options(run)

    demo = sub.add_parser("demo", help="compare the laws on the Panda: table and plots")
    _add_run_options(demo)
    demo.set_defaults(goal_noise=1.0, noise=0.1)
    demo.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder")
    demo.add_argument("--no-html", action="store_true", help="skip the meshcat HTML replay")

    shot = sub.add_parser("screenshot", help="render a replay HTML to a PNG in headless Chromium")
    shot.add_argument("html", type=Path, help="the replay HTML (from run --html or demo)")
    shot.add_argument("png", type=Path, help="output PNG")
    shot.add_argument("--width", type=int, default=1280, help="window width [px]")
    shot.add_argument("--height", type=int, default=800, help="window height [px]")
    shot.add_argument("--at", default="end", help="replay time [s] to show, or 'end'")

    cal = sub.add_parser("calibrate", help="calibrate the stereo rig from rendered ChArUco views")
    cal.add_argument("--robot", default="panda", help="robot name or TOML path")
    cal.add_argument("--out", type=Path, required=True, help="write the calibrated rig (TOML) here")
    cal.add_argument("--views", type=int, default=20, help="arm poses showing the board")
    cal.add_argument("--seed", type=int, default=0, help="seed of the poses and the sensor noise")

    study = sub.add_parser("study", help="run a study (see --help of each)", add_help=False)
    study.add_argument("name", nargs="?", default=None)
    study.add_argument("args", nargs=argparse.REMAINDER)
    return parser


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


def _scenario(args: argparse.Namespace, setup: RobotSetup) -> Scenario:
    return Scenario.from_setup(
        setup, args.start, args.goal, goal_noise_px=args.goal_noise, noise_px=args.noise,
        seed=args.seed,
    )


def cmd_run(args: argparse.Namespace) -> int:
    """``constrained-servo run``."""
    setup = load_robot(args.robot)
    scenario = _scenario(args, setup)
    controller = make_controller(
        setup, args.law, args.gain, args.dt, args.jacobian, args.posture_gain, qp_options(args),
        accelerate=args.accelerate,
    )
    on_step = None
    viewer = None
    if args.meshcat:
        from .viz import LiveViewer

        viewer = LiveViewer(setup, scenario, zmq_url=args.meshcat_url, dt=args.dt)
        print(f"meshcat: {viewer.url}")
        on_step = viewer.on_step
    try:
        trace = simulate(scenario, controller, args.steps, on_step=on_step)
        if viewer is not None:
            viewer.finish()
            viewer.hold()
    finally:
        if viewer is not None:
            viewer.close()
    print(_table({args.law: trace}))
    if args.json is not None:
        trace.write_json(args.json)
        print(f"trace written to {args.json}")
    if args.html is not None:
        from .viz import write_replay_html

        write_replay_html(setup, {args.law: trace}, args.html)
        print(f"replay written to {args.html}")
    return 0


def comparison_rows(traces: dict[str, Trace]) -> list[dict[str, Any]]:
    """One row of comparison measures per law."""
    rows = []
    for name, tr in traces.items():
        rows.append({
            "law": name,
            "iterations": tr.iterations_to_converge,
            "converged": tr.converged,
            "final 3D error [mm]": 1e3 * tr.final_error_3d_m,
            "final pixel error [px]": tr.final_error_px,
            "path straightness": tr.path_straightness,
        })
    return rows


def _table(traces: dict[str, Trace]) -> str:
    rows = comparison_rows(traces)
    head = list(rows[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in r.values()]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cmd_demo(args: argparse.Namespace) -> int:
    """``constrained-servo demo``: every closed-form law (and the QP law) on one scenario."""
    from .plots import plot_all

    setup = load_robot(args.robot)
    scenario = _scenario(args, setup)
    laws = [law.value for law in CLOSED_FORM_LAWS]
    traces: dict[str, Trace] = {}
    for law in laws:
        controller = make_controller(
            setup, law, args.gain, args.dt, args.jacobian, args.posture_gain,
            accelerate=args.accelerate,
        )
        traces[law] = simulate(scenario, controller, args.steps)
    table = _table(traces)
    print(f"robot {setup.name}: goal noise {scenario.goal_noise_px} px, "
          f"measurement noise {scenario.noise_px} px, {args.steps} steps of {traces[laws[0]].dt} s\n")
    print(table)
    out: Path = args.out
    figures = plot_all(traces, setup.rig, out)
    (out / "comparison.md").write_text(table + "\n")
    for law, tr in traces.items():
        tr.write_json(out / f"trace_{law}.json")
    if not args.no_html:
        try:
            from .viz import write_replay_html
        except ImportError:
            pass
        else:
            html = write_replay_html(setup, traces, out / "replay.html")
            figures = [*figures, html]
    print(f"\noutput folder: {out.resolve()}")
    for f in figures:
        print(f"  {f}")
    return 0


def cmd_screenshot(args: argparse.Namespace) -> int:
    """``constrained-servo screenshot HTML PNG``: the replay rendered by headless Chromium."""
    from .viz import screenshot_html

    at = args.at if args.at == "end" else float(args.at)
    png = screenshot_html(args.html, args.png, width=args.width, height=args.height, at=at)
    print(f"screenshot written to {png}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    """``constrained-servo calibrate``: ChArUco views in the simulated world -> rig TOML."""
    from .calibration import run_calibration, write_rig_toml

    setup = load_robot(args.robot)
    report = run_calibration(setup, views=args.views, seed=args.seed)
    print(report.table())
    path = write_rig_toml(args.out, report.calibration, report.F_estimated,
                          header=f"robot {setup.name}, {args.views} views, seed {args.seed}")
    print(f"rig written to {path}")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    """``constrained-servo study NAME ...``: forwards to the study's own parser."""
    from .studies import run_study

    return run_study(args.name, args.args)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``constrained-servo`` console script."""
    args = build_parser().parse_args(argv)
    try:
        if args.command == "run":
            return cmd_run(args)
        if args.command == "demo":
            return cmd_demo(args)
        if args.command == "screenshot":
            return cmd_screenshot(args)
        if args.command == "calibrate":
            return cmd_calibrate(args)
        return cmd_study(args)
    except (ConstrainedServoError, InvalidInputError, ValueError) as e:
        print(f"constrained-servo: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
