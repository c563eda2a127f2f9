#!/usr/bin/env python
"""Study ``images``: same as ``constrained-servo study images [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("images"))
