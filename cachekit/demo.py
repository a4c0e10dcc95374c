"""The main job on the embedded default: what README's first command runs.

toy LeRobot dataset -> tiny real teachers saved as checkpoint directories (OFT family: two
cameras, proprio, bidirectional Llama, 56 hidden states; CogACT family: one camera, causal Llama,
cognition feature, DiT head) -> a cache per teacher -> verify (storage integrity, then recompute
with the teacher: bitwise) -> info. Idempotent: complete caches are verified again rather than
rebuilt (``--fresh`` starts over).
"""

from __future__ import annotations

import shutil
from pathlib import Path

from .build import BuildOptions, build
from .info import cache_info, format_info
from .recompute import recompute
from .teachers import load_teacher, save_teacher
from .toy import make_toy_dataset
from .verify import verify

__all__ = ["run_demo"]

TEACHERS = ("tiny-oft", "tiny-cogact")


def run_demo(out: str | Path, *, fresh: bool = False) -> int:
    """Run the demo under ``out``; returns 0 when every cache verifies and recomputes bitwise."""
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
    for preset in TEACHERS:
        ckpt = out / "teachers" / preset
        if not (ckpt / "config.json").exists():
            print(f"\n== teacher {preset} (seeded random init) -> {ckpt}")
            save_teacher(load_teacher(preset), ckpt, overwrite=True)
        cache = out / f"{preset}.zarr"
        print(f"\n== build {ckpt} -> {cache}")
        build(BuildOptions(dataset=str(dataset), teacher=str(ckpt), out=str(cache), resume=True, shard_rows=32, num_workers=2))
        rep = verify(str(cache))
        print(f"== verify: {'OK' if rep.ok else 'FAILED'} ({rep.shards} shards, fingerprint {rep.recomputed_fingerprint})")
        for p in rep.problems:
            print(f"   {p.array} shard {p.shard}: {p.kind}: {p.detail}")
        again = recompute(str(cache), str(ckpt))
        for r in again.arrays:
            print(f"== recompute {r.array}: {r.differing} of {r.elements} elements differ, max {r.max_ulps} ulps")
        ok &= rep.ok and again.ok
        print(format_info(cache_info(str(cache))))
    print(f"\ndemo {'OK' if ok else 'FAILED'}: caches under {out}")
    return 0 if ok else 1
