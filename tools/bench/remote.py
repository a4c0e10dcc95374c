"""Client throughput of verified rows over HTTP: cachekit's remote store against httpx and fsspec-HTTP,
from one ``cachekit serve`` process over loopback, against the issue's target of 1 GB/s.

What it measures
    One cache of OFT-shaped rows (``tools/bench/_common.py``: ~760 KB a row, bf16 hidden states, two
    224x224 frames, small arrays; no compression, ``--shard-rows`` rows per shard) served by
    ``python -m cachekit serve`` (one worker) on 127.0.0.1. Every client reads every shard of every
    array once per pass; GB/s = logical row bytes delivered / wall time (760 KB a row).

      httpx                GET of every shard object with one ``httpx.Client`` per thread, bytes only
                           (no checks, no decoding): the ceiling of that transfer path
      fsspec               ``CacheReader`` on zarr's ``FsspecStore`` over fsspec's HTTP filesystem
                           (aiohttp): the path an http:// location took before cachekit.remote
      remote               ``CacheReader(url).read_shard`` on cachekit's ``RemoteStore``: whole objects
                           by http.client ``readinto``, each checked against ``X-Cachekit-Digest``,
                           every row against its digest (verify=True)
      loader               ``CacheLoader(CacheDataset(url), 32, num_workers=2)``: the Dataset path
                           (shuffled windows, tensors in shared memory), every row verified; one
                           loader for all passes, one epoch a pass (``set_epoch``), as a trainer runs
                           it: its persistent workers keep their buffers from epoch to epoch
      loader-fresh         a new loader every pass, with ``persistent_workers=False``: new worker
                           processes each epoch, what a first epoch costs
      loader-local         the same loader as ``loader`` on the server's own files (page cache)
      local                ``CacheReader(path).read_shard`` on the server's own files (page cache)

    "1" and "4" are shard fetches in flight: threads for httpx/fsspec (each a quarter of the
    shards), for remote ``parallel=1`` plus the next shard announced vs ``parallel=4`` with the next
    two shards announced (``CacheReader.prefetch``). Each configuration gets a warm-up pass, then
    ``--repeats`` timed passes, interleaved round-robin so that outside load hits all alike; the
    table shows the median and best GB/s, the ratio of each to the 1 GB/s target, and the CPU
    seconds per GB of the client (this process and its DataLoader workers, live or joined) and of
    the server.

How to run
    ./dev bench remote                 # 512 rows (~0.4 GB), ~2 min
    ./dev bench remote --rows 1024 --repeats 5 --only remote-4,httpx-4

    Data goes under ``--workdir`` (default /tmp/cachekit-bench-remote), removed unless ``--keep``
    (a kept cache is reused by the next run with the same ``--rows``/``--shard-rows``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import ROW_BYTES, machine, make_rows, pressure, specs, table, write_cachekit

REPO = Path(__file__).resolve().parents[2]
TARGET = 1.0  # GB/s of verified rows, the client target


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_cpu(server: psutil.Process) -> float:
    """CPU seconds of this process, of its finished children (DataLoader workers it joined) and of its
    live children outside ``server``'s process tree (persistent DataLoader workers)."""
    t = os.times()
    skip = {server.pid}
    with contextlib.suppress(psutil.Error):
        skip |= {p.pid for p in server.children(recursive=True)}
    live = 0.0
    for child in psutil.Process().children(recursive=True):
        if child.pid not in skip:
            with contextlib.suppress(psutil.Error):  # (one that ended meanwhile is counted when joined)
                live += sum(child.cpu_times()[:2])
    return t.user + t.system + t.children_user + t.children_system + live


def in_threads(n: int, shards: list[int], fn: Callable[[list[int]], int]) -> int:
    """``fn`` over ``n`` interleaved parts of ``shards`` in ``n`` threads; the sum of what they return."""
    out = [0] * n

    def run(i: int) -> None:
        out[i] = fn(shards[i::n])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return sum(out)


def clients(url: str, path: str, a: argparse.Namespace) -> dict[str, Callable[[], int]]:
    """name -> one pass, returning the row bytes it delivered."""
    import httpx
    from zarr.storage import FsspecStore

    from cachekit import CacheDataset, CacheLoader
    from cachekit.reader import CacheReader
    from cachekit.store import ObjectStore, shard_key

    probe = CacheReader(path)
    shards = list(range(probe.num_shards))
    keys = {s: [shard_key(n, len(probe.specs[n].row_shape), s) for n in probe.array_names] for s in shards}

    def shard_bytes(s: int) -> int:
        a_, b_ = probe.shard_range(s)
        return (b_ - a_) * ROW_BYTES

    def httpx_pass(n: int) -> int:
        def part(mine: list[int]) -> int:
            with httpx.Client(base_url=url, timeout=120) as c:
                for s in mine:
                    for k in keys[s]:
                        c.get(k).raise_for_status()
            return sum(shard_bytes(s) for s in mine)
        return in_threads(n, shards, part)

    def fsspec_pass(n: int) -> int:
        def part(mine: list[int]) -> int:
            r = CacheReader(path)  # then pointed at the server through zarr's FsspecStore, as before
            r._store = FsspecStore.from_url(url, read_only=True)
            r.objects = ObjectStore(r._store)
            return sum(sum(x.nbytes for x in r.read_shard(s).values()) for s in mine)
        return in_threads(n, shards, part)

    def remote_pass(parallel: int, ahead: int) -> int:
        r = CacheReader(url, storage_options={"parallel": parallel})
        total = 0
        for s in shards:
            r.prefetch(shards[s + 1:s + 1 + ahead])
            total += sum(x.nbytes for x in r.read_shard(s).values())
        r._store.close()
        return total

    loaders: dict[str, CacheLoader] = {}

    def loader_pass(location: str, fresh: bool = False) -> int:
        if fresh:  # new worker processes every pass
            ld = CacheLoader(CacheDataset(location), 32, seed=0, num_workers=2, persistent_workers=False)
        else:  # one loader, the next epoch every pass
            if location not in loaders:
                loaders[location] = CacheLoader(CacheDataset(location), 32, seed=0, num_workers=2)
            ld = loaders[location]
            ld.set_epoch(ld.cache_sampler.epoch + 1)
        return sum(sum(t.nbytes for t in b.values()) for b in ld)

    def local_pass() -> int:
        r = CacheReader(path)
        return sum(sum(x.nbytes for x in r.read_shard(s).values()) for s in shards)

    every = {
        "httpx-1": lambda: httpx_pass(1), "httpx-4": lambda: httpx_pass(4),
        "fsspec-1": lambda: fsspec_pass(1), "fsspec-4": lambda: fsspec_pass(4),
        "remote-1": lambda: remote_pass(1, 1), "remote-4": lambda: remote_pass(4, 2),
        "loader-2w": lambda: loader_pass(url), "loader-fresh-2w": lambda: loader_pass(url, fresh=True),
        "loader-local-2w": lambda: loader_pass(path), "local": local_pass,
    }
    only = [x for x in a.only.split(",") if x]
    return {k: v for k, v in every.items() if not only or k in only}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--rows", type=int, default=512, help="rows of the cache (default 512, ~0.4 GB)")
    ap.add_argument("--shard-rows", type=int, default=64, help="rows per shard (default 64: ~29 MB hidden objects)")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per client after one warm-up pass")
    ap.add_argument("--only", default="", help="comma list of clients (httpx-1,httpx-4,fsspec-1,fsspec-4,remote-1,"
                                               "remote-4,loader-2w,loader-fresh-2w,loader-local-2w,local)")
    ap.add_argument("--workdir", default="/tmp/cachekit-bench-remote")
    ap.add_argument("--keep", action="store_true", help="keep the cache for the next run")
    a = ap.parse_args(argv)

    root = Path(a.workdir) / f"root-{a.rows}-{a.shard_rows}"
    path = root / "bench.zarr"
    if not (path / "zarr.json").exists():
        shutil.rmtree(root, ignore_errors=True)
        data = make_rows(a.rows)
        write_cachekit(str(path), data, specs("none", "none", 16, a.shard_rows), a.shard_rows)
        del data
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "cachekit", "serve", str(root), "--port", str(port)], cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    url = f"http://127.0.0.1:{port}/v1/caches/bench.zarr/objects/"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                if server.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("cachekit serve did not start") from None
                time.sleep(0.2)
        srv = psutil.Process(server.pid)
        runs = clients(url, str(path), a)
        results: dict[str, list[tuple[float, float, float]]] = {k: [] for k in runs}
        for rnd in range(a.repeats + 1):
            for name, fn in runs.items():
                c0, s0, t0 = client_cpu(srv), srv.cpu_times(), time.perf_counter()
                nbytes = fn()
                dt = time.perf_counter() - t0
                c1, s1 = client_cpu(srv), srv.cpu_times()
                if rnd:  # round 0 warms the page cache and the server's digests
                    gb = nbytes / 1e9
                    results[name].append((gb / dt, (c1 - c0) / gb, (s1.user + s1.system - s0.user - s0.system) / gb))
                print(f"round {rnd} {name}: {nbytes / dt / 1e9:.2f} GB/s", flush=True)
        rows = []
        for name, rs in results.items():
            gbs = [r[0] for r in rs]
            med, best = statistics.median(gbs), max(gbs)
            rows.append([name, f"{med:.2f}", f"{best:.2f}", f"{med / TARGET:.2f}", f"{best / TARGET:.2f}",
                         f"{statistics.median(r[1] for r in rs):.2f}", f"{statistics.median(r[2] for r in rs):.2f}"])
        print(f"\n{machine()}\n{pressure()}; {a.rows} rows x {ROW_BYTES / 1e6:.2f} MB, shards of {a.shard_rows} rows, "
              f"{a.repeats} timed passes each\n")
        print(table(rows, ["client", "median GB/s", "best GB/s", "median / 1 GB/s", "best / 1 GB/s",
                           "client CPU s/GB", "server CPU s/GB"]))
    finally:
        os.killpg(server.pid, 15)
        server.wait(timeout=30)
        if not a.keep:
            shutil.rmtree(root, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
