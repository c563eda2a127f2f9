"""The compiled steps' cache key hashes exactly what the generated code depends on: the
sources of the graph modules and of the law with what they import from the package,
CasADi's version and the compiler's identity. Editing a study, a plot or the CLI rebuilds
nothing; editing a law's module rebuilds its steps (and not the other laws')."""

import os
import shutil
import stat
from pathlib import Path

import pytest

pytest.importorskip("casadi")
import constrained_servo  # noqa: E402
from constrained_servo.compiled import build  # noqa: E402
from constrained_servo.compiled.build import (  # noqa: E402
    PACKAGE_ROOT,
    cache_key,
    module_source,
    package_sources,
    source_digest,
)
from constrained_servo.laws.registry import get_law  # noqa: E402

CLOSED_FORM = ("compiled.closed_form", "laws.constrained")
LEFT = ("compiled.closed_form", "laws.monocular")
QP = ("compiled.qp", "laws.constrained")
PINK = ("compiled.pink_task", "laws.constrained")


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    """A fresh copy of the package tree for each test that edits it."""
    base = tmp_path_factory.mktemp("pkg")

    def copy(name: str) -> Path:
        dest = base / name / "constrained_servo"
        shutil.copytree(PACKAGE_ROOT, dest, ignore=shutil.ignore_patterns("__pycache__"))
        return dest

    return copy


def _edit(root: Path, path: str, old: str = "", new: str = "\n# a comment is a change too\n"):
    target = root / path
    text = target.read_text()
    assert old in text
    target.write_text(text.replace(old, new, 1) if old else text + new)


def _rel(paths):
    return {p.relative_to(PACKAGE_ROOT).as_posix() for p in paths}


def test_key_is_the_installed_package_and_stable():
    assert PACKAGE_ROOT == Path(constrained_servo.__file__).resolve().parent
    assert source_digest(CLOSED_FORM) == source_digest(CLOSED_FORM, PACKAGE_ROOT)
    assert module_source(get_law("constrained")) == "laws.constrained"
    assert module_source(get_law("left")) == "laws.monocular"


def test_sources_are_the_graphs_and_what_they_import():
    cf = _rel(package_sources(CLOSED_FORM))
    # the graph, the builder, the law, the baked-in constants and the layouts it imports
    for needed in (
        "compiled/closed_form.py",
        "compiled/build.py",
        "compiled/projection.py",
        "compiled/symbolic_kinematics.py",
        "laws/constrained.py",
        "laws/base.py",
        "constants.py",
        "geometry/stereo.py",
    ):
        assert needed in cf, needed
    # nothing above the graphs, and not the other laws
    for group in ("studies/", "cli/", "viz/", "loops/", "runtime/", "controller/", "interop/"):
        assert not any(p.startswith(group) for p in cf), group
    assert "laws/monocular.py" not in cf and "laws/__init__.py" not in cf
    assert "__init__.py" not in cf
    assert "compiled/gate.py" in cf  # the measurement gate's block of the gated steps
    qp = _rel(package_sources(QP))
    assert {"compiled/qp.py", "compiled/tasks.py", "qp/law.py", "qp/builder.py"} <= qp
    assert "compiled/gate.py" in qp
    assert not any(p.startswith("studies/") for p in qp)
    assert "compiled/pink_task.py" in _rel(package_sources(PINK))


@pytest.mark.parametrize(
    "path",
    [
        "studies/basins.py",
        "studies/mono_vs_stereo.py",
        "viz/geometry.py",
        "cli/commands.py",
        "loops/image_loop.py",
        "controller/controller.py",
        "interop/pink.py",
        "laws/__init__.py",
    ],
)
def test_editing_code_above_the_graphs_rebuilds_nothing(tree, path):
    root = tree(path.replace("/", "_"))
    keys = [source_digest(mods, root) for mods in (CLOSED_FORM, LEFT, QP, PINK)]
    assert keys == [source_digest(mods, PACKAGE_ROOT) for mods in (CLOSED_FORM, LEFT, QP, PINK)]
    _edit(root, path)
    assert [source_digest(mods, root) for mods in (CLOSED_FORM, LEFT, QP, PINK)] == keys


def test_editing_a_law_rebuilds_its_steps_only(tree):
    root = tree("law")
    before = {mods: source_digest(mods, root) for mods in (CLOSED_FORM, LEFT, QP, PINK)}
    _edit(root, "laws/constrained.py", "ee = ee - ge * ge / g2", "ee = ee - 2 * ge * ge / g2")
    after = {mods: source_digest(mods, root) for mods in before}
    assert after[CLOSED_FORM] != before[CLOSED_FORM]
    assert after[QP] != before[QP]  # the QP's objective is eq. 9 too
    assert after[PINK] != before[PINK]
    assert after[LEFT] == before[LEFT]  # the monocular law does not import it


@pytest.mark.parametrize(
    "path, old, new",
    [
        ("constants.py", "ABSURD_PX = 1e6", "ABSURD_PX = 1e7"),
        ("compiled/build.py", "", "\n# the builder wraps every entry point\n"),
        ("compiled/projection.py", "", "\n# the projection twin\n"),
        ("laws/base.py", "", "\n# the default rows and shares\n"),
    ],
)
def test_editing_a_baked_in_source_rebuilds(tree, path, old, new):
    root = tree("baked_" + path.replace("/", "_"))
    before = source_digest(CLOSED_FORM, root)
    _edit(root, path, old, new)
    assert source_digest(CLOSED_FORM, root) != before


def test_editing_the_gate_block_rebuilds_the_steps(tree):
    root = tree("gate")
    before = {mods: source_digest(mods, root) for mods in (CLOSED_FORM, LEFT, QP, PINK)}
    _edit(root, "compiled/gate.py", "JUMP_MARGIN = 1e-9", "JUMP_MARGIN = 1e-8")
    after = {mods: source_digest(mods, root) for mods in before}
    assert after[CLOSED_FORM] != before[CLOSED_FORM] and after[LEFT] != before[LEFT]
    assert after[QP] != before[QP]
    assert after[PINK] == before[PINK]  # pink's task has no gate


def test_qp_key_covers_the_qp_law(tree):
    root = tree("qp")
    before = source_digest(QP, root), source_digest(CLOSED_FORM, root)
    _edit(root, "qp/law.py")
    assert source_digest(QP, root) != before[0]
    assert source_digest(CLOSED_FORM, root) == before[1]


def test_a_law_outside_the_package_hashes_its_own_file(tmp_path):
    law_file = tmp_path / "my_law.py"
    law_file.write_text("from constrained_servo.laws.base import ClosedFormLaw\n")
    one = source_digest(("compiled.closed_form", law_file))
    assert "laws/base.py" in _rel(p for p in package_sources([law_file]) if p != law_file)
    law_file.write_text(law_file.read_text() + "# changed\n")
    assert source_digest(("compiled.closed_form", law_file)) != one


def test_key_covers_casadi_version_and_compiler(monkeypatch, tmp_path):
    key = cache_key("step x", CLOSED_FORM)
    assert cache_key("step x", CLOSED_FORM) == key
    assert cache_key("step y", CLOSED_FORM) != key
    monkeypatch.setattr(build.ca, "__version__", "0.0.0-not-this-one", raising=False)
    other = cache_key("step x", CLOSED_FORM)
    assert other.split("-")[0] != key.split("-")[0] and other.split("-")[1] == key.split("-")[1]
    monkeypatch.undo()
    assert cache_key("step x", CLOSED_FORM) == key
    fake = tmp_path / "fakecc"
    fake.write_text("#!/bin/sh\necho 'fakecc 9.9 (not a compiler)'\n")
    fake.chmod(fake.stat().st_mode | stat.S_IXUSR)
    monkeypatch.setenv("CC", str(fake))
    identity = build.compiler_identity()
    assert identity.startswith(str(fake)) and "fakecc 9.9" in identity
    other = cache_key("step x", CLOSED_FORM)
    assert other.split("-")[0] == key.split("-")[0] and other.split("-")[1] != key.split("-")[1]
    monkeypatch.delenv("CC")
    real = build.find_compiler()
    if real is not None:
        assert real in build.compiler_identity() and os.path.isabs(real)


@pytest.mark.skipif(build.find_compiler() is None, reason="no C compiler")
def test_a_process_without_a_compiler_loads_a_build_of_the_same_sources(monkeypatch, tmp_path):
    import casadi as ca

    from constrained_servo.exceptions import BackendNotInstalledError

    monkeypatch.setenv("CONSTRAINED_SERVO_CACHE", str(tmp_path))
    x = ca.SX.sym("x", 2)
    f = ca.Function("cs_tiny", [x], [ca.vertcat(x[0] * x[1], 0.0)])
    built = []

    def make():
        built.append(1)
        return [build.Entry("cs_tiny_run", f, (0,), 2, 3)], 4, {"what": "tiny"}

    path, meta = build.compile_library("cs_tiny", make, "aaaa-1111")
    assert built == [1] and meta["what"] == "tiny" and meta["n_mem"] >= 4
    lib = build.Library(path, meta, ("cs_tiny_run",))
    lib.mem[:2] = [3.0, 4.0]
    assert lib.functions[0](lib.pointer) == 0 and lib.mem[2] == 12.0
    assert build.compile_library("cs_tiny", make, "aaaa-1111")[0] == path and built == [1]
    monkeypatch.setattr(build, "find_compiler", lambda: None)
    assert build.compile_library("cs_tiny", make, "aaaa-2222")[0] == path  # same sources
    with pytest.raises(BackendNotInstalledError, match="C compiler"):
        build.compile_library("cs_tiny", make, "bbbb-2222")  # other sources: must build
    assert built == [1]


@pytest.mark.skipif(build.find_compiler() is None, reason="no C compiler")
def test_an_entry_point_copies_its_state_and_adds_its_flag(monkeypatch, tmp_path):
    """Entry.outs, .copies and .flag: a second output, copies after the call (one only when
    the flag is 0), and FLAGGED added to the return value when the flag is set."""
    import casadi as ca

    monkeypatch.setenv("CONSTRAINED_SERVO_CACHE", str(tmp_path))
    x, st = ca.SX.sym("x", 2), ca.SX.sym("st", 2)
    # out: (x0 + st0, status 0); second output: (flag = x1 > 0, new state st + 1)
    f = ca.Function(
        "cs_state", [x, st], [ca.vertcat(x[0] + st[0], 0.0), ca.vertcat(x[1] > 0, st + 1)]
    )

    def make():
        # mem: x (0, 1), st (2, 3), out (4, 5), flag and new state (6, 7, 8), last out (9)
        copies = ((7, 2, 2, 6), (4, 9, 1, -1))
        return [build.Entry("cs_state_run", f, (0, 2), 4, 5, (6,), copies, 6)], 10, {}

    path, meta = build.compile_library("cs_state", make, "cccc-1111")
    lib = build.Library(path, meta, ("cs_state_run",))
    run, mem = lib.functions[0], lib.mem
    mem[:4] = [1.0, 0.0, 10.0, 20.0]
    assert run(lib.pointer) == 0 and mem[4] == 11.0 and mem[9] == 11.0
    assert list(mem[2:4]) == [11.0, 21.0]  # not flagged: the new state kept
    mem[1] = 1.0
    assert run(lib.pointer) == build.FLAGGED and mem[4] == 12.0 and mem[9] == 12.0
    assert list(mem[2:4]) == [11.0, 21.0]  # flagged: the state unchanged
    mem[1] = 0.0
    assert run(lib.pointer) == 0 and list(mem[2:4]) == [12.0, 22.0]


def test_the_import_scan_finds_every_import_a_full_parse_finds():
    import ast

    for path in sorted(PACKAGE_ROOT.rglob("*.py")):
        tree = ast.parse(path.read_text())
        full = {ast.dump(n) for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom))}
        fast = {ast.dump(n) for n in build._import_nodes(path)}
        assert full <= fast, f"{path}: {sorted(full - fast)[:3]}"
