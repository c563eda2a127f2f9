#!/usr/bin/env python
"""Study ``calibration``: same as ``constrained-servo study calibration [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("calibration"))
