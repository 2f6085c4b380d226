"""Fingerprints that go into stage keys: the code a stage function runs, and the data a dataset card names.

Code. A stage's code fingerprint hashes the source of its function (and of the helpers and constants of the
same module it names), plus the source of every `sqs` module it imports, transitively. The import graph is
read with `ast` from the files (nothing is imported, so fingerprinting a training stage does not import
torch): every `import` and `from ... import` counts, inside function bodies too (stages defer their heavy
imports there), and importing `sqs.a.b` counts `sqs/__init__.py` and `sqs/a/__init__.py` as Python runs
them. A module's whole import list counts, not only the functions the stage calls: editing any module a stage
can reach makes it stale, which may recompute more than strictly needed but never serves old results.

A stage function may pin its fingerprint with a `code_version` attribute (`synth.code_version = "2"`): its
fingerprint is then that string and nothing else, so comment or formatting edits anywhere keep its outputs;
bump the string when a change alters what the stage computes.

Data. A dataset card's fingerprint (`card_fingerprint`) hashes the contents of its tables or info files
(`*.json`, `*.pkl`, `*.parquet`, `*.csv` in the root and one folder down) and the names, sizes and modification
times of its data files. A folder with more than SAMPLE_PER_DIR files contributes all its names and the size
and mtime of a fixed sample of them (the SAMPLE_PER_DIR names with the smallest hash), so that nuScenes'
folders of 10^5 images are not stat-ed file by file: a file added, removed or renamed is always seen, a file
rewritten in place with its size kept is seen when it is in the sample. A synthetic card has no data of its
own: its data is the synth stage's output, already keyed.
"""

from __future__ import annotations

import ast
import contextlib
import gc
import hashlib
import json
import os
import sys
from pathlib import Path

import sqs
from sqs.data.files import special
from sqs.pipeline.cache import file_sha256

PACKAGE_DIR = Path(sqs.__file__).resolve().parent
TABLE_SUFFIXES = (".json", ".pkl", ".parquet", ".csv")
SAMPLE_PER_DIR = 256


class CodeIndex:
    """The sources and import graph of a package (default: this checkout's `sqs`), read with `ast`, cached.

    `package_dir` may point at a copy of the package (tests edit a copy and fingerprint against it).
    """

    def __init__(self, package_dir: str | Path = PACKAGE_DIR, package: str = "sqs"):
        self.dir, self.package = Path(package_dir), package
        self._trees: dict[str, ast.Module | None] = {}
        self._imports: dict[str, set] = {}
        self._digests: dict[str, str] = {}
        self._fingerprints: dict = {}
        self._paths: dict[str, Path | None] = {}
        self._sources: dict[str, tuple] = {}

    # -- modules -------------------------------------------------------------------------------------------

    def path_of(self, module: str) -> Path | None:
        """The file of `module` in this package, or None (not ours, or no such module)."""
        if module not in self._paths:
            parts = module.split(".")
            self._paths[module] = None
            if parts[0] == self.package:
                base = self.dir.joinpath(*parts[1:])
                self._paths[module] = next((c for c in (base.with_suffix(".py"), base / "__init__.py")
                                            if c.is_file()), None)
        return self._paths[module]

    def tree(self, module: str) -> ast.Module | None:
        if module not in self._trees:
            path = self.path_of(module)
            self._trees[module] = ast.parse(path.read_bytes(), str(path)) if path else None
        return self._trees[module]

    def digest(self, module: str) -> str:
        if module not in self._digests:
            self._digests[module] = hashlib.sha256(self.path_of(module).read_bytes()).hexdigest()
        return self._digests[module]

    def imports(self, module: str) -> set:
        """Our modules that `module` imports anywhere in its file (function bodies included)."""
        if module not in self._imports:
            tree = self.tree(module)
            is_package = self.path_of(module) is not None and self.path_of(module).name == "__init__.py"
            self._imports[module] = self._imported(_statements(tree), module, is_package) if tree else set()
        return self._imports[module]

    def closure(self, modules) -> list:
        """`modules` and everything they import, transitively (our package only), sorted."""
        seen, todo = set(), [m for m in modules if self.path_of(m)]
        while todo:
            module = todo.pop()
            if module in seen:
                continue
            seen.add(module)
            todo += [m for m in self.imports(module) if m not in seen]
        return sorted(seen)

    def _imported(self, nodes, module: str, is_package: bool) -> set:
        found = set()
        for node in nodes:
            if isinstance(node, ast.Import):
                for alias in node.names:
                    found |= self._with_parents(alias.name)
            elif isinstance(node, ast.ImportFrom):
                base = _absolute(node, module, is_package)
                found |= self._with_parents(base)
                for alias in node.names:  # `from sqs.data import card` imports the module sqs.data.card
                    if self.path_of(f"{base}.{alias.name}"):
                        found.add(f"{base}.{alias.name}")
        return {m for m in found if self.path_of(m)}

    def _with_parents(self, module: str) -> set:
        parts = module.split(".")
        return {".".join(parts[:i]) for i in range(1, len(parts) + 1)}

    # -- functions -----------------------------------------------------------------------------------------

    def fingerprint(self, fn) -> str:
        """16 hex digits for the code `fn` runs (its `code_version` when it declares one)."""
        pinned = getattr(fn, "code_version", None)
        if pinned is not None:
            return "v:" + str(pinned)
        ident = (fn.__module__, fn.__qualname__)
        if ident not in self._fingerprints:
            with _no_gc():
                sources, modules = self._function_sources(fn)
                recipe = {"source": sources, "modules": {m: self.digest(m) for m in self.closure(modules)}}
            blob = json.dumps(recipe, sort_keys=True).encode()
            self._fingerprints[ident] = hashlib.sha256(blob).hexdigest()[:16]
        return self._fingerprints[ident]

    def modules_of(self, fn) -> list:
        """Our modules the function's code reaches (what its fingerprint hashes besides its own source)."""
        return self.closure(self._function_sources(fn)[1])

    def _function_sources(self, fn) -> tuple[list, set]:
        """The source of `fn` and of the same-module definitions it names, and the modules they import."""
        module = fn.__module__
        tree, lines = self._module_source(fn)
        is_package = Path(getattr(sys.modules.get(module), "__file__", "") or "").name == "__init__.py"
        top = _top_level(tree)
        sources, modules, todo, seen = [], set(), [fn.__name__], set()
        if self.path_of(module):
            modules.add(module.rsplit(".", 1)[0])  # the packages above the stage's module run on import
        while todo:
            name = todo.pop()
            if name in seen or name not in top:
                continue
            seen.add(name)
            node = top[name]
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                modules |= self._imported([node], module, is_package) | _named_module(node, name, module,
                                                                                        is_package, self)
                continue
            sources.append("".join(lines[node.lineno - 1:node.end_lineno]))
            modules |= self._imported(_statements(node), module, is_package)
            todo += [n.id for n in ast.walk(node) if isinstance(n, ast.Name)]
            todo += [a for a in _annotation_names(node)]
        return sorted(sources), modules

    def _module_source(self, fn) -> tuple[ast.Module, list]:
        """The parsed module of `fn` and its lines (of our copy of the file when the module is ours)."""
        if fn.__module__ not in self._sources:
            path = self.path_of(fn.__module__)
            if path is None:  # a stage defined outside the package (a test's toy stages)
                import inspect

                path = Path(inspect.getsourcefile(fn))
            text = path.read_text()
            self._sources[fn.__module__] = ast.parse(text, str(path)), text.splitlines(keepends=True)
        return self._sources[fn.__module__]


@contextlib.contextmanager
def _no_gc():
    """Parsing makes many small objects: with torch in the process, the collector's passes over its heap cost
    more than the parsing itself (3x measured), and the trees hold no cycles worth collecting meanwhile."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _statements(node):
    """Every statement in `node`, nested blocks included (imports are statements: expressions need no visit)."""
    todo = [node]
    while todo:
        node = todo.pop()
        yield node
        for name in ("body", "orelse", "finalbody", "handlers", "cases"):
            block = getattr(node, name, None)
            if isinstance(block, list):
                todo.extend(block)


def _absolute(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    parts = module.split(".")
    base = parts if is_package else parts[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _top_level(tree: ast.Module) -> dict:
    """Names bound at module level (in `if`/`try` blocks too, e.g. TYPE_CHECKING imports) -> the binding node."""
    found = {}

    def visit(body):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                found[node.name] = node
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for t in targets:
                    for n in ast.walk(t):
                        if isinstance(n, ast.Name):
                            found[n.id] = node
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                for alias in node.names:
                    found[(alias.asname or alias.name).split(".")[0]] = node
            elif isinstance(node, (ast.If, ast.Try)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)

    visit(tree.body)
    return found


def _named_module(node, name: str, module: str, is_package: bool, index: CodeIndex) -> set:
    """The module a module-level import binds `name` to, when that name is itself a module of ours."""
    if isinstance(node, ast.ImportFrom):
        base = _absolute(node, module, is_package)
        for alias in node.names:
            if (alias.asname or alias.name) == name and index.path_of(f"{base}.{alias.name}"):
                return {f"{base}.{alias.name}"}
    return set()


def _annotation_names(node) -> list:
    """Names inside string annotations (`from __future__ import annotations` keeps them as text)."""
    names = []
    for n in ast.walk(node):
        if isinstance(n, ast.Constant) and isinstance(n.value, str) and n.value.isidentifier():
            names.append(n.value)
    return names


DEFAULT_INDEX = None


def code_fingerprint(fn, index: CodeIndex | None = None) -> str:
    """The fingerprint of `fn` against this checkout's `sqs` (one index per process), or against `index`."""
    global DEFAULT_INDEX
    if index is None:
        DEFAULT_INDEX = DEFAULT_INDEX or CodeIndex()
        index = DEFAULT_INDEX
    return index.fingerprint(fn)


# -- data ---------------------------------------------------------------------------------------------------

def card_fingerprint(card) -> str:
    """16 hex digits for the data a dataset card names (see the module); "" for no card or a synthetic one.
    Computed afresh on every call (a dataset may change under a long-lived driver); a missing root
    fingerprints as missing, so status works on a machine without the data."""
    if card is None or card.format == "synthetic":
        return ""
    h = hashlib.sha256()
    for root in (r for r in (card.root, card.occupancy_root) if r):
        h.update(f"root {root}\n".encode())
        _hash_tree(Path(root), h)
    return h.hexdigest()[:16]


def _table_digest(path: Path) -> str:
    """A table's SHA-256; for a FIFO or a device (a FIFO would block `sqs status` for ever, /dev/zero never end)
    what it is, unread: ingest refuses it by name."""
    try:
        kind = special(os.stat(path).st_mode)
    except OSError as e:  # a dangling symlink
        return f"unreadable ({e.strerror})"
    return kind or file_sha256(path)


def _hash_tree(root: Path, h) -> None:
    if not root.exists():
        h.update(b"missing\n")
        return
    if root.is_file():  # one MCAP file, say
        st = root.stat()
        h.update(f"file {st.st_size} {st.st_mtime_ns}\n".encode())
        return
    for folder, dirs, files in os.walk(root):
        dirs.sort()
        rel = Path(folder).relative_to(root)
        depth = len(rel.parts)
        tables = sorted(f for f in files if depth <= 1 and f.endswith(TABLE_SUFFIXES))
        data = sorted(f for f in files if f not in tables)
        for name in tables:
            h.update(f"table {rel / name} {_table_digest(Path(folder) / name)}\n".encode())
        h.update(f"dir {rel} {len(data)} {hashlib.sha256('/'.join(data).encode()).hexdigest()}\n".encode())
        sample = data if len(data) <= SAMPLE_PER_DIR else sorted(
            data, key=lambda n: hashlib.sha256(n.encode()).digest())[:SAMPLE_PER_DIR]
        for name in sample:
            try:
                st = os.stat(Path(folder) / name)
            except OSError:
                continue
            h.update(f"{rel / name} {st.st_size} {st.st_mtime_ns}\n".encode())

