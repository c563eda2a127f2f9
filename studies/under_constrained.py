#!/usr/bin/env python
"""Study ``under-constrained``: same as ``constrained-servo study under-constrained [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("under-constrained"))
