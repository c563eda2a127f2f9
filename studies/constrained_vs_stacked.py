#!/usr/bin/env python
"""Study ``constrained-vs-stacked``: same as
``constrained-servo study constrained-vs-stacked [options]``; ``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("constrained-vs-stacked"))
