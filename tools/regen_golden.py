"""Regenerate the example manifest shown in docs/format.md and used by tests/test_manifest.py.

Run it when the manifest schema (schemas/manifest.py) or the synthetic-cogact teacher changes, i.e.
when tests/test_manifest.py fails because the example no longer validates:

    ./dev run python tools/regen_golden.py

It builds the toy dataset (2 episodes) and a synthetic-cogact cache in a temporary directory, takes
the sealed manifest from the cache's root zarr.json, writes tests/cases/example_manifest.json and
replaces the JSON block between the markers in docs/format.md.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BEGIN, END = "<!-- example-manifest:begin -->", "<!-- example-manifest:end -->"


def main() -> None:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from cachekit.build import BuildOptions, build
    from cachekit.toy import make_toy_dataset

    with tempfile.TemporaryDirectory() as tmp:
        cwd = os.getcwd()
        os.chdir(tmp)  # relative paths, so the example carries no machine-specific directory
        try:
            make_toy_dataset("toy", episodes=2, seed=0)
            build(
                BuildOptions(
                    dataset="toy",
                    teacher="synthetic-cogact",
                    out="cache.zarr",
                    shard_rows=16,
                    num_workers=0,
                    progress=False,
                )
            )
            manifest = json.loads(Path("cache.zarr/zarr.json").read_text())["attributes"]["cachekit"]
        finally:
            os.chdir(cwd)
    text = json.dumps(manifest, indent=2)
    (REPO / "tests" / "cases" / "example_manifest.json").write_text(text + "\n")
    doc = REPO / "docs" / "format.md"
    body = doc.read_text()
    block = f"{BEGIN}\n```json\n{text}\n```\n{END}"
    doc.write_text(re.sub(re.escape(BEGIN) + ".*?" + re.escape(END), lambda _m: block, body, flags=re.S))
    print(f"wrote {doc} and tests/cases/example_manifest.json ({len(text.splitlines())} lines)")


if __name__ == "__main__":
    main()
