"""Sequential read throughput of a cachekit cache against raw memmap, zarr-python, TensorStore and
the dataset formats it replaces (MosaicML Streaming MDS, WebDataset, HF datasets), side by side in
one run.

What it measures
    OFT-shaped rows (~760 KB each): ``teacher/hidden`` (56, 4096) bf16 (bf16 of N(0,1) noise),
    ``inputs/image_primary`` and ``inputs/image_wrist`` (224, 224, 3) uint8 (rendered-looking scenes:
    gradients, shaded discs, mild noise), ``inputs/token_ids`` (64,) int32, ``targets/actions`` (8, 7)
    float32 and three int64 index columns. The same rows are written once in every format; then
    every reader makes one untimed warm-up pass (warm page cache) and ``--repeats`` timed sequential
    passes in this one process, interleaved in rounds (one pass of each reader per round) so that
    outside load hits all readers alike. The best pass is reported as rows/s and GB/s of logical row
    bytes (760 KB/row), with the process CPU time of that pass (all threads). Every pass must deliver
    every row, and rows 0, N/2 and N-1 of every array must match the source bit for bit (xxh3-64 of
    the bytes), so no reader is timed reading nothing.

    Readers (all deliver numpy arrays in process memory):
      ck-<variant>         cachekit ``CacheReader.read_shard`` over all shards, verify=True (default)
      ck-<variant>-noverify the same with verify=False
      memmap               one .npy per array, np.load(mmap_mode="r"), np.array copy per batch
      zarr-<variant>       zarr-python ``zarr.open_array(store, path=name)[start:stop]`` per shard
      ts-<variant>         TensorStore zarr3 driver on the same store, all arrays of a shard in flight
      mds                  MDSWriter (no compression, ndarray encodings) + StreamingDataset (local)
      wds                  WebDataset tar shards of .npy members, ``.decode()``
      hf                   HF datasets save_to_disk/load_from_disk, ``with_format("numpy")``
                           (its default casts integer arrays to int64), ``iter(batch_size=S)``
      hf-native            the same with ``with_format("numpy", dtype=None)`` (native dtypes)

    cachekit variants (hidden and frames in ``--chunk-rows`` chunks; the small arrays one chunk per
    shard, uncompressed, as docs/format.md lays a cache out):
      none   hidden none,       frames none                      (CodecSpec's default everywhere)
      lz4    hidden none,       frames blosc-lz4 level 5, shuffle none   (what `cachekit build`
                                writes today: the teachers' frame codec, docs/format.md)
      zstd   hidden zstd lvl 3, frames none

    The peers store bf16 as its uint16 bits (none of them has a bf16 type); batches are
    ``--shard-rows`` rows for the batch readers, single rows for MDS and WebDataset.

How to run
    ./dev run python -m pip install --no-deps -r tools/bench/requirements.txt   # MDS
    ./dev bench read                  # defaults: 2000 rows, ~3-4 min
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
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import _common as C  # noqa: E402

VARIANTS = {"none": ("none", "none"), "lz4": ("none", "lz4"), "zstd": ("zstd", "none")}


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
        self.seen: dict[str, list[int | None]] = {k: [None, None, None] for k in C.NAMES}

    def batch(self, start: int, arrays: dict[str, np.ndarray]) -> None:
        n = len(arrays[C.NAMES[0]])
        if not self.kind:
            self.kind = C.delivery(arrays["teacher/hidden"])
        for k in C.NAMES:
            self.nbytes += arrays[k].nbytes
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
                raise AssertionError(f"{name}: rows 0/N/2/N-1 of {k} differ from the source: {self.seen[k]} != {ref[k]}")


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
    C.write_cachekit(path, data, C.specs(hidden, frames, a.chunk_rows, a.shard_rows), a.shard_rows)


def pass_cachekit(path: str, verify: bool, rows: int) -> Callable[[], Probe]:
    from cachekit.reader import CacheReader

    def run() -> Probe:
        r = CacheReader(path, verify=verify)
        p = Probe(rows)
        for s in range(r.num_shards):
            p.batch(r.shard_range(s)[0], r.read_shard(s))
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
        arrs = {k: ts.open({"driver": "zarr3", "kvstore": {"driver": "file", "path": f"{path}/{k}"}}, read=True).result() for k in C.NAMES}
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
            p.batch(start, {k: np.array(m[start:stop]) for k, m in mm.items()})  # touches every byte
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
        datasets.Dataset.from_dict({C.flat_name(k): _peer_view(k, v[s:s + shard_rows]) for k, v in data.items()}, features=feats)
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
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=2000, help="rows to write and read (default 2000, ~1.5 GB)")
    ap.add_argument("--shard-rows", type=int, default=256, help="rows per shard / batch (default 256)")
    ap.add_argument("--chunk-rows", type=int, default=16, help="cachekit rows per chunk of hidden and frames (default 16)")
    ap.add_argument("--repeats", type=int, default=2, help="timed rounds (one pass of every reader each) after a warm-up round; best is reported")
    ap.add_argument("--variants", default="none,lz4,zstd", help="cachekit codec variants (none,lz4,zstd)")
    ap.add_argument("--only", default="", help="comma list of reader names to run (default: all)")
    ap.add_argument("--frame-noise", type=float, default=1.0, help="std of the frames' sensor noise in grey levels (default 1.0)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/cachekit-bench")
    ap.add_argument("--keep", action="store_true", help="keep the written stores")
    ap.add_argument("--profile", default="", help="a reader name: print a cProfile of one of its passes")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")

    variants = [v for v in a.variants.split(",") if v]
    readers: list[str] = []
    for v in variants:
        readers += [f"ck-{v}", f"ck-{v}-noverify"]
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
        print(f"not enough disk under {work}: need ~{need / 1e9:.1f} GB, {free / 1e9:.1f} GB free (use --rows or --workdir)")
        return 2

    print(f"machine: {C.machine()}")
    print(f"at start: {C.pressure()}")
    print(f"rows {a.rows} x {C.ROW_BYTES} B ({a.rows * C.ROW_BYTES / 1e9:.2f} GB), shard {a.shard_rows} rows, chunk {a.chunk_rows} rows, "
          f"best of {a.repeats} rounds after 1 warm-up round, frame noise {a.frame_noise}", flush=True)
    data = C.make_rows(a.rows, a.seed, noise=a.frame_noise)
    ref = C.reference_digests(data)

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
            fns[name] = pass_cachekit(ensure(f"ck-{v}"), not name.endswith("-noverify"), a.rows)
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
    del data  # only the reference digests are needed from here on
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

    results: dict[str, C.Result] = {}
    for name in fns:
        notes = [kinds[name]]
        if name == "hf":
            notes.append("integer columns widened to int64")
        if kinds[name] == "mmap view" and name.endswith("-noverify"):
            notes.append("bytes not read by the reader")
        results[name] = C.Result(name, a.rows, walls[name], "; ".join(notes), cpus[name])
        print(f"  {name:18s} {results[name].rows_per_s:8.0f} rows/s {results[name].gb_per_s:6.2f} GB/s  "
              f"passes {', '.join(f'{t:.2f}s' for t in walls[name])}  (delivered {kb_row[name]:.0f} KB/row)", flush=True)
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
    print(f"## Sequential read, {a.rows} rows of {C.ROW_BYTES / 1e3:.0f} KB, shard {a.shard_rows}, chunk {a.chunk_rows}, one process, warm page cache")
    print(C.table(
        [[r.name, f"{r.rows_per_s:,.0f}", f"{r.gb_per_s:.2f}", f"{r.best:.2f}", f"{sorted(r.times)[len(r.times) // 2]:.2f}", f"{r.best_cpu:.2f}", r.note]
         for r in results.values()],
        ["reader", "rows/s", "GB/s", "best pass s", "median pass s", "CPU s of best (all threads)", "hidden delivered as"],
    ))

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
            comp.append([f"{noise:g}", *(f"{len(raw) / len(c.encode(raw)):.2f}x" for c in (Blosc("lz4", 5, Blosc.NOSHUFFLE), Blosc("lz4", 5, Blosc.SHUFFLE), Zstd(3)))])
        print()
        print(f"## Frame compressibility vs sensor noise (one {a.chunk_rows}-row chunk of image_primary; this run used {a.frame_noise:g})")
        print(C.table(comp, ["noise std", "blosc-lz4 5, no shuffle", "blosc-lz4 5, byte shuffle", "zstd 3"]))

    def rps(n: str) -> float | None:
        return results[n].rows_per_s if n in results else None

    peers = {n: rps(n) for n in ("mds", "wds", "hf") if rps(n)}
    lines = []
    for v in variants:
        ck = rps(f"ck-{v}")
        tag = f"ck-{v}" + (" (build default)" if v == "lz4" else "")
        if ck is None:
            continue
        if peers:
            best_name = max(peers, key=peers.get)
            r = ck / peers[best_name]
            lines.append([f"{tag} / best of MDS, WDS, HF ({best_name})", f"{r:.2f}x", ">= 3x", "met" if r >= 3 else f"missed ({r / 3:.0%} of target)"])
        if rps("hf-native"):
            r = ck / rps("hf-native")
            lines.append([f"{tag} / hf-native (HF with native dtypes)", f"{r:.2f}x", "(>= 3x)", "met" if r >= 3 else f"missed ({r / 3:.0%} of target)"])
        if rps("memmap"):
            r = ck / rps("memmap")
            lines.append([f"{tag} / memmap", f"{r:.2f}", ">= 0.40", "met" if r >= 0.4 else f"missed ({r / 0.4:.0%} of target)"])
        if rps(f"ck-{v}-noverify"):
            lines.append([f"ck-{v} / ck-{v}-noverify (cost of verification)", f"{ck / rps(f'ck-{v}-noverify'):.2f}", "", ""])
        if rps(f"ts-{v}"):
            lines.append([f"ck-{v} / ts-{v}", f"{ck / rps(f'ts-{v}'):.2f}", "", ""])
    if lines:
        print()
        print("## Ratios (rows/s over rows/s)")
        print(C.table(lines, ["ratio", "value", "target", "status"]))

    print(f"\nat the end: {C.pressure()}")
    if not a.keep:
        C.drop_path(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
