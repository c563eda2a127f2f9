"""The README and the docs name only modules, objects and files that exist.

Every dotted name ``constrained_servo.a.b`` they mention imports (a module, or an attribute
of the longest importable prefix), and every file path in backticks (``loops/image_loop.py``,
``tests/test_layers.py``) is a file of the repository or of the package.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
DOTTED = re.compile(r"constrained_servo(?:\.[A-Za-z_][A-Za-z0-9_]*)+")
PATH = re.compile(r"`((?:[a-z0-9_]+/)+[A-Za-z0-9_.-]+\.(?:py|md|toml))[`:]")


#: First folders of a path that is the project's own (others name files of other projects).
OWN = {"tests", "studies", "docs", "robots", ".ci", "constrained_servo"} | {
    d.name for d in (ROOT / "constrained_servo").iterdir() if d.is_dir()
}


def _mentions(pattern: re.Pattern[str]) -> list[tuple[str, str]]:
    found = {(p.name, m) for p in PAGES for m in pattern.findall(p.read_text())}
    if pattern is PATH:
        found = {(page, m) for page, m in found if m.split("/")[0] in OWN}
    return sorted(found)


def _resolves(name: str) -> bool:
    parts = name.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        try:
            for attr in parts[i:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


@pytest.mark.parametrize("page, name", _mentions(DOTTED))
def test_dotted_name_imports(page, name):
    assert _resolves(name), f"{page} names {name}, which does not import"


@pytest.mark.parametrize("page, path", _mentions(PATH))
def test_file_path_exists(page, path):
    assert (ROOT / path).exists() or (ROOT / "constrained_servo" / path).exists(), (
        f"{page} names {path}, which is no file of the repository or the package"
    )


def test_the_checks_see_names():
    assert len(_mentions(DOTTED)) >= 5 and len(_mentions(PATH)) >= 5
    assert not _resolves("constrained_servo.no_such_module")
    assert not _resolves("constrained_servo.vision.no_such_name")
