"""The import graph of a source tree, read with ``ast`` (nothing is imported or run).

A module is named by its path below the tree's root, dotted: ``clipmesh_addon/session.py`` is
``clipmesh_addon.session``, ``clipmesh/worker/__init__.py`` is ``clipmesh.worker`` and the
root's own ``__init__.py`` (the extension package) is ``""``. The Blender side's relative
``from ..clipmesh import protocol`` and the engine's absolute ``import clipmesh.protocol`` so
name the same file, as they do at run time (Blender loads the root as a package, the worker puts
the root on ``sys.path``). A file in a folder without ``__init__.py`` (``scripts/``) runs with its
folder on ``sys.path``, so its absolute imports also find its neighbours.

Every ``import`` and ``from ... import`` counts, at module level and inside functions, classes
and ``if`` blocks alike. An edge goes to the module an import needs:

- ``import a.b`` needs ``a.b`` (the packages Python initializes on the way are not edges);
- ``from p import x`` needs the submodule ``p.x`` when there is one, else ``p`` itself, for
  the name ``x`` its ``__init__`` defines.

So the usual idiom is no cycle: a package's ``__init__`` importing its submodules
(``from . import x``: an edge package -> submodule) while those import each other
(``from . import y``: submodule -> submodule). A submodule that takes a name defined in its
package's ``__init__`` (``from . import NAME``) is an edge submodule -> package, and a cycle
when that ``__init__`` imports the submodule, since the name may not be defined yet.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

__all__ = ["ROOT_MODULE", "Import", "SourceTree", "module_name", "python_files"]

# The name of the tree root's own __init__.py.
ROOT_MODULE = ""


@dataclass(frozen=True)
class Import:
    """One imported module, as one import statement of ``source`` names it."""

    source: str  # the importing file, relative to the tree's root (posix)
    line: int
    target: str  # absolute module name; tree-relative for the tree's own modules
    file: str | None  # the tree's file it resolves to; None outside the tree or unresolved
    own: bool  # whether ``target`` belongs to the tree (relative, or a name of the tree's)

    @property
    def unresolved(self) -> bool:
        """The import names a module of the tree that the tree lacks."""
        return self.own and self.file is None

    def __str__(self) -> str:
        return f"{self.source}:{self.line} imports {self.target or '<root package>'}"


def module_name(path: str) -> str:
    """The module name of the tree's file ``path`` (posix, relative to the root)."""
    parts = path.removesuffix(".py").split("/")
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def python_files(root: Path, entries: Iterable[str]) -> dict[str, str]:
    """The source text of the ``.py`` files of the ``entries`` (files or folders) of ``root``,
    by path relative to ``root``, less Python caches."""
    files = {}
    for entry in entries:
        path = root / entry
        for file in [path] if path.is_file() else sorted(path.rglob("*.py")):
            relative = file.relative_to(root).as_posix()
            if file.suffix == ".py" and "__pycache__" not in relative.split("/"):
                files[relative] = file.read_text(encoding="utf-8")
    return files


def _parent(module: str) -> str:
    return module.rpartition(".")[0]


def _join(package: str, name: str | None) -> str:
    return ".".join(part for part in (package, name) if part)


class SourceTree:
    """The modules of a source tree and the imports between them.

    Args:
        files: source text by path (posix, relative to the tree's root); only ``.py`` files.
        own_paths: paths of the project's modules besides those the tree holds (a tree built
            from a zip passes the checkout's), so that importing one the tree lacks counts as
            unresolved rather than as the standard library or third-party.
    """

    def __init__(self, files: Mapping[str, str], own_paths: Iterable[str] = ()):
        self.files = {path: text for path, text in files.items() if path.endswith(".py")}
        self.modules = {module_name(path): path for path in self.files}
        self._own_modules = set(self.modules) | {module_name(path) for path in own_paths}
        self._own_names = {module.split(".")[0] for module in self._own_modules} - {ROOT_MODULE}
        self._trees = {path: ast.parse(text, filename=path) for path, text in self.files.items()}
        self._imports = {path: self._read_imports(path) for path in self.files}

    @classmethod
    def from_folder(cls, root: Path, entries: Iterable[str], **kwargs) -> SourceTree:
        """The tree of the ``.py`` files of the ``entries`` (files or folders) of ``root``."""
        return cls(python_files(root, entries), **kwargs)

    def imports(self, path: str | None = None) -> list[Import]:
        """Every import of ``path``, or of the whole tree."""
        paths = [path] if path is not None else sorted(self.files)
        return [found for p in paths for found in self._imports[p]]

    def unresolved(self) -> list[Import]:
        """The imports of the tree's own modules that it lacks (or of names they lack)."""
        return [found for found in self.imports() if found.unresolved]

    def graph(self) -> dict[str, set[str]]:
        """The tree's files, each with the files it imports."""
        edges: dict[str, set[str]] = {path: set() for path in self.files}
        for found in self.imports():
            if found.file is not None:
                edges[found.source].add(found.file)
        return edges

    def cycles(self) -> list[list[str]]:
        """One import cycle per strongly connected group of files, as ``[a, b, ..., a]``."""
        graph = self.graph()
        return [_cycle_through(group, graph) for group in _strongly_connected(graph)]

    # Reading the imports.

    def _read_imports(self, path: str) -> list[Import]:
        found = []
        for node in ast.walk(self._trees[path]):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    found.append(self._absolute(path, node.lineno, alias.name))
            elif isinstance(node, ast.ImportFrom):
                found.extend(self._from_import(path, node))
        # Names taken from one module by one statement are one import.
        return list(dict.fromkeys(found))

    def _package_of(self, path: str) -> str:
        module = module_name(path)
        return module if path.endswith("__init__.py") else _parent(module)

    def _absolute(self, path: str, line: int, name: str) -> Import:
        """``import name``: the file's own folder first when it is no package (``sys.path``)."""
        folder = path.rpartition("/")[0]
        if folder and f"{folder}/__init__.py" not in self.files:
            local = _join(folder.replace("/", "."), name)
            if local in self._own_modules:
                return Import(path, line, local, self.modules.get(local), own=True)
        own = name.split(".")[0] in self._own_names
        return Import(path, line, name, self.modules.get(name) if own else None, own)

    def _from_import(self, path: str, node: ast.ImportFrom) -> list[Import]:
        if node.level == 0:
            base = self._absolute(path, node.lineno, node.module or "")
            if not base.own:
                return [base]
            package = base.target
        else:
            package = self._package_of(path)
            for _ in range(node.level - 1):
                if package == ROOT_MODULE:
                    # Beyond the top-level package: an ImportError at run time.
                    return [Import(path, node.lineno, "." * node.level, None, own=True)]
                package = _parent(package)
            package = _join(package, node.module)
        found = []
        for alias in node.names:
            submodule = _join(package, alias.name)
            if alias.name != "*" and submodule in self.modules:
                found.append(
                    Import(path, node.lineno, submodule, self.modules[submodule], own=True)
                )
            elif (
                package in self.modules
                # A module taking a name from itself names a submodule that is not there.
                and self.modules[package] != path
                and self._defines(package, alias.name)
            ):
                found.append(Import(path, node.lineno, package, self.modules[package], own=True))
            else:
                target = package if alias.name == "*" else submodule
                found.append(Import(path, node.lineno, target, None, own=True))
        return found

    def _defines(self, module: str, name: str) -> bool:
        """Whether ``module`` binds ``name`` at its top level (``*``: whether it exists)."""
        if name == "*":
            return True
        names = _top_level_names(self._trees[self.modules[module]])
        # A star import or a module __getattr__ may define any name.
        return name in names or "*" in names or "__getattr__" in names


def _top_level_names(tree: ast.Module) -> set[str]:
    """The names a module binds when it runs: definitions, assignments and imports at its top
    level, including inside top-level ``if``, ``try`` and ``with`` blocks."""
    names: set[str] = set()
    pending: list[ast.stmt] = list(tree.body)
    while pending:
        node = pending.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            names.add(node.name)
        elif isinstance(node, ast.Import | ast.ImportFrom):
            for alias in node.names:
                names.add(alias.asname or alias.name.split(".")[0])
        elif isinstance(node, ast.Assign | ast.AnnAssign | ast.AugAssign | ast.For):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            for target in targets:
                names.update(n.id for n in ast.walk(target) if isinstance(n, ast.Name))
        if isinstance(node, ast.If | ast.Try | ast.With | ast.For | ast.While):
            for block in ("body", "orelse", "finalbody"):
                pending.extend(getattr(node, block, []))
            for handler in getattr(node, "handlers", []):
                pending.extend(handler.body)
    return names


def _strongly_connected(graph: Mapping[str, set[str]]) -> list[list[str]]:
    """Tarjan's strongly connected components that hold a cycle (more than one node, or a node
    importing itself), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for successor in sorted(graph[node]):
            if successor not in index:
                visit(successor)
                low[node] = min(low[node], low[successor])
            elif successor in on_stack:
                low[node] = min(low[node], index[successor])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1 or node in graph[node]:
                groups.append(sorted(group))

    # The graphs are a few hundred modules, far below the recursion limit.
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 2 * len(graph) + 100))
    try:
        for node in sorted(graph):
            if node not in index:
                visit(node)
    finally:
        sys.setrecursionlimit(limit)
    return groups


def _cycle_through(group: list[str], graph: Mapping[str, set[str]]) -> list[str]:
    """A shortest cycle from ``group``'s first node back to it, inside the group."""
    start, members = group[0], set(group)
    previous: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for successor in sorted(graph[node] & members):
                if successor == start:
                    chain = [node]  # back from node to start
                    while chain[-1] != start:
                        chain.append(previous[chain[-1]])
                    return [*reversed(chain), start]
                if successor not in previous:
                    previous[successor] = node
                    following.append(successor)
        frontier = following
    raise AssertionError(f"{group} holds no cycle")
