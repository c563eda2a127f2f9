"""The package's import graph: lower layers never import higher ones, and nothing cycles.

Walks every module's ``import`` statements (function-level ones too, ``TYPE_CHECKING``
blocks excepted: they only name types) and checks them against the layer order the
package docstrings describe.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "constrained_servo"

#: Layers, lowest first. A module may import its own layer and those below.
LAYERS: list[set[str]] = [
    {"exceptions", "_checks", "_paths", "_text", "_types", "constants", "linalg", "toml_io"},
    {"geometry"},
    {"robot"},
    {"laws"},
    {"qp"},
    {"compiled"},
    {"controller"},
    {"vision", "world"},
    {"servo"},
    {"setup"},
    {"loops", "runtime"},
    {"viz", "interop"},
    {"studies"},
    {"cli"},
]
#: Imports forbidden inside a layer (or across layers that the order alone would allow).
FORBIDDEN = {
    ("vision", "world"),
    ("world", "vision"),
    ("world", "controller"),
    ("vision", "controller"),
    ("servo", "world"),
}
#: Public re-export shims at the top of the package, and the package itself.
TOP = {"__init__", "pink", "control_output", "__main__"}


def _group(module: str) -> str:
    return module.split(".")[0]


def _layer(group: str) -> int:
    for i, layer in enumerate(LAYERS):
        if group in layer:
            return i
    raise AssertionError(f"module group {group!r} is in no layer: add it to LAYERS")


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1] or ["__init__"]
    return ".".join(parts)


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING"
    )


def _imports(path: Path) -> set[str]:
    """Package-relative module names ``path`` imports (resolved relative imports)."""
    tree = ast.parse(path.read_text())
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out: set[str] = set()

    def visit(node: ast.AST) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child):
                for sub in child.orelse:
                    visit(sub)
                continue
            if isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package[: len(package) - (child.level - 1)]
                    target = base + (child.module.split(".") if child.module else [])
                elif child.module and child.module.startswith("constrained_servo"):
                    target = child.module.split(".")[1:]
                else:
                    target = None
                if target is not None:
                    if target:
                        out.add(".".join(target))
                    elif base:  # from . import x: x is a module of that package or a name in it
                        out.update(".".join(base + [a.name]) for a in child.names)
                    else:  # from .. import __version__: a name of the top package
                        out.add("__init__")
            elif isinstance(child, ast.Import):
                for a in child.names:
                    if a.name.startswith("constrained_servo."):
                        out.add(a.name.split(".", 1)[1])
            visit(child)

    visit(tree)
    return out


def _graph() -> dict[str, set[str]]:
    return {_module_name(p): _imports(p) for p in sorted(PACKAGE.rglob("*.py"))}


def test_no_upward_import() -> None:
    bad = []
    for module, targets in _graph().items():
        if _group(module) in TOP:
            continue
        for target in targets:
            g_from, g_to = _group(module), _group(target)
            if g_to in TOP and target != "__init__":
                bad.append(f"{module} imports the public shim {target}")
            elif g_to == "__init__" or g_to in TOP:
                continue
            elif _layer(g_to) > _layer(g_from) or (g_from, g_to) in FORBIDDEN:
                bad.append(
                    f"{module} (layer {_layer(g_from)}) imports {target} (layer {_layer(g_to)})"
                )
    assert not bad, "upward or forbidden imports:\n" + "\n".join(sorted(bad))


def test_no_import_cycle() -> None:
    graph = _graph()
    modules = set(graph)

    def resolve(target: str) -> str | None:
        while target and target not in modules:
            target = target.rpartition(".")[0]
        return target or None

    edges = {m: {r for t in ts if (r := resolve(t)) and r != m} for m, ts in graph.items()}
    # a package's __init__ re-exporting its children is not a cycle with them
    for m in edges:
        edges[m] = {t for t in edges[m] if not t.startswith(m + ".") and m != "__init__"}
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def dfs(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in edges.get(m, ()):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t) :] + [t])
            elif t not in state:
                dfs(t)
        stack.pop()
        state[m] = 2

    for m in sorted(edges):
        if m not in state:
            dfs(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_nothing_imports_studies_or_cli() -> None:
    for module, targets in _graph().items():
        if _group(module) in ("studies", "cli") or module == "__main__":
            continue  # (``python -m constrained_servo`` is the command: it runs the cli)
        assert not {t for t in targets if _group(t) in ("studies", "cli")}, module


def test_checker_sees_an_upward_import(tmp_path: Path) -> None:
    """The walker itself: a function-level upward import is found, a TYPE_CHECKING one not."""
    f = tmp_path / "mod.py"
    f.write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .a import X\n"
        "def g():\n    from ..studies import run\n"
    )
    global PACKAGE
    saved, PACKAGE = PACKAGE, tmp_path.parent
    try:
        found = _imports(f)
    finally:
        PACKAGE = saved
    assert found == {"studies"}


def _private_imports(path: Path) -> set[tuple[str, str]]:
    """(module, name) of each private name (one leading underscore) ``path`` imports."""
    tree = ast.parse(path.read_text())
    here = _module_name(path).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out: set[tuple[str, str]] = set()
    for node in ast.walk(tree):
        if not isinstance(node, ast.ImportFrom):
            continue
        if node.level:
            base = package[: len(package) - (node.level - 1)]
            target = ".".join(base + (node.module.split(".") if node.module else []))
        elif node.module and node.module.startswith("constrained_servo."):
            target = node.module.split(".", 1)[1]
        else:
            continue
        for a in node.names:
            if a.name.startswith("_") and not a.name.startswith("__"):
                out.add((target, a.name))
    return out


def test_no_private_name_crosses_a_package():
    """A private name of a subpackage (``loops.image_loop._image_motion``) stays inside it."""
    bad = []
    for path in sorted(PACKAGE.rglob("*.py")):
        group = _group(_module_name(path))
        for target, name in _private_imports(path):
            if _group(target) != group:
                bad.append(f"{_module_name(path)} imports {target}.{name}")
    assert not bad, "private names imported across packages:\n" + "\n".join(bad)
