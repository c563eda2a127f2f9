"""The README's and the docs pages' Python examples run as written; their links resolve.

A ```python block is a runnable example; a ```py block is a sketch for the reader (e.g. a
wrapper around a vendor's SDK that is not installed here) and is not run.
"""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
BLOCKS = [
    (p, code)
    for p in PAGES
    for code in re.findall(r"```python\n(.*?)```", p.read_text(), flags=re.S)
]


def test_readme_has_examples():
    assert len(re.findall(r"```python\n", README.read_text())) >= 1
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize(
    "page, code", BLOCKS, ids=[f"{p.stem}-{i}" for i, (p, _) in enumerate(BLOCKS)]
)
def test_example_runs(page, code, capsys):
    exec(compile(code, str(page), "exec"), {})
    out = capsys.readouterr().out
    if "largest image error" in out:
        assert float(out.split("error")[1].split("px")[0]) < 0.01


@pytest.mark.parametrize("page", PAGES, ids=[p.stem for p in PAGES])
def test_relative_links_resolve(page):
    for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", page.read_text()):
        assert (page.parent / target).exists(), f"{page.name}: broken link {target}"
