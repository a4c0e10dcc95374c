"""Row reads (``read_rows`` / ``read_indices``) against ``read_shard``, before and after, in one run.

What it measures
    The OFT-shaped rows of tools/bench/read.py (~760 KB a row, ``_common.make_rows``) written once per
    codec variant (``none``: everything uncompressed; ``lz4``: frames blosc-lz4 as ``cachekit
    build`` writes them), then read in interleaved rounds, one pass of every reader per round, each
    pass delivering every row (shuffled: every row once), verify=True throughout:

      shard            ``read_shard(s)`` for every shard (the reference)
      rows-aligned     ``read_rows`` over the shards' own ranges (shard-sized, aligned)
      rows-aligned views  the same with ``views=True`` (views of the decoded shard, as read_shard's)
      rows-offset      ``read_rows`` over shard-sized ranges shifted by half a shard (each spans two
                       shards and cuts chunks), plus the two half ranges at the ends
      indices-shuffled ``read_indices`` over a random permutation in batches of ``--batch`` rows
                       (any order: each batch touches every shard)

    Each row reader runs twice: ``new`` (the library as it is) and ``old`` (the gather path before
    issue #13: ``picked = data[rows]``, verify, ``out[positions] = picked``, copied here from
    cachekit/reader.py at 500b1eb and driven through the same reader's chunk access and
    verification). The consumer touches every delivered byte (a uint64 sum over each array), as a
    trainer does, so memmap views and copies are compared fairly. The page cache is verified warm
    before timing (``fincore``: every byte of the stores resident). Reported: median rows/s over the
    rounds with min-max, and the median over rounds of each reader's time ratio to ``shard`` in the
    same round (paired, so outside load on this shared machine hits both alike).

How to run
    ./dev bench rows            # ~2 min
    ./dev bench rows --rows 512 --rounds 3 --variants none
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import _common as C

VARIANTS = {"none": ("none", "none"), "lz4": ("none", "lz4")}


def old_read_indices(r: Any, indices: Any, names: Any) -> dict[str, np.ndarray]:
    """The row gather of cachekit/reader.py before issue #13 (two fancy-index copies), verbatim but
    for ``self`` -> ``r`` and the row_indices import."""
    from cachekit import dtypes
    from cachekit.reader import row_indices

    idx = row_indices(indices, r.rows)
    names = r._names(names)
    S = r.manifest.shard_rows
    by_shard: dict[int, list[int]] = defaultdict(list)
    for pos, row in enumerate(idx.tolist()):
        by_shard[row // S].append(pos)
    out = {n: np.empty((idx.size, *r.specs[n].row_shape), dtype=dtypes.numpy_dtype(r.specs[n].dtype)) for n in names}
    for shard, positions in sorted(by_shard.items()):
        local = idx[positions] - shard * S
        for name in names:
            Cr = r.specs[name].chunk_rows
            chunk_ids = np.unique(local // Cr)
            slot = {int(k): i for i, k in enumerate(chunk_ids)}
            n_slots = -(-(r.shard_range(shard)[1] - shard * S) // Cr)
            data = r._read_array_chunks(name, shard, None if len(chunk_ids) == n_slots else chunk_ids.tolist())
            if len(chunk_ids) == n_slots:
                rows_in_data = local
            else:
                rows_in_data = np.array([slot[int(x // Cr)] * Cr + int(x % Cr) for x in local], dtype=np.int64)
            picked = data[rows_in_data]
            r._verify_rows(name, shard, local, picked)
            out[name][positions] = picked
    return out


def consume(arrays: dict[str, np.ndarray]) -> int:
    """Touch every delivered byte: a wrapping uint64 sum over each array (bytes past a multiple of 8 as uint8)."""
    total = 0
    for a in arrays.values():
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        n8 = flat.size // 8 * 8
        total += int(flat[:n8].view(np.uint64).sum(dtype=np.uint64)) + int(flat[n8:].sum())
    return total & (2**64 - 1)


def make_passes(path: str, rows: int, S: int, batch: int, seed: int) -> dict[str, Callable[[], int]]:
    from cachekit.reader import CacheReader

    aligned = [(a, min(a + S, rows)) for a in range(0, rows, S)]
    offset = [(0, S // 2), *[(a, min(a + S, rows)) for a in range(S // 2, rows, S)]]
    perm = np.random.default_rng(seed).permutation(rows)
    batches = [perm[i:i + batch] for i in range(0, rows, batch)]

    def shard() -> int:
        r = CacheReader(path)
        return sum(consume(r.read_shard(s)) for s in range(r.num_shards)) & (2**64 - 1)

    def ranges(spans: list[tuple[int, int]], old: bool) -> Callable[[], int]:
        def run() -> int:
            r = CacheReader(path)
            read = (lambda a, b: old_read_indices(r, np.arange(a, b), None)) if old else r.read_rows
            return sum(consume(read(a, b)) for a, b in spans) & (2**64 - 1)
        return run

    def shuffled(old: bool) -> Callable[[], int]:
        def run() -> int:
            r = CacheReader(path)
            read = (lambda i: old_read_indices(r, i, None)) if old else r.read_indices
            return sum(consume(read(i)) for i in batches) & (2**64 - 1)
        return run

    def views(spans: list[tuple[int, int]]) -> Callable[[], int]:
        def run() -> int:
            r = CacheReader(path)
            return sum(consume(r.read_rows(a, b, views=True)) for a, b in spans) & (2**64 - 1)
        return run

    passes = {"shard": shard, "rows-aligned views": views(aligned)}
    for old in (False, True):
        tag = "old" if old else "new"
        passes[f"rows-aligned {tag}"] = ranges(aligned, old)
        passes[f"rows-offset {tag}"] = ranges(offset, old)
        passes[f"indices-shuffled {tag}"] = shuffled(old)
    return passes


def resident(path: str) -> tuple[int, int]:
    """(bytes resident in the page cache, bytes) over every file under ``path``, from ``fincore``."""
    files = [os.path.join(d, f) for d, _, fs in os.walk(path) for f in fs]
    out = subprocess.run(["fincore", "--bytes", "--noheadings", "--raw", "-o", "RES,SIZE", *files],
                         capture_output=True, text=True, check=True).stdout
    res = size = 0
    for line in out.split("\n"):
        if line.strip():
            a, b = line.split()
            res, size = res + int(a), size + int(b)
    return res, size


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rows", type=int, default=768, help="rows to write and read (default 768, ~0.6 GB a variant)")
    ap.add_argument("--shard-rows", type=int, default=256, help="rows per shard (default 256)")
    ap.add_argument("--chunk-rows", type=int, default=16, help="rows per chunk of hidden and frames (default 16)")
    ap.add_argument(
        "--batch", type=int, default=256, help="rows per read_indices batch in the shuffled pass (default 256)"
    )
    ap.add_argument("--rounds", type=int, default=5, help="timed rounds after one warm-up round (default 5)")
    ap.add_argument("--variants", default="none,lz4", help="codec variants, comma list of none,lz4")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/cachekit-bench-rows")
    a = ap.parse_args(argv)

    print(f"machine: {C.machine()}\nat start: {C.pressure()}", flush=True)
    data = C.make_rows(a.rows, a.seed)
    C.drop_path(a.workdir)
    os.makedirs(a.workdir)
    passes: dict[str, Callable[[], int]] = {}
    paths = []
    for v in a.variants.split(","):
        path = os.path.join(a.workdir, f"{v}.zarr")
        C.write_cachekit(path, data, C.specs(*VARIANTS[v], a.chunk_rows, a.shard_rows), a.shard_rows)
        paths.append(path)
        for name, fn in make_passes(path, a.rows, a.shard_rows, a.batch, a.seed).items():
            passes[f"{v} {name}"] = fn
    del data
    gc.collect()

    times: dict[str, list[float]] = defaultdict(list)
    names = list(passes)
    for rnd in range(a.rounds + 1):
        results = {}
        for name in names[rnd % len(names):] + names[:rnd % len(names)]:  # rotate the order each round
            gc.collect()
            t = time.perf_counter()
            results[name] = passes[name]()
            if rnd:
                times[name].append(time.perf_counter() - t)
        for v in a.variants.split(","):  # every reader of a variant delivered the same bytes
            sums = {n: s for n, s in results.items() if n.startswith(v + " ") and "shuffled" not in n}
            if len(set(sums.values())) != 1:
                raise SystemExit(f"readers disagree on the bytes of {v}: {sums}")
        if rnd == 0:
            for p in paths:
                res, size = resident(p)
                print(f"page cache after warm-up: {p}: {res / 1e6:.0f} of {size / 1e6:.0f} MB resident", flush=True)
                if res < size:
                    raise SystemExit(f"{p} is not fully in the page cache: free memory or lower --rows")
        print(f"{'warm-up' if rnd == 0 else f'round {rnd}/{a.rounds}'} done, {C.pressure()}", flush=True)

    lines = []
    for name in names:
        v = name.split()[0]
        rps = [a.rows / t for t in times[name]]
        ratio = [ref / t for ref, t in zip(times[f"{v} shard"], times[name], strict=True)]
        lines.append([name, f"{statistics.median(rps):,.0f}", f"{min(rps):,.0f}-{max(rps):,.0f}",
                      f"{statistics.median(rps) * C.ROW_BYTES / 1e9:.2f}", f"{statistics.median(ratio):.2f}x",
                      f"{min(ratio):.2f}-{max(ratio):.2f}"])
    print(f"\n## Row reads vs read_shard: {a.rows} rows of {C.ROW_BYTES / 1e3:.0f} KB, shard {a.shard_rows}, chunk "
          f"{a.chunk_rows}, shuffled batch {a.batch}, verify on, consumer touches every byte, warm page cache, "
          f"median of {a.rounds} rounds\n")
    print(C.table(lines, ["reader", "rows/s", "min-max", "GB/s", "vs shard (paired)", "min-max"]))
    print(f"\nat the end: {C.pressure()}")
    C.drop_path(a.workdir)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
