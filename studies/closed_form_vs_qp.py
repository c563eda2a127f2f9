#!/usr/bin/env python
"""Study ``closed-form-vs-qp``: Closed-form constrained law vs the QP law (limits, secondary tasks).

Same as ``constrained-servo study closed-form-vs-qp [options]``; ``--help`` lists the options.
"""

import sys
from pathlib import Path

try:
    from constrained_servo.studies.common import script_main
    from constrained_servo.studies.closed_form_vs_qp import main
except ModuleNotFoundError as e:  # run from a clone without installing: use the repo's package
    if e.name != "constrained_servo":
        raise
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from constrained_servo.studies.common import script_main
    from constrained_servo.studies.closed_form_vs_qp import main

if __name__ == "__main__":
    sys.exit(script_main(main, sys.argv[1:]))
