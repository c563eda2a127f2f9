"""What every ``studies/NAME.py`` script does: run study NAME as ``constrained-servo study NAME``.

A project error is one line on stderr and exit status 2; run from a clone without installing,
the repository's package is used.
"""

import sys
from pathlib import Path


def run(name: str) -> int:
    """Run study ``name`` with the script's arguments; returns the exit status."""
    try:
        import constrained_servo  # noqa: F401
    except ModuleNotFoundError as e:
        if e.name != "constrained_servo":
            raise
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from constrained_servo.studies import run_study
    from constrained_servo.studies.common import script_main

    return script_main(lambda argv: run_study(name, argv), sys.argv[1:])
