"""``python -m constrained_servo.cli``: the ``constrained-servo`` command."""

import sys

from .main import main

sys.exit(main())
