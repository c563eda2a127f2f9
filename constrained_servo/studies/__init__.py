"""Study scripts reproducing the paper's experiments (section 5) and comparing laws.

Each study is a module with ``main(argv) -> int``; run it as
``constrained-servo study NAME [options]`` or ``python studies/NAME.py [options]``.
"""

from __future__ import annotations

import ast
import importlib
import importlib.util
import re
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
    "images": "images",
    "basins": "basins",
    "rotations": "rotations",
    "target": "target",
    "error-model": "error_model",
}


def study_names() -> list[str]:
    """Names of the available studies."""
    return list(STUDIES)


def study_summaries() -> dict[str, str]:
    """Study name -> the one-line description of its module (read without importing it)."""
    out: dict[str, str] = {}
    for name, module in STUDIES.items():
        spec = importlib.util.find_spec(f"{__name__}.{module}")
        doc = ""
        if spec is not None and spec.origin:
            with open(spec.origin, encoding="utf-8") as f:
                doc = ast.get_docstring(ast.parse(f.read())) or ""
        line = doc.strip().splitlines()[0] if doc.strip() else ""
        # "Study ``name`` (paper, 5.2): what it does." -> "what it does. (paper, 5.2)"
        m = re.match(r"Study ``[^`]+``\s*(\([^)]*\))?\s*:\s*(.*)", line)
        out[name] = (
            (m.group(2).rstrip(".") + (f" {m.group(1)}" if m.group(1) else "")) if m else line
        )
    return out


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
        print("studies: " + ", ".join(STUDIES) + "; all (every study, one report)")
        return 0
    if name == "all":
        from .suite import main as run_all

        return int(run_all(list(argv or [])))
    module = STUDIES.get(name) or STUDIES.get(name.replace("_", "-"))
    if module is None:
        raise UnknownNameError(f"unknown study {name!r}; valid choices: {', '.join(STUDIES)}, all")
    mod = importlib.import_module(f"{__name__}.{module}")
    return int(mod.main(list(argv or [])))


__all__ = ["STUDIES", "run_study", "study_names", "study_summaries"]
