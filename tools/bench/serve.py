"""HTTP serving throughput: ``cachekit serve`` against nginx, on the same shard files, with curl.

What it measures
    One cache of random bf16 hidden-state rows (``teacher/hidden`` (56, 4096), ~0.46 MB a row;
    ``--rows`` 2048 by default: ~0.94 GB in ``--shard-rows`` 256-row shards, ~117 MB each), written
    with ``CacheWriter``. nginx (Debian's package, ``sendfile on``, access log off) serves the cache
    directory under the very URLs ``cachekit serve`` uses (``/v1/caches/bench.zarr/objects/...``).
    curl downloads every shard object to /dev/null:

      1 stream    one curl fetching all shards one after another (one keep-alive connection);
      4 streams   four curl processes at once, each fetching all shards in a rotated order.

    GB/s = bytes received / wall time. Servers: nginx with 1 worker process and with ``auto``
    (one per core), ``cachekit serve`` with ``--workers 1`` and ``--workers 4``. Every
    configuration gets an untimed warm-up pass (page cache, cachekit's digest cache), then
    ``--repeats`` timed passes, interleaved round-robin across servers so that noise from other
    processes on the machine hits every server alike; the table shows the median and the best
    pass, their ratios to nginx, and the server's CPU time (user + system, all its processes)
    per GB sent: the cost of serving, which other load on the machine barely changes.

    Every pass checks the byte count; one pass per server is also checked against the file's
    xxh3-128 (and cachekit's ``X-Cachekit-Digest``), so no server is timed sending the wrong bytes.

    cachekit's client (``--clients``, default ``curl,cachekit``): ``CacheReader(URL).read_shard`` over
    every shard, every row checked against its digest (and, from cachekit serve, every object against
    ``X-Cachekit-Digest``; nginx sends none), with 1 or 4 shard fetches in flight for 1 and 4
    streams; one reader per server and stream count, kept across passes as a trainer keeps it (its
    receive buffers reused), and every pass checked to download every shard object again. GB/s
    counts verified row bytes delivered; client CPU is this process's. Passes rotate the order of
    the servers from round to round.

    Small requests (``--requests``, default 3000): one curl process makes that many 4 KiB range
    requests (``Range: bytes=0-4095``, the shape of a Zarr client reading chunk indices and small
    chunks) over ``--parallel`` (default 8) concurrent keep-alive connections (``curl -Z``). Each
    answer must be a 206. This load is bound by the server's per-request CPU, not by bytes, so it
    is where ``--workers`` shows on a machine with few cores: requests/s of each server and its
    ratio to ``cachekit-1``.

How to run
    ./dev bench serve                                                # ~1 GB of disk, ~3 min
    ./dev bench serve                 # the same (installs Debian's
                                                                     # nginx with apt-get if missing, as root)
    ./dev bench serve --rows 512 --repeats 3
    ./dev bench serve --only cachekit-1 --streams 1   # no nginx needed
    ./dev bench serve --only cachekit-1,cachekit-2 --streams 0 --requests 5000

    Data goes under ``--workdir`` (default /tmp/cachekit-bench-serve); removed unless ``--keep``
    (a kept cache is reused by the next run with the same ``--rows``/``--shard-rows``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
import xxhash

REPO = Path(__file__).resolve().parents[2]
NGINX = shutil.which("nginx") or "/usr/sbin/nginx"
CURL = shutil.which("curl") or "/usr/bin/curl"
CACHE = "bench.zarr"
ROW_SHAPE = (56, 4096)


def ensure_nginx() -> str | None:
    """The nginx binary; installs Debian's package with apt-get when missing and running as root."""
    found = shutil.which("nginx") or (NGINX if os.path.exists(NGINX) else None)
    if found or os.geteuid() != 0 or not shutil.which("apt-get"):
        return found
    print("nginx not found: apt-get install -y nginx (Debian's package)", flush=True)
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    for cmd in (
        ["apt-get", "install", "-y", "-q", "nginx"],
        ["apt-get", "update", "-q"],
        ["apt-get", "install", "-y", "-q", "nginx"],
    ):
        ok = subprocess.run(cmd, env=env, stdout=subprocess.DEVNULL).returncode == 0
        if ok and cmd[1] == "install":
            break
    return shutil.which("nginx") or (NGINX if os.path.exists(NGINX) else None)


def free_port() -> int:
    """A TCP port free on loopback right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_http(url: str, timeout: float = 60.0) -> None:
    """Block until ``url`` answers (any status)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            urllib.request.urlopen(url, timeout=1).close()
            return
        except urllib.error.HTTPError:
            return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"{url} did not answer within {timeout} s")


def make_cache(root: Path, rows: int, shard_rows: int) -> list[str]:
    """Write the benchmark cache (unless a matching one is there); the shard object keys."""
    from cachekit.schemas import ArraySpec, BuildConfig, DatasetProvenance, Provenance, TeacherProvenance
    from cachekit.writer import CacheWriter

    path = root / CACHE
    stamp = root / "bench.json"
    want = {"rows": rows, "shard_rows": shard_rows, "row_shape": list(ROW_SHAPE)}
    keys = [f"teacher/hidden/c/{s}/0/0" for s in range(-(-rows // shard_rows))]
    if stamp.exists() and json.loads(stamp.read_text()) == want and all((path / k).is_file() for k in keys):
        return keys
    shutil.rmtree(path, ignore_errors=True)
    prov = Provenance(
        dataset=DatasetProvenance(repo_id="bench/serve", codebase_version="v3.0", fps=10, total_frames=rows, key_map={},
                                  action_horizon=8),
        teacher=TeacherProvenance(name="random", family="synthetic-oft", weights_digest="0" * 32, config={},
                                  config_digest="0" * 32),
        preprocessing={}, build=BuildConfig(shard_rows=shard_rows, batch_size=8, num_workers=0), software={},
        created_at="2026-01-01T00:00:00Z",
    )
    spec = ArraySpec(name="teacher/hidden", dtype="bfloat16", row_shape=ROW_SHAPE, chunk_rows=16)
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    with CacheWriter.create(str(path), arrays=[spec], rows=rows, shard_rows=shard_rows, provenance=prov) as w:
        for s in w.pending_shards():
            a, b = w.shard_range(s)
            block = rng.standard_normal((b - a, *ROW_SHAPE), dtype=np.float32).astype(ml_dtypes.bfloat16)
            w.write_shard(s, {"teacher/hidden": block}, source_digest=xxhash.xxh3_128_hexdigest(str(s).encode()))
        w.finish()
    stamp.write_text(json.dumps(want))
    size = sum((path / k).stat().st_size for k in keys)
    print(
        f"wrote {path}: {rows} rows, {len(keys)} shards, {size / 1e9:.2f} GB in {time.perf_counter() - t0:.0f} s",
        flush=True,
    )
    return keys


@dataclass
class Server:
    """A running server and how to stop it."""

    name: str
    base: str
    proc: subprocess.Popen[bytes]

    def stop(self) -> None:
        """Stop the server and everything it started (its process group)."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def start_nginx(root: Path, work: Path, workers: str) -> Server:
    """nginx serving ``root/CACHE`` at cachekit's object URLs."""
    port = free_port()
    conf_dir = work / f"nginx-{workers}"
    (conf_dir / "tmp").mkdir(parents=True, exist_ok=True)
    conf = conf_dir / "nginx.conf"
    conf.write_text(f"""
daemon off;
worker_processes {workers};
pid {conf_dir}/nginx.pid;
error_log {conf_dir}/error.log;
events {{ worker_connections 1024; }}
http {{
  access_log off;
  sendfile on;
  tcp_nopush on;
  default_type application/octet-stream;
  client_body_temp_path {conf_dir}/tmp; proxy_temp_path {conf_dir}/tmp; fastcgi_temp_path {conf_dir}/tmp;
  uwsgi_temp_path {conf_dir}/tmp; scgi_temp_path {conf_dir}/tmp;
  server {{
    listen 127.0.0.1:{port};
    location /v1/caches/{CACHE}/objects/ {{ alias {root / CACHE}/; }}
  }}
}}
""")
    proc = subprocess.Popen([NGINX, "-c", str(conf), "-p", str(conf_dir)], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}/v1/caches/{CACHE}/objects/"
    wait_http(base + "zarr.json", 20)
    return Server(f"nginx-{workers}", base, proc)


def start_cachekit(root: Path, workers: int) -> Server:
    """``cachekit serve`` as a user runs it."""
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cachekit", "serve", str(root), "--port", str(port), "--workers", str(workers)],
        start_new_session=True,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    base = f"http://127.0.0.1:{port}/v1/caches/{CACHE}/objects/"
    wait_http(f"http://127.0.0.1:{port}/healthz", 120)
    wait_http(base + "zarr.json", 30)
    return Server(f"cachekit-{workers}", base, proc)


def tree_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process and its descendants so far."""
    import psutil

    total = 0.0
    try:
        root = psutil.Process(pid)
        for p in [root, *root.children(recursive=True)]:
            try:
                t = p.cpu_times()
                total += t.user + t.system
            except psutil.NoSuchProcess:
                pass
    except psutil.NoSuchProcess:
        pass
    return total


def curl_pass(base: str, keys: list[str], streams: int) -> tuple[int, float]:
    """Bytes received and wall seconds for ``streams`` curl processes fetching every key."""
    procs = []
    t0 = time.perf_counter()
    for i in range(streams):
        order = keys[i % len(keys):] + keys[: i % len(keys)]
        args = [CURL, "-s", "--fail"]
        for k in order:
            args += ["-o", "/dev/null", "-w", "%{size_download}\\n", base + k]
        procs.append(subprocess.Popen(args, stdout=subprocess.PIPE))
    total = 0
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"curl exited {p.returncode}")
        total += sum(int(x) for x in out.split())
    return total, time.perf_counter() - t0


def curl_requests(base: str, keys: list[str], count: int, parallel: int, work: Path) -> tuple[int, float]:
    """Requests answered 206 and wall seconds for ``count`` 4 KiB range requests over ``parallel``
    keep-alive connections of one curl process (the keys in turn)."""
    config = work / "requests.curl"
    config.write_text("".join(f'url = "{base}{keys[i % len(keys)]}"\noutput = "/dev/null"\n' for i in range(count)))
    t0 = time.perf_counter()
    out = subprocess.run([CURL, "-s", "-Z", "--parallel-max", str(parallel), "-r", "0-4095", "-w", "%{http_code}\\n",
                          "-K", str(config)], capture_output=True, check=True).stdout
    secs = time.perf_counter() - t0
    return out.split().count(b"206"), secs


def check_bytes(server: Server, root: Path, key: str) -> None:
    """One object through curl must have the file's digest (and cachekit's header must agree)."""
    with tempfile.NamedTemporaryFile() as f:
        out = subprocess.run(
            [CURL, "-s", "--fail", "-D", "-", "-o", f.name, server.base + key], capture_output=True, check=True
        )
        got = xxhash.xxh3_128_hexdigest(Path(f.name).read_bytes())
    want = xxhash.xxh3_128_hexdigest((root / CACHE / key).read_bytes())
    if got != want:
        raise RuntimeError(f"{server.name} sent wrong bytes for {key}")
    header = [ln for ln in out.stdout.decode().splitlines() if ln.lower().startswith("x-cachekit-digest:")]
    if server.name.startswith("cachekit") and (not header or header[0].split("=", 1)[1].strip() != want):
        raise RuntimeError(f"{server.name}: X-Cachekit-Digest {header} does not match the object ({want})")


def client_pass(reader: Any, streams: int) -> tuple[int, int, float, float]:
    """``reader`` (cachekit's remote reader, ``streams`` fetches in flight) over every shard, every
    row verified: (row bytes delivered, bytes downloaded, wall seconds, client CPU seconds)."""
    cpu0, t0, got0 = time.process_time(), time.perf_counter(), reader._store.stats.bytes
    shards = list(range(reader.num_shards))
    total = 0
    for s in shards:
        reader.prefetch(shards[s + 1:s + max(streams, 2)])
        total += sum(x.nbytes for x in reader.read_shard(s).values())
    return total, reader._store.stats.bytes - got0, time.perf_counter() - t0, time.process_time() - cpu0


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--rows", type=int, default=2048, help="rows of the cache (default 2048: ~0.94 GB)")
    p.add_argument("--shard-rows", type=int, default=256, help="rows per shard (default 256: ~117 MB objects)")
    p.add_argument("--repeats", type=int, default=5, help="timed passes per configuration (default 5)")
    p.add_argument("--streams", default="1,4", help="concurrent streams to test (default 1,4; 0: no shard transfers)")
    p.add_argument(
        "--clients", default="curl,cachekit", help="shard clients: curl, cachekit (the remote reader; default both)"
    )
    p.add_argument(
        "--requests", type=int, default=3000, help="4 KiB range requests per small-request pass (default 3000; 0: none)"
    )
    p.add_argument(
        "--parallel", type=int, default=8, help="concurrent connections of the small-request pass (default 8)"
    )
    p.add_argument("--only", help="comma-separated servers: nginx-1, nginx-auto, cachekit-1, cachekit-2, cachekit-4 "
                   "(cachekit-N: --workers N)")
    p.add_argument("--workdir", default="/tmp/cachekit-bench-serve")
    p.add_argument("--keep", action="store_true", help="keep the cache for the next run")
    a = p.parse_args()

    work = Path(a.workdir)
    root = work / "root"
    root.mkdir(parents=True, exist_ok=True)
    keys = make_cache(root, a.rows, a.shard_rows)
    nbytes = sum((root / CACHE / k).stat().st_size for k in keys)
    row_bytes = a.rows * int(np.prod(ROW_SHAPE)) * 2
    streams = [int(s) for s in a.streams.split(",") if int(s) > 0]
    client_names = [c for c in a.clients.split(",") if c]
    if bad := [c for c in client_names if c not in ("curl", "cachekit")]:
        sys.exit(f"unknown client(s) {bad}: choose from curl, cachekit")
    names = a.only.split(",") if a.only else ["nginx-1", "nginx-auto", "cachekit-1", "cachekit-2", "cachekit-4"]
    if any(n.startswith("nginx") for n in names) and ensure_nginx() is None:
        sys.exit(
            "nginx not found and not installable here: apt-get install -y nginx (or pass --only cachekit-1,cachekit-4)"
        )
    print(f"{len(keys)} shard objects, {nbytes / 1e9:.2f} GB per stream per pass; {os.cpu_count()} cores; "
          f"{a.repeats} timed passes each", flush=True)

    readers: dict[tuple[str, int], Any] = {}  # one per server and streams: a trainer keeps its reader

    def one(s: Server, client: str, k: int) -> tuple[int, float, float]:
        """(bytes, seconds, client CPU seconds or nan) of one pass."""
        if client == "curl":
            total, secs = curl_pass(s.base, keys, k)
            if total != nbytes * k:
                raise RuntimeError(f"{s.name}: received {total} bytes, expected {nbytes * k}")
            return total, secs, float("nan")
        if (s.name, k) not in readers:
            from cachekit.reader import CacheReader

            readers[s.name, k] = CacheReader(s.base.rstrip("/"), storage_options={"parallel": k})
        total, downloaded, secs, cpu = client_pass(readers[s.name, k], k)
        if total != row_bytes or downloaded < nbytes:  # every shard object downloaded again, none from memory
            raise RuntimeError(f"{s.name}: the reader delivered {total} row bytes (expected {row_bytes}) and "
                               f"downloaded {downloaded} (at least {nbytes})")
        return total, secs, cpu

    servers: list[Server] = []
    results: dict[tuple[str, str, int], list[float]] = {}
    server_cpu: dict[tuple[str, str, int], list[float]] = {}
    client_cpu: dict[tuple[str, str, int], list[float]] = {}
    rates: dict[str, list[float]] = {}
    try:
        for n in names:
            kind, _, w = n.partition("-")
            servers.append(start_nginx(root, work, w) if kind == "nginx" else start_cachekit(root, int(w)))
        for s in servers:
            check_bytes(s, root, keys[0])
            for c in client_names:
                for k in streams:
                    one(s, c, k)  # warm-up: page cache, digests, connections
            if a.requests:
                curl_requests(s.base, keys, min(a.requests, 500), a.parallel, work)
        for r in range(a.repeats):
            order = servers[r % len(servers):] + servers[:r % len(servers)]  # no server always first
            for c in client_names:
                for k in streams:
                    for s in order:
                        cpu0 = tree_cpu_seconds(s.proc.pid)
                        total, secs, ccpu = one(s, c, k)
                        cpu = tree_cpu_seconds(s.proc.pid) - cpu0
                        results.setdefault((s.name, c, k), []).append(total / secs / 1e9)
                        server_cpu.setdefault((s.name, c, k), []).append(cpu / (total / 1e9))
                        client_cpu.setdefault((s.name, c, k), []).append(ccpu / (total / 1e9))
            for s in order if a.requests else []:
                ok, secs = curl_requests(s.base, keys, a.requests, a.parallel, work)
                if ok != a.requests:
                    raise RuntimeError(
                        f"{s.name}: {a.requests - ok} of {a.requests} small requests were not answered 206"
                    )
                rates.setdefault(s.name, []).append(ok / secs)
    finally:
        for reader in readers.values():
            reader._store.close()  # its keep-alive connections and fetch threads
        for s in servers:
            s.stop()
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)

    def ratio(x: float, ref: dict[str, float], n: str) -> str:
        return f"{x / ref[n]:.2f}x" if n in ref else "-"

    print()
    print(f"load average during the run: {os.getloadavg()[0]:.1f} (1 min) on {os.cpu_count()} cores")
    print("GB/s: bytes received (curl) or verified row bytes delivered (cachekit) per second")
    if streams:
        print(
            "| server | client | streams | median GB/s | best GB/s | median vs nginx-1 | best vs nginx-1 | best vs "
            "nginx-auto "
            "| server CPU s/GB | client CPU s/GB |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|")
    for c in client_names:
        for k in streams:
            med_ref = {
                n: statistics.median(results[(n, c, k)]) for n in ("nginx-1", "nginx-auto") if (n, c, k) in results
            }
            best_ref = {n: max(results[(n, c, k)]) for n in ("nginx-1", "nginx-auto") if (n, c, k) in results}
            for s in servers:
                key = (s.name, c, k)
                med, best = statistics.median(results[key]), max(results[key])
                ccpu = statistics.median(client_cpu[key])
                print(f"| {s.name} | {c} | {k} | {med:.2f} | {best:.2f} | {ratio(med, med_ref, 'nginx-1')} "
                      f"| {ratio(best, best_ref, 'nginx-1')} | {ratio(best, best_ref, 'nginx-auto')} "
                      f"| {statistics.median(server_cpu[key]):.2f} | {'-' if ccpu != ccpu else f'{ccpu:.2f}'} |")
    if rates:
        print()
        print(f"small requests: {a.requests} x 4 KiB ranges over {a.parallel} connections per pass")
        print("| server | median requests/s | best requests/s | median vs cachekit-1 |")
        print("|---|---|---|---|")
        ref = statistics.median(rates["cachekit-1"]) if "cachekit-1" in rates else None
        for s in servers:
            med = statistics.median(rates[s.name])
            print(f"| {s.name} | {med:,.0f} | {max(rates[s.name]):,.0f} | {f'{med / ref:.2f}x' if ref else '-'} |")


if __name__ == "__main__":
    main()
