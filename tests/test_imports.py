"""One-way imports: the module-level import graph of the cachekit package has no cycle.

The graph is built from the source with ``ast`` (nothing is imported), over every module of every
package pyproject.toml maps (``cachekit``, ``cachekit.server`` from server/, ``cachekit.schemas``
from schemas/). An edge A -> B means importing A runs B first: ``import B``, ``from B import x``,
``from . import B`` (a submodule), ``from .pkg import name`` (pkg's ``__init__``), and the
``__init__`` of every package on B's path that is not already being imported around A. Imports
under ``if TYPE_CHECKING:`` are never edges. Imports inside functions run later, so they cannot
break an import; a second test counts them too, so a cycle is not hidden by deferring one side.

Run it alone with ``./dev test tests/test_imports.py``.
"""

from __future__ import annotations

import ast
import subprocess
import sys
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def package_dirs(repo: Path = REPO) -> dict[str, Path]:
    """Package name -> directory, as pyproject.toml's ``[tool.setuptools] package-dir`` maps them."""
    conf = tomllib.loads((repo / "pyproject.toml").read_text())["tool"]["setuptools"]
    return {name: repo / path for name, path in conf["package-dir"].items()}


def find_modules(roots: dict[str, Path]) -> dict[str, Path]:
    """Every module under the mapped package directories: dotted name -> file."""
    modules: dict[str, Path] = {}
    for pkg, root in roots.items():
        for path in sorted(root.rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            name = ".".join([pkg, *parts])
            if name not in modules:  # a mapped subpackage (server/) wins over a same-named folder
                modules[name] = path
    return modules


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _module_level_imports(body: list[ast.stmt], deferred: bool = False) -> list[ast.Import | ast.ImportFrom]:
    """Import statements that run when the module is imported: not inside functions, not under
    ``if TYPE_CHECKING:`` (its ``else`` still runs); class bodies, ``try``, ``with`` and other
    ``if`` branches do run. ``deferred=True``: the imports inside functions too."""
    out: list[ast.Import | ast.ImportFrom] = []
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            out.append(node)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node.test):
                out += _module_level_imports(node.body, deferred)
            out += _module_level_imports(node.orelse, deferred)
        elif isinstance(node, ast.Try | ast.TryStar):
            for block in (node.body, node.orelse, node.finalbody, *(h.body for h in node.handlers)):
                out += _module_level_imports(block, deferred)
        elif isinstance(node, ast.With | ast.ClassDef | ast.For | ast.While):
            out += _module_level_imports(node.body, deferred)
        elif deferred and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            out += _module_level_imports(node.body, deferred)
    return out


def import_graph(modules: dict[str, Path], deferred: bool = False) -> dict[str, set[str]]:
    """Module -> the modules of ``modules`` it imports at module level (see the module docstring)."""
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        package = name if is_pkg else name.rpartition(".")[0]
        ancestors = {".".join(name.split(".")[:i]) for i in range(1, name.count(".") + 2)}
        deps: set[str] = set()

        def add(target: str) -> None:
            parts = target.split(".")
            for i in range(1, len(parts)):  # the packages on the way are imported first
                prefix = ".".join(parts[:i])
                if prefix in modules and prefix not in ancestors:
                    deps.add(prefix)
            if target in modules and target != name:
                deps.add(target)

        for node in _module_level_imports(ast.parse(path.read_text(), str(path)).body, deferred):
            if isinstance(node, ast.Import):
                for alias in node.names:
                    add(alias.name)
                continue
            if node.level:
                base_parts = package.split(".")
                if node.level > 1:
                    base_parts = base_parts[: len(base_parts) - (node.level - 1)]
                base = ".".join([*base_parts, *([node.module] if node.module else [])])
            else:
                base = node.module or ""
            attributes = False
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                if sub in modules:
                    add(sub)
                else:
                    attributes = True
            if attributes:  # names defined in base itself: base must have run (even an ancestor)
                add(base)
                if base in modules and base != name:
                    deps.add(base)
        graph[name] = deps
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as ``[a, b, ..., a]``, or None. Deterministic (sorted traversal)."""
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt):], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_no_import_cycles() -> None:
    """Importing any module never meets a module that is half imported."""
    cycle = find_cycle(import_graph(find_modules(package_dirs())))
    assert cycle is None, "module-level import cycle: " + " -> ".join(cycle)


def test_no_cycles_hidden_in_functions() -> None:
    """One-way imports by design: an import moved into a function to dodge a cycle (``from .writer
    import manifest_digest`` in the reader, ``from .prismatic import FAMILIES`` in the checkpoint
    code) still ties two modules both ways. Lazy imports of heavy dependencies stay fine; they just
    must not point back."""
    cycle = find_cycle(import_graph(find_modules(package_dirs()), deferred=True))
    assert cycle is None, "import cycle (through imports inside functions): " + " -> ".join(cycle)


def test_graph_sees_the_package() -> None:
    """The graph is real: every mapped package, known edges of each kind, none inside functions."""
    modules = find_modules(package_dirs())
    assert {"cachekit", "cachekit.server", "cachekit.schemas", "cachekit.teachers.prismatic",
            "cachekit.server.app", "cachekit.schemas.manifest"} <= set(modules)
    assert "cachekit.server" in modules and modules["cachekit.server"].parent.name == "server"
    graph = import_graph(modules)
    assert "cachekit.store" in graph["cachekit.reader"]  # from .store import ...
    assert "cachekit.dtypes" in graph["cachekit"]  # from . import dtypes (a submodule)
    assert "cachekit.store" in graph["cachekit.server.paths"]  # from ..store import ... across the mapping
    assert "cachekit.teachers" in graph["cachekit.source"]  # from .teachers.base: teachers/__init__ runs first
    assert "cachekit.teachers.base" in graph["cachekit.source"]
    assert graph["cachekit.__main__"] == {"cachekit.cli"}
    # the CLI imports lazily
    cli_halves = {"cachekit", "cachekit.cli_models", "cachekit.cli_teachers"}
    assert not graph["cachekit.cli"] - cli_halves, graph["cachekit.cli"]
    assert not graph["cachekit.cli_models"] - {"cachekit"}, graph["cachekit.cli_models"]  # its model-side half too
    assert not graph["cachekit.cli_teachers"] - {"cachekit", "cachekit.cli_models"}, graph["cachekit.cli_teachers"]


def test_finds_a_cycle_and_ignores_deferred_imports(tmp_path: Path) -> None:
    """The checker itself can fail: a two-module cycle is found; one deferred to a function or
    hidden under TYPE_CHECKING is not a cycle."""
    pkg = tmp_path / "p"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from .sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from .. import c\n"
                                      "def f():\n    from ..a import x\n")
    (pkg / "c.py").write_text("import p.a\n")
    graph = import_graph(find_modules({"p": pkg}))
    assert graph["p.a"] == {"p.sub", "p.sub.b"} and graph["p.sub.b"] == set() and graph["p.c"] == {"p.a"}
    assert find_cycle(graph) is None
    (pkg / "sub" / "b.py").write_text("try:\n    from ..c import y\nexcept ImportError:\n    pass\n")
    graph = import_graph(find_modules({"p": pkg}))
    assert find_cycle(graph) == ["p.a", "p.sub.b", "p.c", "p.a"]


def test_public_import_paths() -> None:
    """``from cachekit import CacheDataset, CacheLoader`` (README's path) works and is what the
    modules define; ``import cachekit`` alone does not pay for torch; the old path
    ``cachekit.dataset.CacheLoader`` still works, with a DeprecationWarning."""
    code = (
        "import sys, warnings\n"
        "import cachekit\n"
        "assert 'torch' not in sys.modules, 'import cachekit imported torch'\n"
        "from cachekit import CacheDataset, CacheLoader, CacheReader, CacheWriter\n"
        "import cachekit.dataset, cachekit.loader\n"
        "assert CacheDataset is cachekit.dataset.CacheDataset and CacheLoader is cachekit.loader.CacheLoader\n"
        "with warnings.catch_warnings(record=True) as w:\n"
        "    warnings.simplefilter('always')\n"
        "    from cachekit.dataset import CacheLoader as old\n"
        "assert old is CacheLoader and [x.category for x in w] == [DeprecationWarning], w\n"
        "assert set(cachekit.__all__) >= {'CacheDataset', 'CacheLoader', 'CacheReader', 'CacheWriter'}\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_layers() -> None:
    """Named one-way dependencies (imports inside functions included): the teachers never reach the
    toy environment, the dataset never reaches the loader, the manifest and the stores never reach
    the reader or the writer."""
    graph = import_graph(find_modules(package_dirs()), deferred=True)

    def reach(start: str) -> set[str]:
        seen, todo = set(), [start]
        while todo:
            for nxt in graph[todo.pop()] - seen:
                seen.add(nxt)
                todo.append(nxt)
        return seen

    for module in [m for m in graph if m.startswith("cachekit.teachers")]:
        assert "cachekit.toy" not in reach(module), module
    assert "cachekit.loader" not in reach("cachekit.dataset")
    for module in ("cachekit.manifest", "cachekit.store", "cachekit.remote", "cachekit.codecs", "cachekit.shardio"):
        assert not {"cachekit.reader", "cachekit.writer"} & reach(module), module


def test_architecture_names_every_module() -> None:
    """docs/architecture.md's module table names every module by its path in the repository."""
    text = (REPO / "docs" / "architecture.md").read_text()
    table = {line.split("|")[1].strip() for line in text.splitlines() if line.startswith("| `")}
    named = {part.strip().strip("`") for cell in table for part in cell.split(",")}
    files = {str(p.relative_to(REPO)) for p in find_modules(package_dirs()).values()}
    assert not files - named, f"docs/architecture.md does not name {sorted(files - named)}"
    assert not named - files, f"docs/architecture.md names modules that do not exist: {sorted(named - files)}"
