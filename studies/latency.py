#!/usr/bin/env python
"""Study ``latency``: same as ``constrained-servo study latency [options]``; ``--help`` lists the options."""

import sys
from pathlib import Path

try:
    from constrained_servo.studies.framework import script_main
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from constrained_servo.studies.framework import script_main
from constrained_servo.studies.latency import STUDY

if __name__ == "__main__":
    sys.exit(script_main(STUDY, sys.argv[1:]))
