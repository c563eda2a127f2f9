r"""The compiler apart from the graphs: generate C, compile, cache, load with ctypes.

Every compiled piece of the package (the closed-form step, :mod:`.closed_form`; the QP
step, :mod:`.qp`; pink's task, :mod:`.pink_task`) hands this module a build function
returning CasADi functions and where their arguments sit in one buffer
(:class:`Entry`); :func:`compile_library` generates the C, wraps each entry as
``int name(double *mem)``, compiles it with the system's C compiler into the cache
(:func:`cache_dir`) and returns it with its metadata; :class:`Library` loads it with
ctypes. A second process finds the library under the same key and loads it without
building a graph or calling the compiler.

The cache key (:func:`cache_key`) hashes exactly what the generated code depends on:

* the sources of the graph modules and of the law, and every module of the package they
  import, transitively (:func:`package_sources`; a package's ``__init__`` counts only
  where it is imported itself), so editing a study, a plot or the CLI rebuilds nothing and
  editing a law's module or a constant the graphs bake in rebuilds their steps;
* CasADi's version;
* the compiler's identity: its path and the output of ``cc --version``.
"""

from __future__ import annotations

import ast
import ctypes
import functools
import hashlib
import json
import marshal
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from ..exceptions import BackendNotInstalledError, SolverError

#: The package's folder: the sources a cache key hashes are read from here.
PACKAGE_ROOT = Path(__file__).resolve().parent.parent
PACKAGE = PACKAGE_ROOT.name


# -- the compiler and the cache folder -------------------------------------------------------
def find_compiler() -> str | None:
    """The C compiler to use: $CC, else cc, gcc or clang on PATH."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def require_compiler() -> str:
    """The C compiler, or a clear error saying how to get one."""
    compiler = find_compiler()
    if compiler is None:
        raise BackendNotInstalledError(
            "the compiled control law needs a C compiler: install one "
            "(e.g. 'apt-get install gcc') or use accelerate='numpy'"
        )
    return compiler


@functools.lru_cache(maxsize=8)
def _identity(compiler: str | None) -> str:
    if compiler is None:
        return "no compiler"
    try:
        res = subprocess.run(
            [compiler, "--version"], capture_output=True, text=True, timeout=30, check=False
        )
        version = res.stdout.strip() or res.stderr.strip()
    except (OSError, subprocess.SubprocessError) as e:
        version = f"--version failed: {type(e).__name__}"
    return f"{compiler}\n{version}"


def compiler_identity() -> str:
    """The compiler's path and its ``--version`` output (run once per process and compiler)."""
    return _identity(find_compiler())


def cache_dir() -> Path:
    """Where compiled laws are kept ($CONSTRAINED_SERVO_CACHE or the user cache)."""
    root = os.environ.get("CONSTRAINED_SERVO_CACHE")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "constrained_servo"


def build_shared_library(code: str, lib: Path) -> Path:
    """Compile C source ``code`` into the shared library ``lib`` (atomically: parallel
    workers may build the same library)."""
    compiler = require_compiler()
    lib.parent.mkdir(parents=True, exist_ok=True)
    c_file = lib.with_suffix(f".{os.getpid()}.c")
    c_file.write_text(code)
    tmp_lib = lib.with_suffix(f".{os.getpid()}.tmp")
    cmd = [compiler, "-O2", "-shared", "-fPIC", "-o", str(tmp_lib), str(c_file)]
    try:
        subprocess.run(cmd, check=True, capture_output=True, text=True)
    except subprocess.CalledProcessError as e:
        raise SolverError(f"compiling the control law failed: {e.stderr.strip()[:500]}") from e
    finally:
        c_file.unlink(missing_ok=True)
    os.replace(tmp_lib, lib)
    return lib


# -- the cache key -------------------------------------------------------------------------
def _module_file(parts: list[str], root: Path) -> Path | None:
    """The file of the package module ``parts`` (package-relative), or None."""
    if not parts:
        return root / "__init__.py"
    base = root.joinpath(*parts)
    for path in (base.with_suffix(".py"), base / "__init__.py"):
        if path.is_file():
            return path
    return None


#: An import statement at any indentation (a parenthesised name list may span lines).
_IMPORT = re.compile(
    r"^[ \t]*(from[ \t]+[\w.]+[ \t]+import[ \t]+(?:\([^)]*\)|[^\n]*)|import[ \t]+[^\n]*)",
    re.MULTILINE,
)


def _import_nodes(path: Path) -> list[ast.stmt]:
    """The import statements of a file (found by a pattern, each parsed alone: much faster
    than parsing the file; an import quoted in a docstring only adds a dependency)."""
    nodes: list[ast.stmt] = []
    for match in _IMPORT.finditer(path.read_text()):
        try:
            text = "\n".join(line.split("#")[0] for line in match.group(1).splitlines())
            nodes.extend(ast.parse(text.strip()).body)
        except SyntaxError:  # e.g. "import" starting a line of prose
            continue
    return nodes


def _imported_modules(path: Path, parts: list[str] | None, root: Path) -> set[tuple[str, ...]]:
    """Package-relative modules ``path`` imports (any depth, function-level ones too);
    ``parts`` is its own module path (None: a file outside the package). ``from a import
    b`` counts the submodule a.b where there is one, else the module a."""
    package: list[str] = []
    if parts is not None:
        package = parts if path.name == "__init__.py" else parts[:-1]
    out: set[tuple[str, ...]] = set()
    for node in _import_nodes(path):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                if parts is None:
                    continue
                base = package[: len(package) - (node.level - 1)]
                target = base + (node.module.split(".") if node.module else [])
            elif node.module and node.module.split(".")[0] == PACKAGE:
                target = node.module.split(".")[1:]
            else:
                continue
            for alias in node.names:
                sub = target + [alias.name]
                out.add(tuple(sub) if _module_file(sub, root) is not None else tuple(target))
        elif isinstance(node, ast.Import):
            for a in node.names:
                names = a.name.split(".")
                if names[0] == PACKAGE:
                    out.add(tuple(names[1:]))
    return out


def package_sources(modules: Iterable[str | Path], root: Path = PACKAGE_ROOT) -> list[Path]:
    """The source files the given modules depend on inside the package, themselves included.

    Args:
        modules: Package-relative dotted names (``"compiled.closed_form"``) or paths of
            files outside the package (a law defined elsewhere; its imports of the package
            are followed too).
        root: The package's folder.
    """
    seen: dict[Path, None] = {}
    todo: list[tuple[Path, list[str] | None]] = []
    for mod in modules:
        if isinstance(mod, Path):
            todo.append((mod, None))
            continue
        if mod.startswith(CODE_TOKEN):  # a class with no source file: hashed by its code
            continue
        parts = mod.split(".") if mod else []
        path = _module_file(parts, root)
        if path is None:
            raise SolverError(f"no module {mod!r} in {root}")
        todo.append((path, parts))
    while todo:
        path, own_parts = todo.pop()
        if path in seen:
            continue
        seen[path] = None
        for target in _imported_modules(path, own_parts, root):
            found = _module_file(list(target), root)
            if found is not None and found not in seen:
                rel = found.relative_to(root).with_suffix("").parts
                own = list(rel[:-1]) if found.name == "__init__.py" else list(rel)
                todo.append((found, own))
    return sorted(seen)


def source_digest(modules: Iterable[str | Path], root: Path = PACKAGE_ROOT) -> str:
    """Hash of :func:`package_sources` (their paths and bytes)."""
    h = hashlib.sha256()
    modules = tuple(modules)
    for mod in modules:
        if isinstance(mod, str) and mod.startswith(CODE_TOKEN):
            h.update(mod.encode() + b"\0")
    for path in package_sources(modules, root):
        name = path.relative_to(root).as_posix() if path.is_relative_to(root) else path.name
        h.update(name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


@functools.lru_cache(maxsize=64)
def _cached_digest(modules: tuple[str | Path, ...]) -> str:
    return source_digest(modules)


#: How :func:`module_source` names a class defined with no source file (``exec``, a shell).
CODE_TOKEN = "<code>"


def _code_digest(cls: type) -> str:
    """Hash of the bytecode of a class's own methods and those of its bases outside the
    package (a class defined in ``exec`` or a shell has no file to hash)."""
    h = hashlib.sha256()
    for klass in cls.__mro__:
        if klass.__module__.split(".")[0] in (PACKAGE, "builtins") and klass is not cls:
            continue
        for name, value in sorted(vars(klass).items()):
            code = getattr(getattr(value, "__func__", value), "__code__", None)
            h.update(name.encode())
            if code is not None:
                h.update(marshal.dumps(code))
    return h.hexdigest()[:16]


def module_source(obj: object) -> str | Path:
    """Where the class of ``obj`` is defined: its package-relative module name, the path of
    its file when it is defined outside the package, or a token with the hash of its
    bytecode when it has no file."""
    cls = type(obj)
    module = cls.__module__
    if module.split(".")[0] == PACKAGE:
        return module.split(".", 1)[1] if "." in module else ""
    file = getattr(sys.modules.get(module), "__file__", None)
    if file is None or not Path(file).is_file():
        return f"{CODE_TOKEN}{cls.__qualname__}:{_code_digest(cls)}"
    return Path(file).resolve()


def cache_key(what: str, modules: Iterable[str | Path]) -> str:
    """The cache key of a library, ``"<sources>-<compiler>"``: the first part hashes
    ``what`` it is (kind, law, sizes, model digest), the sources its graphs depend on and
    CasADi's version, the second the compiler's identity.

    A process with no compiler loads a library of the same first part built by any
    compiler (see :func:`compile_library`).
    """
    text = "\n".join([what, _cached_digest(tuple(modules)), getattr(ca, "__version__", "")])
    sources = hashlib.sha256(text.encode()).hexdigest()[:16]
    compiler = hashlib.sha256(compiler_identity().encode()).hexdigest()[:8]
    return f"{sources}-{compiler}"


# -- C generation, compilation, loading -------------------------------------------------------
class Entry(NamedTuple):
    """One exported entry point: a generated function and where its arguments live in mem."""

    name: str
    function: ca.Function
    args: tuple[int, ...]
    """Offsets (in doubles) of each input inside mem."""
    out: int
    """Offset of the (single) output inside mem."""
    status: int
    """Offset of the status inside mem (its value is the entry's return value)."""
    outs: tuple[int, ...] = ()
    """Offsets of further outputs, in order after the first."""
    copies: tuple[tuple[int, int, int, int], ...] = ()
    """(from, to, count, when): copied inside mem after each call (outputs made the next
    call's inputs: state kept in C between calls); ``when`` >= 0: only if mem[when] is 0."""
    flag: int = -1
    """Offset of a flag (>= 0): when not 0, :data:`FLAGGED` is added to the return value."""


#: Added to an entry's return value when its flag is set (:attr:`Entry.flag`): above every
#: status code.
FLAGGED = 256

#: What a build function returns: the entries, the buffer's size before the work area, and
#: metadata to keep beside the library.
Built = tuple[list[Entry], int, dict[str, Any]]


def _wrapper(entries: list[Entry], w_offset: int) -> str:
    lines = ["", "/* constrained_servo: one entry point per step on one buffer */"]
    for e in entries:
        f = e.function
        lines += [
            f"int {e.name}(casadi_real* mem) {{",
            f"  const casadi_real* arg[{max(1, f.sz_arg())}];",
            f"  casadi_real* res[{max(1, f.sz_res())}];",
            f"  casadi_int iw[{max(1, f.sz_iw())}];",
        ]
        lines += [f"  arg[{i}] = mem + {off};" for i, off in enumerate(e.args)]
        lines += [f"  res[{i + 1}] = mem + {off};" for i, off in enumerate(e.outs)]
        lines += [
            f"  res[0] = mem + {e.out};",
            f"  if ({f.name()}(arg, res, iw, mem + {w_offset}, 0)) return -1;",
        ]
        for src, dst, count, when in e.copies:
            guard = f"if (mem[{when}] == 0) " if when >= 0 else ""
            lines.append(
                f"  {guard}for (int k = 0; k < {count}; ++k) mem[{dst} + k] = mem[{src} + k];"
            )
        flag = f" + (mem[{e.flag}] != 0 ? {FLAGGED} : 0)" if e.flag >= 0 else ""
        lines += [f"  return (int) mem[{e.status}]{flag};", "}"]
    return "\n".join(lines) + "\n"


def compile_library(name: str, build: Callable[[], Built], key: str) -> tuple[Path, dict]:
    """The cached library ``name`` for ``key``, building it with ``build()`` when missing.

    Its metadata (``n_mem``: the buffer's size, work area included) is kept beside it.
    Without a C compiler, the newest library of the same sources (the key's first part,
    see :func:`cache_key`) is loaded, whichever compiler built it.
    """
    lib = cache_dir() / f"{name}_{key}.so"
    meta_file = lib.with_suffix(".json")
    if lib.exists() and meta_file.exists():
        return lib, json.loads(meta_file.read_text())
    if find_compiler() is None:
        sources = key.split("-")[0]
        built = [
            p for p in cache_dir().glob(f"{name}_{sources}-*.so") if p.with_suffix(".json").exists()
        ]
        if built:
            found = max(built, key=lambda p: p.stat().st_mtime)
            return found, json.loads(found.with_suffix(".json").read_text())
    require_compiler()
    entries, n_mem, meta = build()
    sz_w = max(max(1, e.function.sz_w()) for e in entries)
    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for e in entries:
            cg.add(e.function)
        cwd = os.getcwd()
        try:
            os.chdir(tmp)
            cg.generate()
        finally:
            os.chdir(cwd)
        code = (Path(tmp) / f"{name}.c").read_text() + _wrapper(entries, n_mem)
    build_shared_library(code, lib)
    meta = {**meta, "n_mem": n_mem + sz_w}
    tmp_meta = meta_file.with_suffix(f".{os.getpid()}.jsontmp")
    tmp_meta.write_text(json.dumps(meta))
    os.replace(tmp_meta, meta_file)
    return lib, meta


class Library:
    """A loaded library: its buffer ``mem`` and its entry points as ctypes functions."""

    def __init__(self, path: Path, meta: dict, entries: tuple[str, ...]) -> None:
        self.path = path
        self._lib = ctypes.CDLL(str(path))
        self.mem = np.zeros(int(meta["n_mem"]))
        self.pointer = ctypes.c_void_p(self.mem.ctypes.data)
        self.functions = []
        for name in entries:
            fn = getattr(self._lib, name)
            fn.argtypes = [ctypes.c_void_p]
            fn.restype = ctypes.c_int
            self.functions.append(fn)


def load_library(
    name: str,
    build: Callable[[], Built],
    what: str,
    modules: Iterable[str | Path],
    entries: tuple[str, ...],
) -> Library:
    """:func:`compile_library` under :func:`cache_key` ``(what, modules)``, loaded."""
    path, meta = compile_library(name, build, cache_key(what, modules))
    return Library(path, meta, entries)
