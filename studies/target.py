#!/usr/bin/env python
"""Study ``target``: same as ``constrained-servo study target [options]``; ``--help``
lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("target"))
