"""Entry point of the ``constrained-servo`` console script."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from ..exceptions import ConstrainedServoError
from .commands import one_line_warnings
from .common import PROG
from .parser import build_parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``constrained-servo`` console script."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        args.given_flags = {
            a.split("=", 1)[0]
            for a in (sys.argv[1:] if argv is None else argv)
            if a.startswith("-")
        }
    except SystemExit as e:  # --help, --version (0) and usage errors (2): a status, not an exit
        return e.code if isinstance(e.code, int) else 2
    try:
        with one_line_warnings():
            return int(args.func(args))
    except SystemExit as e:  # a usage error raised by a subcommand's parser
        return e.code if isinstance(e.code, int) else 2
    except (ConstrainedServoError, ValueError, OSError) as e:
        print(f"{PROG}: error: {' '.join(str(e).split())}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
