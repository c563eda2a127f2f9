"""The robot file's schema: checked at load, whatever world uses a value; one error line each.

The sweep replaces one value of ``robots/panda.toml`` at a time (another type, a negative,
zero, NaN, infinite or huge number, an empty list, a list one too long or a row one too short)
and runs ``run --robot FILE --steps 2`` in-process: every invalid file gives rc 2 and one line
on stderr, the few mutations that stay valid (a zero gain or margin) give rc 0.
"""

from __future__ import annotations

import functools
import math
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from constrained_servo import toml_io
from constrained_servo.cli import main
from constrained_servo.exceptions import RobotConfigError
from constrained_servo.robot.schema import ROBOT_SCHEMA, TAG_FAMILIES, schema_markdown
from constrained_servo.robot.setup import load_robot, robot_file
from constrained_servo.toml_io import Section

DOC = Path(__file__).resolve().parents[2] / "docs" / "robots.md"


@functools.cache
def _study_summaries() -> dict[str, str]:
    from constrained_servo import studies

    return studies.study_summaries()


@pytest.fixture(autouse=True)
def _study_list_read_once(monkeypatch):
    """main() builds its parser at every call, and the study list parses 9 sources (0.25 s):
    the sweep's runs read it once."""
    from constrained_servo import studies

    summaries = _study_summaries()
    monkeypatch.setattr(studies, "study_summaries", lambda: summaries)


def _sections(raw: dict[str, Any]) -> list[Section]:
    """A parsed document as sections for toml_io.dumps (nested tables as dotted names)."""
    out = []

    def walk(table: dict[str, Any], name: str) -> None:
        out.append(Section(name, {k: v for k, v in table.items() if not isinstance(v, dict)}))
        for k, v in table.items():
            if isinstance(v, dict):
                walk(v, f"{name}.{k}" if name else k)

    walk(raw, "")
    return out


def _leaves(raw: dict[str, Any], prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    out = []
    for k, v in raw.items():
        if isinstance(v, dict):
            out += _leaves(v, prefix + (k,))
        else:
            out.append(prefix + (k,))
    return out


def _mutations(value: Any) -> dict[str, Any]:
    """Replacements of one value: each of another type, or out of any sane range."""
    out: dict[str, Any] = {
        "negative": -1.0,
        "zero": 0,
        "nan": math.nan,
        "inf": math.inf,
        "huge": 1e300,
        "empty list": [],
        "bool": True,
        "table": {"x": 1},
    }
    if isinstance(value, str):
        out["number"] = 1
        out["list"] = [value]
    else:
        out["string"] = "1"
    if isinstance(value, list) and value:
        if isinstance(value[0], list):
            out["short row"] = [value[0][:-1]] + value[1:]
        else:
            out["one too many"] = value + [value[-1]]
    elif not isinstance(value, str):
        out["list"] = [value]
    return out


#: Mutations that leave the file valid: a servo gain, damping, armature or margin of zero.
STAYS_VALID = {
    ("world", "kp", "zero"),
    ("world", "kv", "zero"),
    ("world", "armature", "zero"),
    ("control", "damping", "zero"),
    ("tags", "margin", "zero"),
}
#: Mutations whose error is rightly about another key: unlocking the fingers gives the model
#: 9 joints, and the configurations hold 7 angles.
BLAMES = {("model", "locked_joints", "empty list"): "configurations.start"}


def _all_mutations() -> list[tuple[tuple[str, ...], str, Any]]:
    raw = toml_io.loads(robot_file("panda").read_text())
    cases = []
    for key in _leaves(raw):
        value = raw
        for k in key:
            value = value[k]
        for kind, new in _mutations(value).items():
            cases.append((key, kind, new))
    return cases


def _run(tmp_path: Path, key: tuple[str, ...], new: Any, capsys: Any) -> tuple[int, str]:
    raw = toml_io.loads(robot_file("panda").read_text())
    table = raw
    for k in key[:-1]:
        table = table[k]
    table[key[-1]] = new
    path = toml_io.write(tmp_path / "mutated.toml", _sections(raw))
    capsys.readouterr()
    rc = main(["run", "--robot", str(path), "--steps", "2"])
    return rc, capsys.readouterr().err


def test_the_sweep_covers_every_key_and_kind():
    cases = _all_mutations()
    assert len({c[0] for c in cases}) == 40  # every value of panda.toml ([target] included)
    assert len(cases) > 300


def test_the_unmutated_file_written_back_runs(tmp_path, capsys):
    rc, err = _run(tmp_path, ("name",), "panda", capsys)
    assert rc == 0 and err == ""


@pytest.mark.parametrize("seed", [0])
def test_a_seeded_sweep_of_60_mutations_gives_one_line_and_rc_2(tmp_path, capsys, seed):
    cases = _all_mutations()
    rng = np.random.default_rng(seed)
    picked = [cases[i] for i in rng.choice(len(cases), size=60, replace=False)]
    bad = []
    for key, kind, new in picked:
        rc, err = _run(tmp_path, key, new, capsys)
        lines = err.strip().splitlines()
        if (*key, kind) in STAYS_VALID:
            ok = rc == 0 and not lines
        else:
            ok = (
                rc == 2
                and len(lines) == 1
                and lines[0].startswith("constrained-servo: error: ")
                # the key, or one row of it (``target.tags[0]:``)
                and re.search(
                    re.escape(BLAMES.get((*key, kind), ".".join(key))) + r"(\[\d+\])?:", lines[0]
                )
            )
        if not ok:
            bad.append(f"{'.'.join(key)} = {new!r} ({kind}): rc {rc}, stderr {err!r}")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize(
    "key, new, expected",
    [  # the 6 tracebacks and 4 silent acceptances that issue 24 found
        (("urdf", "distribution"), ["example-robot-data"], "a non-empty string"),
        (("urdf", "distribution"), 3, "a non-empty string"),
        (("urdf", "path"), ["panda.urdf"], "a non-empty string"),
        (("urdf", "path"), 2.0, "a non-empty string"),
        (("world", "physics_dt"), [0.001], r"a number in \(0, 0.01\]"),
        (("model", "tool_frame"), ["panda_hand_tcp"], "a non-empty string"),
        (("world", "kv"), True, r"a number in \[0, 100000\] or a list of them"),
        (("world", "armature"), -1, r"a number in \[0, 100\]"),
        (("name",), 1e300, "a non-empty string"),
        (("tags", "family"), [], 'one of "tag36h11"'),
    ],
)
def test_the_mutations_issue_24_found(tmp_path, capsys, key, new, expected):
    rc, err = _run(tmp_path, key, new, capsys)
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert "mutated.toml, line " in err and f"{'.'.join(key)}: expected " in err, err
    with pytest.raises(RobotConfigError, match=f"{'.'.join(key)}: expected {expected}.*, got"):
        load_robot(tmp_path / "mutated.toml")


def test_the_target_table_is_checked_by_its_parser(tmp_path):
    assert load_robot("panda").target is not None  # the shipped default target
    text = robot_file("panda").read_text().replace("[target]\n", '[target]\nanything = "x"\n')
    (tmp_path / "t.toml").write_text(text)
    with pytest.raises(RobotConfigError, match=r"t.toml: target.anything: unknown key"):
        load_robot(tmp_path / "t.toml")


def test_a_missing_required_key_is_named(tmp_path):
    text = robot_file("panda").read_text().replace('tool_frame = "panda_hand_tcp"\n', "")
    (tmp_path / "m.toml").write_text(text)
    with pytest.raises(RobotConfigError, match=r"m.toml: model.tool_frame: missing key"):
        load_robot(tmp_path / "m.toml")


def test_tag_families_are_the_vision_layers():
    pytest.importorskip("cv2")
    from constrained_servo.vision.tags import FAMILIES

    assert set(TAG_FAMILIES) == set(FAMILIES)


def test_every_shipped_robot_and_the_writer_round_trip(tmp_path):
    """The shipped files pass the schema, and a file the writer writes back loads the same."""
    for name in ("panda", "ur5"):
        raw = toml_io.loads(robot_file(name).read_text())
        toml_io.check(raw, ROBOT_SCHEMA, name, error=RobotConfigError)
        again = toml_io.loads(toml_io.dumps(_sections(raw)))
        assert again == raw


def test_docs_table_of_keys_is_current():
    text = DOC.read_text()
    from constrained_servo.robot.schema import DOC_BEGIN, DOC_END

    assert DOC_BEGIN in text and DOC_END in text
    table = text.split(DOC_BEGIN, 1)[1].split(DOC_END, 1)[0].strip()
    assert table == schema_markdown().strip(), (
        "docs/robots.md is out of date: run constrained_servo.robot.schema.update_doc"
        "('docs/robots.md')"
    )
    # every key of the schema is in the table, the full list of tag families included
    for family in TAG_FAMILIES:
        assert f'"{family}"' in table
