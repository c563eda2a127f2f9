#!/usr/bin/env python
"""Study ``error-model``: same as ``constrained-servo study error-model [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("error-model"))
