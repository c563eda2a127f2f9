#!/usr/bin/env python
"""Study ``latency``: same as ``constrained-servo study latency [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("latency"))
