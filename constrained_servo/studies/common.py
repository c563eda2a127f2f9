"""Options, seeds and the robot cache shared by every study."""

from __future__ import annotations

import argparse
import functools
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..robot import RobotSetup, load_robot
from .parallel import TrialRunner

#: Control period and gain of the study runs: g dt = 0.3, so a noiseless run settles
#: (to 1e-7 rad per cycle) in about 40 cycles.
STUDY_DT = 0.05
STUDY_GAIN = 6.0


@dataclass(frozen=True)
class CommonOptions:
    """Options every study takes."""

    out: Path
    seed: int
    positions: int
    scheduler: str | None
    workers: int | None
    progress: bool
    robot: str


def add_common_arguments(p: argparse.ArgumentParser, default_out: str, positions: int) -> None:
    """``--out --seed --positions --scheduler --workers --no-progress --robot``."""
    p.add_argument("--out", type=Path, default=Path(default_out),
                   help=f"output folder (default {default_out})")
    p.add_argument("--seed", type=int, default=0, help="random seed of rigs and noise (default 0)")
    p.add_argument("--positions", type=int, default=positions,
                   help=f"number of rig positions (default {positions})")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address (tcp://host:port), or 'local' for a loopback "
                        "LocalCluster; default: a local process pool")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: all cores; 1 = serial)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.add_argument("--robot", default="panda", help="robot name or TOML path (default panda)")


def common_options(args: argparse.Namespace) -> CommonOptions:
    """The :class:`CommonOptions` of parsed arguments."""
    return CommonOptions(args.out, args.seed, args.positions, args.scheduler, args.workers,
                         not args.no_progress, args.robot)


def runner(opts: CommonOptions) -> TrialRunner:
    """The trial runner the options ask for."""
    return TrialRunner(opts.scheduler, opts.workers, opts.progress)


@functools.lru_cache(maxsize=4)
def robot(name: str) -> RobotSetup:
    """The robot setup, loaded once per process (workers included)."""
    return load_robot(name)


def trial_seed(seed: int, *keys: int) -> int:
    """A 32-bit seed derived from the study seed and integer keys (position, variant)."""
    return int(np.random.SeedSequence([int(seed), *map(int, keys)]).generate_state(1)[0])


def write_json(path: Path, data: dict[str, Any]) -> Path:
    """Write ``data`` as indented JSON (NaN written as null)."""
    path.write_text(json.dumps(_clean(data), indent=2) + "\n")
    return path


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    return x


class Stopwatch:
    """Wall-clock time since creation [s]."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()

    @property
    def elapsed(self) -> float:
        """Seconds since creation."""
        return time.perf_counter() - self.t0


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse ``argv`` (None: sys.argv)."""
    return parser.parse_args(None if argv is None else list(argv))
