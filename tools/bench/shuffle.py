"""Shuffled training epochs through torch's DataLoader: cachekit's CacheLoader against MosaicML
Streaming (shuffled), WebDataset (shard shuffle + shuffle buffer) and HF datasets (``.shuffle()``),
on the same OFT-shaped rows, in one run; plus read amplification and shuffle quality.

What it measures
    The rows of tools/bench/_common.py (~760 KB each: bf16 hidden (56, 4096), two 224x224x3 frames,
    tokens, actions, three int64 index columns) are written once per format. cachekit uses the
    format's defaults: 256-row shards, 16-row chunks for the large arrays (frames blosc-lz4, hidden
    uncompressed), one chunk per shard for the small ones. Every reader then runs full shuffled epochs
    through a ``torch.utils.data.DataLoader`` with ``--workers`` worker processes (default 2) and
    batches of ``--batch-size`` (32), delivering batched torch tensors to the main process, which
    touches only ``index/source_row`` (plus the bytes of one row per batch for the check below).
    One untimed warm-up epoch per reader, then ``--epochs`` timed epochs (each a new epoch / seed);
    the best epoch is reported. An epoch is timed from creating the iterator (worker start-up
    included, for every reader alike) to its last batch.

    Checks, per epoch: every row is delivered exactly once; the first row of every batch matches the
    source bit for bit (xxh3-64 of the hidden state and the primary frame).

    Shuffle quality (cachekit.sampler.shuffle_quality, 1.0 = a uniform shuffle) of each reader's
    delivered order: displacement (global reach), neighbour separation (local mixing) and distinct
    episodes per batch (``EPISODE_LEN``-row episodes), each over its uniform expectation.

    Read amplification (cachekit only): bytes decoded / bytes delivered, counted inside the
    DataLoader workers during the warm-up epoch (each worker reports its own ReadStats).

    ``--quality-only`` skips the data and prints, from the sampler's plan alone, shuffle quality
    and per-worker window memory for several ``window_shards`` at a realistic scale.

Peers (benchmark-only installs: tools/bench/requirements.txt)
    mds     StreamingDataset(shuffle=True, py1e, shuffle_block_size default and = cachekit's window)
    wds     WebDataset(shardshuffle=number of shards).shuffle(buffer), buffer 1000 and = the window
    hf      load_from_disk(...).with_format("numpy").shuffle(seed) (a global shuffle: random rows)

How to run
    /work/main/.venv/bin/python tools/bench/shuffle.py                    # 3072 rows, ~10 min
    /work/main/.venv/bin/python tools/bench/shuffle.py --rows 1024 --only ck,mds
    /work/main/.venv/bin/python tools/bench/shuffle.py --quality-only
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time
import warnings
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import _common as C  # noqa: E402

SOURCE_ROW = "index/source_row"


# -- cachekit ---------------------------------------------------------------------------------------


def ck_specs(chunk_rows: int, shard_rows: int) -> list[Any]:
    """The format's defaults: large arrays chunked, frames lz4, hidden none; small arrays one chunk per shard."""
    from cachekit.schemas import ArraySpec, CodecSpec

    out = []
    for name, (shape, dt, dn) in C.LAYOUT.items():
        big = int(np.prod(shape, dtype=np.int64)) * dt.itemsize >= 16 * 1024
        codec = CodecSpec(name="blosc-lz4", level=5, shuffle="none") if name in C.FRAMES else CodecSpec()
        out.append(ArraySpec(name=name, dtype=dn, row_shape=shape, chunk_rows=chunk_rows if big else shard_rows, codec=codec))
    return out


def ck_epochs(path: str, a: argparse.Namespace) -> Callable[[int], Iterable[Any]]:
    import torch

    from cachekit.dataset import CacheDataset, CacheLoader

    ds = CacheDataset(path)
    loader = CacheLoader(ds, a.batch_size, seed=a.seed, window_shards=a.window_shards, num_workers=a.workers)

    def epoch(e: int) -> Iterable[Any]:
        loader.set_epoch(e)
        for b in loader:
            yield b[SOURCE_ROW], b["teacher/hidden"][0].view(torch.uint16), b["inputs/image_primary"][0]

    return epoch


def ck_amplification(path: str, a: argparse.Namespace) -> tuple[float, int, int]:
    """One epoch with in-worker counting: (read amplification, peak window bytes per worker, decoded bytes)."""
    import torch

    from cachekit.dataset import CacheDataset, CacheLoader

    class Counted(CacheDataset):
        def __getitems__(self, indices):  # type: ignore[no-untyped-def]
            b = super().__getitems__(indices)
            s = self.stats
            b.collated["_stats"] = torch.tensor([os.getpid(), s.bytes_decoded, s.bytes_delivered, s.peak_window_bytes])
            return b

    ds = Counted(path)
    loader = CacheLoader(ds, a.batch_size, seed=a.seed, window_shards=a.window_shards, num_workers=a.workers)
    last: dict[int, list[int]] = {}
    for b in loader:
        pid, *vals = b["_stats"].tolist()
        last[pid] = vals
    dec = sum(v[0] for v in last.values())
    dlv = sum(v[1] for v in last.values())
    return dec / dlv, max(v[2] for v in last.values()), dec


# -- peers ------------------------------------------------------------------------------------------


def mds_epochs(path: str, a: argparse.Namespace, block: int | None) -> tuple[Callable[[int], Iterable[Any]], Callable[[], None]]:
    import torch
    from streaming import StreamingDataset
    from streaming.base.util import clean_stale_shared_memory

    clean_stale_shared_memory()
    kw = {"shuffle_block_size": block} if block else {}
    ds = StreamingDataset(local=path, remote=None, shuffle=True, shuffle_seed=a.seed, batch_size=a.batch_size, **kw)
    loader = torch.utils.data.DataLoader(ds, batch_size=a.batch_size, num_workers=a.workers)

    def epoch(e: int) -> Iterable[Any]:
        for b in loader:  # StreamingDataset moves to its next epoch on each new iteration
            yield b[C.flat_name(SOURCE_ROW)], b[C.flat_name("teacher/hidden")][0], b[C.flat_name("inputs/image_primary")][0]

    def close() -> None:
        nonlocal ds, loader
        del loader, ds
        clean_stale_shared_memory()

    return epoch, close


def wds_epochs(path: str, a: argparse.Namespace, buffer: int) -> Callable[[int], Iterable[Any]]:
    import torch
    import webdataset as wds

    urls = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".tar"))

    def epoch(e: int) -> Iterable[Any]:
        ds = (wds.WebDataset(urls, shardshuffle=len(urls), seed=a.seed + e, empty_check=False)
              .shuffle(buffer).decode())
        loader = torch.utils.data.DataLoader(ds, batch_size=a.batch_size, num_workers=a.workers)
        for b in loader:
            yield b[C.flat_name(SOURCE_ROW) + ".npy"], b[C.flat_name("teacher/hidden") + ".npy"][0], b[C.flat_name("inputs/image_primary") + ".npy"][0]

    return epoch


def hf_epochs(path: str, a: argparse.Namespace) -> Callable[[int], Iterable[Any]]:
    import datasets
    import torch

    datasets.disable_progress_bars()
    base = datasets.load_from_disk(path).with_format("numpy", dtype=None)

    def epoch(e: int) -> Iterable[Any]:
        ds = base.shuffle(seed=a.seed + e)
        loader = torch.utils.data.DataLoader(ds, batch_size=a.batch_size, num_workers=a.workers)
        for b in loader:
            yield b[C.flat_name(SOURCE_ROW)], b[C.flat_name("teacher/hidden")][0], b[C.flat_name("inputs/image_primary")][0]

    return epoch


# -- running and checking ---------------------------------------------------------------------------


def run_epoch(name: str, fn: Callable[[int], Iterable[Any]], e: int, rows: int, ref: dict[str, np.ndarray]) -> tuple[float, np.ndarray]:
    """Time one epoch; check exactly-once delivery and the first row of every batch. Returns (s, order)."""
    order: list[np.ndarray] = []
    t = time.perf_counter()
    for src, hidden, frame in fn(e):
        r = np.asarray(src).reshape(-1) - C.INDEX_OFFSET
        order.append(r)
        first = int(r[0])
        if C.row_digest(np.asarray(hidden)) != ref["hidden"][first] or C.row_digest(np.asarray(frame)) != ref["frame"][first]:
            raise AssertionError(f"{name}: row {first} differs from the source")
    dt = time.perf_counter() - t
    got = np.concatenate(order)
    if got.size != rows or np.unique(got).size != rows:
        raise AssertionError(f"{name}: delivered {got.size} rows ({np.unique(got).size} distinct), expected each of {rows} once")
    return dt, got


def quality_only(a: argparse.Namespace) -> None:
    """Shuffle quality and window memory from the sampler's plan alone, at a realistic scale."""
    from cachekit.sampler import SamplingLayout, plan_epoch, shuffle_quality

    n, S = a.quality_rows, 256
    layout = SamplingLayout(shard_of=np.arange(n) // S, shard_sizes=np.minimum(S, n - np.arange(-(-n // S)) * S), chunk_rows=16,
                            fingerprint="x", selection="all")
    rows = []
    for k in (1, 2, 4, 8, 16):
        plan = plan_epoch(layout, seed=0, epoch=0, batch_size=a.batch_size, num_workers=a.workers, window_shards=k)
        q = shuffle_quality(np.concatenate(plan.batches), a.batch_size, C.EPISODE_LEN)
        rows.append([str(k), str(k * S), f"{k * S * C.ROW_BYTES / 2**20:,.0f}", f"{q['displacement']:.3f}",
                     f"{q['neighbour_separation']:.4f}", f"{q['batch_groups']:.3f}"])
    print(f"## Shuffle quality vs window, {n:,} rows, 256-row shards, 1 rank x {a.workers} workers, batch {a.batch_size} "
          f"(1.0 = uniform shuffle)")
    print(C.table(rows, ["window_shards", "window rows", "window MiB/worker (all arrays)", "displacement",
                         "neighbour separation", f"episodes per batch ({C.EPISODE_LEN}-row episodes)"]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=3072, help="rows (default 3072, ~2.3 GB per format)")
    ap.add_argument("--shard-rows", type=int, default=256)
    ap.add_argument("--chunk-rows", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers (default 2)")
    ap.add_argument("--window-shards", type=int, default=4, help="cachekit shuffle window in shards (default: the library's)")
    ap.add_argument("--epochs", type=int, default=2, help="timed epochs per reader after one warm-up (best reported)")
    ap.add_argument("--only", default="", help="comma list among ck,mds,mds-window,wds,wds-window,hf (default all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--frame-noise", type=float, default=1.0)
    ap.add_argument("--workdir", default="/tmp/cachekit-bench")
    ap.add_argument("--keep", action="store_true", help="keep the written stores (and reuse them on the next run)")
    ap.add_argument("--quality-only", action="store_true")
    ap.add_argument("--quality-rows", type=int, default=100_000)
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if a.quality_only:
        quality_only(a)
        return 0

    import read as R  # the peers' writers, shared with the sequential read benchmark

    readers = ["ck", "mds", "mds-window", "wds", "wds-window", "hf"]
    if a.only:
        readers = [r for r in readers if r in set(a.only.split(","))]
    window_rows = a.window_shards * a.shard_rows
    work = os.path.join(a.workdir, "shuffle")
    stamp = os.path.join(work, f"rows-{a.rows}-{a.shard_rows}-{a.chunk_rows}-{a.seed}-{a.frame_noise}")
    if not (a.keep and os.path.exists(stamp)):
        C.drop_path(work)
    os.makedirs(work, exist_ok=True)
    need = int(a.rows * C.ROW_BYTES * 4 * 1.1)
    if shutil.disk_usage(work).free < need and not os.path.exists(stamp):
        print(f"not enough disk under {work}: need ~{need / 1e9:.1f} GB")
        return 2

    print(f"machine: {C.machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"rows {a.rows} x {C.ROW_BYTES / 1e3:.0f} KB ({a.rows * C.ROW_BYTES / 1e9:.2f} GB), shard {a.shard_rows}, chunk {a.chunk_rows}, "
          f"batch {a.batch_size}, {a.workers} DataLoader workers, cachekit window {a.window_shards} shards ({window_rows} rows)", flush=True)
    paths = {f: os.path.join(work, f) for f in ("ck", "mds", "wds", "hf")}
    ref_path = os.path.join(work, "ref.npz")
    if os.path.exists(stamp):
        refs = dict(np.load(ref_path))
    else:
        data = C.make_rows(a.rows, a.seed, noise=a.frame_noise)
        refs = {"hidden": np.array([C.row_digest(x.view(np.uint16)) for x in data["teacher/hidden"]], dtype=np.uint64),
                "frame": np.array([C.row_digest(x) for x in data["inputs/image_primary"]], dtype=np.uint64)}
        np.savez(ref_path, **refs)
        needed = {r.split("-")[0] for r in readers}
        for fmt in ("ck", "mds", "wds", "hf"):
            if fmt not in needed:
                continue
            t = time.perf_counter()
            if fmt == "ck":
                C.write_cachekit(paths[fmt], data, ck_specs(a.chunk_rows, a.shard_rows), a.shard_rows)
            elif fmt == "mds":
                R.build_mds(paths[fmt], data, a.shard_rows)
            elif fmt == "wds":
                R.build_wds(paths[fmt], data, a.shard_rows)
            else:
                R.build_hf(paths[fmt], data, a.shard_rows)
            os.sync()
            print(f"  wrote {fmt:4s} {C.du(paths[fmt]) / 1e9:5.2f} GB in {time.perf_counter() - t:5.1f}s", flush=True)
        del data
        if a.keep and needed == {"ck", "mds", "wds", "hf"}:
            open(stamp, "w").close()

    from cachekit.sampler import shuffle_quality

    results: dict[str, dict[str, Any]] = {}
    for name in readers:
        close = None
        if name == "ck":
            fn = ck_epochs(paths["ck"], a)
            note = f"CacheLoader, window {a.window_shards} shards ({window_rows} rows)"
        elif name == "mds":
            fn, close = mds_epochs(paths["mds"], a, None)
            note = "StreamingDataset shuffle=True (py1e, default block)"
        elif name == "mds-window":
            fn, close = mds_epochs(paths["mds"], a, window_rows)
            note = f"StreamingDataset shuffle=True (py1e, shuffle_block_size {window_rows})"
        elif name == "wds":
            fn, note = wds_epochs(paths["wds"], a, 1000), "shardshuffle + shuffle(1000)"
        elif name == "wds-window":
            fn, note = wds_epochs(paths["wds"], a, window_rows), f"shardshuffle + shuffle({window_rows})"
        else:
            fn, note = hf_epochs(paths["hf"], a), "Dataset.shuffle(seed) (global, indices mapping)"
        run_epoch(name, fn, 0, a.rows, refs)  # warm-up
        times, orders = [], []
        for e in range(1, a.epochs + 1):
            dt, order = run_epoch(name, fn, e, a.rows, refs)
            times.append(dt)
            orders.append(order)
        q = shuffle_quality(orders[int(np.argmin(times))], a.batch_size, C.EPISODE_LEN)
        res = {"note": note, "times": times, "rows_s": a.rows / min(times), **q}
        if name == "ck":
            res["amp"], res["peak"], _ = ck_amplification(paths["ck"], a)
        results[name] = res
        print(f"  {name:11s} {res['rows_s']:7.0f} rows/s  epochs {', '.join(f'{t:.2f}s' for t in times)}  "
              f"displacement {q['displacement']:.3f}  neighbour sep {q['neighbour_separation']:.4f}  episodes/batch {q['batch_groups']:.3f}"
              + (f"  read amp {res['amp']:.3f}, peak window {res['peak'] / 2**20:.0f} MiB/worker" if name == "ck" else ""), flush=True)
        if close:
            close()

    print()
    print(f"## Shuffled epochs through DataLoader ({a.workers} workers, batch {a.batch_size}), {a.rows} rows of "
          f"{C.ROW_BYTES / 1e3:.0f} KB, warm page cache; quality: 1.0 = uniform shuffle")
    print(C.table([[n, f"{r['rows_s']:,.0f}", f"{r['rows_s'] * C.ROW_BYTES / 1e9:.2f}", f"{r['displacement']:.3f}",
                    f"{r['neighbour_separation']:.4f}", f"{r['batch_groups']:.3f}", f"{r['amp']:.3f}" if "amp" in r else "", r["note"]]
                   for n, r in results.items()],
                  ["reader", "rows/s", "GB/s", "displacement", "neighbour sep.", "episodes/batch", "read amp.", "configuration"]))
    if "ck" in results:
        peers = {n: r["rows_s"] for n, r in results.items() if n != "ck"}
        if peers:
            best = max(peers, key=peers.get)
            ratio = results["ck"]["rows_s"] / peers[best]
            print(f"\nck / best peer ({best}): {ratio:.2f}x (target >= 2x: {'met' if ratio >= 2 else 'missed'}); "
                  f"read amplification {results['ck']['amp']:.3f} (target <= 1.1: {'met' if results['ck']['amp'] <= 1.1 else 'missed'})")
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    if not a.keep:
        C.drop_path(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
