"""Reading caches over HTTP (cachekit.remote) against a real uvicorn server on 127.0.0.1.

Caches are real (CacheWriter through tests/_factories.py) and carry ``index/row`` = row + 1, so a
batch names its rows; every delivered byte is compared with the source arrays. Most tests share one
in-process server (uvicorn in a thread, as in test_server.py); the restart and 16-client tests run
``python -m cachekit serve`` as a subprocess (to kill it, and to measure its memory), the retry test
a deliberately faulty server, and the DDP test ``torchrun`` (2 ranks x 2 DataLoader workers).
"""

from __future__ import annotations

import contextlib
import gc
import http.server
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
import xxhash
import zarr
from zarr.abc.store import OffsetByteRequest, RangeByteRequest, SuffixByteRequest

from cachekit import CacheDataset, CacheLoader
from cachekit.diskcache import DiskCache
from cachekit.errors import CacheNotFoundError, ChecksumError, ConfigError, IncompleteCacheError, RemoteError
from cachekit.reader import CacheReader
from cachekit.remote import RemoteOptions, RemoteStore, _Buffers, _range_header, _slice
from cachekit.server import ServerConfig
from cachekit.store import open_store, shard_key

from ._factories import BF16, CODECS, create_writer, live_server, random_arrays, shard_data, source_digest, write_cache
from .conftest import free_port

REPO = Path(__file__).resolve().parents[1]
SHARD = 16
TOKEN = "remote-T0ken"
FAST = {"retries": 3, "backoff": 0.01, "backoff_max": 0.05}

# DataLoader forks its workers while this process runs threads (the test server, zarr's loop).
pytestmark = pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")


# -- caches, servers, helpers ------------------------------------------------------------------------


def make_data(rows: int, seed: int) -> dict[str, np.ndarray]:
    data = random_arrays(np.random.default_rng(seed), rows)
    data["index/row"] = np.arange(1, rows + 1, dtype=np.int64)
    return data


def build(path: Path, rows: int, seed: int) -> dict[str, np.ndarray]:
    data = make_data(rows, seed)
    chunks = {k: (SHARD if k.startswith("index/") else 4) for k in data}
    write_cache(path, data, shard_rows=SHARD, chunk_rows=chunks, codecs={"targets/actions": CODECS["zstd"]})
    return data


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict[str, np.ndarray]]]:
    """A server root: a.zarr (203 rows: divides nothing), b.zarr (same layout, other rows), an unfinished cache."""
    root = tmp_path_factory.mktemp("remote") / "root"
    data = {"a.zarr": build(root / "a.zarr", 203, 0), "b.zarr": build(root / "b.zarr", 96, 1)}
    w = create_writer(root / "building.zarr", data["b.zarr"], shard_rows=SHARD, chunk_rows=4)
    with w:
        a, b = w.shard_range(0)
        w.write_shard(0, shard_data(data["b.zarr"], a, b), source_digest=source_digest(0))
    return root, data


@pytest.fixture(scope="module")
def base(root) -> Iterator[str]:
    with live_server(ServerConfig(root=root[0], port=0, chunk_bytes=256 * 1024)) as url:
        yield url


def store_url(base: str, name: str = "a.zarr") -> str:
    return f"{base}/v1/caches/{name}/objects/"



def spawn_server(root: Path, port: int) -> subprocess.Popen[bytes]:
    """``python -m cachekit serve ROOT --port PORT`` as a user runs it; returns once it answers."""
    proc = subprocess.Popen([sys.executable, "-m", "cachekit", "serve", str(root), "--port", str(port)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + 90
    while True:
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1):
            return proc
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError("cachekit serve did not start")
        time.sleep(0.1)


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGTERM) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)
    try:
        proc.wait(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


def bits(a: np.ndarray | torch.Tensor) -> np.ndarray:
    if isinstance(a, torch.Tensor):
        return a.view(torch.uint16).numpy() if a.dtype == torch.bfloat16 else a.numpy()
    return a.view(np.uint16) if a.dtype == BF16 else a


def check_rows(got: dict[str, object], data: dict[str, np.ndarray], rows: np.ndarray) -> None:
    for name, arr in got.items():
        assert np.array_equal(bits(arr), bits(data[name][rows])), name  # type: ignore[arg-type]


def records(loader: CacheLoader, data: dict[str, np.ndarray] | None = None) -> list[tuple[list[int], str]]:
    """(rows, xxh3-128 of every byte) of each batch, in order; each checked against ``data``."""
    out = []
    for batch in loader:
        rows = (batch["index/row"] - 1).numpy()
        if data is not None:
            check_rows(batch, data, rows)
        h = xxhash.xxh3_128()
        for k in sorted(batch):
            h.update(np.ascontiguousarray(bits(batch[k])).tobytes())
        out.append((rows.tolist(), h.hexdigest()))
    return out


# -- the store and the reader over HTTP ----------------------------------------------------------------


def test_http_location_reads_bitwise_like_local(root, base):
    path, data = root[0] / "a.zarr", root[1]["a.zarr"]
    url = store_url(base)
    assert isinstance(open_store(url, read_only=True), RemoteStore)
    remote, local = CacheReader(url), CacheReader(str(path))
    assert remote.fingerprint == local.fingerprint and remote.rows == 203
    for s in (0, 5, remote.num_shards - 1):
        a, b = remote.shard_range(s)
        check_rows(remote.read_shard(s), data, np.arange(a, b))
    idx = np.array([202, 3, 3, 77, 16, 15, 150])
    check_rows(remote.read_indices(idx), data, idx)
    check_rows(remote.read_rows(40, 71, ["teacher/hidden", "targets/actions"]), data, np.arange(40, 71))
    t = remote.read_indices([9], torch=True)["teacher/hidden"]
    assert t.dtype == torch.bfloat16 and np.array_equal(bits(t[0]), bits(data["teacher/hidden"][9]))
    assert remote.stored_nbytes("teacher/hidden") == local.stored_nbytes("teacher/hidden")
    # zarr-python reads through the same store (its own codec pipeline, ranged reads)
    z = zarr.open_array(remote._store, path="targets/actions", mode="r")
    assert np.array_equal(z[30:90], data["targets/actions"][30:90])
    store = remote._store
    assert remote.objects.exists("zarr.json") and not remote.objects.exists("no/such/key")
    assert remote.objects.get("no/such/key") is None
    assert store.stats.retries == 0 and store.stats.downloads["teacher/hidden/c/5/0/0"] == 1


def test_prefetch_downloads_each_object_once_in_parallel(root, base):
    data = root[1]["a.zarr"]
    reader = CacheReader(store_url(base), storage_options={"parallel": 3})
    reader.prefetch(range(4))
    reader.prefetch(range(4), ["teacher/hidden"])  # already on its way: nothing more
    for s in range(4):
        a, b = reader.shard_range(s)
        check_rows(reader.read_shard(s), data, np.arange(a, b))
    shard_keys = [k for k in reader._store.stats.downloads if "/c/" in k]
    assert len(shard_keys) == 4 * (len(data) + 1) and set(reader._store.stats.downloads.values()) == {1}
    with pytest.raises(IndexError):
        reader.prefetch([reader.num_shards])
    CacheReader(str(root[0] / "a.zarr")).prefetch([0])  # a local store ignores the hint


def test_iter_shards_over_http_prefetches_the_next_shard(root, base):
    """Over HTTP the sequential pass asks for the next shard's download while the caller holds this one."""
    data = root[1]["a.zarr"]
    reader = CacheReader(store_url(base), storage_options={"parallel": 3})
    got = list(reader.iter_shards(["targets/actions"], shards=[2, 3, 4]))
    for g, s in zip(got, [2, 3, 4], strict=True):
        check_rows(g, data, np.arange(*reader.shard_range(s)))
    downloads = reader._store.stats.downloads
    assert {k for k in downloads if "/c/" in k} == {f"targets/actions/c/{s}/0/0" for s in (2, 3, 4)} | {
        f"checksums/rows/c/{s}/0" for s in (2, 3, 4)}
    assert set(downloads.values()) == {1}


@pytest.mark.parametrize("world,rank,workers", [(1, 0, 0), (1, 0, 2), (2, 1, 2)])
def test_loader_over_http_is_bitwise_the_local_loader(root, base, world, rank, workers):
    path, data = root[0] / "a.zarr", root[1]["a.zarr"]

    def run(location: str) -> list[tuple[list[int], str]]:
        ld = CacheLoader(CacheDataset(location), 8, seed=5, num_workers=workers, world_size=world, rank=rank)
        ld.set_epoch(3)
        return records(ld, data)

    remote = run(store_url(base))
    assert remote == run(str(path))
    if world == 1:
        assert sorted(r for rows, _ in remote for r in rows) == list(range(203))


def test_resume_state_moves_between_local_and_remote(root, base):
    path, data = str(root[0] / "a.zarr"), root[1]["a.zarr"]
    K = 5

    def loader(location: str) -> CacheLoader:
        ld = CacheLoader(CacheDataset(location), 8, seed=2, num_workers=2)
        ld.set_epoch(1)
        return ld

    full = records(loader(path))
    for first, then in ((path, store_url(base)), (store_url(base), path)):
        ld = loader(first)
        it = iter(ld)
        for _ in range(K):
            next(it)
        state = json.loads(json.dumps(ld.state_dict()))
        del it
        rest = loader(then)
        rest.load_state_dict(state)
        assert records(rest, data) == full[K:]


def test_incomplete_cache_is_refused_clearly(base):
    with pytest.raises(IncompleteCacheError, match="1 of 6 shards committed"):
        CacheReader(store_url(base, "building.zarr"))
    with pytest.raises(CacheNotFoundError, match="no cache named 'missing.zarr'"):
        CacheReader(store_url(base, "missing.zarr"))


# -- token and options ---------------------------------------------------------------------------------


def test_bearer_token_from_env_file_or_options(root, tmp_path, monkeypatch):
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    data = root[1]["b.zarr"]
    monkeypatch.delenv("CACHEKIT_TOKEN", raising=False)
    monkeypatch.delenv("CACHEKIT_TOKEN_FILE", raising=False)
    with live_server(ServerConfig(root=root[0], port=0, token_file=token_file)) as b:
        url = store_url(b, "b.zarr")
        with pytest.raises(RemoteError, match="HTTP 401.*CACHEKIT_TOKEN"):
            CacheReader(url)
        with pytest.raises(RemoteError, match="HTTP 401.*refused"):
            CacheReader(url, storage_options={"token": "wrong"})
        for opts, env in (
            ({"token": TOKEN}, {}),
            ({"token_file": str(token_file)}, {}),
            ({}, {"CACHEKIT_TOKEN": TOKEN}),
            ({}, {"CACHEKIT_TOKEN_FILE": str(token_file)}),
            ({"headers": {"Authorization": f"Bearer {TOKEN}"}}, {}),
        ):
            with monkeypatch.context() as m:
                for k, v in env.items():
                    m.setenv(k, v)
                check_rows(CacheReader(url, storage_options=opts).read_shard(1), data, np.arange(16, 32))


def test_options_are_parsed_and_checked_all_at_once(tmp_path):
    o = RemoteOptions.parse(
        {"retries": 7, "cache_bytes": "2G"}, {"CACHEKIT_CACHE_DIR": str(tmp_path), "CACHEKIT_TOKEN": "t"}
    )
    assert o.retries == 7 and o.cache_bytes == 2 << 30 and o.cache_dir == tmp_path and o.token == "t"
    assert RemoteOptions.parse({}, {"CACHEKIT_CACHE_BYTES": "512M"}).cache_bytes == 512 << 20
    with pytest.raises(ConfigError) as e:
        RemoteOptions.parse({"retries": 0, "client_kwargs": {}, "token_file": str(tmp_path / "nope")}, {})
    assert len(e.value.problems) == 3, e.value.problems
    p = RemoteOptions(retries=5, backoff=0.1, backoff_max=0.3)
    assert all(0.05 <= p.delay(k) <= 0.45 for k in range(1, 6)) and p.delay(5) >= 0.15


def test_receive_buffers_are_reused_only_once_nothing_refers_to_them():
    pool = _Buffers(8 << 20)
    a = pool.take(2 << 20)
    first = a.ctypes.data
    view = a[10:20]
    del a
    b = pool.take(2 << 20)
    assert b.ctypes.data != first  # still referenced through a view: never handed out twice
    second = b.ctypes.data
    del view, b
    assert pool.take(2 << 20).ctypes.data == first  # both idle now: the first fitting one is handed out again
    assert [x.ctypes.data for x in pool.bufs] == [first, second]  # and nothing new was allocated
    assert pool.take(3 << 19).ctypes.data == first  # a buffer up to 1.5x the request still fits it
    pool.take(5 << 20)  # other sizes: idle buffers beyond the 8 MiB limit are let go, newest first
    assert [x.size for x in pool.bufs] == [2 << 20, 5 << 20] and pool.bufs[0].ctypes.data == first


def test_byte_ranges():
    data = np.arange(10, dtype=np.uint8)
    assert _range_header(RangeByteRequest(2, 5)) == "bytes=2-4" and _range_header(RangeByteRequest(3, 3)) is None
    assert _range_header(SuffixByteRequest(4)) == "bytes=-4" and _range_header(OffsetByteRequest(7)) == "bytes=7-"
    assert _slice(data, RangeByteRequest(2, 5)).tolist() == [2, 3, 4] and _slice(data, SuffixByteRequest(0)).size == 0
    assert _slice(data, SuffixByteRequest(30)).size == 10 and _slice(data, OffsetByteRequest(8)).tolist() == [8, 9]


# -- failures: retries, damage, a server that goes away ------------------------------------------------


class _Faulty(http.server.BaseHTTPRequestHandler):
    """Serves a cache directory (whole objects and one range), failing the first tries of shard objects."""

    protocol_version = "HTTP/1.1"
    cache: Path
    faults: dict[str, list[str]]

    def log_message(self, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        key = self.path.split("/objects/", 1)[1]
        fault = self.faults.get(key, []).pop(0) if self.faults.get(key) else None
        if fault == "reset":
            self.close_connection = True
            self.connection.shutdown(socket.SHUT_RDWR)
            return
        if fault == "503":
            body = b'{"error": {"code": "busy", "message": "try later", "status": 503}}'
            self.send_response(503)
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)
            return
        try:
            body = (self.cache / key).read_bytes()
        except OSError:
            self.send_response(404)
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Cachekit-Digest", f"xxh3-128={xxhash.xxh3_128_hexdigest(body)}")
        self.end_headers()
        if fault == "truncate":
            self.wfile.write(body[: len(body) // 2])
            self.close_connection = True
            return
        self.wfile.write(body)


@contextlib.contextmanager
def faulty_server(cache: Path, faults: dict[str, list[str]]) -> Iterator[str]:
    handler = type("Handler", (_Faulty,), {"cache": cache, "faults": faults})
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()
    try:
        yield f"http://127.0.0.1:{httpd.server_address[1]}/v1/caches/a.zarr/objects/"
    finally:
        httpd.shutdown()
        httpd.server_close()


def test_retries_on_5xx_truncated_bodies_and_resets(root):
    cache, data = root[0] / "a.zarr", root[1]["a.zarr"]
    hidden = [shard_key("teacher/hidden", 2, s) for s in range(3)]
    faults = {hidden[0]: ["503", "503"], hidden[1]: ["truncate", "reset"], hidden[2]: ["reset", "truncate", "503"]}
    with faulty_server(cache, faults) as url:
        reader = CacheReader(url, storage_options={"retries": 4, "backoff": 0.01})
        for s in range(3):
            check_rows(reader.read_shard(s), data, np.arange(s * SHARD, (s + 1) * SHARD))
        assert not any(faults.values())  # every fault was met (a reset keep-alive connection is reopened uncounted)
        assert reader._store.stats.retries >= 6
        # read_shard prefetches; a failed prefetch is forgotten and the read tries again: 2 + 2 tries
        faults[hidden[1]] = ["503", "truncate", "503", "503"]
        impatient = CacheReader(url, storage_options={"retries": 2, "backoff": 0.01})
        with pytest.raises(
            RemoteError, match=r"teacher/hidden/c/1/0/0 \(array teacher/hidden, shard 1\): 2 attempts failed"
        ):
            impatient.read_shard(1)


def flip_byte(path: Path, offset: int, keep_mtime: bool = False) -> None:
    st = path.stat()
    raw = bytearray(path.read_bytes())
    raw[offset] ^= 0x40
    with open(path, "r+b") as f:
        f.write(raw)
    if keep_mtime:  # the server then keeps serving the digest it computed for the intact file
        os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_corrupted_shard_is_refetched_then_named_never_a_wrong_row(root, tmp_path):
    data = root[1]["a.zarr"]
    shutil.copytree(root[0] / "a.zarr", tmp_path / "root" / "a.zarr")
    key = shard_key("teacher/hidden", 2, 2)
    flip_byte(tmp_path / "root" / "a.zarr" / key, 100)
    with live_server(ServerConfig(root=tmp_path / "root", port=0)) as b:
        reader = CacheReader(store_url(b), storage_options=FAST)
        check_rows(reader.read_shard(1), data, np.arange(16, 32))
        with pytest.raises(ChecksumError, match=r"array teacher/hidden, shard 2, row \d+.*all 3 downloads") as e:
            reader.read_shard(2)
        assert e.value.shard == 2 and e.value.array == "teacher/hidden"
        assert reader._store.stats.downloads[key] == 3 and reader._store.stats.refetches == 2
        for workers in (0, 2):  # through the loader: every batch before the error is right, then the error
            ld = CacheLoader(CacheDataset(store_url(b), storage_options=FAST), 8, seed=0, num_workers=workers)
            delivered = []
            with pytest.raises(ChecksumError, match="shard 2"):
                for batch in ld:
                    rows = (batch["index/row"] - 1).numpy()
                    check_rows(batch, data, rows)
                    delivered += rows.tolist()
            assert not set(delivered) & set(range(32, 48))


def test_damage_in_transit_fails_the_servers_digest(root, tmp_path):
    shutil.copytree(root[0] / "a.zarr", tmp_path / "root" / "a.zarr")
    key = shard_key("inputs/image", 3, 4)
    with live_server(ServerConfig(root=tmp_path / "root", port=0)) as b:
        reader = CacheReader(store_url(b), storage_options=FAST)
        assert reader.objects.exists(key)  # HEAD: the server computes and remembers the object's digest
        flip_byte(tmp_path / "root" / "a.zarr" / key, 7, keep_mtime=True)
        with pytest.raises(ChecksumError, match="all 3 downloads differ from the server's digest") as e:
            reader.read_shard(4)
        assert (e.value.array, e.value.shard) == ("inputs/image", 4) and reader._store.stats.downloads[key] == 0


@pytest.mark.slow
def test_server_killed_and_restarted_mid_epoch(root):
    path, data = str(root[0] / "a.zarr"), root[1]["a.zarr"]
    port = free_port()
    proc = spawn_server(root[0], port)
    patient = {"retries": 60, "backoff": 0.05, "backoff_max": 0.5}
    try:
        ld = CacheLoader(
            CacheDataset(store_url(f"http://127.0.0.1:{port}"), storage_options=patient), 8, seed=4, num_workers=2
        )
        ld.set_epoch(2)
        got, it = [], iter(ld)
        for _ in range(4):
            got.append(next(it))
        stop(proc, signal.SIGKILL)
        time.sleep(0.5)
        proc = spawn_server(root[0], port)
        got += list(it)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
            served = sum(
                float(line.rsplit(" ", 1)[1])
                for line in r.read().decode().splitlines()
                if line.startswith("cachekit_http_requests_total{endpoint=\"/v1/caches/{name}/objects/{key}\"")
            )
        assert served > 0, "the rest of the epoch came from the restarted server"
    finally:
        stop(proc)
    rows = np.concatenate([(b["index/row"] - 1).numpy() for b in got])
    assert sorted(rows.tolist()) == list(range(203)), "every row exactly once"
    for b in got:
        check_rows(b, data, (b["index/row"] - 1).numpy())
    local = CacheLoader(CacheDataset(path), 8, seed=4, num_workers=2)
    local.set_epoch(2)
    assert [(b["index/row"] - 1).tolist() for b in got] == [rows for rows, _ in records(local)]


# -- the disk cache ------------------------------------------------------------------------------------


def test_disk_cache_is_namespaced_verified_bounded_and_never_evicts_a_mapped_shard(root, base, tmp_path):
    data = root[1]["a.zarr"]
    opts = {"cache_dir": str(tmp_path / "dc")}
    first = CacheReader(store_url(base), storage_options=opts)
    for s in range(first.num_shards):
        first.read_shard(s)
    ns_dir = tmp_path / "dc" / f"{first.fingerprint}-{first.manifest.manifest_digest[:16]}"
    files = sorted(p.name for p in ns_dir.iterdir())
    assert len(files) == first.num_shards * (len(data) + 1) and not any(n.startswith(".") for n in files)
    CacheReader(store_url(base, "b.zarr"), storage_options=opts).read_shard(0)
    assert len(list((tmp_path / "dc").iterdir())) == 2, "another cache: another folder, same keys"

    # a new process (a new store) reads from disk, verifying each file once; a damaged file is fetched again
    key = shard_key("teacher/hidden", 2, 3)
    flip_byte(ns_dir / key.replace("/", "%2F"), 5)
    second = CacheReader(store_url(base), storage_options=opts)
    for s in range(second.num_shards):
        a, b = second.shard_range(s)
        check_rows(second.read_shard(s), data, np.arange(a, b))
    downloads = {k: n for k, n in second._store.stats.downloads.items() if "/c/" in k}  # metadata is never kept
    assert downloads == {key: 1}, downloads
    assert second._store.stats.disk_hits == len(files) - 1

    # eviction: least recently used first, never a file a reader still maps
    held = CacheReader(store_url(base), storage_options=opts)
    pinned = held.read_shard(5)  # uncompressed arrays are views of the mapped files
    pinned_files = {shard_key(n, len(held.specs[n].row_shape), 5).replace("/", "%2F") for n in held.specs
                    if n != "targets/actions"}  # zstd: decoded into new memory, the file is let go
    left = DiskCache(tmp_path / "dc", limit=0).evict()
    remaining = {p.name for p in ns_dir.iterdir()}
    assert pinned_files <= remaining and left == sum((ns_dir / f).stat().st_size for f in remaining)
    check_rows(pinned, data, np.arange(80, 96))
    del pinned
    for reader in (held, second):  # a store keeps recently used objects (their files mapped) until closed
        reader._store.close()
    del held, second, reader
    gc.collect()
    assert DiskCache(tmp_path / "dc", limit=0).evict() == 0 and not list(ns_dir.iterdir())
    bounded = CacheReader(store_url(base), storage_options={**opts, "cache_bytes": 20_000})
    for s in range(bounded.num_shards):
        bounded.read_shard(s)
    assert sum(p.stat().st_size for p in ns_dir.iterdir()) <= 20_000


# -- load and scale ------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def big(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    """A cache with ~7 MB shard objects (bf16 hidden states), in a root of its own."""
    root = tmp_path_factory.mktemp("big") / "root"
    rng = np.random.default_rng(11)
    data = {"teacher/hidden": rng.standard_normal((96, 56, 2048)).astype(np.float32).astype(BF16),
            "index/row": np.arange(1, 97, dtype=np.int64)}
    write_cache(root / "big.zarr", data, shard_rows=32, chunk_rows=8)
    return root, data


@pytest.mark.slow
@pytest.mark.timing
def test_sixteen_concurrent_clients(big):
    """16 readers (threads) for a bounded time against one server process: no errors, every payload
    checked against the source, memory of the server and of the clients bounded."""
    root, data = big
    port = free_port()
    proc = spawn_server(root, port)
    url = store_url(f"http://127.0.0.1:{port}", "big.zarr")
    try:
        server, me = psutil.Process(proc.pid), psutil.Process()
        CacheReader(url).read_shard(0)  # warm: server digests computed, imports done
        server_before, client_before = server.memory_info().rss, me.memory_info().rss
        peaks = [server_before, client_before]
        errors: list[str] = []
        done = {"rows": 0, "bytes": 0}
        lock = threading.Lock()
        stop_at = time.monotonic() + 8.0

        def client(seed: int) -> None:
            rnd = random.Random(seed)
            reader = CacheReader(url, storage_options={"memory_bytes": 16 << 20})
            while time.monotonic() < stop_at:
                try:
                    if rnd.random() < 0.5:
                        s = rnd.randrange(reader.num_shards)
                        rows, got = np.arange(*reader.shard_range(s)), reader.read_shard(s)
                    else:
                        rows = np.array(rnd.sample(range(96), rnd.randint(1, 12)))
                        got = reader.read_indices(rows)
                    check_rows(got, data, rows)
                except Exception as e:  # noqa: BLE001  (every failure is collected and reported)
                    with lock:
                        errors.append(f"{type(e).__name__}: {e}")
                    return
                with lock:
                    done["rows"] += rows.size
                    done["bytes"] += sum(a.nbytes for a in got.values())

        threads = [threading.Thread(target=client, args=(i,)) for i in range(16)]
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            peaks = [max(peaks[0], server.memory_info().rss), max(peaks[1], me.memory_info().rss)]
            time.sleep(0.05)
        growth = [(peaks[0] - server_before) >> 20, (peaks[1] - client_before) >> 20]
        print(f"16 clients x 8 s: {done['rows']} rows, {done['bytes'] / 1e9:.2f} GB verified; RSS growth MiB server "
              f"{growth[0]}, clients {growth[1]}")
        assert not errors, errors[:3]
        assert done["rows"] >= 500, done
        assert growth[0] < 400, growth  # ~2 read blocks (16 MiB) per open response
        assert growth[1] < 1200, growth  # per client: <= 16 MiB kept, plus the shard being checked
    finally:
        stop(proc)


@pytest.mark.slow
def test_ddp_two_ranks_two_workers_over_http(root, base, tmp_path):
    path, data = str(root[0] / "a.zarr"), root[1]["a.zarr"]
    out = tmp_path / "out.json"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore::DeprecationWarning"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(free_port()),
        str(Path(__file__).with_name("_ddp_remote_worker.py")),
        str(out),
        store_url(base),
    ]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, f"torchrun failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
    result = json.loads(out.read_text())
    assert result["world_size"] == 2
    for epoch in ("0", "1"):
        ranks = result[epoch]
        rows = [r for batches in ranks for rows_, _ in batches for r in rows_]
        assert np.bincount(rows, minlength=203).min() == 1 and len(rows) == 204  # 203 rows, one padded repeat
        for rank, batches in enumerate(ranks):
            ld = CacheLoader(CacheDataset(path), 8, seed=11, num_workers=2, world_size=2, rank=rank)
            ld.set_epoch(int(epoch))
            assert [tuple(b) for b in batches] == records(ld, data), f"rank {rank} epoch {epoch} differs from local"
