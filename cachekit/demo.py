"""The main job on the embedded default: what README's first command runs.

toy LeRobot dataset -> a cache per synthetic teacher (OFT-shaped and CogACT-shaped) -> verify ->
info. Idempotent: an existing complete cache is verified again rather than rebuilt (``--fresh``
starts over).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .build import BuildOptions, build
from .info import cache_info, format_info
from .toy import make_toy_dataset
from .verify import verify

__all__ = ["run_demo"]


def run_demo(out: str | Path, *, fresh: bool = False) -> int:
    """Run the demo under ``out``; returns 0 when every cache verifies."""
    out = Path(out)
    if fresh and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    dataset = out / "toy-dataset"
    if not (dataset / "meta" / "info.json").exists():
        if dataset.exists():
            shutil.rmtree(dataset)  # an interrupted earlier generation
        print(f"== toy dataset -> {dataset}")
        make_toy_dataset(dataset)
    ok = True
    for teacher in ("synthetic-oft", "synthetic-cogact"):
        cache = out / f"{teacher}.zarr"
        print(f"\n== build {teacher} -> {cache}")
        build(BuildOptions(dataset=str(dataset), teacher=teacher, out=str(cache), resume=True, shard_rows=64, num_workers=2))
        rep = verify(str(cache))
        print(f"== verify: {'OK' if rep.ok else 'FAILED'} ({rep.shards} shards, fingerprint {rep.recomputed_fingerprint})")
        for p in rep.problems:
            print(f"   {p.array} shard {p.shard}: {p.kind}: {p.detail}")
        ok &= rep.ok
        print(format_info(cache_info(str(cache))))
    return 0 if ok else 1
