"""The reference site's build (docs/conf.py, ``bash .ci/docs``) fails on a broken
cross-reference and names it, and does not fail on names that exist but have no page.

Each test builds a throw-away Sphinx project in a temporary folder whose conf.py runs the
site's own docs/conf.py (same extensions, ``nitpicky``, napoleon and the resolver in
docs/_ext), with ``-W --keep-going`` as .ci/docs uses it. Skipped, saying so, where Sphinx
or the site's extensions are not installed (they are the ``docs`` extra).
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "docs" / "conf.py"

_MISSING = [m for m in ("sphinx", "myst_parser", "furo") if importlib.util.find_spec(m) is None]
pytestmark = pytest.mark.skipif(
    bool(_MISSING),
    reason=f"the docs extra is not installed (no {', '.join(_MISSING)}): pip install '.[docs]'",
)


def _build(tmp_path: Path, body: str, markdown: bool = False) -> subprocess.CompletedProcess[str]:
    src = tmp_path / "src"
    src.mkdir()
    (src / "conf.py").write_text(
        "import runpy\n"
        f"_site = runpy.run_path({str(CONF)!r})\n"
        "globals().update({k: v for k, v in _site.items() if not k.startswith('__')})\n"
    )
    if markdown:
        (src / "index.md").write_text("# Probe\n\n" + body)
    else:
        (src / "index.rst").write_text("Probe\n=====\n\n" + body)
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "sphinx",
            "-W",
            "--keep-going",
            "-q",
            "-b",
            "html",
            "-d",
            str(tmp_path / "doctrees"),
            str(src),
            str(tmp_path / "html"),
        ],
        capture_output=True,
        text=True,
        timeout=240,
        cwd=ROOT,
    )


def test_a_broken_cross_reference_fails_the_build_naming_it(tmp_path: Path) -> None:
    result = _build(
        tmp_path,
        ".. py:currentmodule:: constrained_servo\n\n"
        "A name that exists: :class:`StereoRig`. Ones that do not:\n"
        ":func:`no_such_function_anywhere`, :class:`constrained_servo.qp.NoSuchClass`.\n",
    )
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert "py:func reference target not found: no_such_function_anywhere" in output, output
    assert "py:class reference target not found: constrained_servo.qp.NoSuchClass" in output
    assert "index.rst:" in output  # the warning says where
    assert "StereoRig" not in output  # the name that exists is not reported


def test_names_that_exist_without_a_page_build_cleanly(tmp_path: Path) -> None:
    # an internal class, another project's class, a builtin, a documented-elsewhere name
    # through the module that wrote it: code without a link, no warning
    result = _build(
        tmp_path,
        ".. py:currentmodule:: constrained_servo.qp\n\n"
        ":class:`~constrained_servo.qp.tasks.TaskGram`, :class:`numpy.ndarray`,\n"
        ":class:`int`, :mod:`constrained_servo.controller.law_steps`,\n"
        ":data:`~constrained_servo.constants.TIME_BUDGET_FRACTION`,\n"
        ":meth:`constrained_servo.StereoRig.features`.\n",
    )
    assert result.returncode == 0, result.stdout + result.stderr
    page = (tmp_path / "html" / "index.html").read_text()
    assert "TaskGram" in page and "TIME_BUDGET_FRACTION" in page


def test_guide_links_outside_the_site_become_text_and_missing_files_fail(tmp_path: Path) -> None:
    # the throw-away project's root is tmp_path (src/ is its docs/)
    (tmp_path / "README.md").write_text("# Readme\n")
    result = _build(
        tmp_path,
        "See [lost points](../README.md#quick-start) and [gone](../NO_SUCH_PAGE.md).\n",
        markdown=True,
    )
    output = result.stdout + result.stderr
    assert result.returncode != 0, output
    assert "NO_SUCH_PAGE" in output and "README" not in output, output
    ok = tmp_path / "ok"
    ok.mkdir()
    (ok / "README.md").write_text("# Readme\n")
    result = _build(ok, "See [lost points](../README.md#quick-start).\n", markdown=True)
    assert result.returncode == 0, result.stdout + result.stderr
    page = (ok / "html" / "index.html").read_text()
    assert (
        'lost points (<code class="docutils literal notranslate"><span class="pre">README.md'
        in page
    )
    assert "README.html" not in page
