"""Build overhead: `cachekit build` wall time vs its two stages measured alone, in one run.

    ./dev bench build [--episodes 40] [--teacher synthetic-oft] [--workers 2]

1. decode alone: the build's DataLoader (PreparedRows: lerobot decode + teacher.prepare) iterated
   with the same workers and batches, results dropped;
2. forward alone: teacher.forward over the same prepared batches, held in memory beforehand;
3. the full build (fresh output), same batches.

Prints each wall time and build / max(decode, forward); the target is <= 1.05: the build's
overlap of decode, teacher and writing hides everything but the slower stage. Times exclude
interpreter start-up and imports (all three run in this process after a warm-up).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

from cachekit.build import BuildOptions, _batches, build  # noqa: E402
from cachekit.source import PreparedRows, collate_rows, open_source  # noqa: E402
from cachekit.teachers import load_teacher  # noqa: E402
from cachekit.toy import make_toy_dataset  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--teacher", default="synthetic-oft")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--shard-rows", type=int, default=64)
    ap.add_argument("--workdir", default=None)
    a = ap.parse_args()
    work = Path(a.workdir or tempfile.mkdtemp(prefix="cachekit-bench-build-"))
    ds = work / "toy"
    if not ds.exists():
        make_toy_dataset(ds, episodes=a.episodes, seed=1)
    teacher = load_teacher(a.teacher)
    source = open_source(str(ds), teacher)
    teacher.bind(source.role_stats())
    plan = _batches(range(-(-source.rows // a.shard_rows)), a.shard_rows, source.rows, a.batch_size)

    def loader() -> torch.utils.data.DataLoader:
        return torch.utils.data.DataLoader(PreparedRows(source, teacher), batch_sampler=[i for _, i in plan], num_workers=a.workers,
                                           collate_fn=collate_rows, prefetch_factor=4 if a.workers else None,
                                           multiprocessing_context="spawn" if a.workers else None)

    t0 = time.perf_counter()
    batches = [{k: torch.from_numpy(v) for k, v in b.items() if k.startswith("inputs/")} for b in loader()]
    t_decode = time.perf_counter() - t0
    teacher.forward(batches[0])
    t0 = time.perf_counter()
    for b in batches:
        teacher.forward(b)
    t_forward = time.perf_counter() - t0
    del batches
    out = work / "cache.zarr"
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    build(BuildOptions(dataset=str(ds), teacher=a.teacher, out=str(out), batch_size=a.batch_size, shard_rows=a.shard_rows,
                       num_workers=a.workers, progress=False), log=lambda s: None)
    t_build = time.perf_counter() - t0
    slower = max(t_decode, t_forward)
    print(f"rows {source.rows}, teacher {a.teacher}, workers {a.workers}, batch {a.batch_size}, shard rows {a.shard_rows}")
    print(f"{'stage':22} {'wall s':>8} {'rows/s':>8}")
    for name, t in (("decode+prepare alone", t_decode), ("forward alone", t_forward), ("build (all stages)", t_build)):
        print(f"{name:22} {t:8.2f} {source.rows / t:8.1f}")
    print(f"build / max(decode, forward) = {t_build / slower:.3f}   (target <= 1.05)")


if __name__ == "__main__":
    main()
