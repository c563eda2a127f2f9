"""Study scripts reproducing the paper's experiments (section 5) and comparing laws.

Each study is a module with ``main(argv) -> int``; run it as
``constrained-servo study NAME [options]`` or ``python studies/NAME.py [options]``.
"""

from __future__ import annotations

import importlib
from collections.abc import Sequence

from ..exceptions import UnknownNameError

#: Study name -> module (inside this package).
STUDIES: dict[str, str] = {
    "mono-vs-stereo": "mono_vs_stereo",
    "smoothness": "smoothness",
    "constrained-vs-stacked": "constrained_vs_stacked",
    "closed-form-vs-qp": "closed_form_vs_qp",
    "calibration": "calibration",
    "latency": "latency",
    "under-constrained": "under_constrained",
}


def study_names() -> list[str]:
    """Names of the available studies."""
    return list(STUDIES)


def run_study(name: str | None, argv: Sequence[str] | None = None) -> int:
    """Run study ``name`` with its own command-line arguments.

    Args:
        name: One of :data:`STUDIES` (``None``, ``-h`` or ``--help`` lists them).
        argv: The study's arguments (e.g. ``["--positions", "20"]``).

    Returns:
        The study's exit status.

    Raises:
        UnknownNameError: if ``name`` is not a study; the message lists the valid names.
    """
    if name in (None, "-h", "--help"):
        print("usage: constrained-servo study NAME [options]   (NAME --help for its options)")
        print("studies: " + ", ".join(STUDIES))
        return 0
    module = STUDIES.get(name) or STUDIES.get(name.replace("_", "-"))
    if module is None:
        raise UnknownNameError(f"unknown study {name!r}; valid choices: {', '.join(STUDIES)}")
    mod = importlib.import_module(f"{__name__}.{module}")
    return int(mod.main(list(argv or [])))


__all__ = ["STUDIES", "run_study", "study_names"]
