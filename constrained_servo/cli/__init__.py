"""The ``constrained-servo`` command: :mod:`.parser` builds it, :mod:`.commands` runs it,
:mod:`.tables` formats what it prints. Nothing imports this package."""

from .commands import main

__all__ = ["main"]
