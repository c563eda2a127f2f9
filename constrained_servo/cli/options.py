"""Argument types and the help formatter shared by every subcommand's parser."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import NoReturn

import numpy as np

from .._checks import in_range
from .._checks import positive_int as checked_positive_int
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
        top = None if high == math.inf else high
        name = f"the value{unit_s}"
        return in_range(v, name, low, top, low_open=low_open, error=argparse.ArgumentTypeError)

    parse.__name__ = kind
    return parse


def positive_int(text: str) -> int:
    """An integer >= 1 (argparse type)."""
    try:
        v = int(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from e
    return checked_positive_int(v, "the value", error=argparse.ArgumentTypeError)


px = number("pixels", 0.0, unit="px")
positive = number("positive", 0.0, low_open=True)
nonnegative = number("non-negative", 0.0)


def add_live_options(p: argparse.ArgumentParser) -> None:
    """``--live`` and ``--live-port``: the Foxglove live view (``run``, ``serve``)."""
    g = p.add_argument_group("live view (Foxglove)")
    g.add_argument(
        "--live",
        action="store_true",
        help="stream the run to Foxglove (WebSocket on 127.0.0.1; the bag's topics)",
    )
    g.add_argument(
        "--live-port",
        type=int,
        default=8765,
        metavar="PORT",
        help="with --live: the WebSocket port on 127.0.0.1",
    )
