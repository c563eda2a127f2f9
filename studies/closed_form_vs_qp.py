#!/usr/bin/env python
"""Study ``closed-form-vs-qp``: same as ``constrained-servo study closed-form-vs-qp [options]``;
``--help`` lists the options.
"""

from _study_script import run

if __name__ == "__main__":
    raise SystemExit(run("closed-form-vs-qp"))
