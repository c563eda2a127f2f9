"""Seeds, output folders, JSON and the robot cache shared by every study."""

from __future__ import annotations

import functools
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..exceptions import ConstrainedServoError
from ..robot.setup import RobotSetup, load_robot

#: Control period and gain of the study runs: g dt = 0.3, so a noiseless run settles
#: (to 1e-7 rad per cycle) in about 40 cycles.
STUDY_DT = 0.05
STUDY_GAIN = 6.0


#: Parent of every study's default output folder, ``study_output/<module name>``.
OUTPUT_ROOT = Path("study_output")


def default_out(name: str) -> Path:
    """The default output folder of study ``name`` (``mono-vs-stereo`` or ``mono_vs_stereo``),
    the same for ``python studies/NAME.py`` and ``constrained-servo study NAME``."""
    return OUTPUT_ROOT / name.replace("-", "_")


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


def script_main(main: Callable[[Sequence[str]], int], argv: Sequence[str]) -> int:
    """Run a study's ``main`` as ``python studies/NAME.py`` does: a project error is one
    line on stderr and exit status 2, as with ``constrained-servo study NAME``."""
    try:
        return int(main(list(argv)))
    except ConstrainedServoError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
