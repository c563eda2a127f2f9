#!/usr/bin/env python
"""Study ``basins``: same as ``constrained-servo study basins [options]``; ``--help`` lists
the options."""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("basins"))
