"""One rank of the torchrun job behind tests/test_remote.py: CacheLoader over HTTP (gloo, CPU, 2 workers).

    python -m torch.distributed.run --nproc-per-node 2 --master-port PORT tests/_ddp_remote_worker.py OUT_JSON URL

Epochs 0 and 1 of the cache served at URL through ``CacheLoader(CacheDataset(URL), 8, seed=11,
num_workers=2)`` (rank and world size from torch.distributed); every batch's rows and the xxh3-128
of its bytes are gathered on rank 0 and written to OUT_JSON, with each rank's remote-store counters.
"""

from __future__ import annotations

import json
import sys

import torch.distributed as dist
from _ddp_dataset_worker import BATCH, SEED, WORKERS, batch_record  # its sibling script (tests/ is sys.path[0])

from cachekit import CacheDataset, CacheLoader


def main() -> None:
    out, url = sys.argv[1], sys.argv[2]
    dist.init_process_group("gloo")
    loader = CacheLoader(CacheDataset(url, storage_options={"retries": 8}), BATCH, seed=SEED, num_workers=WORKERS)
    result: dict[str, object] = {"world_size": dist.get_world_size()}
    for epoch in (0, 1):
        loader.set_epoch(epoch)
        mine = [batch_record(b) for b in loader]
        everyone: list[object] = [None] * dist.get_world_size()
        dist.all_gather_object(everyone, mine)
        result[str(epoch)] = everyone
    if dist.get_rank() == 0:
        with open(out, "w") as f:
            json.dump(result, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
