"""The ``constrained-servo`` command, the top layer (nothing imports it).

* :mod:`.parser`: the argument parser, one ``add_<name>_parser`` per subcommand (add yours to
  ``SUBCOMMANDS``).
* :mod:`.commands`: what each subcommand does, ``cmd_<name>(args) -> int``.
* :mod:`.tables`: the results tables it prints.
* :mod:`.desk`: ``print`` (plate and board PDFs) and ``export-rig`` (ROS files of a rig).
* :mod:`.main`: :func:`main`, which turns every project error into one line and exit status 2.
"""

from .main import main

__all__ = ["main"]
