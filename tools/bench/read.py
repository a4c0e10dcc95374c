"""Sequential read throughput of a cachekit cache against raw memmap, zarr-python, TensorStore and
the dataset formats it replaces (MosaicML Streaming MDS, WebDataset, HF datasets), side by side in
one run.

What it measures
    OFT-shaped rows (~760 KB each): ``teacher/hidden`` (56, 4096) bf16 (bf16 of N(0,1) noise),
    ``inputs/image_primary`` and ``inputs/image_wrist`` (224, 224, 3) uint8 (rendered-looking scenes:
    gradients, shaded discs, mild noise), ``inputs/token_ids`` (64,) int32, ``targets/actions`` (8, 7)
    float32 and three int64 index columns. The same rows are written once in every format; then
    every reader makes one untimed warm-up pass and ``--repeats`` timed sequential passes in this
    one process, interleaved in rounds (one pass of each reader per round) so that outside load
    hits all readers alike. The page cache is checked after the warm-up and after the last round
    (mincore(2) over every stored file: the share of resident pages), not assumed. The consumer
    reads every delivered byte (xxh3-64 over each delivered array, as cheap as reading gets), so a
    memmap view and a copy are compared by what a trainer pays for them. Reported: median rows/s
    and GB/s of logical row bytes (760 KB/row) with the slowest and fastest pass, CPU time per pass
    (all threads), and ratios taken per round (both passes of one round) as median and range.
    Every pass must deliver every row, and rows 0, N/2 and N-1 of every array must match the
    source bit for bit (xxh3-64 of the bytes), so no reader is timed reading nothing.

    Readers (all deliver numpy arrays in process memory):
      ck-<variant>         cachekit ``CacheReader.iter_shards()``, verify=True (default): the sequential
                           pass, each next shard read and verified on a thread while the consumer
                           reads the current one
      ck-<variant>-shards  ``CacheReader.read_shard`` shard after shard, verified (no read-ahead)
      ck-<variant>-noverify ``iter_shards`` with verify=False
      memmap               one .npy per array, np.load(mmap_mode="r"), views per batch (the fastest consumer:
                           no copy, the probe reads the mapped bytes)
      zarr-<variant>       zarr-python ``zarr.open_array(store, path=name)[start:stop]`` per shard
      ts-<variant>         TensorStore zarr3 driver on the same store, all arrays of a shard in flight
      mds                  MDSWriter (no compression, ndarray encodings) + StreamingDataset (local)
      wds                  WebDataset tar shards of .npy members, ``.decode()``
      hf                   HF datasets save_to_disk/load_from_disk, ``with_format("numpy")``
                           (its default casts integer arrays to int64), ``iter(batch_size=S)``
      hf-native            the same with ``with_format("numpy", dtype=None)`` (native dtypes)

    cachekit variants (hidden and frames in ``--chunk-rows`` chunks; the small arrays one chunk per
    shard, uncompressed, as docs/format.md lays a cache out):
      auto   hidden none,       frames as `cachekit build` chooses them (codec ``auto``, resolved by
                                cachekit.codecs.choose_codec on the first 64 rows): the headline row;
                                a variant that auto resolves to is not run a second time
      none   hidden none,       frames none                      (CodecSpec's default everywhere)
      lz4    hidden none,       frames blosc-lz4 level 5, shuffle none   (the frame default before auto)
      zstd   hidden zstd lvl 3, frames none

    The peers store bf16 as its uint16 bits (none of them has a bf16 type); batches are
    ``--shard-rows`` rows for the batch readers, single rows for MDS and WebDataset.

How to run
    ./dev run python -m pip install --no-deps -r tools/bench/requirements.txt   # MDS
    ./dev bench read                  # defaults: 2000 rows, 5 rounds, ~6-8 min
    ./dev bench read --rows 512 --only ck-none,memmap,ts-none
    ./dev bench read --profile ck-none   # cProfile of one pass

    Data goes under ``--workdir`` (default /tmp/cachekit-bench; ~7.5 x rows x 760 KB of disk,
    11.5 GB at 2000 rows) and is removed at the end unless ``--keep``. All stores stay in the page
    cache together (~12 GB at 2000 rows): leave that much RAM free, or lower ``--rows``.
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import io
import os
import pstats
import shutil
import sys
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import _common as C

VARIANTS = {"none": ("none", "none"), "lz4": ("none", "lz4"), "zstd": ("zstd", "none"), "auto": ("none", "auto")}


# -- delivery check -------------------------------------------------------------------------------


class Probe:
    """Counts delivered rows and bytes and digests rows 0, N/2, N-1 of every array."""

    def __init__(self, rows: int, *, cast: bool = False):
        self.rows = rows
        self.cast = cast  # digest values cast back to the stored dtype (for readers that widen them)
        self.want = {0: 0, rows // 2: 1, rows - 1: 2}
        self.n = 0
        self.nbytes = 0
        self.kind = ""  # how the first batch's teacher/hidden was delivered (C.delivery)
        self.sink = 0  # xor of C.touch over every delivered array: every byte read once
        self.seen: dict[str, list[int | None]] = {k: [None, None, None] for k in C.NAMES}

    def batch(self, start: int, arrays: dict[str, np.ndarray]) -> None:
        n = len(arrays[C.NAMES[0]])
        if not self.kind:
            self.kind = C.delivery(arrays["teacher/hidden"])
        for k in C.NAMES:
            self.nbytes += arrays[k].nbytes
            self.sink ^= C.touch(arrays[k])  # the consumer reads every delivered byte, as a trainer does
        for r, slot in self.want.items():
            if start <= r < start + n:
                for k in C.NAMES:
                    self.seen[k][slot] = self._digest(k, arrays[k][r - start])
        self.n += n

    def row(self, i: int, arrays: dict[str, Any]) -> None:
        if not self.kind:
            self.kind = C.delivery(arrays["teacher/hidden"])
        for k in C.NAMES:
            self.nbytes += np.asarray(arrays[k]).nbytes
            self.sink ^= C.touch(arrays[k])
        slot = self.want.get(i)
        if slot is not None:
            for k in C.NAMES:
                self.seen[k][slot] = self._digest(k, np.asarray(arrays[k]))
        self.n += 1

    def _digest(self, k: str, row: np.ndarray) -> int:
        if self.cast:
            dt = C.LAYOUT[k][1]
            row = np.asarray(row).astype(np.uint16 if dt == C.BF16 else dt)
        return C.row_digest(row)

    def check(self, name: str, ref: dict[str, tuple[int, int, int]]) -> None:
        if self.n != self.rows:
            raise AssertionError(f"{name}: delivered {self.n} rows, expected {self.rows}")
        for k in C.NAMES:
            if tuple(self.seen[k]) != ref[k]:
                raise AssertionError(
                    f"{name}: rows 0/N/2/N-1 of {k} differ from the source: {self.seen[k]} != {ref[k]}"
                )


def _peer_view(k: str, v: np.ndarray) -> np.ndarray:
    """bf16 stored by peers as uint16 bits."""
    return v.view(np.uint16) if v.dtype == C.BF16 else v


def _unflat(d: dict[str, Any], suffix: str = "") -> dict[str, Any]:
    return {k: d[C.flat_name(k) + suffix] for k in C.NAMES}


# -- builders and readers -------------------------------------------------------------------------
# Each builder writes one format under the workdir and returns a "pass" callable that reads every
# row once into a Probe and returns it.


def build_cachekit(path: str, data: dict[str, np.ndarray], variant: str, a: argparse.Namespace) -> None:
    hidden, frames = VARIANTS[variant]
    C.write_cachekit(path, data, C.specs(hidden, frames, a.chunk_rows, a.shard_rows, data), a.shard_rows)


def pass_cachekit(path: str, verify: bool, rows: int, *, ahead: bool = True) -> Callable[[], Probe]:
    from cachekit.reader import CacheReader

    def run() -> Probe:
        r = CacheReader(path, verify=verify)
        p = Probe(rows)
        shards = r.iter_shards() if ahead else (r.read_shard(s) for s in range(r.num_shards))
        for s, arrays in enumerate(shards):
            p.batch(r.shard_range(s)[0], arrays)
        return p

    return run


def pass_zarr(path: str, rows: int, shard_rows: int) -> Callable[[], Probe]:
    import zarr
    from zarr.storage import LocalStore

    import cachekit.dtypes  # noqa: F401  (registers bfloat16 with zarr-python)

    def run() -> Probe:
        store = LocalStore(path, read_only=True)
        arrs = {k: zarr.open_array(store, path=k, mode="r") for k in C.NAMES}
        p = Probe(rows)
        for start in range(0, rows, shard_rows):
            stop = min(start + shard_rows, rows)
            p.batch(start, {k: z[start:stop] for k, z in arrs.items()})
        return p

    return run


def pass_tensorstore(path: str, rows: int, shard_rows: int) -> Callable[[], Probe]:
    import tensorstore as ts

    def run() -> Probe:
        arrs = {
            k: ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": f"{path}/{k}"}}, read=True).result()
            for k in C.NAMES
        }
        p = Probe(rows)
        for start in range(0, rows, shard_rows):
            stop = min(start + shard_rows, rows)
            futs = {k: t[start:stop].read() for k, t in arrs.items()}  # all arrays of the shard in flight
            p.batch(start, {k: f.result() for k, f in futs.items()})
        return p

    return run


def build_memmap(path: str, data: dict[str, np.ndarray]) -> None:
    os.makedirs(path, exist_ok=True)
    for k, v in data.items():
        np.save(os.path.join(path, C.flat_name(k) + ".npy"), _peer_view(k, v))


def pass_memmap(path: str, rows: int, shard_rows: int) -> Callable[[], Probe]:
    def run() -> Probe:
        mm = {k: np.load(os.path.join(path, C.flat_name(k) + ".npy"), mmap_mode="r") for k in C.NAMES}
        p = Probe(rows)
        for start in range(0, rows, shard_rows):
            stop = min(start + shard_rows, rows)
            p.batch(start, {k: m[start:stop] for k, m in mm.items()})  # views: the probe reads every byte of them
        return p

    return run


def _mds_columns() -> dict[str, str]:
    cols = {}
    for k, (shape, dt, _) in C.LAYOUT.items():
        dn = "uint16" if dt == C.BF16 else dt.name
        cols[C.flat_name(k)] = f"ndarray:{dn}:{','.join(map(str, shape))}" if shape else dn
    return cols


def build_mds(path: str, data: dict[str, np.ndarray], shard_rows: int) -> None:
    from streaming import MDSWriter

    rows = len(data[C.NAMES[0]])
    limit = int(shard_rows * C.ROW_BYTES * 1.02) + (1 << 20)  # one MDS shard ~ one cachekit shard
    with MDSWriter(out=path, columns=_mds_columns(), compression=None, size_limit=limit) as w:
        for i in range(rows):
            w.write({C.flat_name(k): (_peer_view(k, v[i]) if v.ndim > 1 else v[i].item()) for k, v in data.items()})


def pass_mds(path: str, rows: int, batch_size: int) -> tuple[Callable[[], Probe], Callable[[], None]]:
    from streaming import StreamingDataset
    from streaming.base.util import clean_stale_shared_memory

    clean_stale_shared_memory()
    ds = StreamingDataset(local=path, remote=None, shuffle=False, batch_size=batch_size)

    def run() -> Probe:
        p = Probe(rows)
        for i, sample in enumerate(ds):
            p.row(i, _unflat(sample))
        return p

    def close() -> None:
        nonlocal ds
        del ds
        clean_stale_shared_memory()

    return run, close


def build_wds(path: str, data: dict[str, np.ndarray], shard_rows: int) -> None:
    import webdataset as wds

    os.makedirs(path, exist_ok=True)
    rows = len(data[C.NAMES[0]])
    with wds.ShardWriter(os.path.join(path, "shard-%06d.tar"), maxcount=shard_rows, maxsize=1 << 40, verbose=0) as sw:
        for i in range(rows):
            sample = {"__key__": f"{i:09d}"}
            for k, v in data.items():
                sample[C.flat_name(k) + ".npy"] = np.asarray(_peer_view(k, v[i]))
            sw.write(sample)


def pass_wds(path: str, rows: int) -> Callable[[], Probe]:
    import webdataset as wds

    urls = sorted(os.path.join(path, f) for f in os.listdir(path) if f.endswith(".tar"))

    def run() -> Probe:
        p = Probe(rows)
        for i, sample in enumerate(wds.WebDataset(urls, shardshuffle=False, empty_check=False).decode()):
            p.row(i, _unflat(sample, ".npy"))
        return p

    return run


def _hf_features() -> Any:
    from datasets import Array2D, Array3D, Features, List, Value

    feats = {}
    for k, (shape, dt, _) in C.LAYOUT.items():
        dn = "uint16" if dt == C.BF16 else dt.name
        if len(shape) == 0:
            f = Value(dn)
        elif len(shape) == 1:
            f = List(Value(dn), length=shape[0])
        elif len(shape) == 2:
            f = Array2D(shape, dn)
        else:
            f = Array3D(shape, dn)
        feats[C.flat_name(k)] = f
    return Features(feats)


def build_hf(path: str, data: dict[str, np.ndarray], shard_rows: int) -> None:
    import datasets

    datasets.disable_progress_bars()
    rows = len(data[C.NAMES[0]])
    feats = _hf_features()
    parts = [
        datasets.Dataset.from_dict(
            {C.flat_name(k): _peer_view(k, v[s : s + shard_rows]) for k, v in data.items()}, features=feats
        )
        for s in range(0, rows, shard_rows)
    ]
    datasets.concatenate_datasets(parts).save_to_disk(path, max_shard_size=int(shard_rows * C.ROW_BYTES * 1.05))


def pass_hf(path: str, rows: int, shard_rows: int, native: bool) -> Callable[[], Probe]:
    import datasets

    datasets.disable_progress_bars()
    kw = {"dtype": None} if native else {}

    def run() -> Probe:
        ds = datasets.load_from_disk(path).with_format("numpy", **kw)
        p = Probe(rows, cast=not native)  # the default format delivers int64 for integer columns
        start = 0
        for b in ds.iter(batch_size=shard_rows):
            batch = _unflat(b)
            p.batch(start, batch)
            start += len(batch[C.NAMES[0]])
        return p

    return run


# -- main -----------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rows", type=int, default=2000, help="rows to write and read (default 2000, ~1.5 GB)")
    ap.add_argument("--shard-rows", type=int, default=256, help="rows per shard / batch (default 256)")
    ap.add_argument(
        "--chunk-rows", type=int, default=16, help="cachekit rows per chunk of hidden and frames (default 16)"
    )
    ap.add_argument(
        "--repeats",
        type=int,
        default=5,
        help="timed rounds (one pass of every reader each) after a warm-up round; medians and the spread are reported",
    )
    ap.add_argument(
        "--variants",
        default="auto,none,lz4,zstd",
        help="cachekit codec variants (auto,none,lz4,zstd; auto: the "
        "build's default, resolved on these frames; a variant it equals is not run twice)",
    )
    ap.add_argument("--only", default="", help="comma list of reader names to run (default: all)")
    ap.add_argument(
        "--frame-noise", type=float, default=1.0, help="std of the frames' sensor noise in grey levels (default 1.0)"
    )
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/cachekit-bench")
    ap.add_argument("--keep", action="store_true", help="keep the written stores")
    ap.add_argument("--profile", default="", help="a reader name: print a cProfile of one of its passes")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")

    variants = [v for v in a.variants.split(",") if v]
    readers: list[str] = []
    for v in variants:
        readers += [f"ck-{v}", f"ck-{v}-shards", f"ck-{v}-noverify"]
    readers += ["memmap"]
    readers += [f"zarr-{v}" for v in variants] + [f"ts-{v}" for v in variants]
    readers += ["mds", "wds", "hf", "hf-native"]
    if a.only:
        keep = set(a.only.split(","))
        readers = [r for r in readers if r in keep]

    work = os.path.join(a.workdir, "read")
    C.drop_path(work)
    os.makedirs(work, exist_ok=True)
    need = int(a.rows * C.ROW_BYTES * (len(variants) + 4.5) * 1.1)  # HF Arrow is ~1.5x the logical bytes
    free = shutil.disk_usage(work).free
    if free < need:
        print(
            f"not enough disk under {work}: need ~{need / 1e9:.1f} GB, {free / 1e9:.1f} GB free (use --rows or "
            "--workdir)"
        )
        return 2

    print(f"machine: {C.machine()}")
    print(f"at start: {C.pressure()}")
    print(
        f"rows {a.rows} x {C.ROW_BYTES} B ({a.rows * C.ROW_BYTES / 1e9:.2f} GB), shard {a.shard_rows} rows, "
        f"chunk {a.chunk_rows} rows, "
        f"{a.repeats} timed rounds after 1 warm-up round, frame noise {a.frame_noise}",
        flush=True,
    )
    data = C.make_rows(a.rows, a.seed, noise=a.frame_noise)
    ref = C.reference_digests(data)
    labels = {v: C.codec_label(C.specs(*VARIANTS[v], a.chunk_rows, a.shard_rows, data)) for v in variants}
    if "auto" in variants:  # the build's default: a variant that stores the same codecs is that variant
        same = [v for v in variants if v != "auto" and labels[v] == labels["auto"]]
        if same:
            variants.remove(same[0])
            readers = [
                r
                for r in readers
                if r not in {f"ck-{same[0]}", f"ck-{same[0]}-shards", f"ck-{same[0]}-noverify", f"zarr-{same[0]}",
                             f"ts-{same[0]}"}
            ]
        print(
            f"auto (the build's default) stores {labels['auto']}" + (f", as variant {same[0]} does" if same else ""),
            flush=True,
        )

    built: dict[str, float] = {}

    def ensure(fmt: str) -> str:
        """Write format ``fmt`` once (timed, for information); returns its path."""
        path = os.path.join(work, fmt)
        if fmt in built:
            return path
        t = time.perf_counter()
        if fmt.startswith("ck-"):
            build_cachekit(path, data, fmt[3:], a)
        elif fmt == "memmap":
            build_memmap(path, data)
        elif fmt == "mds":
            build_mds(path, data, a.shard_rows)
        elif fmt == "wds":
            build_wds(path, data, a.shard_rows)
        elif fmt == "hf":
            build_hf(path, data, a.shard_rows)
        os.sync()
        built[fmt] = time.perf_counter() - t
        print(f"  wrote {fmt:8s} {C.du(path) / 1e9:6.2f} GB in {built[fmt]:5.1f}s", flush=True)
        return path

    # Build every store first, then time in rounds: round 0 is the warm-up pass of every reader,
    # rounds 1..repeats time one pass of each reader in turn. Interleaving spreads any outside load
    # over all readers alike instead of penalising whichever ran during a burst.
    fns: dict[str, Callable[[], Probe]] = {}
    closers: list[Callable[[], None]] = []
    for name in readers:
        if name.startswith("ck-"):
            v = name.split("-")[1]
            fns[name] = pass_cachekit(ensure(f"ck-{v}"), not name.endswith("-noverify"), a.rows,
                                      ahead=not name.endswith("-shards"))
        elif name == "memmap":
            fns[name] = pass_memmap(ensure("memmap"), a.rows, a.shard_rows)
        elif name.startswith("zarr-"):
            fns[name] = pass_zarr(ensure(f"ck-{name[5:]}"), a.rows, a.shard_rows)
        elif name.startswith("ts-"):
            fns[name] = pass_tensorstore(ensure(f"ck-{name[3:]}"), a.rows, a.shard_rows)
        elif name == "wds":
            fns[name] = pass_wds(ensure("wds"), a.rows)
        elif name in ("hf", "hf-native"):
            fns[name] = pass_hf(ensure("hf"), a.rows, a.shard_rows, native=name == "hf-native")
        elif name != "mds":
            raise SystemExit(f"unknown reader {name}")
    if "mds" in readers:
        ensure("mds")
    data.clear()  # only the reference digests are needed from here on
    if "mds" in readers:
        fns["mds"], close = pass_mds(os.path.join(work, "mds"), a.rows, a.shard_rows)
        closers.append(close)
        fns = {n: fns[n] for n in readers}

    walls: dict[str, list[float]] = {n: [] for n in fns}
    cpus: dict[str, list[float]] = {n: [] for n in fns}
    kb_row: dict[str, float] = {}
    kinds: dict[str, str] = {}
    for rnd in range(a.repeats + 1):
        load = C.pressure()
        for name, fn in fns.items():
            gc.collect()
            c, t = time.process_time(), time.perf_counter()
            probe = fn()
            wall, cpu = time.perf_counter() - t, time.process_time() - c
            probe.check(name, ref)  # every pass, warm-up included, must deliver the source rows
            kb_row[name] = probe.nbytes / a.rows / 1e3
            kinds[name] = probe.kind
            if rnd:
                walls[name].append(wall)
                cpus[name].append(cpu)
        label = "warm-up" if rnd == 0 else f"round {rnd}/{a.repeats}"
        print(f"  {label}: done ({load} at its start)", flush=True)
        if rnd in (0, a.repeats):  # the page cache must hold every store: check, do not assume
            res = {fmt: C.resident_fraction(os.path.join(work, fmt)) for fmt in built}
            print(f"  page cache after {label}: " + ", ".join(f"{f} {r:.1%}" for f, r in res.items()), flush=True)
            if min(res.values()) < 0.95:  # HF leaves ~2% of its Arrow files' pages unread (metadata, padding)
                print(
                    "  WARNING: a store is not fully in the page cache; these passes read from disk in part", flush=True
                )

    results: dict[str, C.Result] = {}
    for name in fns:
        notes = [kinds[name]]
        if name == "hf":
            notes.append("integer columns widened to int64")
        if kinds[name] == "mmap view" and name.endswith("-noverify"):
            notes.append("bytes not read by the reader")
        results[name] = C.Result(name, a.rows, walls[name], "; ".join(notes), cpus[name])
        print(
            f"  {name:18s} {results[name].median_rows_per_s:8.0f} rows/s (median) "
            f"passes {', '.join(f'{t:.2f}s' for t in walls[name])}  (delivered {kb_row[name]:.0f} KB/row)",
            flush=True,
        )
    if a.profile in fns:
        prof = cProfile.Profile()
        prof.enable()
        fns[a.profile]()
        prof.disable()
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(18)
        print(f"cProfile of one {a.profile} pass (main thread only):")
        print(s.getvalue())
    for close in closers:
        close()

    # -- report ----------------------------------------------------------------------------------
    print()
    print(
        f"## Sequential read, {a.rows} rows of {C.ROW_BYTES / 1e3:.0f} KB, shard {a.shard_rows}, "
        f"chunk {a.chunk_rows}, one process, "
        f"warm page cache (checked), the consumer reads every delivered byte; {a.repeats} rounds"
    )
    print(
        C.table(
            [
                [
                    r.name
                    + (
                        f" ({labels[r.name.split('-')[1]]})"
                        if r.name.startswith("ck-") and not r.name.endswith("-noverify")
                        else ""
                    ),
                    f"{r.median_rows_per_s:,.0f}",
                    f"{r.spread_rows_per_s[0]:,.0f}–{r.spread_rows_per_s[1]:,.0f}",
                    f"{r.median_rows_per_s * C.ROW_BYTES / 1e9:.2f}",
                    f"{sorted(r.cpu or [0])[len(r.cpu or [0]) // 2]:.2f}",
                    r.note,
                ]
                for r in results.values()
            ],
            [
                "reader",
                "rows/s (median)",
                "rows/s (slowest–fastest)",
                "GB/s (median)",
                "CPU s/pass (median, all threads)",
                "hidden delivered as",
            ],
        )
    )

    sizes = []
    for v in variants:
        path = os.path.join(work, f"ck-{v}")
        if not os.path.isdir(path):
            continue
        row = [f"ck-{v}"]
        for k in ("teacher/hidden", *C.FRAMES):
            logical = a.rows * int(np.prod(C.LAYOUT[k][0])) * C.LAYOUT[k][1].itemsize
            row.append(f"{logical / C.du(os.path.join(path, k)):.3f}x")
        row.append(f"{C.du(path) / 1e9:.3f} GB")
        sizes.append(row)
    if sizes:
        print()
        print("## Stored size (logical bytes / stored bytes; >1 means it compresses)")
        print(C.table(sizes, ["variant", "teacher/hidden", "image_primary", "image_wrist", "whole store"]))

    if "lz4" in variants:
        from numcodecs import Blosc, Zstd

        comp = []
        for noise in (0.0, 0.5, 1.0, 2.0):
            frames = C._render(np.random.default_rng(a.seed), a.chunk_rows, 224, 0, 1.0, noise)
            raw = frames.tobytes()
            comp.append(
                [
                    f"{noise:g}",
                    *(
                        f"{len(raw) / len(c.encode(raw)):.2f}x"
                        for c in (Blosc("lz4", 5, Blosc.NOSHUFFLE), Blosc("lz4", 5, Blosc.SHUFFLE), Zstd(3))
                    ),
                ]
            )
        print()
        print(
            f"## Frame compressibility vs sensor noise (one {a.chunk_rows}-row chunk of image_primary; this run used "
            f"{a.frame_noise:g})"
        )
        print(C.table(comp, ["noise std", "blosc-lz4 5, no shuffle", "blosc-lz4 5, byte shuffle", "zstd 3"]))

    def rps(n: str) -> float | None:
        return results[n].median_rows_per_s if n in results else None

    peers = {n: rps(n) for n in ("mds", "wds", "hf") if rps(n)}

    def ratio(num: str, den: str, target: float | None, tgt: str) -> list[str]:
        """Per-round ratio (both passes of one round, side by side): median and range over rounds."""
        per = sorted(walls[den][i] / walls[num][i] for i in range(a.repeats))
        med = (per[(len(per) - 1) // 2] + per[len(per) // 2]) / 2
        status = "" if target is None else "met" if med >= target else f"missed ({med / target:.0%} of target)"
        return [f"{med:.2f}", f"{per[0]:.2f}–{per[-1]:.2f}", tgt, status]

    lines = []
    for v in variants:
        n = f"ck-{v}"
        if n not in results:
            continue
        tag = n + (" (build default)" if v == "auto" else "")
        if peers:
            best_name = max(peers, key=peers.get)
            lines.append([f"{tag} / best of MDS, WDS, HF ({best_name})", *ratio(n, best_name, 3.0, ">= 3x")])
        if "hf-native" in results:
            lines.append([f"{tag} / hf-native (HF with native dtypes)", *ratio(n, "hf-native", 3.0, "(>= 3x)")])
        if "memmap" in results:
            lines.append([f"{tag} / memmap (both read every byte)", *ratio(n, "memmap", 0.4, ">= 0.40")])
        if f"{n}-shards" in results:
            lines.append([f"{n} / {n}-shards (gain of the read-ahead)", *ratio(n, f"{n}-shards", None, "")])
        if f"{n}-noverify" in results:
            lines.append([f"{n} / {n}-noverify (cost of verification)", *ratio(n, f"{n}-noverify", None, "")])
        if f"ts-{v}" in results:
            lines.append([f"{n} / ts-{v}", *ratio(n, f"ts-{v}", None, "")])
    if lines:
        print()
        print(f"## Ratios (rows/s over rows/s, per round: median and range over {a.repeats} rounds)")
        print(C.table(lines, ["ratio", "median", "range", "target", "status"]))

    print(f"\nat the end: {C.pressure()}")
    if not a.keep:
        C.drop_path(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
