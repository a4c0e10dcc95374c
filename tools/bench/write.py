"""Writer throughput of cachekit on OFT-shaped rows, with a breakdown of where the time goes, side by
side in one run.

What it measures
    The rows of tools/bench/read.py (~760 KB each; bf16 hidden states, two rendered uint8 frames,
    token ids, actions, index columns), all in memory before timing starts, written with each
    ``--variants`` codec set (read.py's docstring lists them; default ``lz4,none``: frames
    blosc-lz4 level 5 without shuffle as ``cachekit build`` writes them, then all uncompressed).

      writer           the public path: ``CacheWriter.create`` + ``submit_shard`` for every shard
                       + ``finish`` (the writer's own 2 threads), rows/s end to end
      writer-sync      the same with ``write_shard`` (everything on the calling thread)
      validate         the writer's validation alone over every shard: ``CacheWriter._check`` (names,
                       shapes, dtypes; on the caller's thread inside ``submit_shard``) and
                       ``_check_finite`` (the NaN/inf scan of float arrays by their exponent bits,
                       bf16 included, in 1 Mi-element blocks; on the writer's thread)
      reference: bitwise finite scan  not cachekit code: the same non-finite check done on bf16's
                       exponent bits (and np.isfinite for float32) in 1 Mi-element blocks
      fingerprint      ``cachekit.fingerprint.row_digests`` over every array of every shard alone
      zarr-encode+io   zarr-python ``array[start:stop] = data`` for every array of every shard into a
                       fresh cache, arrays opened as the writer opens them (``mode="r+"``, so zarr's
                       default write_empty_chunks=False), nothing else: codecs + sharding + LocalStore
      zarr-..., empty kept  the same with ``config={"write_empty_chunks": True}``
      np.save          one ``np.save`` per array per shard of the same data: the raw-I/O reference

    Everything but ``writer`` runs on one thread. Each path is timed ``--repeats`` times into a
    fresh folder (``os.sync()`` between runs, untimed, so no run pays for another's writeback), in
    rounds (one run of every path per round) so that outside load hits all paths alike; the best
    run is reported. Writes land in the page cache (no fsync anywhere, as in cachekit). For
    validate and zarr-encode+io only the loop over shards is timed, not creating the arrays.

How to run
    ./dev bench write                  # defaults: 2000 rows, ~2 min
    ./dev bench write --rows 512 --variants none,lz4,zstd
    ./dev bench write --profile        # cProfile of writer-sync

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

import _common as C

VARIANTS = {"none": ("none", "none"), "lz4": ("none", "lz4"), "zstd": ("zstd", "none")}


def shards(rows: int, shard_rows: int) -> list[tuple[int, int, int]]:
    return [(i, s, min(s + shard_rows, rows)) for i, s in enumerate(range(0, rows, shard_rows))]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rows", type=int, default=2000, help="rows to write (default 2000, ~1.5 GB)")
    ap.add_argument("--shard-rows", type=int, default=256, help="rows per shard (default 256)")
    ap.add_argument("--chunk-rows", type=int, default=16, help="rows per chunk of hidden and frames (default 16)")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per path; best is reported")
    ap.add_argument("--threads", type=int, default=2, help="CacheWriter threads (default 2, the writer's default)")
    ap.add_argument(
        "--variants",
        default="lz4,none",
        help="codec variants (none,lz4,zstd; default lz4,none: what cachekit build writes, then all uncompressed)",
    )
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

    print(f"machine: {C.machine()}")
    print(f"at start: {C.pressure()}")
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

    def finite_bits(x: np.ndarray) -> bool:
        """A reference non-finite scan (not cachekit code): bf16 by its exponent bits, float32 with
        np.isfinite, both in blocks of 1 Mi elements so temporaries stay in cache."""
        flat = x.reshape(-1)
        step = 1 << 20
        for i in range(0, flat.size, step):
            blk = flat[i:i + step]
            if blk.dtype == C.BF16:
                if ((blk.view(np.uint16) & 0x7F80) == 0x7F80).any():
                    return False
            elif not np.isfinite(blk).all():
                return False
        return True

    all_results: dict[str, dict[str, C.Result]] = {}
    for v in [x for x in a.variants.split(",") if x]:
        spec_list = C.specs(*VARIANTS[v], a.chunk_rows, a.shard_rows)
        floats = [sp.name for sp in spec_list if sp.dtype in ("bfloat16", "float32")]
        print(f"variant {v}:", flush=True)

        def writer(path: str, sync: bool = False) -> None:
            with CacheWriter.create(
                path, arrays=spec_list, rows=a.rows, shard_rows=a.shard_rows, provenance=prov, threads=a.threads
            ) as w:
                for i, s, e in plan:
                    part = {k: x[s:e] for k, x in data.items()}
                    if sync:
                        w.write_shard(i, part, source_digest="0" * 32)
                    else:
                        w.submit_shard(i, part, source_digest="0" * 32)
                w.finish()

        def validate(path: str) -> None:
            w0 = CacheWriter.create(
                path, arrays=spec_list, rows=a.rows, shard_rows=a.shard_rows, provenance=prov, threads=1
            )
            t = time.perf_counter()
            for i, s, e in plan:
                w0._check_finite(i, w0._check(i, {k: x[s:e] for k, x in data.items()}))
            w0.close()
            return time.perf_counter() - t  # only the checks are timed

        def finite_ref(_path: str) -> None:
            for _, s, e in plan:
                for k in floats:
                    assert finite_bits(data[k][s:e])

        def fingerprint(_path: str) -> None:
            for _, s, e in plan:
                for k in C.NAMES:
                    row_digests(data[k][s:e])

        def zarr_io(path: str, config: dict | None = None) -> float:
            import zarr
            from zarr.storage import LocalStore

            from cachekit.store import create_content_array

            store = LocalStore(path)
            for spec in spec_list:
                create_content_array(store, spec, a.rows, a.shard_rows)
            arrs = {spec.name: zarr.open_array(store, path=spec.name, mode="r+", config=config) for spec in spec_list}
            t = time.perf_counter()
            for _, s, e in plan:
                for k in C.NAMES:
                    arrs[k][s:e] = data[k][s:e]
            return time.perf_counter() - t  # array creation is not timed

        def npsave(path: str) -> None:
            os.makedirs(path)
            for i, s, e in plan:
                for k in C.NAMES:
                    x = data[k][s:e]
                    np.save(
                        os.path.join(path, f"{C.flat_name(k)}.{i}.npy"), x.view(np.uint16) if x.dtype == C.BF16 else x
                    )

        paths: dict[str, tuple[str, Callable[[str], float | None]]] = {
            "writer": (f"writer ({a.threads} threads)", writer),
            "writer-sync": ("writer-sync (1 thread)", lambda p: writer(p, sync=True)),
            "validate": ("validate (_check + _check_finite)", validate),
            "finite-ref": ("  reference: bitwise finite scan", finite_ref),
            "fingerprint": ("fingerprint (row_digests)", fingerprint),
            "zarr": ("zarr-encode+io", zarr_io),
            "zarr-wec": ("zarr-encode+io, empty kept", lambda p: zarr_io(p, {"write_empty_chunks": True})),
            "npsave": ("np.save (raw I/O)", npsave),
        }
        # Rounds: one run of every path per round, so outside load hits all paths alike.
        walls: dict[str, list[float]] = {k: [] for k in paths}
        cpus: dict[str, list[float]] = {k: [] for k in paths}
        for rnd in range(a.repeats):
            load = C.pressure()
            for key, (_, fn) in paths.items():
                path = fresh()
                gc.collect()
                c, t = time.process_time(), time.perf_counter()
                inner = fn(path)
                wall, cpu = time.perf_counter() - t, time.process_time() - c
                walls[key].append(inner if inner is not None else wall)
                cpus[key].append(cpu)
            print(f"  round {rnd + 1}/{a.repeats} done ({load} at its start)", flush=True)
        res = {k: C.Result(label, a.rows, walls[k], cpu=cpus[k]) for k, (label, _) in paths.items()}
        for r in res.values():
            print(
                f"  {r.name:32s} {r.rows_per_s:8.0f} rows/s {r.gb_per_s:6.2f} GB/s  runs "
                f"{', '.join(f'{t:.2f}s' for t in r.times)}",
                flush=True,
            )
        all_results[v] = res

        if a.profile:
            path = fresh()
            prof = cProfile.Profile()
            prof.enable()
            writer(path, sync=True)
            prof.disable()
            s = io.StringIO()
            pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(20)
            print("cProfile of one writer-sync run (main thread only; zarr's I/O runs on its event-loop thread):")
            print(s.getvalue())

    # -- report ----------------------------------------------------------------------------------
    for v, res in all_results.items():
        print()
        print(
            f"## Write, variant {v}: {a.rows} rows of {C.ROW_BYTES / 1e3:.0f} KB, shard {a.shard_rows}, chunk "
            f"{a.chunk_rows}"
        )
        e2e = res["writer"].best
        rows = []
        for key, r in res.items():
            share = "" if key.startswith("writer") or key == "npsave" else f"{r.best / e2e:.0%}"
            cpu = "" if key in ("validate", "zarr", "zarr-wec") else f"{r.best_cpu:.2f}"  # those include untimed setup
            rows.append([r.name.strip(), f"{r.rows_per_s:,.0f}", f"{r.gb_per_s:.2f}", f"{r.best:.2f}", cpu, share])
        print(C.table(rows, ["path", "rows/s", "GB/s", "best s", "CPU s of best (all threads)", "time / writer time"]))
        comp = res["validate"].best + res["fingerprint"].best + res["zarr"].best
        w = res["writer"]
        print()
        print(
            C.table(
                [
                    [
                        "writer rows/s vs target 600",
                        f"{w.rows_per_s:,.0f}",
                        "met" if w.rows_per_s >= 600 else f"missed ({w.rows_per_s / 600:.0%} of target)",
                    ],
                    [
                        "validate + fingerprint + zarr, one thread (s)",
                        f"{comp:.2f}",
                        f"writer-sync {res['writer-sync'].best:.2f} s, writer {e2e:.2f} s",
                    ],
                    [
                        "fingerprint / zarr-encode+io time",
                        f"{res['fingerprint'].best / res['zarr'].best:.2f}",
                        "fingerprinting is the bottleneck if > 1",
                    ],
                    ["writer / np.save rows/s", f"{w.rows_per_s / res['npsave'].rows_per_s:.2f}", ""],
                ],
                ["measure", "value", "note"],
            )
        )
    print(f"\nat the end: {C.pressure()}")
    C.drop_path(work)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
