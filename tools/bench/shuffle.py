"""Shuffled training epochs through torch's DataLoader: cachekit's CacheLoader against MosaicML
Streaming (shuffled), WebDataset (shard shuffle + shuffle buffer) and HF datasets (``.shuffle()``),
on the same OFT-shaped rows, in one run; plus read amplification and shuffle quality.

What it measures
    The rows of tools/bench/_common.py (~760 KB each: bf16 hidden (56, 4096), two 224x224x3 frames,
    tokens, actions, three int64 index columns) are written once per format. cachekit uses the
    build's defaults: 256-row shards, 16-row chunks for the large arrays (frames ``auto``, resolved
    on these frames as ``cachekit build`` resolves it; hidden uncompressed), one chunk per shard for
    the small ones. Every reader then runs full shuffled epochs
    through a ``torch.utils.data.DataLoader`` with ``--workers`` worker processes (default 2) and
    batches of ``--batch-size`` (32), delivering batched torch tensors to the main process, which
    touches only ``index/source_row`` (plus the bytes of one row per batch for the check below).
    One untimed warm-up epoch per reader, then ``--epochs`` timed epochs per reader, interleaved
    across readers (so a busy spell on a shared machine hits all of them), each a new epoch / seed;
    the median epoch is reported (all columns from that epoch) with the range over epochs, and the
    ratio to the best peer epoch by epoch (median and range). An epoch is timed from creating the
    iterator (worker start-up included, for every reader alike) to its last batch; "first batch s"
    is the time to the first batch and "rows/s after it" the rate from there to the end (what a long
    epoch sees). CPU ms/row is the CPU time of the main process and its DataLoader workers over rows
    delivered.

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
    ./dev bench shuffle                    # 3072 rows, 4 timed epochs, ~15 min
    ./dev bench shuffle --rows 1024 --only ck,mds
    ./dev bench shuffle --quality-only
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

import _common as C

SOURCE_ROW = "index/source_row"


# -- cachekit ---------------------------------------------------------------------------------------


def ck_specs(chunk_rows: int, shard_rows: int, data: dict[str, np.ndarray]) -> list[Any]:
    """The build's defaults: large arrays chunked, frames ``auto`` (resolved on ``data`` as the build
    resolves it), hidden none; small arrays one chunk per shard."""
    return C.specs("none", "auto", chunk_rows, shard_rows, data)


# Every reader is a function ``make(epoch) -> (batches, close)``: ``make`` does the untimed set-up
# (opening the store, building the epoch's shuffle), iterating ``batches`` is timed (DataLoader worker
# start-up included), ``close`` releases what the epoch held. Batches are (source_row, hidden of the
# first row as uint16 bits, primary frame of the first row).
Batches = Iterable[tuple[Any, Any, Any]]
Maker = Callable[[int], tuple[Batches, Callable[[], None]]]


def _nothing() -> None:
    pass


def ck_maker(path: str, a: argparse.Namespace) -> Maker:
    import torch

    from cachekit import CacheDataset, CacheLoader

    ds = CacheDataset(path)
    # New workers every epoch, as for the peers: each epoch's time and CPU include worker start-up
    # (CacheLoader's default keeps its workers from epoch to epoch).
    loader = CacheLoader(
        ds, a.batch_size, seed=a.seed, window_shards=a.window_shards, num_workers=a.workers, persistent_workers=False
    )

    def make(e: int) -> tuple[Batches, Callable[[], None]]:
        loader.set_epoch(e)
        loader.cache_sampler.plan()  # the epoch's order is computed before timing, as for the peers

        def batches() -> Batches:
            for b in loader:
                yield b[SOURCE_ROW], b["teacher/hidden"][0].view(torch.uint16), b["inputs/image_primary"][0]

        return batches(), _nothing

    return make


def ck_amplification(path: str, a: argparse.Namespace) -> tuple[float, int, int]:
    """One epoch, counted inside the workers: (read amplification, peak window bytes of one worker, bytes decoded)."""
    from cachekit import CacheDataset, CacheLoader

    loader = CacheLoader(
        CacheDataset(path), a.batch_size, seed=a.seed, window_shards=a.window_shards, num_workers=a.workers
    )
    for _ in loader:
        pass
    per_worker = list(loader._worker_stats.values()) or [loader.read_stats()]
    total = loader.read_stats()
    return total.amplification, max(s.peak_window_bytes for s in per_worker), total.bytes_decoded


def mds_maker(path: str, a: argparse.Namespace, block: int | None) -> Maker:
    import torch
    from streaming import StreamingDataset
    from streaming.base.util import clean_stale_shared_memory

    kw = {"shuffle_block_size": block} if block else {}

    def make(e: int) -> tuple[Batches, Callable[[], None]]:
        clean_stale_shared_memory()  # one StreamingDataset per local directory at a time
        ds = StreamingDataset(
            local=path, remote=None, shuffle=True, shuffle_seed=a.seed + e, batch_size=a.batch_size, **kw
        )
        loader = torch.utils.data.DataLoader(ds, batch_size=a.batch_size, num_workers=a.workers)

        def batches() -> Batches:
            for b in loader:
                yield (
                    b[C.flat_name(SOURCE_ROW)],
                    b[C.flat_name("teacher/hidden")][0],
                    b[C.flat_name("inputs/image_primary")][0],
                )

        def close() -> None:
            nonlocal ds, loader
            del loader, ds
            clean_stale_shared_memory()

        return batches(), close

    return make


def wds_maker(path: str, a: argparse.Namespace, buffer: int) -> Maker:
    import torch
    import webdataset as wds

    urls = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".tar"))

    def make(e: int) -> tuple[Batches, Callable[[], None]]:
        ds = wds.WebDataset(urls, shardshuffle=len(urls), seed=a.seed + e, empty_check=False).shuffle(buffer).decode()
        loader = torch.utils.data.DataLoader(ds, batch_size=a.batch_size, num_workers=a.workers)

        def batches() -> Batches:
            for b in loader:
                yield (
                    b[C.flat_name(SOURCE_ROW) + ".npy"],
                    b[C.flat_name("teacher/hidden") + ".npy"][0],
                    b[C.flat_name("inputs/image_primary") + ".npy"][0],
                )

        return batches(), _nothing

    return make


def hf_maker(path: str, a: argparse.Namespace) -> Maker:
    import datasets
    import torch

    datasets.disable_progress_bars()
    base = datasets.load_from_disk(path).with_format("numpy", dtype=None)

    def make(e: int) -> tuple[Batches, Callable[[], None]]:
        loader = torch.utils.data.DataLoader(
            base.shuffle(seed=a.seed + e), batch_size=a.batch_size, num_workers=a.workers
        )

        def batches() -> Batches:
            for b in loader:
                hidden, image = b[C.flat_name("teacher/hidden")][0], b[C.flat_name("inputs/image_primary")][0]
                yield b[C.flat_name(SOURCE_ROW)], hidden, image

        return batches(), _nothing

    return make


# -- running and checking ---------------------------------------------------------------------------


def run_epoch(
    name: str, make: Maker, e: int, rows: int, ref: dict[str, np.ndarray]
) -> tuple[float, float, float, np.ndarray]:
    """Time one epoch; check exactly-once delivery and the first row of every batch.

    Returns (wall seconds, seconds to the first batch, CPU seconds of all processes, delivered order)."""
    batches, close = make(e)
    order: list[np.ndarray] = []
    c0 = _cpu()
    t = time.perf_counter()
    first_at = None
    for src, hidden, frame in batches:
        if first_at is None:
            first_at = time.perf_counter() - t
        r = np.asarray(src).reshape(-1) - int(ref["offset"])
        order.append(r)
        first = int(r[0])
        if (
            C.row_digest(np.asarray(hidden)) != ref["hidden"][first]
            or C.row_digest(np.asarray(frame)) != ref["frame"][first]
        ):
            raise AssertionError(f"{name}: row {first} differs from the source")
    dt = time.perf_counter() - t
    cpu = _cpu() - c0
    close()
    got = np.concatenate(order)
    if got.size != rows or np.unique(got).size != rows:
        raise AssertionError(
            f"{name}: delivered {got.size} rows ({np.unique(got).size} distinct), expected each of {rows} once"
        )
    return dt, first_at or 0.0, cpu, got


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the DataLoader workers, once joined)."""
    import resource

    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _interleave(per_worker: list[list[np.ndarray]]) -> np.ndarray:
    """DataLoader's delivery order: batch i of every worker in turn (round robin)."""
    out = []
    for i in range(max(len(w) for w in per_worker)):
        out += [w[i] for w in per_worker if i < len(w)]
    return np.concatenate(out)


def _batches(order: np.ndarray, b: int) -> list[np.ndarray]:
    return [order[i : i + b] for i in range(0, len(order), b)]


def peer_orders(n: int, shard_rows: int, workers: int, batch: int, block: int, buffer: int) -> dict[str, np.ndarray]:
    """The delivered order of each peer at ``n`` rows, from the peers' own shuffle code (no data).

    mds: Streaming's get_shuffle("py1e", block) over its get_partitions("relaxed") for one node,
    one rank, ``workers`` workers; wds: shard list shuffled, split by worker, each worker's samples
    through webdataset's own shuffle buffer; hf: a uniform permutation (Dataset.shuffle).
    """
    import random

    out: dict[str, np.ndarray] = {}
    try:
        from streaming.base.partition import get_partitions
        from streaming.base.shuffle import get_shuffle

        sizes = np.full(-(-n // shard_rows), shard_rows, dtype=np.int64)
        sizes[-1] = n - shard_rows * (len(sizes) - 1)
        for name, blk in ((f"mds (py1e, block {block})", block), ("mds (py1e, default block 262144)", 1 << 18)):
            ids = get_partitions("relaxed", n, 1, 1, 1, workers, batch)
            shuf = get_shuffle("py1e", sizes, 1, 0, 0, blk)
            ids = np.where(ids == -1, -1, shuf[ids])[0, 0]  # (workers, batches, batch)
            out[name] = _interleave([[b[b >= 0] for b in w] for w in ids])
    except ImportError:
        pass
    try:
        from webdataset.filters import _shuffle

        shards = [np.arange(a, min(a + shard_rows, n)) for a in range(0, n, shard_rows)]
        rng = random.Random(0)
        rng.shuffle(shards)
        per_worker = []
        for w in range(workers):
            stream = (int(r) for sh in shards[w::workers] for r in sh)
            per_worker.append(
                _batches(np.fromiter(_shuffle(stream, bufsize=buffer, rng=random.Random(w)), dtype=np.int64), batch)
            )
        out[f"wds (shard shuffle + buffer {buffer})"] = _interleave(per_worker)
    except ImportError:
        pass
    out["hf (Dataset.shuffle: uniform)"] = permutation_uniform(n)
    return out


def permutation_uniform(n: int) -> np.ndarray:
    return np.random.default_rng(0).permutation(n)


def plan_amplification(n: int, S: int, C: int, world: int, workers: int, batch: int, k: int) -> float:
    """Read amplification of an epoch for an array of ``C``-row chunks, from the plans alone: what the
    dataset decodes (held shards once, whole or just the needed chunks; other rows chunk by chunk
    per batch), the same rules as CacheDataset.fetch, over rows delivered."""
    from cachekit.sampler import SamplingLayout, plan_epoch

    layout = SamplingLayout(
        shard_of=np.arange(n) // S,
        shard_sizes=np.minimum(S, n - np.arange(-(-n // S)) * S),
        fingerprint="x",
        selection="all",
    )
    decoded = delivered = 0
    for r in range(world):
        plan = plan_epoch(
            layout, seed=0, epoch=0, batch_size=batch, world_size=world, rank=r, num_workers=workers, window_shards=k
        )
        for j in range(max(1, workers)):
            held: set[int] = set()
            for i in range(j, len(plan.batches), max(1, workers)):
                b = plan.batches[i]
                sh = b // S
                delivered += b.size
                for s in np.unique(sh).tolist():
                    if s in held:
                        continue
                    if s in plan.holds[i]:
                        held.add(s)
                        need = plan.needs[i][s]
                        decoded += (
                            int(layout.shard_sizes[s])
                            if need.size == layout.shard_sizes[s]
                            else np.unique(need // C).size * C
                        )
                    else:
                        decoded += np.unique(b[sh == s] // C).size * C
                held &= set(plan.holds[i])
    return decoded / delivered


def quality_only(a: argparse.Namespace) -> None:
    """Shuffle quality and window memory from the sampler's plan alone, at a realistic scale, and
    the peers' orders from their own shuffle code at the same scale."""
    from cachekit.sampler import SamplingLayout, plan_epoch, shuffle_quality

    n, S = a.quality_rows, 256
    layout = SamplingLayout(
        shard_of=np.arange(n) // S,
        shard_sizes=np.minimum(S, n - np.arange(-(-n // S)) * S),
        fingerprint="x",
        selection="all",
    )
    rows = []
    for k in (1, 2, 4, 8, 16):
        plan = plan_epoch(layout, seed=0, epoch=0, batch_size=a.batch_size, num_workers=a.workers, window_shards=k)
        q = shuffle_quality(np.concatenate(plan.batches), a.batch_size, C.EPISODE_LEN)
        rows.append(
            [
                f"cachekit, window_shards={k}",
                f"{(k + 1) * S * C.ROW_BYTES / 2**20:,.0f}",
                f"{q['displacement']:.3f}",
                f"{q['neighbour_separation']:.4f}",
                f"{q['batch_groups']:.3f}",
            ]
        )
    for name, order in peer_orders(n, S, a.workers, a.batch_size, a.window_shards * S, 1000).items():
        q = shuffle_quality(order, a.batch_size, C.EPISODE_LEN)
        rows.append(
            [name, "", f"{q['displacement']:.3f}", f"{q['neighbour_separation']:.4f}", f"{q['batch_groups']:.3f}"]
        )
    print(
        f"## Shuffle quality at scale: {n:,} rows, 256-row shards, 1 rank x {a.workers} workers, batch {a.batch_size} "
        f"(1.0 = uniform shuffle)"
    )
    print(
        C.table(
            rows,
            [
                "order",
                "decoded rows held per worker, MiB (all arrays)",
                "displacement",
                "neighbour separation",
                f"episodes per batch ({C.EPISODE_LEN}-row episodes)",
            ],
        )
    )
    amp = []
    for n_, world, workers in ((20_000, 8, 8), (100_000, 1, 2), (100_000, 8, 4), (1_000_000, 8, 8)):
        amp.append(
            [
                f"{n_:,}",
                str(world),
                str(workers),
                f"{plan_amplification(n_, S, 16, world, workers, a.batch_size, a.window_shards):.4f}",
            ]
        )
    print(
        f"\n## Read amplification from the plans (16-row chunks, 256-row shards, window {a.window_shards} shards, "
        f"batch {a.batch_size})"
    )
    print(C.table(amp, ["rows", "ranks", "workers per rank", "decoded / delivered"]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rows", type=int, default=3072, help="rows (default 3072, ~2.3 GB per format)")
    ap.add_argument("--shard-rows", type=int, default=256)
    ap.add_argument("--chunk-rows", type=int, default=16)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--workers", type=int, default=2, help="DataLoader workers (default 2)")
    ap.add_argument(
        "--window-shards", type=int, default=4, help="cachekit shuffle window in shards (default: the library's)"
    )
    ap.add_argument(
        "--epochs",
        type=int,
        default=4,
        help="timed epochs per reader after one warm-up (default 4; the median epoch and the range are reported)",
    )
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
    ref_path = os.path.join(work, "ref.npz")
    reuse = a.keep and os.path.exists(stamp) and os.path.exists(ref_path) and "offset" in np.load(ref_path)
    if not reuse:
        C.drop_path(work)
    os.makedirs(work, exist_ok=True)
    need = int(a.rows * C.ROW_BYTES * 4 * 1.1)
    if shutil.disk_usage(work).free < need and not reuse:
        print(f"not enough disk under {work}: need ~{need / 1e9:.1f} GB")
        return 2

    print(f"machine: {C.machine()}; load average {os.getloadavg()[0]:.2f}")
    print(
        f"rows {a.rows} x {C.ROW_BYTES / 1e3:.0f} KB ({a.rows * C.ROW_BYTES / 1e9:.2f} GB), shard {a.shard_rows}, "
        f"chunk {a.chunk_rows}, "
        f"batch {a.batch_size}, {a.workers} DataLoader workers, cachekit window {a.window_shards} shards "
        f"({window_rows} rows)",
        flush=True,
    )
    paths = {f: os.path.join(work, f) for f in ("ck", "mds", "wds", "hf")}
    if reuse:
        refs = dict(np.load(ref_path))
    else:
        data = C.make_rows(a.rows, a.seed, noise=a.frame_noise)
        refs = {
            "offset": np.array(int(data[SOURCE_ROW][0])),  # source_row of row 0
            "hidden": np.array([C.row_digest(x.view(np.uint16)) for x in data["teacher/hidden"]], dtype=np.uint64),
            "frame": np.array([C.row_digest(x) for x in data["inputs/image_primary"]], dtype=np.uint64),
        }
        np.savez(ref_path, **refs)
        for fmt in ("ck", "mds", "wds", "hf"):  # all four, so that --keep can reuse them for any --only
            t = time.perf_counter()
            if fmt == "ck":
                specs = ck_specs(a.chunk_rows, a.shard_rows, data)
                print(f"  cachekit stores {C.codec_label(specs)} (codec auto, as cachekit build chooses)", flush=True)
                C.write_cachekit(paths[fmt], data, specs, a.shard_rows)
            elif fmt == "mds":
                R.build_mds(paths[fmt], data, a.shard_rows)
            elif fmt == "wds":
                R.build_wds(paths[fmt], data, a.shard_rows)
            else:
                R.build_hf(paths[fmt], data, a.shard_rows)
            os.sync()
            print(f"  wrote {fmt:4s} {C.du(paths[fmt]) / 1e9:5.2f} GB in {time.perf_counter() - t:5.1f}s", flush=True)
        del data
        if a.keep:
            open(stamp, "w").close()

    from cachekit.sampler import shuffle_quality

    makers: dict[str, tuple[Maker, str]] = {}
    for name in readers:
        if name == "ck":
            makers[name] = (
                ck_maker(paths["ck"], a),
                f"CacheLoader, window {a.window_shards} shards ({window_rows} rows)",
            )
        elif name == "mds":
            makers[name] = mds_maker(paths["mds"], a, None), "StreamingDataset shuffle=True (py1e, default block)"
        elif name == "mds-window":
            makers[name] = (
                mds_maker(paths["mds"], a, window_rows),
                f"StreamingDataset shuffle=True (py1e, block {window_rows})",
            )
        elif name == "wds":
            makers[name] = wds_maker(paths["wds"], a, 1000), "shardshuffle + shuffle(1000)"
        elif name == "wds-window":
            makers[name] = wds_maker(paths["wds"], a, window_rows), f"shardshuffle + shuffle({window_rows})"
        else:
            makers[name] = hf_maker(paths["hf"], a), "Dataset.shuffle(seed) (global, indices mapping)"
    runs: dict[str, list[tuple[float, float, float, np.ndarray]]] = {n: [] for n in makers}
    for name, (make, _) in makers.items():
        run_epoch(name, make, 0, a.rows, refs)  # warm-up
    for e in range(1, a.epochs + 1):  # interleaved, so that a busy spell on the machine hits every reader
        for name, (make, _) in makers.items():
            runs[name].append(run_epoch(name, make, e, a.rows, refs))
            dt, first, cpu, _ = runs[name][-1]
            print(
                f"  epoch {e} {name:11s} {a.rows / dt:7.0f} rows/s  first batch {first:.2f}s  "
                f"after it {(a.rows - a.batch_size) / (dt - first):6.0f} rows/s  {cpu / a.rows * 1e3:.2f} ms CPU/row",
                flush=True,
            )
    results: dict[str, dict[str, Any]] = {}
    for name, (_make, note) in makers.items():
        by_time = sorted(range(a.epochs), key=lambda i: runs[name][i][0])
        median = by_time[(a.epochs - 1) // 2]  # a real epoch: the lower median
        dt, first, cpu, order = runs[name][median]
        q = shuffle_quality(order, a.batch_size, C.EPISODE_LEN)
        res = {
            "note": note,
            "rows_s": a.rows / dt,
            "first": first,
            "steady": (a.rows - a.batch_size) / (dt - first),
            "cpu_row": cpu / a.rows,
            "all": [a.rows / r[0] for r in runs[name]],
            **q,
        }
        if name == "ck":
            res["amp"], res["peak"], _ = ck_amplification(paths["ck"], a)
        results[name] = res
        print(
            f"  {name:11s} {res['rows_s']:7.0f} rows/s  displacement {q['displacement']:.3f}  neighbour sep "
            f"{q['neighbour_separation']:.4f}"
            f"  episodes/batch {q['batch_groups']:.3f}"
            + (
                f"  read amp {res['amp']:.3f}, peak window {res['peak'] / 2**20:.0f} MiB/worker" if name == "ck" else ""
            ),
            flush=True,
        )

    print()
    print(
        f"## Shuffled epochs through DataLoader ({a.workers} workers, batch {a.batch_size}), {a.rows} rows of "
        f"{C.ROW_BYTES / 1e3:.0f} KB, warm page cache; quality: 1.0 = uniform shuffle"
    )
    print(
        C.table(
            [
                [
                    n,
                    f"{r['rows_s']:,.0f}",
                    f"{min(r['all']):,.0f}–{max(r['all']):,.0f}",
                    f"{r['rows_s'] * C.ROW_BYTES / 1e9:.2f}",
                    f"{r['first']:.2f}",
                    f"{r['steady']:,.0f}",
                    f"{r['cpu_row'] * 1e3:.2f}",
                    f"{r['displacement']:.3f}",
                    f"{r['neighbour_separation']:.4f}",
                    f"{r['batch_groups']:.3f}",
                    f"{r['amp']:.3f}" if "amp" in r else "",
                    r["note"],
                ]
                for n, r in results.items()
            ],
            [
                "reader",
                "rows/s (median epoch)",
                "rows/s (range)",
                "GB/s",
                "first batch s",
                "rows/s after it",
                "CPU ms/row",
                "displacement",
                "neighbour sep.",
                "episodes/batch",
                "read amp.",
                "configuration",
            ],
        )
    )
    if "ck" in results:
        peers = {n: r["rows_s"] for n, r in results.items() if n != "ck"}
        if peers:
            best = max(peers, key=peers.get)
            ratio = results["ck"]["rows_s"] / peers[best]
            steady = {n: r["steady"] for n, r in results.items() if n != "ck"}
            sbest = max(steady, key=steady.get)
            cpu = {n: r["cpu_row"] for n, r in results.items() if n != "ck"}
            cbest = min(cpu, key=cpu.get)
            print(
                f"\nck / best peer, after the first batch ({sbest}): {results['ck']['steady'] / steady[sbest]:.2f}x; "
                f"CPU per row, best peer ({cbest}) / ck: {cpu[cbest] / results['ck']['cpu_row']:.2f}x"
            )
            per = sorted(ck_e / peer_e for ck_e, peer_e in zip(results["ck"]["all"], results[best]["all"], strict=True))
            print(
                f"ck / best peer ({best}), epoch by epoch (interleaved): "
                f"median {(per[(len(per) - 1) // 2] + per[len(per) // 2]) / 2:.2f}x, "
                f"range {per[0]:.2f}–{per[-1]:.2f}x"
            )
            print(
                f"ck / best peer ({best}), median epochs: {ratio:.2f}x "
                f"(target >= 2x: {'met' if ratio >= 2 else 'missed'}); "
                f"read amplification {results['ck']['amp']:.3f} "
                f"(target <= 1.1: {'met' if results['ck']['amp'] <= 1.1 else 'missed'})"
            )
    print(
        "\nrows/s of every timed epoch: "
        + "; ".join(f"{n} {', '.join(f'{x:.0f}' for x in r['all'])}" for n, r in results.items())
    )
    print(f"load average at the end {os.getloadavg()[0]:.2f}")
    if not a.keep:
        C.drop_path(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
