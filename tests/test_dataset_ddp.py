"""CacheLoader under torchrun: 2 ranks (gloo, CPU) x 2 DataLoader workers each, real processes.

Two launches of tests/_ddp_dataset_worker.py: the first reads epochs 0 and 1 of two caches (192
rows, which divide 2 ranks x batches of 8, and 203, which divide nothing) with ``drop_last`` off and
on, then saves the position after K batches of epoch 1; the second, in new processes, restores it
and reads the rest. Every batch's bytes are checked against the source rows here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import xxhash

from cachekit.dataset import CacheDataset
from cachekit.sampler import CacheSampler

from .conftest import free_port
from .test_dataset import build, source_bits

REPO = Path(__file__).resolve().parents[1]
WORKER = Path(__file__).with_name("_ddp_dataset_worker.py")
K = 3
ROWS = (192, 203)



def torchrun(*args: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(free_port()), str(WORKER), *args]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, f"torchrun failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory):
    tmp = tmp_path_factory.mktemp("ddp")
    caches = [build(tmp / f"c{n}.zarr", n, seed=n) for n in ROWS]
    paths = [p for p, _ in caches]
    torchrun("full", str(tmp / "full.json"), str(tmp), str(K), *paths)
    torchrun("resume", str(tmp / "resume.json"), str(tmp), str(K), *paths)
    return caches, json.loads((tmp / "full.json").read_text()), json.loads((tmp / "resume.json").read_text())


def digest_of(data: dict[str, np.ndarray], rows: list[int]) -> str:
    h = xxhash.xxh3_128()
    for k in sorted(data):
        h.update(np.ascontiguousarray(source_bits(data, k, np.asarray(rows))).tobytes())
    return h.hexdigest()


@pytest.mark.parametrize("which", [0, 1], ids=[f"{n}-rows" for n in ROWS])
@pytest.mark.parametrize("drop_last", [False, True])
def test_every_row_exactly_once_per_epoch(runs, which, drop_last):
    caches, full, _ = runs
    assert full["world_size"] == 2
    n = ROWS[which]
    _, data = caches[which]
    orders = []
    for epoch in (0, 1):
        ranks = full[f"{which}/{drop_last}/{epoch}"]
        assert len(ranks) == 2 and len(ranks[0]) == len(ranks[1]), "ranks must take the same number of steps"
        for batches in ranks:
            for rows, dig in batches:
                assert dig == digest_of(data, rows), "a batch differs from the source rows"
        rows = np.concatenate([np.concatenate([b[0] for b in r]) for r in ranks])
        counts = np.bincount(rows, minlength=n)
        if drop_last:
            assert counts.max() == 1 and counts.sum() == n // 2 * 2
        else:
            assert counts.min() == 1 and counts.sum() == -(-n // 2) * 2  # 203: one row repeated (pad)
        orders.append(rows.tolist())
    assert orders[0] != orders[1], "epochs must differ"


@pytest.mark.parametrize("which", [0, 1], ids=[f"{n}-rows" for n in ROWS])
def test_same_seed_epoch_and_world_size_give_the_same_order_anywhere(runs, which):
    caches, full, _ = runs
    ds = CacheDataset(caches[which][0], arrays=["index/row"])
    for rank in (0, 1):
        sampler = CacheSampler(ds, 8, seed=11, num_workers=2, world_size=2, rank=rank)
        for epoch in (0, 1):
            sampler.set_epoch(epoch)
            assert [list(b) for b in sampler] == [rows for rows, _ in full[f"{which}/False/{epoch}"][rank]]


@pytest.mark.parametrize("which", [0, 1], ids=[f"{n}-rows" for n in ROWS])
def test_resume_in_new_processes_yields_the_rest_bitwise(runs, which):
    _, full, resumed = runs
    for rank in (0, 1):
        assert resumed[f"{which}/resume"][rank] == full[f"{which}/False/1"][rank][K:]
