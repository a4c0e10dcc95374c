"""Writer throughput of cachekit on OFT-shaped rows, with a breakdown of where the time goes, side by
side in one run.

What it measures
    The rows of tools/bench/read.py (~760 KB each; bf16 hidden states, two rendered uint8 frames,
    token ids, actions, index columns), all in memory before timing starts.

      writer           the public path: ``CacheWriter.create`` + ``submit_shard`` for every shard
                       + ``finish`` (the writer's own 2 threads), rows/s end to end
      writer-sync      the same with ``write_shard`` (everything on the calling thread)
      validate         ``CacheWriter._check`` alone over every shard (shape/dtype checks and the
                       non-finite scan of float arrays, which widens bf16 to float32): it runs on the
                       caller's thread inside ``submit_shard``, before any work is handed off
      fingerprint      ``cachekit.fingerprint.row_digests`` over every array of every shard alone
      zarr-encode+io   zarr-python ``array[start:stop] = data`` for every array of every shard into a
                       fresh cache, arrays opened as the writer opens them (``mode="r+"``, so zarr's
                       default write_empty_chunks=False), nothing else: codecs + sharding + LocalStore
      zarr-..., empty kept  the same with ``config={"write_empty_chunks": True}``
      np.save          one ``np.save`` per array per shard of the same data: the raw-I/O reference

    Everything but ``writer`` runs on one thread. Each path is timed ``--repeats`` times into a
    fresh folder (``os.sync()`` between runs, untimed, so no run pays for another's writeback);
    the best run is reported. Writes land in the page cache (no fsync anywhere, as in cachekit).

How to run
    /work/main/.venv/bin/python tools/bench/write.py                  # defaults: 2000 rows, ~2 min
    /work/main/.venv/bin/python tools/bench/write.py --rows 512 --variants none,lz4,zstd
    /work/main/.venv/bin/python tools/bench/write.py --profile        # cProfile of writer-sync

    Data goes under ``--workdir`` (default /tmp/cachekit-bench) and is removed at the end.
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

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

import _common as C  # noqa: E402

VARIANTS = {"none": ("none", "none"), "lz4": ("none", "lz4"), "zstd": ("zstd", "none")}


def shards(rows: int, shard_rows: int) -> list[tuple[int, int, int]]:
    return [(i, s, min(s + shard_rows, rows)) for i, s in enumerate(range(0, rows, shard_rows))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=2000, help="rows to write (default 2000, ~1.5 GB)")
    ap.add_argument("--shard-rows", type=int, default=256, help="rows per shard (default 256)")
    ap.add_argument("--chunk-rows", type=int, default=16, help="rows per chunk (default 16)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per path; best is reported")
    ap.add_argument("--threads", type=int, default=2, help="CacheWriter threads (default 2, the writer's default)")
    ap.add_argument("--variants", default="none", help="codec variants (none,lz4,zstd; default none = default CodecSpec)")
    ap.add_argument("--frame-noise", type=float, default=1.0, help="std of the frames' sensor noise in grey levels")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workdir", default="/tmp/cachekit-bench")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of one writer-sync run")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")

    from cachekit.fingerprint import row_digests
    from cachekit.writer import CacheWriter

    work = os.path.join(a.workdir, "write")
    C.drop_path(work)
    os.makedirs(work, exist_ok=True)
    need = int(a.rows * C.ROW_BYTES * 2.2)
    free = shutil.disk_usage(work).free
    if free < need:
        print(f"not enough disk under {work}: need ~{need / 1e9:.1f} GB, {free / 1e9:.1f} GB free")
        return 2

    print(f"machine: {C.machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"rows {a.rows} x {C.ROW_BYTES} B ({a.rows * C.ROW_BYTES / 1e9:.2f} GB), shard {a.shard_rows} rows, "
          f"chunk {a.chunk_rows} rows, best of {a.repeats}", flush=True)
    data = C.make_rows(a.rows, a.seed, noise=a.frame_noise)
    plan = shards(a.rows, a.shard_rows)
    prov = C.provenance(a.rows, a.shard_rows)

    def fresh() -> str:
        path = os.path.join(work, "out")
        C.drop_path(path)
        os.sync()
        return path

    def run(name: str, fn: Callable[[str], object]) -> C.Result:
        times, cpus = [], []
        for _ in range(a.repeats):
            path = fresh()
            gc.collect()
            c = time.process_time()
            t = time.perf_counter()
            fn(path)
            times.append(time.perf_counter() - t)
            cpus.append(time.process_time() - c)
        r = C.Result(name, a.rows, times, cpu=cpus)
        print(f"  {name:26s} {r.rows_per_s:8.0f} rows/s {r.gb_per_s:6.2f} GB/s  runs {', '.join(f'{t:.2f}s' for t in times)}", flush=True)
        return r

    all_results: dict[str, dict[str, C.Result]] = {}
    for v in [x for x in a.variants.split(",") if x]:
        spec_list = C.specs(*VARIANTS[v], a.chunk_rows)
        res: dict[str, C.Result] = {}
        print(f"variant {v}:")

        def writer(path: str, sync: bool = False) -> None:
            with CacheWriter.create(path, arrays=spec_list, rows=a.rows, shard_rows=a.shard_rows, provenance=prov, threads=a.threads) as w:
                for i, s, e in plan:
                    part = {k: x[s:e] for k, x in data.items()}
                    if sync:
                        w.write_shard(i, part, source_digest="0" * 32)
                    else:
                        w.submit_shard(i, part, source_digest="0" * 32)
                w.finish()

        res["writer"] = run(f"writer ({a.threads} threads)", writer)
        res["writer-sync"] = run("writer-sync (1 thread)", lambda p: writer(p, sync=True))

        # the components, each alone on this thread
        probe_path = fresh()
        w0 = CacheWriter.create(probe_path, arrays=spec_list, rows=a.rows, shard_rows=a.shard_rows, provenance=prov, threads=1)

        def validate(_path: str) -> None:
            for i, s, e in plan:
                w0._check(i, {k: x[s:e] for k, x in data.items()})

        res["validate"] = run("validate (_check)", validate)
        w0.close()

        def fingerprint(_path: str) -> None:
            for _, s, e in plan:
                for k in C.NAMES:
                    row_digests(data[k][s:e])

        res["fingerprint"] = run("fingerprint (row_digests)", fingerprint)

        def zarr_io(path: str, config: dict | None = None) -> None:
            import zarr
            from zarr.storage import LocalStore

            from cachekit.store import create_content_array

            store = LocalStore(path)
            for spec in spec_list:
                create_content_array(store, spec, a.rows, a.shard_rows)
            arrs = {spec.name: zarr.open_array(store, path=spec.name, mode="r+", config=config) for spec in spec_list}
            for _, s, e in plan:
                for k in C.NAMES:
                    arrs[k][s:e] = data[k][s:e]

        res["zarr"] = run("zarr-encode+io", zarr_io)
        res["zarr-wec"] = run("zarr-encode+io, empty kept", lambda p: zarr_io(p, {"write_empty_chunks": True}))

        def npsave(path: str) -> None:
            os.makedirs(path)
            for i, s, e in plan:
                for k in C.NAMES:
                    x = data[k][s:e]
                    np.save(os.path.join(path, f"{C.flat_name(k)}.{i}.npy"), x.view(np.uint16) if x.dtype == C.BF16 else x)

        res["npsave"] = run("np.save (raw I/O)", npsave)
        all_results[v] = res

        if a.profile:
            path = fresh()
            prof = cProfile.Profile()
            prof.enable()
            writer(path, sync=True)
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(20)
            print(s.getvalue())

    # -- report ----------------------------------------------------------------------------------
    for v, res in all_results.items():
        print()
        print(f"## Write, variant {v}: {a.rows} rows of {C.ROW_BYTES / 1e3:.0f} KB, shard {a.shard_rows}, chunk {a.chunk_rows}")
        e2e = res["writer"].best
        rows = []
        for key, r in res.items():
            share = "" if key.startswith("writer") or key == "npsave" else f"{r.best / e2e:.0%}"
            rows.append([r.name, f"{r.rows_per_s:,.0f}", f"{r.gb_per_s:.2f}", f"{r.best:.2f}", f"{r.best_cpu:.2f}", share])
        print(C.table(rows, ["path", "rows/s", "GB/s", "best s", "CPU s (all threads)", "time / writer time"]))
        comp = res["validate"].best + res["fingerprint"].best + res["zarr"].best
        w = res["writer"]
        print()
        print(C.table([
            ["writer rows/s vs target 600", f"{w.rows_per_s:,.0f}", "met" if w.rows_per_s >= 600 else f"missed ({w.rows_per_s / 600:.0%} of target)"],
            ["validate + fingerprint + zarr, one thread (s)", f"{comp:.2f}", f"writer-sync {res['writer-sync'].best:.2f} s, writer {e2e:.2f} s"],
            ["fingerprint / zarr-encode+io time", f"{res['fingerprint'].best / res['zarr'].best:.2f}", "fingerprinting is the bottleneck if > 1"],
            ["writer / np.save rows/s", f"{w.rows_per_s / res['npsave'].rows_per_s:.2f}", ""],
        ], ["measure", "value", "note"]))
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    C.drop_path(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
