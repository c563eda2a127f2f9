"""The one TOML reader (schema checks) and writer, and the scalar checks of _checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from constrained_servo import _checks, toml_io
from constrained_servo.exceptions import InvalidInputError, RobotConfigError
from constrained_servo.toml_io import Key, Section, Table

SCHEMA = Table(
    {
        "name": Key("string", "a name", required=True),
        "run": Table(
            {
                "dt": Key("number", "period", "s", low=0, high=1, low_open=True),
                "steps": Key("integer", "cycles", low=1),
                "q": Key("numbers", "angles", "rad", length=3),
                "M": Key("matrix", "a matrix", length=2, width=2),
                "mode": Key("string", "a mode", choices=("fast", "slow")),
                "gains": Key("number_or_numbers", "gains", low=0),
                "on": Key("boolean", "switch"),
                "ids": Key("integers", "ids", low=0, distinct=True, min_length=0),
            },
            doc="the run",
        ),
        "notes": Table(doc="anything", free=True),
    }
)

GOOD = """name = "x"

[run]
dt = 0.01
steps = 3
q = [0.0, 1.0, 2.0]
M = [[1, 2], [3, 4]]
mode = "fast"
gains = [1.0, 2.0]
on = true
ids = []

[notes]
whatever = [1, "a"]
"""


def _read(tmp_path, text, **kw):
    p = tmp_path / "f.toml"
    p.write_text(text)
    return toml_io.read(p, SCHEMA, error=RobotConfigError, **kw)


def test_a_valid_file_reads_once_and_passes(tmp_path):
    raw, text = _read(tmp_path, GOOD)
    assert text == GOOD and raw["run"]["q"] == [0.0, 1.0, 2.0] and raw["notes"]["whatever"]


@pytest.mark.parametrize(
    "old, new, pattern",
    [
        (
            "dt = 0.01",
            "dt = 0",
            r"f.toml, line 4: run.dt: expected a number in \(0, 1\] \[s\], got 0$",
        ),
        ("dt = 0.01", "dt = nan", r"line 4: run.dt: expected .*, got nan"),
        ("dt = 0.01", 'dt = "0.01"', r'line 4: run.dt: expected .*, got "0.01"'),
        ("dt = 0.01", "dt = true", r"line 4: run.dt: expected .*, got true"),
        ("steps = 3", "steps = 3.0", r"line 5: run.steps: expected an integer >= 1, got 3.0"),
        (
            "q = [0.0, 1.0, 2.0]",
            "q = [0.0, 1.0]",
            r"run.q: expected 3 numbers \[rad\], got 2 values",
        ),
        ("q = [0.0, 1.0, 2.0]", "q = [0.0, 1.0, inf]", r"run.q: expected 3 numbers"),
        ("M = [[1, 2], [3, 4]]", "M = [[1, 2], [3]]", r"run.M: row 2 \(\[3\]\) has 1 numbers"),
        ("M = [[1, 2], [3, 4]]", "M = [[1, 2]]", r"run.M: expected 2 rows of 2 numbers, got 1"),
        ('mode = "fast"', 'mode = "fsat"', r'run.mode: .*got "fsat" \(did you mean `fast`\?\)'),
        ("gains = [1.0, 2.0]", "gains = -1", r"run.gains: expected a number >= 0 or a list"),
        ("gains = [1.0, 2.0]", "gains = []", r"run.gains: expected a number >= 0 or a list"),
        ("on = true", "on = 1", r"run.on: expected true or false, got 1"),
        ("ids = []", "ids = [1, 1]", r"run.ids: expected .*all different, got repeated values"),
        ("ids = []", "ids = [-1]", r"run.ids: expected a list of integers >= 0"),
        ('name = "x"', "name = 1", r"line 1: name: expected a non-empty string, got 1"),
        ('name = "x"', 'name = " "', r"name: expected a non-empty string"),
        ("[run]\n", "run = 1\n[other]\n", r"line 3: run: expected a table, got 1"),
        (
            "steps = 3",
            "step = 3",
            r"line 5: run.step: unknown key `step` in \[run\]; did you mean `steps`",
        ),
        ('name = "x"', "", r"f.toml: name: missing key \(a non-empty string\): a name"),
        ("dt = 0.01", "dt = {a = 1}", r"run.dt: expected a number in \(0, 1\] \[s\], got a table"),
    ],
)
def test_each_bad_value_is_one_line_naming_file_line_key_and_expectation(
    tmp_path, old, new, pattern
):
    assert old in GOOD
    with pytest.raises(RobotConfigError, match=pattern) as err:
        _read(tmp_path, GOOD.replace(old, new, 1))
    assert "\n" not in str(err.value)


def test_required_keys_only_when_asked(tmp_path):
    raw, _ = _read(tmp_path, "[run]\ndt = 0.5\n", required=False)
    assert raw == {"run": {"dt": 0.5}}
    with pytest.raises(RobotConfigError, match="missing key"):
        _read(tmp_path, "[run]\ndt = 0.5\n")


def test_missing_and_unparsable_files(tmp_path):
    with pytest.raises(RobotConfigError, match="rig file .*nothing.toml does not exist"):
        toml_io.read(tmp_path / "nothing.toml", error=RobotConfigError, what="rig file")
    (tmp_path / "bad.toml").write_text("a = [1,")
    with pytest.raises(RobotConfigError, match="bad.toml: invalid TOML"):
        toml_io.read(tmp_path / "bad.toml", error=RobotConfigError)
    with pytest.raises(InvalidInputError):  # the default error class
        toml_io.read(tmp_path / "bad.toml")


def test_the_writer_round_trips_every_float_and_keeps_comments(tmp_path):
    rng = np.random.default_rng(3)
    floats = np.concatenate(
        [rng.normal(size=20) * 10.0 ** rng.integers(-20, 20, size=20), [1 / 3, 1e-300, -0.0]]
    )
    M = rng.normal(size=(3, 3))
    sections = [
        Section("", {"name": "x", "n": np.int64(3)}),
        Section("run", {"v": floats, "M": M, "on": np.bool_(True), "path": tmp_path}, "a note"),
        Section("cameras.left", {"w": 640, "inf": math.inf}, notes={"w": "width [px]"}),
    ]
    path = toml_io.write(tmp_path / "sub" / "out.toml", sections, "header 1\nheader 2")
    text = path.read_text()
    raw = toml_io.loads(text)
    assert raw["run"]["v"] == floats.tolist()  # bit for bit
    assert raw["run"]["M"] == M.tolist() and raw["run"]["on"] is True and raw["n"] == 3
    assert raw["run"]["path"] == str(tmp_path) and raw["cameras"]["left"]["inf"] == math.inf
    assert text.startswith("# header 1\n# header 2\n")
    assert "[run]\n# a note\n" in text and "w = 640  # width [px]" in text
    assert "[cameras.left]" in text and "M = [\n" in text  # rows one per line


def test_the_writer_rejects_what_toml_cannot_hold():
    with pytest.raises(InvalidInputError, match="TOML cannot hold None"):
        toml_io.dumps([Section("a", {"x": None})])
    with pytest.raises(InvalidInputError, match=r"table \[a\] written twice"):
        toml_io.dumps([Section("a", {"x": 1}), Section("a", {"y": 1})])


def test_markdown_table_lists_every_key_with_unit_and_range():
    table = toml_io.markdown_table(SCHEMA)
    rows = [r for r in table.splitlines() if r.startswith("| `")]
    assert len(rows) == 1 + 1 + 8 + 1  # name, [run], its 8 keys, [notes]
    assert "| `run.dt` | a number in (0, 1] [s] |" in table
    assert "| `[notes]` | a table, not checked here |" in table
    assert "| `name` | a non-empty string (required) |" in table


def test_a_key_of_an_unknown_kind_is_refused():
    with pytest.raises(InvalidInputError, match="Key.kind"):
        Key("float", "x")
    with pytest.raises(InvalidInputError, match="numbers per row"):
        Key("matrix", "x")


# -- _checks ----------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "check, value, message",
    [
        (_checks.positive, 0.0, "dt [s] must be finite and > 0, got 0.0"),
        (_checks.positive, math.inf, "dt [s] must be finite and > 0, got inf"),
        (_checks.non_negative, -1e-9, "dt [s] must be finite and >= 0, got -1e-09"),
        (_checks.non_negative, math.nan, "dt [s] must be finite and >= 0, got nan"),
        (_checks.finite, math.inf, "dt [s] must be finite, got inf"),
        (_checks.finite, "1", "dt [s] must be a number (finite), got '1'"),
        (_checks.positive, True, "dt [s] must be a number (finite and > 0), got True"),
        (_checks.positive_int, 0, "dt [s] must be a positive integer, got 0"),
        (_checks.positive_int, 2.0, "dt [s] must be a positive integer, got 2.0"),
        (_checks.positive_int, True, "dt [s] must be a positive integer, got True"),
    ],
)
def test_scalar_checks_name_the_value_and_the_range(check, value, message):
    with pytest.raises(InvalidInputError) as err:
        check(value, "dt [s]")
    assert str(err.value) == message


def test_scalar_checks_return_python_numbers_and_raise_the_given_class():
    assert _checks.positive(np.float32(0.5), "x") == 0.5
    assert type(_checks.positive(np.float32(0.5), "x")) is float
    assert _checks.non_negative(0, "x") == 0.0
    assert _checks.positive_int(np.int64(4), "n") == 4
    assert _checks.in_range(0.01, "dt", 0, 0.01, low_open=True) == 0.01
    with pytest.raises(RobotConfigError, match=r"dt must be finite and in \(0, 0.01\], got 0.02"):
        _checks.in_range(0.02, "dt", 0, 0.01, low_open=True, error=RobotConfigError)
    with pytest.raises(RobotConfigError, match=r"must be finite and < 1, got 1"):
        _checks.in_range(1, "h", high=1, high_open=True, error=RobotConfigError)
    assert _checks.interval(0, 1e6) == "in [0, 1000000]"
    assert _checks.interval(None, None) == ""
