"""The compiled step's cache key cannot go stale: it covers every source of the package."""

import shutil
from pathlib import Path

import pytest

pytest.importorskip("casadi")
import constrained_servo  # noqa: E402
from constrained_servo.compiled.closed_form import PACKAGE_ROOT, generator_version  # noqa: E402


def test_key_is_the_installed_package_and_stable():
    assert PACKAGE_ROOT == Path(constrained_servo.__file__).resolve().parent
    assert generator_version() == generator_version(PACKAGE_ROOT)


@pytest.mark.parametrize(
    "path, old, new",
    [
        ("constants.py", "NULL_SPACE_TOL = 1e-8", "NULL_SPACE_TOL = 2e-8"),
        ("constants.py", "ABSURD_PX = 1e6", "ABSURD_PX = 1e7"),
        ("qp/law.py", "", "\n# a comment is a change too\n"),
    ],
)
def test_changing_a_baked_in_source_changes_the_key(tmp_path, path, old, new):
    copy = tmp_path / "constrained_servo"
    shutil.copytree(PACKAGE_ROOT, copy, ignore=shutil.ignore_patterns("__pycache__"))
    before = generator_version(copy)
    assert before == generator_version(PACKAGE_ROOT)
    target = copy / path
    text = target.read_text()
    assert old in text
    target.write_text(text.replace(old, new, 1) if old else text + new)
    assert generator_version(copy) != before
