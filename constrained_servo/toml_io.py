"""TOML in and out: the one place the package reads and writes TOML.

Reading: :func:`loads` parses (``tomllib``; the same parser as ``tomli`` on Python 3.10) and
:func:`read` also checks the document against a schema, a :class:`Table` of :class:`Key` s:
unknown keys (with the closest valid one), missing required keys, types, lengths and ranges,
each error one line naming the file, the line where it can be found, the dotted key, what was
expected and what was found. :func:`markdown_table` renders a schema for the docs.

Writing: :func:`dumps` and :func:`write` (``tomlkit``) take :class:`Section` s, tables of plain
values (numpy arrays and scalars welcome) with the comments a person editing the file needs;
numbers are written as Python's shortest round-trip repr, so a file read back gives the
same floats.
"""

from __future__ import annotations

import difflib
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._checks import interval, is_number
from .exceptions import InvalidInputError

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, as the ``tomli`` package (a dependency there)
    import tomli as tomllib

TOMLDecodeError = tomllib.TOMLDecodeError
loads = tomllib.loads

__all__ = [
    "Key",
    "Section",
    "TOMLDecodeError",
    "Table",
    "check",
    "dumps",
    "key_line",
    "loads",
    "markdown_table",
    "read",
    "write",
]

#: Kinds of value a :class:`Key` takes.
KINDS = (
    "string",
    "integer",
    "number",
    "boolean",
    "numbers",
    "integers",
    "strings",
    "matrix",
    "number_or_numbers",
)


# -- schema ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Key:
    """One key of a schema: the kind of its value, its range and its meaning.

    Args:
        kind: One of :data:`KINDS`: ``string``, ``integer``, ``number``, ``boolean``;
            ``numbers``, ``integers``, ``strings`` (lists); ``matrix`` (a list of rows of
            numbers); ``number_or_numbers`` (one number, or a list of them).
        doc: What the value means (the docs' table says it).
        unit: Its unit, e.g. ``"s"`` (without brackets).
        required: Whether the key must be given.
        default: The value used when the key is absent, as the docs show it ("" for none).
        low: Lower bound of a number (of each element of a list), or None.
        high: Upper bound, or None.
        low_open: Whether ``low`` itself is excluded.
        high_open: Whether ``high`` itself is excluded.
        length: Exact length of a list, or rows of a matrix; None for any.
        width: Numbers per row of a matrix.
        min_length: Smallest length of a list (or rows of a matrix).
        choices: Valid strings (empty: any non-empty string).
        distinct: Whether the elements of a list must differ.
        form: How the elements are laid out, added to "expected" (``"[k1, k2, p1, p2, k3]"``).
        per: What a list of model-dependent length has one element for (``"joint"``).
    """

    kind: str
    doc: str
    unit: str = ""
    _: KW_ONLY
    required: bool = False
    default: str = ""
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    length: int | None = None
    width: int | None = None
    min_length: int = 1
    choices: tuple[str, ...] = ()
    distinct: bool = False
    form: str = ""
    per: str = ""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InvalidInputError(f"Key.kind must be one of {', '.join(KINDS)}, got {self.kind}")
        if self.kind == "matrix" and self.width is None:
            raise InvalidInputError("Key.width: a matrix key needs the numbers per row")

    def _range(self) -> str:
        return interval(self.low, self.high, self.low_open, self.high_open)

    def expected(self, brief: bool = True) -> str:
        """What a valid value is, in words: the error messages say it (``brief``: a long list
        of choices shortened), the docs' table says it in full."""
        rng = self._range()
        num = f"numbers {rng}" if rng else "numbers"
        if self.kind == "string":
            if self.choices:
                shown = self.choices[:6] if brief else self.choices
                n = len(self.choices)
                more = f", ... ({n} in all)" if len(shown) < n else ""
                return "one of " + ", ".join(f'"{c}"' for c in shown) + more
            return "a non-empty string"
        if self.kind == "boolean":
            return "true or false"
        if self.kind in ("number", "integer"):
            what = "a number" if self.kind == "number" else "an integer"
            return f"{what} {rng}" if rng else what
        if self.kind == "matrix":
            if self.length:
                text = f"{self.length} rows of {self.width} {num}"
            else:
                text = f"a non-empty list of rows of {self.width} {num}"
        elif self.kind == "number_or_numbers":
            text = f"a number {rng} or a list of them" if rng else "a number or a list of numbers"
        else:
            elem = {"numbers": num, "integers": "integers", "strings": "non-empty strings"}
            if self.kind == "integers" and rng:
                elem["integers"] = f"integers {rng}"
            if self.length is not None:
                text = f"{self.length} {elem[self.kind]}"
            elif self.min_length == 0:
                text = f"a list of {elem[self.kind]}"
            else:
                text = f"a non-empty list of {elem[self.kind]}"
            if self.distinct:
                text += ", all different"
        extra = "; ".join(s for s in (self.form, f"one per {self.per}" if self.per else "") if s)
        return f"{text} ({extra})" if extra else text

    def wanted(self) -> str:
        """:meth:`expected` with the unit, as an error message says it."""
        return self.expected() + (f" [{self.unit}]" if self.unit else "")

    def check(self, value: Any, where: str, error: type[Exception]) -> None:
        """Raise ``error`` (``WHERE: expected ..., got ...``) unless ``value`` fits this key."""

        def fail(got: str | None = None) -> None:
            raise error(f"{where}: expected {self.wanted()}, got {got or show(value)}")

        if self.kind == "string":
            if not isinstance(value, str) or not value.strip():
                fail()
            if self.choices and value not in self.choices:
                close = difflib.get_close_matches(value, self.choices, n=1, cutoff=0.5)
                hint = f" (did you mean `{close[0]}`?)" if close else ""
                fail(show(value) + hint)
        elif self.kind == "boolean":
            if not isinstance(value, bool):
                fail()
        elif self.kind in ("number", "integer"):
            if not self._scalar_ok(value):
                fail()
        elif self.kind == "number_or_numbers":
            if not (self._scalar_ok(value) or self._list_ok(value, "number")):
                fail()
        elif self.kind == "matrix":
            self._check_matrix(value, where, error)
        else:
            elem = {"numbers": "number", "integers": "integer", "strings": "string"}[self.kind]
            if not isinstance(value, list):
                fail()
            if not self._list_ok(value, elem, check_length=False):
                fail()
            if self.length is not None and len(value) != self.length:
                fail(f"{len(value)} values {show(value)}")
            if len(value) < self.min_length:
                fail()
            if self.distinct and len(set(value)) != len(value):
                fail(f"repeated values {show(value)}")

    def _scalar_ok(self, value: Any, kind: str | None = None) -> bool:
        kind = kind or self.kind
        if kind == "string":
            return isinstance(value, str) and bool(value.strip())
        if kind == "integer" and (isinstance(value, bool) or not isinstance(value, int)):
            return False
        if not is_number(value) or not math.isfinite(value):
            return False
        if self.low is not None and not (value > self.low if self.low_open else value >= self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def _list_ok(self, value: Any, elem: str, check_length: bool = True) -> bool:
        if not isinstance(value, list) or (check_length and len(value) < self.min_length):
            return False
        return all(self._scalar_ok(v, elem) for v in value)

    def _check_matrix(self, value: Any, where: str, error: type[Exception]) -> None:
        width = self.width
        rng = self._range()
        what = f"numbers {rng}" if rng else "numbers"
        if self.form:
            what += f" ({self.form})"
        if not isinstance(value, list) or len(value) < max(self.min_length, 1):
            raise error(f"{where}: expected {self.expected()}, got {show(value)}")
        if self.length is not None and len(value) != self.length:
            raise error(f"{where}: expected {self.length} rows of {width} {what}, got {len(value)}")
        for i, row in enumerate(value):
            if not isinstance(row, list) or len(row) != width:
                got = f"{len(row)} numbers" if isinstance(row, list) else show(row)
                raise error(
                    f"{where}: row {i + 1} ({show(row)}) has {got}, expected {width} {what}"
                )
            if not all(self._scalar_ok(v, "number") for v in row):
                raise error(f"{where}: row {i + 1} ({show(row)}): expected {width} {what}")


@dataclass(frozen=True)
class Table:
    """A table of a schema: its keys (values or sub-tables), or free (its content unchecked).

    Args:
        keys: Key name -> :class:`Key` or :class:`Table`, in the order the docs list them.
        doc: What the table holds.
        required: Whether the table must be given.
        free: Whether any content is accepted (a table another part of the package checks).
    """

    keys: Mapping[str, Key | Table] = field(default_factory=dict)
    doc: str = ""
    required: bool = False
    free: bool = False


def show(value: Any, limit: int = 60) -> str:
    """A value as TOML would spell it, shortened to about ``limit`` characters."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = '"' + value + '"'
    elif isinstance(value, float):
        text = repr(value)
    elif isinstance(value, list):
        text = "[" + ", ".join(show(v, limit) for v in value) + "]"
    elif isinstance(value, dict):
        text = "a table {" + ", ".join(f"{k} = {show(v, limit)}" for k, v in value.items()) + "}"
    else:
        text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def key_line(text: str, table: str, key: str) -> int | None:
    """The 1-based line of ``key = ...`` in ``[table]`` of a TOML text ("" the top level),
    or of the header ``[table.key]``; None when not found (e.g. an inline table)."""
    current = ""
    header = f"{table}.{key}" if table else key
    for n, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped.startswith("["):
            current = stripped.strip("[]").split("#")[0].strip().replace(" ", "")
            current = current.split("]")[0]
            if current == header:
                return n
            continue
        name = stripped.split("=", 1)[0].strip().strip('"').strip("'")
        if "=" in stripped and current == table and name == key:
            return n
    return None


def at(path: Path | str, text: str | None, table: str, key: str) -> str:
    """``file, line N: table.key`` (the line when it can be found) for error messages."""
    line = key_line(text, table, key) if text is not None else None
    dotted = f"{table}.{key}" if table else key
    return f"{path}, line {line}: {dotted}" if line is not None else f"{path}: {dotted}"


def check(
    raw: Mapping[str, Any],
    schema: Table,
    path: Path | str,
    text: str | None = None,
    *,
    error: type[Exception] = InvalidInputError,
    required: bool = True,
) -> None:
    """Check a parsed document against a schema; the first problem raises ``error``.

    Args:
        raw: The parsed document.
        schema: Its schema.
        path: The file, for the messages.
        text: The file's text, to find the line of a key (None: no lines).
        error: The exception class raised.
        required: Whether missing required keys are errors (False: only what is given is
            checked, e.g. a rig file that holds only some tables of a robot file's schema).

    Raises:
        error: ``file, line N: table.key: expected ..., got ...``; ``...: unknown key `k` in
            [table]; did you mean `...`? valid keys: ...``; ``file: table.key: missing key``.
    """

    def walk(table: Mapping[str, Any], spec: Table, name: str) -> None:
        for key, value in table.items():
            sub = spec.keys.get(key)
            if sub is None:
                valid = list(spec.keys)
                close = difflib.get_close_matches(key, valid, n=1, cutoff=0.5)
                hint = f"did you mean `{close[0]}`? " if close else ""
                where = f"[{name}]" if name else "the top level"
                raise error(
                    f"{at(path, text, name, key)}: unknown key `{key}` in {where}; {hint}"
                    f"valid keys: {', '.join(valid)}"
                )
            dotted = f"{name}.{key}" if name else key
            if isinstance(sub, Table):
                if not isinstance(value, dict):
                    raise error(f"{at(path, text, name, key)}: expected a table, got {show(value)}")
                if not sub.free:
                    walk(value, sub, dotted)
            else:
                if isinstance(value, dict):
                    raise error(
                        f"{at(path, text, name, key)}: expected {sub.wanted()}, got a table"
                    )
                sub.check(value, at(path, text, name, key), error)
        if not required:
            return
        for key, sub in spec.keys.items():
            if sub.required and key not in table:
                dotted = f"{name}.{key}" if name else key
                what = "table" if isinstance(sub, Table) else f"key ({sub.wanted()})"
                raise error(f"{path}: {dotted}: missing {what}: {sub.doc}")

    walk(raw, schema, "")


def read(
    path: Path | str,
    schema: Table | None = None,
    *,
    error: type[Exception] = InvalidInputError,
    required: bool = True,
    what: str = "file",
) -> tuple[dict[str, Any], str]:
    """Read a TOML file once, check it against ``schema`` (when given); (document, text).

    Args:
        path: The file.
        schema: Its schema, or None to only parse.
        error: The exception class raised.
        required: See :func:`check`.
        what: What the file is, for the "does not exist" message (``"rig file"``).

    Raises:
        error: a missing file, invalid TOML, or what :func:`check` raises.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as e:
        raise error(f"{what} {p} does not exist") from e
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{p}: cannot read the {what}: {e}") from e
    try:
        raw = loads(text)
    except TOMLDecodeError as e:
        raise error(f"{p}: invalid TOML: {e}") from e
    if schema is not None:
        check(raw, schema, p, text, error=error, required=required)
    return raw, text


def markdown_table(schema: Table) -> str:
    """The schema as a Markdown table: key, value (type and range), default, meaning."""
    lines = ["| key | value | default | meaning |", "|---|---|---|---|"]

    def cell(s: str) -> str:
        return s.replace("|", "\\|")

    def walk(spec: Table, name: str) -> None:
        for key, sub in spec.keys.items():
            dotted = f"{name}.{key}" if name else key
            req = " (required)" if sub.required else ""
            if isinstance(sub, Table):
                kind = "a table, not checked here" if sub.free else "a table"
                lines.append(f"| `[{dotted}]` | {kind}{req} |  | {cell(sub.doc)} |")
                walk(sub, dotted)
            else:
                unit = f" [{sub.unit}]" if sub.unit else ""
                prose = " " in sub.default and not sub.default.startswith("[")
                default = sub.default if prose else f"`{sub.default}`" if sub.default else ""
                value = cell(sub.expected(brief=False)) + unit + req
                lines.append(f"| `{dotted}` | {value} | {default} | {cell(sub.doc)} |")

    walk(schema, "")
    return "\n".join(lines) + "\n"


# -- writing --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Section:
    """One table of a TOML file to write.

    Args:
        name: The table's dotted name (``"cameras.left"``); "" for the top-level keys.
        values: Key -> value: str, bool, int, float, numpy scalars and arrays, lists and
            tuples of them, paths; a list of lists is written one row per line.
        comment: Lines written under the header, above the keys.
        notes: Key -> a comment written at the end of its line.
    """

    name: str
    values: Mapping[str, Any]
    comment: str = ""
    notes: Mapping[str, str] = field(default_factory=dict)


def plain(value: Any) -> Any:
    """A value as TOML can hold it: numpy arrays as lists, numpy scalars as Python numbers,
    paths as strings, tuples as lists.

    Raises:
        InvalidInputError: None or an object TOML cannot hold.
    """
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if isinstance(value, (str, bool, int, float)):
        return value
    raise InvalidInputError(f"TOML cannot hold {value!r} ({type(value).__name__})")


def dumps(sections: Sequence[Section], header: str = "") -> str:
    """The TOML text of ``sections`` (in order) under the comment lines ``header``.

    Raises:
        InvalidInputError: a value TOML cannot hold, or the same table twice.
    """
    import tomlkit

    doc = tomlkit.document()
    for line in header.splitlines():
        doc.add(tomlkit.comment(line) if line.strip() else tomlkit.nl())
    for sec in sections:
        if not sec.name:
            container: Any = doc
        else:
            parent: Any = doc
            parts = sec.name.split(".")
            for part in parts[:-1]:
                if part not in parent:
                    parent.add(part, tomlkit.table(is_super_table=True))
                parent = parent[part]
            if parts[-1] in parent:
                raise InvalidInputError(f"table [{sec.name}] written twice")
            container = tomlkit.table()
            parent.add(parts[-1], container)
        for line in sec.comment.splitlines():
            container.add(tomlkit.comment(line))
        for key, value in sec.values.items():
            v = plain(value)
            item = tomlkit.item(v)
            if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
                item.multiline(True)
            container.add(key, item)
            if key in sec.notes:
                container[key].comment(sec.notes[key])
                container[key].trivia.comment_ws = "  "
        if not sec.name:
            doc.add(tomlkit.nl())
    text = tomlkit.dumps(doc)
    loads(text)  # what is written parses
    return text


def write(path: Path | str, sections: Sequence[Section], header: str = "") -> Path:
    """Write :func:`dumps` to ``path`` (folders created); returns the path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(dumps(sections, header))
    return p
