#!/usr/bin/env python
"""Study ``rotations``: same as ``constrained-servo study rotations [options]``; ``--help``
lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("rotations"))
