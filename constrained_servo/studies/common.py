"""Options, seeds and the robot cache shared by every study."""

from __future__ import annotations

import argparse
import functools
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._paths import check_output_dir
from ..exceptions import ConstrainedServoError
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


#: Parent of every study's default output folder, ``study_output/<module name>``.
OUTPUT_ROOT = Path("study_output")


def default_out(name: str) -> Path:
    """The default output folder of study ``name`` (``mono-vs-stereo`` or ``mono_vs_stereo``),
    the same for ``python studies/NAME.py`` and ``constrained-servo study NAME``."""
    return OUTPUT_ROOT / name.replace("-", "_")


def add_common_arguments(p: argparse.ArgumentParser, default_folder: str, positions: int) -> None:
    """``--out --force --seed --positions --scheduler --workers --no-progress --robot``."""
    p.add_argument("--out", type=Path, default=Path(default_folder),
                   help=f"output folder (default {default_folder}); a non-empty one needs --force")
    p.add_argument("--force", action="store_true",
                   help="overwrite the files of a non-empty --out folder")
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
    """The :class:`CommonOptions` of parsed arguments; checks ``--out`` before any work.

    Raises:
        OutputPathError: ``--out`` is a file, cannot be created, or is a non-empty folder
            without ``--force``.
    """
    check_output_dir(args.out, "--out", force=args.force)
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


def script_main(main: Callable[[Sequence[str]], int], argv: Sequence[str]) -> int:
    """Run a study's ``main`` as ``python studies/NAME.py`` does: a project error is one
    line on stderr and exit status 2, as with ``constrained-servo study NAME``."""
    try:
        return int(main(list(argv)))
    except ConstrainedServoError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
