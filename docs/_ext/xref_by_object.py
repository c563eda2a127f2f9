"""Cross-references resolved by what the name is in Python, not only by where it is documented.

The reference documents each public object once, under its public path
(``constrained_servo.qp.QPBuilder``), while a docstring names objects as its own module sees
them (``:class:`QPBuilder``` in ``constrained_servo/qp/law.py``, an internal
``:class:`~constrained_servo.qp.tasks.TaskGram```, ``np.ndarray`` in a signature). When
Sphinx finds no documented target, this extension looks the name up in Python: from the
documented context (``py:module``, ``py:class``), from the module and class whose docstring
holds the reference, and as an absolute dotted path. A name that resolves to a documented
object (the same object, under its public path) becomes a link to it; a name that resolves
to an undocumented object (internal, or another project's) stays as plain code without a
link. A name that resolves to nothing is left to Sphinx, which (``nitpicky = True``) warns
``py:func reference target not found: NAME``: under ``-W`` the build fails, naming it.
"""

from __future__ import annotations

import builtins
import functools
import importlib
import inspect
import re
import sys
from pathlib import Path
from typing import Any

from docutils import nodes
from sphinx import addnodes
from sphinx.application import Sphinx
from sphinx.environment import BuildEnvironment
from sphinx.errors import PycodeError
from sphinx.pycode import ModuleAnalyzer
from sphinx.transforms.post_transforms import SphinxPostTransform
from sphinx.util.nodes import make_refnode

_MISSING = object()
_TABLES: dict[int, dict[Any, str]] = {}
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*$")
_SOURCE = re.compile(r"docstring of ([A-Za-z0-9_.]+)")
_WORD = re.compile(r"~?[A-Za-z_][A-Za-z0-9_.]*")
_QUOTED = re.compile(r"'[^']*'?|\"[^\"]*\"?")


#: The package's import aliases (``import pinocchio as pin``), for names only annotations use.
_IMPORT_ALIASES = {"pin.": "pinocchio", "np.": "numpy", "ca.": "casadi"}


@functools.cache
def lookup(dotted: str) -> Any:
    """The object a dotted path names (module prefix imported, the rest by getattr), or _MISSING."""
    for short, module in _IMPORT_ALIASES.items():  # ``pin.SE3`` in a TYPE_CHECKING annotation
        if dotted.startswith(short):
            dotted = module + dotted[len(short) - 1 :]
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        obj: Any = _module(".".join(parts[:i]))
        if obj is None:
            continue
        for j, attr in enumerate(parts[i:], start=i):
            if hasattr(obj, attr):
                obj = getattr(obj, attr)
            elif inspect.isclass(obj) and j == len(parts) - 1 and _instance_attribute(obj, attr):
                return _InstanceAttribute(obj, attr)
            else:
                return _MISSING
        return obj
    if len(parts) == 1 and hasattr(builtins, dotted):
        return getattr(builtins, dotted)
    return _MISSING


@functools.cache
def _module(name: str) -> Any:
    """The module of that name (imported), or None when there is none."""
    if name in sys.modules:
        return sys.modules[name]
    try:
        return importlib.import_module(name)
    except Exception:  # noqa: BLE001 (not a module, or one that cannot be imported)
        return None


class _InstanceAttribute:
    """An attribute that a class's ``__init__`` assigns (``self.name = ...``)."""

    def __init__(self, cls: type, name: str) -> None:
        self.cls, self.name = cls, name

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _InstanceAttribute) and (other.cls, other.name) == (
            self.cls,
            self.name,
        )

    def __hash__(self) -> int:
        return hash((self.cls, self.name))


@functools.cache
def _instance_attribute(cls: type, name: str) -> bool:
    annotations = {}
    for klass in inspect.getmro(cls):
        annotations.update(getattr(klass, "__annotations__", {}))
    if name in annotations or name in getattr(cls, "__slots__", ()):
        return True
    return re.search(rf"\bself\.{re.escape(name)}\s*[:=]", _class_source(cls)) is not None


@functools.cache
def _class_source(cls: type) -> str:
    """A class's source text ('' when there is none); inspect.getsource parses the module."""
    try:
        return inspect.getsource(cls)
    except (OSError, TypeError):
        return ""


def _key(obj: Any) -> Any:
    """A key that identifies a documented object: by identity for classes, functions, modules."""
    if isinstance(obj, _InstanceAttribute):
        return obj
    if inspect.isclass(obj) or inspect.isroutine(obj) or inspect.ismodule(obj):
        return ("id", id(obj))
    if isinstance(obj, property):
        return ("id", id(obj))
    return None  # data (numbers, strings, tuples) is matched by name only


def _documented(env: BuildEnvironment) -> dict[Any, str]:
    """Documented object key -> its documented full name (first one wins)."""
    cache = _TABLES.get(id(env))
    if cache is not None:
        return cache
    table: dict[Any, str] = {}
    for name in sorted(env.domains["py"].objects):
        key = _key(lookup(name))
        if key is not None:
            table.setdefault(key, name)
    _TABLES.clear()  # one build per process at a time; ids are only valid in this process
    _TABLES[id(env)] = table
    return table


def _defining_module(package: str, attr: str, obj: Any) -> str | None:
    """The submodule of ``package`` that holds ``obj`` as ``attr`` (a re-exported constant)."""
    for module_name, module in sorted(sys.modules.items()):
        if module_name.startswith(package + ".") and getattr(module, attr, _MISSING) is obj:
            return module_name
    return None


def _object_scopes(dotted: str) -> list[str]:
    """Where the object a documented name stands for was written: its class and module."""
    scopes: list[str] = []
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        obj = lookup(".".join(parts[:i]))
        if inspect.isclass(obj) or inspect.isroutine(obj):
            module = getattr(obj, "__module__", None)
            if module:
                if inspect.isclass(obj):
                    scopes.append(f"{module}.{obj.__qualname__}")
                scopes.append(module)
        elif inspect.ismodule(obj):
            scopes.append(obj.__name__)
        elif i == len(parts) > 1 and obj is not _MISSING:  # a constant: where it is written
            module = _defining_module(".".join(parts[:-1]), parts[-1], obj)
            if module:
                scopes.append(module)
    return scopes


def _scopes(node: nodes.Element) -> list[str]:
    """Dotted prefixes a relative name may hang from, nearest first."""
    scopes: list[str] = []
    module, cls = node.get("py:module"), node.get("py:class")
    if module and cls:
        scopes.append(f"{module}.{cls}")
    if module:
        scopes.append(module)
    documented: list[str] = []
    match = _SOURCE.search(str(node.source or ""))
    if match:
        documented.append(match.group(1))
    parent = node.parent
    while parent is not None:  # the signature of the object whose description holds the node
        if isinstance(parent, addnodes.desc):
            for sig in parent.findall(addnodes.desc_signature):
                if sig.get("fullname"):
                    documented.append(f"{sig.get('module') or ''}.{sig['fullname']}".lstrip("."))
                break
        parent = parent.parent
    for name in documented:
        scopes.extend(_object_scopes(name))
    return list(dict.fromkeys(scopes))


def _resolve(target: str, scopes: list[str]) -> tuple[str, Any] | None:
    for dotted in [*(f"{scope}.{target}" for scope in scopes), target]:
        obj = lookup(dotted)
        if obj is not _MISSING:
            return dotted, obj
    return None


def _missing_reference(
    app: Sphinx, env: BuildEnvironment, node: nodes.Element, contnode: nodes.Element
) -> nodes.Node | None:
    if node.get("refdomain") != "py":
        return None
    target = str(node.get("reftarget", "")).lstrip("~.")
    scopes = _scopes(node)
    if not _NAME.match(target):
        # a piece of a type expression that Sphinx split badly (``Literal['a'``,
        # ``tuple[str | X``): text if every name in it exists
        names = _WORD.findall(_QUOTED.sub("", target))
        if names and all(_resolve(name.lstrip("~"), scopes) for name in names):
            return contnode
        return None
    found = _resolve(target, scopes)
    if found is None:
        return None  # Sphinx warns: "py:<role> reference target not found: <target>"
    dotted, obj = found
    objects = env.domains["py"].objects
    key = _key(obj)
    name = _documented(env).get(key) if key is not None else None
    if name is None and dotted in objects:
        name = dotted
    if name is None:
        return contnode  # a real name, documented nowhere on this site: code, no link
    entry = objects[name]
    return make_refnode(app.builder, node["refdoc"], entry.docname, entry.node_id, contnode, name)


_ALIAS_REPR = re.compile(r"TypeAliasForwardRef\('([A-Za-z_][A-Za-z0-9_.]*)'\)")


def _alias_names(
    app: Sphinx,
    what: str,
    name: str,
    obj: Any,
    options: Any,
    signature: str | None,
    return_annotation: str | None,
) -> tuple[str | None, str | None]:
    """``TypeAliasForwardRef('FloatArray') | None`` (a Sphinx 9 quirk) as ``FloatArray | None``."""
    return tuple(  # type: ignore[return-value]
        _ALIAS_REPR.sub(r"\1", text) if text else text for text in (signature, return_annotation)
    )


def _source_comment_docs(
    app: Sphinx, what: str, name: str, obj: Any, options: Any, lines: list[str]
) -> None:
    """A re-exported constant's ``#:`` comment, read in the module that defines it.

    autodoc reads ``#:`` comments only in the module it documents (``constrained_servo.vision``),
    while the constant is written in a submodule (``constrained_servo.vision.tags``); without
    this, a ``dict`` constant would show ``dict``'s own docstring.
    """
    if what != "data" or "." not in name:
        return
    package, attr = name.rsplit(".", 1)
    module_name = _defining_module(package, attr, obj)
    if module_name is None:
        return
    try:
        comment = ModuleAnalyzer.for_module(module_name).find_attr_docs().get(("", attr))
    except PycodeError:
        return
    if comment:
        lines[:] = [*comment]


class OutsideLinks(SphinxPostTransform):
    """A guide's link to a Markdown file of the repository outside docs/ (``../README.md``)
    as text: the link's words and the file's path from the repository's root in code, e.g.
    "lost points (``README.md``)". The site has no page for such a file and links to no
    hosting service. (A link to any other file, ``../robots/panda.toml``, is myst's download
    link: the file is copied into the site.) A link to a file that does not exist still
    fails the build (myst: "Unknown source document").
    """

    default_priority = 8  # before myst's resolver (9), which would warn

    def run(self, **kwargs: Any) -> None:
        srcdir = Path(self.env.srcdir).resolve()
        root = srcdir.parent
        for node in list(self.document.findall(addnodes.pending_xref)):
            if node.get("reftype") != "myst" or node.get("refdomain") != "doc":
                continue
            target = Path(str(node.get("reftarget", "")))
            path = (target if target.is_absolute() else srcdir / target).resolve()
            if path.suffix != ".md":
                path = path.with_name(path.name + ".md")
            if not path.is_file() or path.is_relative_to(srcdir) or not path.is_relative_to(root):
                continue
            relative = path.relative_to(root).as_posix()
            words = node.astext().strip()
            replacement: list[nodes.Node] = [nodes.literal(relative, relative)]
            if words and words != relative:
                replacement = [nodes.Text(f"{words} ("), *replacement, nodes.Text(")")]
            node.replace_self(replacement)


def setup(app: Sphinx) -> dict[str, Any]:
    """Sphinx entry point."""
    app.add_post_transform(OutsideLinks)
    app.connect("autodoc-process-docstring", _source_comment_docs, priority=400)
    app.connect("autodoc-process-signature", _alias_names)
    # after the Python domain's own resolver of builtins (priority 900)
    app.connect("missing-reference", _missing_reference, priority=950)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
