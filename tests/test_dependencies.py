"""pyproject.toml declares what the code imports, and nothing else.

Every module of the installed packages (``cachekit/``, ``server/``, ``schemas/``) is parsed with
``ast``; each top-level import that is neither the standard library nor cachekit itself is mapped to
its distribution (``importlib.metadata.packages_distributions``) and must be a
``[project].dependencies`` entry. In the other direction every declared dependency must be imported
somewhere, or be listed in :data:`RUNTIME_ONLY` with the reason it is needed without an import.
What the tests import must be declared too (dependencies or the ``test`` extra), and every declared
distribution must be pinned in ``requirements.lock`` at a version its range allows, so README's
test command installs what pyproject promises.
"""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

REPO = Path(__file__).resolve().parents[1]
LIBRARY = ("cachekit", "server", "schemas")  # schemas/ and server/ install as cachekit.schemas, cachekit.server
FIRST_PARTY = {"cachekit", "server", "schemas", "tests"}

# Declared without a cachekit import; each reason says what loads it.
RUNTIME_ONLY = {
    "fsspec": "zarr's FsspecStore imports it when a cache location is a URL (s3://, gs://, file://)",
    "s3fs": "fsspec's implementation of s3://, loaded by protocol name",
    "httptools": "the HTTP parser uvicorn runs under when cachekit serve selects http='httptools'",
}


def canonical(name: str) -> str:
    """PEP 503 normalised distribution name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def imported_modules(roots: list[Path]) -> dict[str, set[str]]:
    """Top-level names of absolute imports under ``roots`` -> the files that import them."""
    found: dict[str, set[str]] = {}
    for root in roots:
        for path in sorted(root.rglob("*.py")):
            tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    names = [node.module]
                else:
                    continue
                for name in names:
                    found.setdefault(name.split(".")[0], set()).add(str(path.relative_to(REPO)))
    return found


def third_party(found: dict[str, set[str]], local: set[str] = frozenset()) -> dict[str, set[str]]:
    """``found`` without the standard library, cachekit's own packages and ``local`` module names."""
    return {m: f for m, f in found.items() if m not in sys.stdlib_module_names and m not in FIRST_PARTY | local}


def distributions(modules: dict[str, set[str]]) -> tuple[dict[str, set[str]], list[str]]:
    """Import names -> {canonical distribution: files}, and the names no installed distribution provides."""
    provides = importlib.metadata.packages_distributions()
    dists: dict[str, set[str]] = {}
    unknown = []
    for module, files in sorted(modules.items()):
        if module not in provides:
            unknown.append(f"{module} (imported by {', '.join(sorted(files))})")
            continue
        for dist in provides[module]:
            dists.setdefault(canonical(dist), set()).update(files)
    return dists, unknown


def declared(pyproject: dict, extra: str | None = None) -> dict[str, Requirement]:
    """The ``[project].dependencies`` (or one optional extra) of a parsed pyproject, by canonical name."""
    project = pyproject["project"]
    entries = project["dependencies"] if extra is None else project["optional-dependencies"][extra]
    return {canonical(r.name): r for r in map(Requirement, entries)}


def undeclared_and_unused(pyproject: dict) -> tuple[list[str], list[str]]:
    """(imported but not declared, declared but neither imported nor runtime-only) for the library."""
    dists, unknown = distributions(third_party(imported_modules([REPO / r for r in LIBRARY])))
    deps = declared(pyproject)
    missing = unknown + [f"{d} (imported by {', '.join(sorted(f))})" for d, f in sorted(dists.items()) if d not in deps]
    unused = sorted(d for d in deps if d not in dists and d not in RUNTIME_ONLY)
    return missing, unused


@pytest.fixture(scope="module")
def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))


def test_every_library_import_is_declared_and_every_dependency_imported(pyproject) -> None:
    missing, unused = undeclared_and_unused(pyproject)
    assert not missing, f"imported by the library but not in [project].dependencies: {missing}"
    assert not unused, (
        f"declared in [project].dependencies but imported nowhere (add to RUNTIME_ONLY with a reason?): {unused}"
    )
    assert set(RUNTIME_ONLY) <= set(declared(pyproject)), "a RUNTIME_ONLY entry is no longer declared"


def test_the_check_catches_the_undeclared_imports_of_the_old_pyproject(pyproject) -> None:
    # pyproject.toml before the dependencies were declared: the same check must name what it missed
    old = {"project": {"dependencies": [
        str(r) for name, r in declared(pyproject).items()
        if name not in {"timm", "safetensors", "tokenizers", "pillow", "google-crc32c"}] + ["httpx>=0.27"]}}
    missing, unused = undeclared_and_unused(old)
    assert sorted(m.split(" ")[0] for m in missing) == ["google-crc32c", "pillow", "safetensors", "timm", "tokenizers"]
    assert unused == ["httpx"]


def test_every_test_import_is_declared(pyproject) -> None:
    tests = REPO / "tests"
    local = {p.stem for p in tests.glob("*.py")}
    dists, unknown = distributions(third_party(imported_modules([tests]), local))
    allowed = set(declared(pyproject)) | set(declared(pyproject, "test"))
    missing = unknown + [
        f"{d} (imported by {', '.join(sorted(f))})" for d, f in sorted(dists.items()) if d not in allowed
    ]
    assert not missing, f"imported by the tests but in neither [project].dependencies nor the test extra: {missing}"


def test_requirements_lock_pins_every_declared_dependency_inside_its_range(pyproject) -> None:
    pins = {}
    for line in (REPO / "requirements.lock").read_text(encoding="utf-8").splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            pins[canonical(name.split("[")[0])] = Version(version)
    problems = []
    for extra in (None, "test"):
        for name, req in declared(pyproject, extra).items():
            if name not in pins:
                problems.append(f"{req} is not pinned in requirements.lock")
            elif not req.specifier.contains(pins[name], prereleases=True):
                problems.append(f"requirements.lock pins {name}=={pins[name]}, outside {req}")
    assert not problems, problems
