"""Install cachekit into a new virtual environment from ``pyproject.toml`` alone and import every module.

``tests/test_dependencies.py`` checks the declarations statically (every import declared, every declaration
pinned); this script is the end-to-end check behind it: no extras, no test dependencies, only what
``[project] dependencies`` names (versions constrained to ``requirements.lock``, so pip resolves nothing new).
It takes minutes and needs the package registry, so it is not part of the test suite::

    ./dev run python tools/fresh_venv.py [--venv /tmp/cachekit-fresh]

Exit status 0 when every ``cachekit.*`` module imports, 1 otherwise (each failure printed).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: Run inside the new environment: import every cachekit module (``__main__`` runs the CLI, so it is skipped).
IMPORT_ALL = """
import importlib, pkgutil, sys
import cachekit
failed, n = [], 0
for m in pkgutil.walk_packages(cachekit.__path__, "cachekit."):
    if m.name.endswith("__main__"):
        continue
    n += 1
    try:
        importlib.import_module(m.name)
    except Exception as e:  # noqa: BLE001 - every failure is reported, not only the first
        failed.append(f"{m.name}: {e!r}")
print(f"{n} modules imported from {cachekit.__file__}; {len(failed)} failed")
print("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


def main(argv: list[str] | None = None) -> int:
    """Create the environment, install the project without extras and import every module."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--venv", type=Path, default=None, help="where to create it (default: a temporary directory)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="cachekit-fresh-") as tmp:
        venv = args.venv or Path(tmp) / "venv"
        subprocess.run([sys.executable, "-m", "venv", "--clear", str(venv)], check=True)
        py = str(venv / "bin" / "python")
        pip = [py, "-m", "pip", "install", "-q", "--disable-pip-version-check"]
        subprocess.run([*pip, "-c", str(ROOT / "requirements.lock"), str(ROOT)], check=True)
        # run from the temporary directory, so the checkout's own cachekit/ is not the one imported
        return subprocess.run([py, "-c", IMPORT_ALL], cwd=tmp).returncode


if __name__ == "__main__":
    raise SystemExit(main())
