"""Builds over damaged copies of the toy LeRobot dataset: one line naming what is wrong, exit 2, no Hub.

Each copy is damaged as a disk, a partial download or a hand edit would: a truncated video, a
flipped byte in a data parquet, a deleted metadata or video file; plus an option lerobot would only
reject halfway through the build.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import REPO, copy_dataset, run_cli

FAST = ["--teacher", "synthetic-cogact", "--quiet", "--shard-rows", "16", "--batch-size", "4"]


def build(dataset: Path, out: Path, *extra: str, workers: int = 0, check: int | None = 2) -> str:
    """The one line a failing build prints (asserting it is one line)."""
    res = run_cli(
        "build", "--dataset", str(dataset), "--out", str(out), *FAST, "--num-workers", str(workers), *extra, check=check
    )
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


def test_unknown_video_backend_is_refused_before_the_output_exists(toy_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.zarr"
    line = build(toy_root, out, "--video-backend", "garbage")
    assert line == "cachekit build: error: --video-backend 'garbage': unknown; lerobot decodes with torchcodec or pyav"
    assert not out.exists()


def test_truncated_video_names_episode_frame_and_file(toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "ds")
    video = ds / "videos" / "observation.images.image" / "chunk-000" / "file-000.mp4"
    os.truncate(video, video.stat().st_size // 2)
    out = tmp_path / "c.zarr"
    line = build(ds, out, workers=1)  # the error crosses a DataLoader worker, as in a default build
    m = re.fullmatch(
        rf"cachekit build: error: dataset {ds}: cannot read episode (\d+), frame (\d+) from "
        r"videos/observation\.images\.image/chunk-000/file-000\.mp4: (\w+): .+ \(the shards committed so far "
        rf"stay in {out}: rerun with --resume once the dataset is fixed\)",
        line,
    )
    assert m, line
    assert m.group(3) == "InvalidDataError"  # PyAV's, from the truncated stream: the wrist video is intact
    assert "Traceback" not in line


def test_flipped_byte_in_a_data_parquet_names_the_file(toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "ds")
    data = ds / "data" / "chunk-000" / "file-000.parquet"
    raw = bytearray(data.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    data.write_bytes(bytes(raw))
    out = tmp_path / "c.zarr"
    line = build(ds, out)
    assert line.startswith(
        f"cachekit build: error: dataset {ds}: data/chunk-000/file-000.parquet (episodes 0-3, all frames) "
        "is unreadable ("
    ), line
    assert not out.exists(), "the dataset is checked before the output is created"


def test_missing_video_file_is_named(toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "ds")
    (ds / "videos" / "observation.images.wrist_image" / "chunk-000" / "file-000.mp4").unlink()
    line = build(ds, tmp_path / "c.zarr")
    assert line == (f"cachekit build: error: {ds} is not a complete LeRobot v3 dataset: missing "
                    "videos/observation.images.wrist_image/chunk-000/file-000.mp4 (episode 0)")


def test_missing_episode_metadata_never_reaches_the_hub(toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "ds")
    (ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").unlink()
    out = tmp_path / "c.zarr"
    # A user's environment: no offline switch set (tests/conftest.py sets one for the test process), and
    # a Hub endpoint that refuses connections, so a request would show as a connection error.
    env = {k: v for k, v in os.environ.items() if k not in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE")}
    env["HF_ENDPOINT"] = "http://127.0.0.1:9"
    proc = subprocess.run([sys.executable, "-m", "cachekit", "build", "--dataset", str(ds), "--out", str(out), *FAST,
                           "--num-workers", "0"], capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == (f"cachekit build: error: {ds} is not a complete LeRobot v3 dataset: missing "
                           "meta/episodes/chunk-*/file-*.parquet (episode metadata)\n")
    assert not out.exists()


def test_hub_offline_is_scoped_to_its_block() -> None:
    import datasets.config
    import huggingface_hub.constants as hub
    from huggingface_hub import HfApi
    from huggingface_hub.errors import OfflineModeIsEnabled

    from cachekit.source import hub_offline

    before = (hub.HF_HUB_OFFLINE, datasets.config.HF_HUB_OFFLINE, dict(os.environ))
    hub.HF_HUB_OFFLINE = datasets.config.HF_HUB_OFFLINE = False  # as in a user's process
    try:
        with hub_offline(), pytest.raises(OfflineModeIsEnabled):
            # refused before any connection is attempted (the endpoint would refuse one anyway)
            HfApi(endpoint="http://127.0.0.1:9").list_repo_refs("someone/dataset", repo_type="dataset")
        assert hub.HF_HUB_OFFLINE is False and datasets.config.HF_HUB_OFFLINE is False
        assert dict(os.environ) == before[2]
    finally:
        hub.HF_HUB_OFFLINE, datasets.config.HF_HUB_OFFLINE = before[:2]
