"""pink interop (moved to :mod:`constrained_servo.interop.pink`); this path stays public."""

from .interop.pink import *  # noqa: F401,F403
from .interop.pink import __all__  # noqa: F401
