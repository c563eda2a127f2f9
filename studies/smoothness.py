#!/usr/bin/env python
"""Study ``smoothness``: same as ``constrained-servo study smoothness [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("smoothness"))
