"""``python -m constrained_servo``: the ``constrained-servo`` command."""

import sys

from .cli.main import main

sys.exit(main())
