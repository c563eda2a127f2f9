"""Argument types and the help formatter shared by every subcommand's parser."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

import numpy as np

from .._text import PlainHelpMixin


class ArgumentParser(argparse.ArgumentParser):
    """argparse with one-line usage errors (the full usage is in ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


class HelpFormatter(
    PlainHelpMixin, argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter
):
    """Shows defaults (except None and off switches), keeps descriptions as written, without
    reST markup (:func:`~constrained_servo._text.strip_roles`)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:  # as argparse types it
        d = action.default
        if d is None or d is False or d == "" or d == argparse.SUPPRESS:
            return action.help or ""
        return super()._get_help_string(action)


def add_allow_unreachable(p: argparse.ArgumentParser) -> None:
    """``--allow-unreachable``: the one switch of the unreachable-goal rule
    (:func:`~constrained_servo.setup.reachable.check_goal_reachable`)."""
    p.add_argument(
        "--allow-unreachable",
        action="store_true",
        help="keep a goal outside the joint limits or out of a camera's view (a study of "
        "the limits), with a warning; otherwise it is an error before any work",
    )


# -- option types: errors name the flag (argparse adds "argument --flag:") ---------------
def joint_list(text: str) -> np.ndarray:
    """A comma-separated list of joint values [rad] (argparse type)."""
    try:
        q = np.array([float(x) for x in text.split(",")])
    except ValueError as e:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated joint angles [rad], got {text!r}"
        ) from e
    if not np.all(np.isfinite(q)):
        raise argparse.ArgumentTypeError(f"joint angles must be finite, got {text!r}")
    return q


def number(
    kind: str, low: float, high: float = math.inf, low_open: bool = False, unit: str = ""
) -> Callable[[str], float]:
    """An argparse type: a finite float in [low, high] (or (low, high])."""
    unit_s = f" [{unit}]" if unit else ""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(f"expected a number{unit_s}, got {text!r}") from e
        ok = math.isfinite(v) and (v > low if low_open else v >= low) and v <= high
        if not ok:
            rng = f"{'>' if low_open else '>='} {low:g}" + (
                "" if high == math.inf else f" and <= {high:g}"
            )
            raise argparse.ArgumentTypeError(f"must be finite and {rng}{unit_s}, got {text}")
        return v

    parse.__name__ = kind
    return parse


def positive_int(text: str) -> int:
    """An integer >= 1 (argparse type)."""
    try:
        v = int(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from e
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


px = number("pixels", 0.0, unit="px")
positive = number("positive", 0.0, low_open=True)
nonnegative = number("non-negative", 0.0)
