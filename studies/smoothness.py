#!/usr/bin/env python
"""Study ``smoothness``: Movement smoothness with a re-estimated Jacobian (paper, section 5.2.4).

Same as ``constrained-servo study smoothness [options]``; ``--help`` lists the options.
"""

import sys
from pathlib import Path

try:
    from constrained_servo.studies.common import script_main
    from constrained_servo.studies.smoothness import main
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from constrained_servo.studies.common import script_main
    from constrained_servo.studies.smoothness import main

if __name__ == "__main__":
    sys.exit(script_main(main, sys.argv[1:]))
