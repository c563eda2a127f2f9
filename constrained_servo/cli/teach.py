"""``constrained-servo teach``: record the tool's placement relative to a target by showing.

The tool stands at the robot file's goal configuration in the kinematic world (exact
projections plus ``--noise``); both cameras see the tool's control points and the target's
tags; the tool's pose (triangulation and a rigid fit of its features) relative to the
target's pose (:class:`~constrained_servo.vision.target.TargetEstimator`), both as the rig
sees them, averaged over ``--frames`` frames, is written to a taught goal file
(:mod:`constrained_servo.robot.taught`) that a target's ``taught = "goal.toml"`` names.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from .._paths import check_output_file
from ..exceptions import InvalidInputError
from .target import parse_target_options


def add_teach_parser(sub: Any) -> argparse.ArgumentParser:
    """``constrained-servo teach --robot R [--target FILE] --out goal.toml``."""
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
        help="place the target here instead (world frame [m], rotation vector [rad])",
    )
    p.add_argument("--out", type=Path, required=True, help="the taught goal file to write")
    p.add_argument("--noise", type=float, default=0.0, help="feature noise [px] (default 0)")
    p.add_argument("--frames", type=int, default=10, help="frames averaged (default 10)")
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
    from ..geometry.target_goal import taught_tool_in_target
    from ..robot import load_robot
    from ..robot.taught import rig_digest, write_taught_goal
    from ..vision.target import TargetEstimator
    from ..world.kinematic import KinematicWorld

    if not (np.isfinite(args.noise) and args.noise >= 0):
        raise InvalidInputError(f"--noise must be finite and >= 0 [px], got {args.noise}")
    if args.frames < 1:
        raise InvalidInputError(f"--frames must be >= 1, got {args.frames}")
    out = check_output_file(args.out, "--out")
    setup = load_robot(args.robot)
    args.target_goal, args.no_feedforward = "live", False
    spec = parse_target_options(args, setup)
    assert spec is not None
    target = spec.spec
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
    T = _mean_pose(placements)
    write_taught_goal(
        out,
        setup.name,
        setup.rig,
        target.ids,
        T,
        f"kinematic world, {setup.name}'s goal configuration, {args.frames} frames, "
        f"noise {args.noise:g} px",
    )
    print(
        f"taught goal written to {out}: robot {setup.name}, rig {rig_digest(setup.rig)}, "
        f'target ids {list(target.ids)}; name it with taught = "{out.name}" in a [target]'
    )
    return 0
