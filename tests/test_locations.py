"""Where datasets and caches can live: repo ids in lerobot's local cache, fsspec URLs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from cachekit.reader import CacheReader

from .conftest import run_cli

FAST = ["--num-workers", "0", "--quiet", "--shard-rows", "16", "--batch-size", "4", "--teacher", "synthetic-cogact"]


def test_repo_id_resolves_from_the_local_lerobot_cache(
    toy_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import lerobot.utils.constants as constants

    home = tmp_path / "lerobot-home"
    shutil.copytree(toy_root, home / "someone" / "toy")
    monkeypatch.setattr(constants, "HF_LEROBOT_HOME", home)
    out = tmp_path / "c.zarr"
    run_cli("build", "--dataset", "someone/toy", "--out", str(out), *FAST)
    info = json.loads(run_cli("info", str(out), "--json").stdout)
    assert info["provenance"]["dataset"]["repo_id"] == "someone/toy"
    assert info["provenance"]["dataset"]["root"] == str(home / "someone" / "toy")
    res = run_cli("build", "--dataset", "someone/absent", "--out", str(tmp_path / "d.zarr"), *FAST, check=2)
    assert "not found" in res.stderr and "never download" in res.stderr


def test_repo_id_with_explicit_root(toy_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.zarr"
    run_cli("build", "--dataset", "me/toy", "--root", str(toy_root), "--out", str(out), *FAST)
    assert CacheReader(str(out)).manifest.provenance.dataset.repo_id == "me/toy"


def test_build_to_and_read_from_a_file_url(toy_root: Path, tmp_path: Path) -> None:
    local = tmp_path / "local.zarr"
    run_cli("build", "--dataset", str(toy_root), "--out", str(local), *FAST)
    url = f"file://{tmp_path / 'remote.zarr'}"
    run_cli("build", "--dataset", str(toy_root), "--out", url, *FAST)
    a, b = CacheReader(str(local)), CacheReader(url)
    assert a.fingerprint == b.fingerprint
    idx = [0, a.rows - 1, 5, 5]
    ra, rb = a.read_indices(idx), b.read_indices(idx)
    for name in a.array_names:
        assert ra[name].tobytes() == rb[name].tobytes(), name
    assert run_cli("verify", url).returncode == 0
