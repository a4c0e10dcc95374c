"""`cachekit verify --recompute`: the cache is what its teacher produces on its inputs."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cachekit.dtypes import numpy_dtype
from cachekit.recompute import ulps

from .conftest import REPO, free_port, run_cli


@pytest.fixture(scope="module")
def cache(toy_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("rc") / "c.zarr"
    run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        "synthetic-oft",
        "--out",
        str(out),
        "--num-workers",
        "0",
        "--quiet",
        "--shard-rows",
        "16",
        "--batch-size",
        "4",
    )
    return out


def test_same_teacher_is_bitwise(cache: Path) -> None:
    res = json.loads(
        run_cli("verify", str(cache), "--recompute", "--shards", "2", "--teacher", "synthetic-oft", "--json").stdout
    )
    assert res["ok"] and len(res["shards"]) == 2 and res["shards"] == sorted(res["shards"])
    assert {a["array"]: a["differing"] for a in res["arrays"]} == {"teacher/hidden": 0, "teacher/actions": 0}
    hidden = next(a for a in res["arrays"] if a["array"] == "teacher/hidden")
    from cachekit.reader import CacheReader

    r = CacheReader(str(cache))
    rows = sum(r.shard_range(s)[1] - r.shard_range(s)[0] for s in res["shards"])
    assert hidden["elements"] == rows * 56 * 4096
    all_ = json.loads(run_cli("verify", str(cache), "--recompute", "--teacher", "synthetic-oft", "--json").stdout)
    assert all_["ok"] and all_["shards"] == list(range(len(all_["shards"])))


def test_other_teacher_is_refused_unless_forced(cache: Path) -> None:
    res = run_cli("verify", str(cache), "--recompute", "--shards", "1", "--teacher", "synthetic-oft@1", check=2)
    assert "is not the teacher of" in res.stderr and "weights_digest" in res.stderr and "--force" in res.stderr
    res = run_cli(
        "verify",
        str(cache),
        "--recompute",
        "--shards",
        "1",
        "--teacher",
        "synthetic-oft@1",
        "--force",
        "--json",
        check=1,
    )
    out = json.loads(res.stdout)
    assert not out["ok"] and out["forced"]
    hidden = next(a for a in out["arrays"] if a["array"] == "teacher/hidden")
    assert hidden["differing"] > 0.5 * hidden["elements"] and hidden["max_ulps"] > 0
    loose = json.loads(
        run_cli(
            "verify",
            str(cache),
            "--recompute",
            "--shards",
            "1",
            "--teacher",
            "synthetic-oft@1",
            "--force",
            "--tolerance",
            str(2**32),
            "--json",
        ).stdout
    )
    assert loose["ok"]


def test_bad_recompute_arguments(cache: Path) -> None:
    assert run_cli("verify", str(cache), "--recompute", "--shards", "1", check=2).stderr == (
        "cachekit verify: error: --recompute needs --teacher (the checkpoint directory or name the cache was built "
        "with)\n"
    )
    assert run_cli(
        "verify", str(cache), "--recompute", "--shards", "x", "--teacher", "synthetic-oft", check=2
    ).stderr == ("cachekit verify: error: --shards takes a number of shards or 'all', got 'x'\n")
    assert run_cli(
        "verify", str(cache), "--recompute", "--shards", "0", "--teacher", "synthetic-oft", check=2
    ).stderr == ("cachekit verify: error: --shards takes a positive number of shards or 'all', got 0\n")


def test_cache_named_after_recompute(cache: Path) -> None:
    # the cache path right after --recompute is the cache, never a shard count
    res = json.loads(
        run_cli("verify", "--recompute", str(cache), "--shards", "1", "--teacher", "synthetic-oft", "--json").stdout
    )
    assert res["ok"] and len(res["shards"]) == 1 and res["location"] == str(cache)


def test_ulps_counts_representable_steps() -> None:
    bf = numpy_dtype("bfloat16")
    one = np.array([1.0], bf)
    nxt = (one.view(np.uint16) + 1).view(bf)
    assert ulps(one, nxt)[0] == 1
    neg = np.array([-0.0], bf)
    pos = np.array([0.0], bf)
    assert ulps(neg, pos)[0] == 0  # -0 and +0 are the same point
    tiny_neg = (neg.view(np.uint16) + 1).view(bf)  # the negative number closest to zero
    assert ulps(tiny_neg, pos)[0] == 1
    a = np.array([1.0, 2.0], np.float32)
    assert list(ulps(a, np.nextafter(a, np.float32(3)))) == [1, 1]


def test_checkpoint_teacher_end_to_end(toy_root: Path, tmp_path: Path) -> None:
    ckpt = tmp_path / "teacher"
    run_cli("init-teacher", "tiny-oft", str(ckpt))
    assert (ckpt / "config.json").is_file() and (ckpt / "model.safetensors").is_file()
    assert "not a transformer preset" in run_cli("init-teacher", "synthetic-oft", str(tmp_path / "x"), check=2).stderr
    out = tmp_path / "c.zarr"
    run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        str(ckpt),
        "--out",
        str(out),
        "--num-workers",
        "0",
        "--quiet",
        "--shard-rows",
        "16",
        "--batch-size",
        "4",
    )
    res = json.loads(
        run_cli("verify", str(out), "--recompute", "--shards", "all", "--teacher", str(ckpt), "--json").stdout
    )
    assert res["ok"] and all(a["differing"] == 0 for a in res["arrays"])
    other = tmp_path / "other"
    run_cli("init-teacher", "tiny-cogact", str(other))
    assert (
        "is not the teacher of"
        in run_cli("verify", str(out), "--recompute", "--shards", "1", "--teacher", str(other), check=2).stderr
    )


def test_transformer_teacher_builds_the_same_in_any_process(toy_root: Path, tmp_path: Path) -> None:
    """tiny-oft (real transformers modules) built in this process with 2 CPU threads and under
    torchrun (2 ranks, OMP_NUM_THREADS=1): bitwise the same cache. Found by tools/gpu_check.py: before
    builds pinned one intra-op thread, the last, one-row batch's actions differed by 7.7e-7."""
    ckpt = tmp_path / "teacher"
    run_cli("init-teacher", "tiny-oft", str(ckpt))
    args = ["--dataset", str(toy_root), "--teacher", str(ckpt), "--num-workers", "0", "--quiet", "--batch-size", "8"]
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # what a process on 2 cores starts with
    try:
        one = json.loads(run_cli("build", *args, "--out", str(tmp_path / "one.zarr"), "--json").stdout)
    finally:
        torch.set_num_threads(before)
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        str(free_port()),
        "-m",
        "cachekit",
        "build",
        *args,
        "--out",
        str(tmp_path / "ddp.zarr"),
    ]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"})
    assert res.returncode == 0, res.stderr
    assert one["rows"] % 8 == 1  # the toy's 57 rows end in a one-row batch, the case that differed
    assert run_cli("diff", str(tmp_path / "one.zarr"), str(tmp_path / "ddp.zarr"), check=None).returncode == 0

