#!/usr/bin/env python
"""Study ``mono-vs-stereo``: same as ``constrained-servo study mono-vs-stereo [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("mono-vs-stereo"))
