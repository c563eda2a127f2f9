"""The command line's target and rig-error options: ``--target [FILE]``, ``--target-pose``,
``--target-motion``, ``--target-goal``, ``--no-feedforward`` and ``--rig-error``.

Every spec is parsed before anything moves; a bad one is one line naming the option or the
file (the project's errors, exit status 2)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

from ..exceptions import InvalidInputError, RobotConfigError
from ..geometry.perturb import RIG_ERROR_FORM, RigError, parse_rig_error
from ..geometry.target_goal import GOAL_MODES
from ..robot.setup import RobotSetup
from ..robot.target import (
    MOTION_FORMS,
    TargetMotion,
    TargetSpec,
    load_target,
    parse_motion,
    parse_pose,
)

#: Options that need ``--target``: (dest, flag).
TARGET_FLAGS = (
    ("target_pose", "--target-pose"),
    ("target_motion", "--target-motion"),
    ("target_goal", "--target-goal"),
    ("no_feedforward", "--no-feedforward"),
    ("target_plot", "--target-plot"),
)


def add_target_options(p: argparse.ArgumentParser, moving: bool = True) -> None:
    """The target options (``moving``: ``--target-motion`` too) and ``--rig-error``."""
    g = p.add_argument_group("servo to a target the cameras see")
    g.add_argument(
        "--target",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help="servo the tool to its placement relative to a tagged target: the [target] of "
        "FILE, or without FILE the robot file's (s* from the target's tags in every frame)",
    )
    g.add_argument(
        "--target-pose",
        default=None,
        metavar="X,Y,Z,RX,RY,RZ",
        help="place the target here instead (world frame [m], rotation vector [rad])",
    )
    if moving:
        g.add_argument(
            "--target-motion",
            default=None,
            metavar="SPEC",
            help=f"move the target during the run: {MOTION_FORMS}",
        )
    g.add_argument(
        "--target-goal",
        choices=GOAL_MODES,
        default="live",
        help="s* recomputed from every frame (live) or from the first, then fixed (once)",
    )
    g.add_argument(
        "--no-feedforward",
        action="store_true",
        help="do not feed the goal's image velocity forward (live goals)",
    )
    if moving:
        g.add_argument(
            "--target-plot",
            type=Path,
            default=None,
            metavar="PNG",
            help="with --target: plot the target's and the tool's tracks in 3-D and in both "
            "images here",
        )
    p.add_argument(
        "--rig-error",
        default=None,
        metavar="ROT_DEG,TRANS_MM[,SEED]",
        help="perturb the rig the controller believes: each camera turned by ROT_DEG about "
        "a random axis and moved by TRANS_MM in a random direction (the world's cameras stay "
        f"true); {RIG_ERROR_FORM}",
    )


class TargetChoice(NamedTuple):
    """The target of a command line, parsed."""

    spec: TargetSpec
    """The target, placed (``--target-pose``), its ``source`` naming where it came from."""
    motion: TargetMotion | None
    """Its motion (None: it stays)."""
    mode: str
    """``"live"`` or ``"once"``."""
    feedforward: bool
    """Feed the goal's rate forward."""


def _given(args: argparse.Namespace, dest: str) -> bool:
    value = getattr(args, dest, None)
    return value not in (None, False, "live")


def parse_target_options(args: argparse.Namespace, setup: RobotSetup) -> TargetChoice | None:
    """The target of ``args`` (None without ``--target``), every spec checked.

    Raises:
        InvalidInputError: a target option without ``--target``, a pose or motion that does
            not parse, a robot file without a ``[target]`` for a bare ``--target``.
        RobotConfigError: a target file that does not load (ids overlapping the tool's,
            fewer than three tags, collinear centres, a non-rigid ``tool_in_target``, ...).
    """
    target = getattr(args, "target", None)
    if target is None:
        flags = [flag for dest, flag in TARGET_FLAGS if _given(args, dest)]
        if flags:
            raise InvalidInputError(f"{', '.join(flags)}: needs --target (a target to servo to)")
        return None
    tool_ids = setup.tags.ids if setup.tags is not None else ()
    if target == "":
        if setup.target is None:
            raise InvalidInputError(
                f"--target: robot {setup.name!r} has no [target] table; give a target file "
                "(--target FILE)"
            )
        spec = setup.target
    else:
        spec = load_target(target, tool_ids)
    if spec.tool_in_target is None:
        if spec.taught is None:
            raise RobotConfigError(f"{spec.source}: the target has no goal")
        from ..robot.taught import load_taught_goal

        placement = load_taught_goal(spec.taught, setup.name, setup.rig, spec.ids)
        spec = dataclasses.replace(spec, tool_in_target=placement)
    pose_text = getattr(args, "target_pose", None)
    if pose_text is not None:
        try:
            pose = parse_pose(pose_text)
        except InvalidInputError as e:
            raise InvalidInputError(f"--target-pose: {e}") from e
        spec = dataclasses.replace(spec.at(pose), source=f"--target-pose {pose_text}")
    motion = None
    motion_text = getattr(args, "target_motion", None)
    if motion_text is not None:
        try:
            motion = parse_motion(motion_text, spec.world_T_target)
        except InvalidInputError as e:
            raise InvalidInputError(f"--target-motion: {e}") from e
    mode = getattr(args, "target_goal", "live")
    return TargetChoice(spec, motion, mode, not getattr(args, "no_feedforward", False))


def parse_rig_error_option(args: argparse.Namespace) -> RigError | None:
    """``--rig-error`` parsed (None without it).

    Raises:
        InvalidInputError: a spec that does not parse or is out of range, naming the option.
    """
    text = getattr(args, "rig_error", None)
    if text is None:
        return None
    try:
        return parse_rig_error(text)
    except InvalidInputError as e:
        raise InvalidInputError(f"--rig-error: {e}") from e


def target_header(choice: TargetChoice, rig_error: RigError | None) -> str:
    """The run header's target line."""
    from ..robot.target import pose_vector

    pose = ", ".join(f"{v:.3g}" for v in pose_vector(choice.spec.world_T_target))
    motion = "static" if choice.motion is None else choice.motion.kind
    ff = "feed-forward" if choice.feedforward and choice.mode == "live" else "no feed-forward"
    err = "" if rig_error is None else f"; believed rig off by {describe_rig_error(rig_error)}"
    return f"target {choice.spec.source}: pose [{pose}], {motion}, goal {choice.mode}, {ff}{err}"


def describe_rig_error(error: RigError) -> str:
    """``"1 deg, 10 mm (seed 0)"``."""
    return f"{error.rotation_deg:g} deg, {error.translation_mm:g} mm (seed {error.seed})"


def no_feedforward_ignored(args: Any) -> bool:
    """``--no-feedforward`` given with ``--target-goal once`` (nothing to switch off)."""
    return bool(getattr(args, "no_feedforward", False)) and getattr(args, "target_goal", "") == (
        "once"
    )
