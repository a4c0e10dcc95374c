"""One rank of the torchrun job behind tests/test_dataset_ddp.py (gloo, CPU, 2 DataLoader workers).

    python -m torch.distributed.run --nproc-per-node 2 --master-port PORT tests/_ddp_dataset_worker.py \\
        MODE OUT_JSON STATE_DIR K CACHE [CACHE ...]

MODE ``full``: for every cache and ``drop_last`` in (False, True), epochs 0 and 1 through
CacheLoader (seed 11, batch 8, rank and world size from torch.distributed); every batch's rows and
the xxh3-128 of its bytes are gathered on rank 0 and written to OUT_JSON. Then a fresh loader reads
K batches of epoch 1 and saves ``state_dict()`` to STATE_DIR (rank 0 only: a state is rank-independent).
MODE ``resume``: in this new process, a new loader per cache loads that state and records the
remaining batches of epoch 1.
"""

from __future__ import annotations

import json
import os
import sys

import torch
import torch.distributed as dist
import xxhash

from cachekit import CacheDataset, CacheLoader

SEED, BATCH, WORKERS = 11, 8, 2


def batch_record(batch: dict[str, torch.Tensor]) -> tuple[list[int], str]:
    h = xxhash.xxh3_128()
    for k in sorted(batch):
        t = batch[k]
        h.update((t.view(torch.uint16) if t.dtype == torch.bfloat16 else t).contiguous().numpy().tobytes())
    return (batch["index/row"] - 1).tolist(), h.hexdigest()


def loader(path: str, drop_last: bool = False) -> CacheLoader:
    return CacheLoader(CacheDataset(path), BATCH, seed=SEED, num_workers=WORKERS, drop_last=drop_last)


def main() -> None:
    mode, out, state_dir, k, caches = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5:]
    dist.init_process_group("gloo")
    rank = dist.get_rank()
    result: dict[str, object] = {"world_size": dist.get_world_size()}
    for i, path in enumerate(caches):
        state_file = os.path.join(state_dir, f"state-{i}.json")
        if mode == "full":
            for drop_last in (False, True):
                ld = loader(path, drop_last)
                for epoch in (0, 1):
                    ld.set_epoch(epoch)
                    mine = [batch_record(b) for b in ld]
                    everyone: list[object] = [None] * dist.get_world_size()
                    dist.all_gather_object(everyone, mine)
                    result[f"{i}/{drop_last}/{epoch}"] = everyone
            ld = loader(path)
            ld.set_epoch(1)
            it = iter(ld)
            for _ in range(k):
                next(it)
            state = ld.state_dict()
            it.close()
            if rank == 0:
                with open(state_file, "w") as f:
                    json.dump(state, f)
        else:
            with open(state_file) as f:
                state = json.load(f)
            ld = loader(path)
            ld.load_state_dict(state)
            ld.set_epoch(state["epoch"])
            mine = [batch_record(b) for b in ld]
            everyone = [None] * dist.get_world_size()
            dist.all_gather_object(everyone, mine)
            result[f"{i}/resume"] = everyone
        dist.barrier()
    if rank == 0:
        with open(out, "w") as f:
            json.dump(result, f)
    dist.destroy_process_group()


if __name__ == "__main__":
    main()
