#!/usr/bin/env python
"""Study ``constrained-vs-stacked``: Constrained vs stacked stereo servoing (paper, section 5.3).

Same as ``constrained-servo study constrained-vs-stacked [options]``; ``--help`` lists the options.
"""

import sys
from pathlib import Path

try:
    from constrained_servo.studies.common import script_main
    from constrained_servo.studies.constrained_vs_stacked import main
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from constrained_servo.studies.common import script_main
    from constrained_servo.studies.constrained_vs_stacked import main

if __name__ == "__main__":
    sys.exit(script_main(main, sys.argv[1:]))
