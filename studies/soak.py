#!/usr/bin/env python
"""Soak test of issue 8: randomised closed-loop episodes with injected faults (``--help``)."""

import sys
from pathlib import Path

try:
    from constrained_servo.studies.soak import main
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from constrained_servo.studies.soak import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
