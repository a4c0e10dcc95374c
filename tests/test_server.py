"""``cachekit serve`` against real clients: a real uvicorn server on 127.0.0.1, real caches on disk.

The module's caches are written once with the real writer: two complete ones (depth 1 and 2), an
incomplete one, two damaged ones, plus a plain Zarr group, files and symbolic links that must never
be served. Most tests share one in-process server (uvicorn in a thread); the token, rescan and
multi-worker tests start their own, the last as a subprocess through the CLI as a user would.
"""

from __future__ import annotations

import contextlib
import hashlib
import http.client
import json
import os
import random
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest
import xxhash
from hypothesis import given, settings
from hypothesis import strategies as st

from cachekit.reader import CacheReader
from cachekit.schemas import CacheList, ErrorBody, Health, Manifest
from cachekit.server import ServerConfig, create_app
from cachekit.server.metrics import MULTIPROC_ENV, Metrics
from cachekit.server.ranges import ByteRange, Unsatisfiable, parse_range, satisfiable_ranges

from ._factories import (
    BF16,
    as_bytes,
    create_writer,
    live_server,
    random_arrays,
    shard_data,
    source_digest,
    write_cache,
)
from .conftest import REPO, run_cli

TOKEN = "s3cr3t-Token_value"
OBJ = "/v1/caches/good.zarr/objects"


# -- fixtures: caches on disk and live servers ---------------------------------------------------------


def build_root(base: Path) -> Path:
    """A server root with every kind of cache and every kind of trap; returns the root."""
    root = base / "root"
    outside = base / "outside"
    outside.mkdir(parents=True)
    (outside / "secret.txt").write_text("outside secret\n")
    rng = np.random.default_rng(7)
    data = random_arrays(rng, 100)
    write_cache(root / "good.zarr", data, shard_rows=32, chunk_rows=8)
    write_cache(root / "group" / "nested.zarr", data, shard_rows=32, chunk_rows=8)
    w = create_writer(root / "building.zarr", data, shard_rows=32, chunk_rows=8)
    with w:
        a, b = w.shard_range(0)
        w.write_shard(0, shard_data(data, a, b), source_digest=source_digest(0))
    # Damaged after the fact: array metadata that no longer matches the manifest's digest ...
    write_cache(root / "badmeta.zarr", data, shard_rows=32, chunk_rows=8)
    meta = root / "badmeta.zarr" / "teacher" / "hidden" / "zarr.json"
    meta.write_text(meta.read_text() + "\n")
    # ... and a manifest edited by hand (its self-digest no longer matches).
    write_cache(root / "tampered.zarr", data, shard_rows=32, chunk_rows=8)
    doc = json.loads((root / "tampered.zarr" / "zarr.json").read_text())
    doc["attributes"]["cachekit"]["provenance"]["teacher"]["name"] = "someone else"
    (root / "tampered.zarr" / "zarr.json").write_text(json.dumps(doc))
    # Not caches: a plain Zarr group, a folder of notes, a file at the root, a link to a cache outside.
    (root / "plain.zarr").mkdir()
    (root / "plain.zarr" / "zarr.json").write_text(
        json.dumps({"zarr_format": 3, "node_type": "group", "attributes": {}})
    )
    (root / "notes").mkdir()
    (root / "notes" / "readme.txt").write_text("hello")
    (root / "secret.txt").write_text("root secret\n")
    shutil.copytree(root / "good.zarr", outside / "elsewhere.zarr")
    os.symlink(outside / "elsewhere.zarr", root / "linked.zarr")
    # Traps inside a served cache.
    good = root / "good.zarr"
    os.symlink(outside, good / "escape")  # absolute, to a directory outside the root
    os.symlink("../../outside/secret.txt", good / "escape_rel")  # relative, out of the root
    os.symlink("../secret.txt", good / "to_root_file")  # inside the root, outside the cache
    os.symlink("teacher/hidden/zarr.json", good / "inside_link")  # inside the cache: served
    (good / ".hidden").write_text("hidden")
    return root


@pytest.fixture(scope="module")
def served_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The module's server root (see :func:`build_root`)."""
    return build_root(tmp_path_factory.mktemp("serve"))


@pytest.fixture(scope="module")
def url(served_root: Path) -> Iterator[str]:
    """Base URL of an unauthenticated server over ``served_root``."""
    with live_server(ServerConfig(root=served_root, port=0, chunk_bytes=256 * 1024)) as base:
        yield base


@pytest.fixture(scope="module")
def client(url: str) -> Iterator[httpx.Client]:
    """An httpx client bound to the module's server."""
    with httpx.Client(base_url=url, timeout=30) as c:
        yield c


def raw_request(
    base: str, target: str, method: str = "GET", headers: dict[str, str] | None = None
) -> tuple[int, dict[str, str], bytes]:
    """Send ``target`` byte for byte (no client-side normalisation) and read the whole response."""
    host, port = base.removeprefix("http://").split(":")
    lines = [
        f"{method} {target} HTTP/1.1",
        f"Host: {host}",
        "Connection: close",
        *(f"{k}: {v}" for k, v in (headers or {}).items()),
    ]
    with socket.create_connection((host, int(port)), timeout=30) as s:
        s.sendall(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        buf = b""
        while chunk := s.recv(1 << 16):
            buf += chunk
    head, _, body = buf.partition(b"\r\n\r\n")
    status_line, *header_lines = head.decode("latin-1").split("\r\n")
    hdrs = {k.strip().lower(): v.strip() for k, _, v in (h.partition(":") for h in header_lines)}
    return int(status_line.split()[1]), hdrs, body


def assert_error(
    resp: httpx.Response | tuple[int, dict[str, str], bytes], status: int, code: str | None = None
) -> None:
    """The response has ``status`` and the stable JSON error body (no traceback)."""
    if isinstance(resp, tuple):
        got_status, headers, body = resp
    else:
        got_status, headers, body = resp.status_code, dict(resp.headers), resp.content
    assert got_status == status, body
    assert headers["content-type"].startswith("application/json")
    err = ErrorBody.model_validate_json(body).error
    assert err.status == status
    if code:
        assert err.code == code
    assert "Traceback" not in body.decode() and 'File "' not in body.decode()


# -- listing, manifest, health -----------------------------------------------------------------------


def test_list_caches_reports_every_status(client: httpx.Client, served_root: Path) -> None:
    listing = CacheList.model_validate_json(client.get("/v1/caches").content)
    by_name = {c.name: c for c in listing.caches}
    assert sorted(by_name) == ["badmeta.zarr", "building.zarr", "good.zarr", "group/nested.zarr", "tampered.zarr"]
    good = by_name["good.zarr"]
    assert good.served and good.status == "complete" and good.rows == 100 and good.shards == 4
    assert good.fingerprint == CacheReader(str(served_root / "good.zarr")).fingerprint
    assert good.store_url == "/v1/caches/good.zarr/objects/" and good.manifest_url == "/v1/caches/good.zarr/manifest"
    assert by_name["group/nested.zarr"].served
    building = by_name["building.zarr"]
    assert (building.status, building.served, building.rows) == ("incomplete", False, 100)
    assert "1 of 4 shards committed" in (building.reason or "")
    assert building.fingerprint is None and building.store_url is None
    for name in ("badmeta.zarr", "tampered.zarr"):
        assert by_name[name].status == "invalid" and not by_name[name].served, by_name[name]
    assert "teacher/hidden" in (by_name["badmeta.zarr"].reason or "")
    assert "digest" in (by_name["tampered.zarr"].reason or "")
    for entry in listing.caches:  # the server's own paths never reach a client
        assert str(served_root) not in (entry.reason or "")


def test_one_cache_entry(client: httpx.Client) -> None:
    r = client.get("/v1/caches/group/nested.zarr")
    assert r.status_code == 200 and r.json()["name"] == "group/nested.zarr"
    assert client.get("/v1/caches/building.zarr").json()["status"] == "incomplete"
    assert_error(client.get("/v1/caches/nope.zarr"), 404, "cache_not_found")


def test_manifest_is_the_validated_manifest(client: httpx.Client, served_root: Path) -> None:
    r = client.get("/v1/caches/group/nested.zarr/manifest")
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    assert Manifest.model_validate_json(r.content) == CacheReader(str(served_root / "group" / "nested.zarr")).manifest
    etag = r.headers["etag"]
    assert client.get("/v1/caches/group/nested.zarr/manifest", headers={"If-None-Match": etag}).status_code == 304


def test_unserved_caches_are_409_never_404(client: httpx.Client) -> None:
    # A Zarr client reads a 404 as "absent: fill value"; an unfinished cache must fail loudly instead.
    for name in ("building.zarr", "badmeta.zarr", "tampered.zarr"):
        assert_error(client.get(f"/v1/caches/{name}/manifest"), 409, "cache_not_served")
        assert_error(client.get(f"/v1/caches/{name}/objects/zarr.json"), 409, "cache_not_served")
    assert_error(client.get("/v1/caches/plain.zarr/objects/zarr.json"), 404, "cache_not_found")
    assert_error(client.get("/v1/caches/linked.zarr/objects/zarr.json"), 404, "cache_not_found")


def test_healthz_and_openapi(client: httpx.Client) -> None:
    assert Health.model_validate_json(client.get("/healthz").content).served == 2
    assert client.head("/healthz").status_code == 200
    spec = client.get("/openapi.json").json()
    paths = set(spec["paths"])
    assert {"/healthz", "/metrics", "/v1/caches", "/v1/caches/{name}", "/v1/caches/{name}/manifest",
            "/v1/caches/{name}/objects/{key}"} <= paths
    assert set(spec["paths"]["/v1/caches/{name}/objects/{key}"]) == {"get", "head"}
    assert {"206", "304", "409", "416"} <= set(spec["paths"]["/v1/caches/{name}/objects/{key}"]["get"]["responses"])
    # the reference's endpoint table lists exactly the schema's operations (a HEAD the schema has must
    # be in the table; GET-only rows get HEAD from "every endpoint answers HEAD like GET")
    docs = (REPO / "docs" / "server.md").read_text().split("## Endpoints", 1)[1].split("\n## ", 1)[0]
    documented: dict[str, set[str]] = {}
    for line in docs.splitlines():
        cell = line.split("|")[1] if line.startswith("| `") else ""
        if path := re.search(r"(/\S*?)`", cell):
            documented[path.group(1)] = set(re.findall(r"\b(GET|HEAD|POST|PUT|PATCH|DELETE)\b", cell))
    assert documented == {p: {m.upper() for m in ops} for p, ops in spec["paths"].items()}
    assert "Every endpoint answers `HEAD` like `GET` without a body." in docs


# -- objects: whole, ranges, validators ----------------------------------------------------------------


def test_whole_object_headers_and_bytes(client: httpx.Client, served_root: Path) -> None:
    key = "teacher/hidden/c/1/0/0"
    want = (served_root / "good.zarr" / key).read_bytes()
    r = client.get(f"{OBJ}/{key}")
    assert r.status_code == 200 and r.content == want
    assert r.headers["content-length"] == str(len(want))
    assert r.headers["content-type"] == "application/octet-stream"
    assert r.headers["accept-ranges"] == "bytes"
    assert r.headers["x-cachekit-digest"] == f"xxh3-128={xxhash.xxh3_128_hexdigest(want)}"
    fingerprint = client.get("/v1/caches/good.zarr").json()["fingerprint"]
    manifest_digest = CacheReader(str(served_root / "good.zarr")).manifest.manifest_digest
    # the documented tag: fingerprint, then xxh3-64 of "manifest digest|key|size" (no mtime: replicas agree)
    tag = xxhash.xxh3_64_hexdigest(f"{manifest_digest}|{key}|{len(want)}".encode())
    assert r.headers["etag"] == f'"{fingerprint}-{tag}"'
    meta = client.get(f"{OBJ}/zarr.json")
    assert meta.headers["content-type"] == "application/json"
    assert meta.content == (served_root / "good.zarr" / "zarr.json").read_bytes()
    assert meta.headers["etag"] != r.headers["etag"]
    head = client.head(f"{OBJ}/{key}")
    assert head.status_code == 200 and head.content == b""
    assert {k: head.headers[k] for k in ("etag", "content-length", "x-cachekit-digest")} == \
        {k: r.headers[k] for k in ("etag", "content-length", "x-cachekit-digest")}


def test_object_larger_than_a_read_block(client: httpx.Client, tmp_path: Path) -> None:
    """Several 256 KiB blocks (the module server's chunk size) arrive in order, whole."""
    rng = np.random.default_rng(1)
    big = {"teacher/hidden": rng.standard_normal((64, 56, 512)).astype(np.float32).astype(BF16)}
    root = tmp_path / "r"
    write_cache(root / "big.zarr", big, shard_rows=64, chunk_rows=16)
    want = (root / "big.zarr" / "teacher/hidden/c/0/0/0").read_bytes()
    assert len(want) > 8 * 256 * 1024
    with live_server(ServerConfig(root=root, port=0, chunk_bytes=256 * 1024)) as base:
        r = httpx.get(f"{base}/v1/caches/big.zarr/objects/teacher/hidden/c/0/0/0", timeout=30)
        assert r.status_code == 200 and hashlib.sha256(r.content).digest() == hashlib.sha256(want).digest()
        part = httpx.get(
            f"{base}/v1/caches/big.zarr/objects/teacher/hidden/c/0/0/0", headers={"Range": "bytes=100000-1999999"}
        )
        assert part.status_code == 206 and part.content == want[100000:2000000]


def _big_cache(root: Path, seed: int) -> tuple[str, Path]:
    """One cache with 29 MB hidden-state objects; returns an object's key and path."""
    rng = np.random.default_rng(seed)
    write_cache(
        root / "big.zarr",
        {"teacher/hidden": rng.standard_normal((64, 56, 4096)).astype(np.float32).astype(BF16)},
        shard_rows=64,
        chunk_rows=16,
    )
    key = "teacher/hidden/c/0/0/0"
    return key, root / "big.zarr" / key


def _raw_get(s: socket.socket, path: str, extra: str = "") -> tuple[int, int, bytes]:
    """Send a GET on a raw socket; returns (status, Content-Length, the body bytes read with the head)."""
    s.sendall(f"GET {path} HTTP/1.1\r\nHost: x\r\n{extra}\r\n".encode())
    head = b""
    while b"\r\n\r\n" not in head:
        got = s.recv(65536)
        assert got, head
        head += got
    head, body = head.split(b"\r\n\r\n", 1)
    status = int(head.split()[1])
    length = int(re.search(rb"(?im)^content-length: *(\d+)", head).group(1))
    return status, length, body


def test_mapped_blocks_whole_and_ranged(tmp_path: Path) -> None:
    """Blocks of >= 1 MiB are sent from a mapping of the file: whole objects, ranges and multipart
    ranges that start anywhere (not page aligned) arrive byte for byte."""
    key, path = _big_cache(tmp_path / "r", 2)
    want = path.read_bytes()
    with live_server(ServerConfig(root=tmp_path / "r", port=0, chunk_bytes=3 * 1024 * 1024 + 5)) as base:
        url = f"{base}/v1/caches/big.zarr/objects/{key}"
        r = httpx.get(url, timeout=60)
        assert r.status_code == 200 and len(r.content) == len(want) and r.content == want
        part = httpx.get(url, headers={"Range": "bytes=4097-20000000"}, timeout=60)
        assert part.status_code == 206 and part.content == want[4097:20000001]
        multi = httpx.get(url, headers={"Range": "bytes=1-2000000,9999999-19999999"}, timeout=60)
        assert multi.status_code == 206
        body = multi.content
        assert want[1:2000001] in body and want[9999999:20000000] in body


def test_object_truncated_while_served(tmp_path: Path) -> None:
    """A shard file cut short under a response in flight: that connection breaks (the client gets
    fewer bytes than Content-Length, never other bytes), and the server process lives on. The
    blocks already handed to the socket are mappings of the file, which only the kernel reads:
    it fails the copy (EFAULT) instead of killing the process (SIGBUS)."""
    key, path = _big_cache(tmp_path / "r", 3)
    want = path.read_bytes()
    with live_server(ServerConfig(root=tmp_path / "r", port=0, chunk_bytes=8 * 1024 * 1024)) as base:
        host, port = base.removeprefix("http://").split(":")
        with socket.create_connection((host, int(port))) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 64 * 1024)  # keep blocks waiting in the server
            s.settimeout(30)
            status, length, body = _raw_get(s, f"/v1/caches/big.zarr/objects/{key}")
            assert status == 200 and length == len(want)
            while len(body) < 1 << 20:
                body += s.recv(65536)
            time.sleep(0.3)  # the server now holds a mapped block it could not send yet
            os.truncate(path, 4096)
            while chunk := s.recv(1 << 20):
                body += chunk
        assert len(body) < length
        assert body == want[: len(body)]
        assert httpx.get(f"{base}/healthz", timeout=30).status_code == 200
        again = httpx.get(f"{base}/v1/caches/big.zarr/objects/{key}", timeout=30)
        assert again.status_code == 200 and again.content == want[:4096]


def _range_cases(size: int) -> list[tuple[str, int, slice | None]]:
    return [
        ("bytes=0-9", 206, slice(0, 10)),
        ("bytes=10-", 206, slice(10, None)),
        ("bytes=-5", 206, slice(size - 5, None)),
        ("bytes=0-99999999", 206, slice(0, None)),
        (f"bytes={size - 1}-{size - 1}", 206, slice(size - 1, None)),
        ("bytes=-99999999", 206, slice(0, None)),
        ("bytes=0-5,3-9", 206, slice(0, 10)),  # overlapping ranges are merged into one
        ("bytes=0-1,2-3", 206, slice(0, 4)),  # adjacent too
        (f"bytes=0-1,{size}-", 206, slice(0, 2)),  # an unsatisfiable part among satisfiable ones is dropped
        ("BYTES = 0-9", 206, slice(0, 10)),
        (f"bytes={size}-", 416, None),
        (f"bytes={size + 10}-{size + 20}", 416, None),
        ("bytes=-0", 416, None),
        (f"bytes={size}-,{size + 5}-", 416, None),
        ("bytes=5-2", 200, None),  # last-pos < first-pos: invalid, so ignored (RFC 9110 §14.1.1)
        ("bytes=abc", 200, None),
        ("bytes=", 200, None),
        ("bytes=1-2-3", 200, None),
        ("bytes=--1", 200, None),
        ("bytes=0x10-20", 200, None),
        ("items=0-5", 200, None),
        ("0-5", 200, None),
        (",".join(f"bytes={i}-{i}" for i in range(3)), 200, None),  # "bytes=" only once
        ("bytes=" + ",".join(f"{2 * i}-{2 * i}" for i in range(65)), 200, None),  # too many parts: ignored
        # numerals past Python's 4,300-digit int() limit used to answer 500 (ValueError); a header that
        # long is ignored, and long numerals in a shorter one saturate (RFC 9110 §14.1.1's advice)
        ("bytes=" + "9" * 5000 + "-", 200, None),
        ("bytes=0-" + "9" * 4301, 200, None),
        ("bytes=" + "9" * 1000 + "-", 416, None),  # past any object
        ("bytes=0-" + "9" * 1000, 206, slice(0, None)),  # to the end
        ("bytes=-" + "9" * 1000, 206, slice(0, None)),  # the whole object
        ("bytes=" + "0" * 2000 + "3-" + "0" * 2000 + "7", 206, slice(3, 8)),  # leading zeros are not significant
        ("bytes=99999999999999999999-", 416, None),  # 20 digits: over int64, still past the object
    ]


def test_ranges_exact_status_codes(client: httpx.Client, served_root: Path) -> None:
    key = "teacher/hidden/c/0/0/0"
    want = (served_root / "good.zarr" / key).read_bytes()
    size = len(want)
    for header, status, sl in _range_cases(size):
        r = client.get(f"{OBJ}/{key}", headers={"Range": header})
        assert r.status_code == status, (header, r.status_code, r.content[:200])
        if status == 206:
            assert sl is not None and r.content == want[sl], header
            start, stop, _ = sl.indices(size)
            assert r.headers["content-range"] == f"bytes {start}-{stop - 1}/{size}", header
            assert r.headers["content-length"] == str(stop - start)
        elif status == 416:
            assert_error(r, 416, "range_not_satisfiable")
            assert r.headers["content-range"] == f"bytes */{size}"
        else:
            assert r.content == want and "content-range" not in r.headers, header


def test_multipart_byteranges(client: httpx.Client, served_root: Path) -> None:
    key = "teacher/hidden/c/0/0/0"
    want = (served_root / "good.zarr" / key).read_bytes()
    size = len(want)
    r = client.get(f"{OBJ}/{key}", headers={"Range": "bytes=-4,0-9,100-119"})
    assert r.status_code == 206
    m = re.fullmatch(r"multipart/byteranges; boundary=(\S+)", r.headers["content-type"])
    assert m, r.headers["content-type"]
    assert int(r.headers["content-length"]) == len(r.content)
    parts = r.content.split(b"--" + m.group(1).encode())
    assert parts[0] == b"" and parts[-1] == b"--\r\n"
    got = []
    for part in parts[1:-1]:
        head, _, body = part.partition(b"\r\n\r\n")
        if body.endswith(b"\r\n"):
            body = body[:-2]
        cr = re.search(rb"Content-Range: bytes (\d+)-(\d+)/(\d+)", head)
        assert cr and int(cr.group(3)) == size
        a, b = int(cr.group(1)), int(cr.group(2))
        assert body == want[a:b + 1]
        got.append((a, b))
    assert got == [(0, 9), (100, 119), (size - 4, size - 1)]  # sorted by position


def test_etag_if_none_match_and_if_range(client: httpx.Client, served_root: Path) -> None:
    key = "teacher/hidden/c/2/0/0"
    first = client.get(f"{OBJ}/{key}")
    etag = first.headers["etag"]
    assert client.get(f"{OBJ}/{key}").headers["etag"] == etag  # stable
    for inm in (etag, f"W/{etag}", "*", f'"nope", {etag}'):
        r = client.get(f"{OBJ}/{key}", headers={"If-None-Match": inm})
        assert r.status_code == 304 and r.content == b"", inm
        assert r.headers["etag"] == etag and r.headers["x-cachekit-digest"] == first.headers["x-cachekit-digest"]
    assert client.head(f"{OBJ}/{key}", headers={"If-None-Match": etag}).status_code == 304
    assert client.get(f"{OBJ}/{key}", headers={"If-None-Match": '"other"'}).status_code == 200
    assert client.get(f"{OBJ}/{key}", headers={"Range": "bytes=0-3", "If-Range": etag}).status_code == 206
    full = client.get(f"{OBJ}/{key}", headers={"Range": "bytes=0-3", "If-Range": '"stale"'})
    assert full.status_code == 200 and full.content == first.content  # validator changed: whole object
    assert (
        client.get(
            f"{OBJ}/{key}", headers={"Range": "bytes=0-3", "If-Range": "Tue, 01 Jan 2030 00:00:00 GMT"}
        ).status_code
        == 200
    )
    head = client.head(f"{OBJ}/{key}", headers={"Range": "bytes=0-3"})
    assert head.status_code == 206 and head.headers["content-length"] == "4" and head.content == b""


def test_inside_link_is_served(client: httpx.Client, served_root: Path) -> None:
    r = client.get(f"{OBJ}/inside_link")
    assert r.status_code == 200 and r.content == (served_root / "good.zarr/teacher/hidden/zarr.json").read_bytes()


# -- path safety ---------------------------------------------------------------------------------------

TRAVERSALS = [
    f"{OBJ}/../../../etc/passwd",
    f"{OBJ}/../secret.txt",
    f"{OBJ}/%2e%2e/secret.txt",
    f"{OBJ}/%2E%2E/%2E%2E/outside/secret.txt",
    f"{OBJ}/%2e%2e%2fsecret.txt",
    f"{OBJ}/teacher/%2e%2e/%2e%2e/secret.txt",
    f"{OBJ}/%252e%252e/secret.txt",
    f"{OBJ}/..%5csecret.txt",
    f"{OBJ}/..\\..\\secret.txt",
    f"{OBJ}/teacher\\hidden\\zarr.json",
    f"{OBJ}//etc/passwd",
    f"{OBJ}/%2Fetc%2Fpasswd",
    f"{OBJ}/teacher/%00/zarr.json",
    f"{OBJ}/zarr.json%00",
    f"{OBJ}/./zarr.json",
    f"{OBJ}/teacher/./hidden/zarr.json",
    f"{OBJ}/teacher//hidden/zarr.json",
    f"{OBJ}/escape/secret.txt",
    f"{OBJ}/escape",
    f"{OBJ}/escape_rel",
    f"{OBJ}/to_root_file",
    f"{OBJ}/.hidden",
    f"{OBJ}/teacher",
    f"{OBJ}/teacher/",
    f"{OBJ}/",
    f"{OBJ}/%ff%fe",
    "/v1/caches/../secret.txt",
    "/v1/caches/%2e%2e/objects/secret.txt",
    "/v1/caches/good.zarr%2f..%2f../objects/secret.txt",
    "/v1/caches/group%2fnested.zarr/objects/zarr.json",
    "/v1/caches/linked.zarr/objects/zarr.json",
    "/v1/caches/notes/objects/readme.txt",
    "/v1/caches//good.zarr/objects/zarr.json",
    "/v1/caches/good.zarr/objects/../../good.zarr/objects/zarr.json",
]

_AUDIT: list[tuple[str, str]] = []
_AUDIT_ON = threading.Event()


def _audit(event: str, args: tuple[object, ...]) -> None:
    if _AUDIT_ON.is_set() and event in ("open", "os.listdir", "os.scandir", "os.readlink") and args:
        _AUDIT.append((event, str(args[0])))


@pytest.mark.parametrize("target", TRAVERSALS)
def test_traversal_is_404(url: str, target: str) -> None:
    resp = raw_request(url, target)
    assert_error(resp, 404)


def test_traversal_never_opens_outside(url: str, served_root: Path) -> None:
    """Every file open the server makes while refusing traversals stays inside the served cache."""
    sys.addaudithook(_audit)
    _AUDIT.clear()
    _AUDIT_ON.set()
    try:
        for target in TRAVERSALS:
            assert raw_request(url, target)[0] == 404
    finally:
        _AUDIT_ON.clear()
    cache = os.path.realpath(served_root / "good.zarr")
    for event, path in _AUDIT:
        inside = path.startswith(cache) or ("/" not in path and path not in ("secret.txt", "outside", "passwd", "etc"))
        assert inside, (event, path)


# -- read-only, auth -------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["POST", "PUT", "PATCH", "DELETE", "OPTIONS"])
@pytest.mark.parametrize("path", ["/v1/caches", f"{OBJ}/zarr.json", f"{OBJ}/new-object", "/healthz", "/nowhere"])
def test_write_methods_are_405(client: httpx.Client, method: str, path: str, served_root: Path) -> None:
    before = sorted(p.name for p in (served_root / "good.zarr").iterdir())
    r = client.request(method, path, content=b"payload")
    assert_error(r, 405, "method_not_allowed")
    assert r.headers["allow"] == "GET, HEAD"
    assert sorted(p.name for p in (served_root / "good.zarr").iterdir()) == before


def test_bearer_token(served_root: Path, tmp_path: Path) -> None:
    token_file = tmp_path / "token"
    token_file.write_text(f"  {TOKEN}\n")
    with (
        live_server(ServerConfig(root=served_root, port=0, token_file=token_file)) as base,
        httpx.Client(base_url=base) as c,
    ):
        missing = c.get("/v1/caches")
        assert_error(missing, 401, "unauthorized")
        assert missing.headers["www-authenticate"].startswith("Bearer")
        for value in (
            f"Bearer {TOKEN}x",
            f"Bearer {TOKEN[:-1]}",
            "Bearer",
            f"Basic {TOKEN}",
            TOKEN,
            f"Bearer {TOKEN.lower()}",
        ):
            r = c.get(f"{OBJ}/zarr.json", headers={"Authorization": value})
            assert_error(r, 401, "unauthorized")
            assert r.headers["www-authenticate"].startswith("Bearer")
        good = {"Authorization": f"Bearer {TOKEN}"}
        assert c.get("/v1/caches", headers=good).status_code == 200
        assert c.get(f"{OBJ}/zarr.json", headers={"Authorization": f"bearer {TOKEN}"}).status_code == 200
        assert c.get("/healthz").status_code == 200  # liveness stays open
        assert_error(c.get("/metrics"), 401)
        assert c.get("/metrics", headers=good).status_code == 200
        assert_error(c.get("/openapi.json"), 401)
        assert_error(c.get("/nowhere"), 401)  # no probing for what exists without the token
        assert_error(raw_request(base, f"{OBJ}/%2e%2e/secret.txt"), 401)
        assert_error(c.post("/v1/caches"), 405)  # the same answer for everyone


def test_bad_token_file_is_a_config_error(served_root: Path, tmp_path: Path) -> None:
    from cachekit.errors import ConfigError

    empty = tmp_path / "empty"
    empty.write_text("  \n")
    spaced = tmp_path / "spaced"
    spaced.write_text("two words")
    for f in (empty, spaced, tmp_path / "missing"):
        with pytest.raises(ConfigError):
            create_app(ServerConfig(root=served_root, token_file=f))
    with pytest.raises(ConfigError) as e:
        ServerConfig(root=tmp_path / "nope", workers=0, port=70000, token_file=empty)
    assert len(e.value.problems) == 4  # every problem at once


# -- errors never leak internals -------------------------------------------------------------------------


def test_errors_are_json_and_io_failures_are_5xx(client: httpx.Client, monkeypatch: pytest.MonkeyPatch) -> None:
    assert_error(client.get("/nowhere"), 404, "not_found")
    assert_error(client.get(f"{OBJ}/teacher/hidden/c/99/0/0"), 404, "not_found")
    import errno

    import cachekit.server.app as app_module

    def broken_disk(base: str, segments: list[str]) -> object:
        raise OSError(errno.EIO, "Input/output error", "/secret/server/path")

    monkeypatch.setattr(app_module, "open_beneath", broken_disk)
    r = client.get(f"{OBJ}/zarr.json")
    assert_error(r, 500, "io_error")  # an I/O failure is never a 404
    assert "/secret/server/path" not in r.text

    def bug(base: str, segments: list[str]) -> object:
        raise RuntimeError("internal detail /secret/server/path")

    monkeypatch.setattr(app_module, "open_beneath", bug)
    r = client.get(f"{OBJ}/zarr.json")
    assert_error(r, 500, "internal_error")
    assert "secret" not in r.text and "RuntimeError" not in r.text


def test_client_disconnect_stops_the_response(tmp_path: Path) -> None:
    """A client that hangs up mid-object: the server stops reading and closes the file."""
    rng = np.random.default_rng(5)
    root = tmp_path / "r"
    hidden = rng.standard_normal((64, 56, 4096)).astype(np.float32).astype(BF16)
    write_cache(root / "big.zarr", {"teacher/hidden": hidden}, shard_rows=64, chunk_rows=16)
    key = "teacher/hidden/c/0/0/0"
    size = (root / "big.zarr" / key).stat().st_size

    def open_fds() -> int:
        return len(os.listdir("/proc/self/fd"))

    with live_server(ServerConfig(root=root, port=0, chunk_bytes=64 * 1024)) as base:
        httpx.get(f"{base}/v1/caches", timeout=30)
        baseline = open_fds()
        host, port = base.removeprefix("http://").split(":")
        for _ in range(4):
            with socket.create_connection((host, int(port))) as s:
                s.sendall(f"GET /v1/caches/big.zarr/objects/{key} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
                s.recv(100)
        deadline = time.monotonic() + 20
        ep = 'endpoint="/v1/caches/{name}/objects/{key}"'
        while time.monotonic() < deadline:
            metrics = _parse_metrics(httpx.get(f"{base}/metrics", timeout=30).text)
            if metrics[f"cachekit_http_requests_in_progress{{{ep}}}"] == 0 and open_fds() <= baseline:
                break
            time.sleep(0.05)
        assert open_fds() <= baseline
        assert metrics[f"cachekit_http_requests_in_progress{{{ep}}}"] == 0
        sent = metrics[f"cachekit_http_response_body_bytes_total{{{ep}}}"]
        assert sent < 4 * size / 2, (sent, size)  # stopped early, not read to the end for nobody


# -- metrics -----------------------------------------------------------------------------------------------


def _parse_metrics(text: str) -> dict[str, float]:
    out: dict[str, float] = {}
    types: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("# TYPE "):
            _, _, name, kind = line.split()
            types[name] = kind
            continue
        if not line or line.startswith("#"):
            continue
        m = re.fullmatch(r'([a-zA-Z_:][a-zA-Z0-9_:]*)(\{(?:[a-zA-Z_]+="(?:[^"\\]|\\.)*",?)*\})? (\S+)', line)
        assert m, line
        out[m.group(1) + (m.group(2) or "")] = float(m.group(3))
    assert types["cachekit_http_requests_total"] == "counter"
    assert types["cachekit_http_request_duration_seconds"] == "histogram"
    return out


def test_metrics_prometheus_format(client: httpx.Client) -> None:
    ep = "/v1/caches/{name}/objects/{key}"
    deadline = time.monotonic() + 10
    while True:  # responses of earlier tests (e.g. to clients that hung up) may still be finishing
        before = _parse_metrics(client.get("/metrics").text)
        if before.get(f'cachekit_http_requests_in_progress{{endpoint="{ep}"}}', 0) == 0 or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    r = client.get(f"{OBJ}/teacher/hidden/c/3/0/0")
    client.get(f"{OBJ}/missing")
    scrape = client.get("/metrics")
    assert scrape.headers["content-type"] == "text/plain; version=0.0.4; charset=utf-8"
    after = _parse_metrics(scrape.text)
    ok = f'cachekit_http_requests_total{{endpoint="{ep}",method="GET",status="200"}}'
    assert after[ok] == before.get(ok, 0) + 1
    nf = f'cachekit_http_errors_total{{endpoint="{ep}",status="404"}}'
    assert after[nf] == before.get(nf, 0) + 1
    b = f'cachekit_http_response_body_bytes_total{{endpoint="{ep}"}}'
    assert after[b] - before.get(b, 0) >= len(r.content)
    h = "cachekit_http_request_duration_seconds"
    buckets = sorted(((float(k.split('le="')[1].split('"')[0].replace("+Inf", "inf")), v) for k, v in after.items()
                      if k.startswith(f'{h}_bucket{{endpoint="{ep}"')))
    counts = [v for _, v in buckets]
    assert counts == sorted(counts) and buckets[-1][0] == float("inf")
    assert buckets[-1][1] == after[f'{h}_count{{endpoint="{ep}"}}']
    assert after['cachekit_caches{status="complete"}'] == 2


def test_metrics_label_escaping() -> None:
    """Label values a route template or a status could hold come back intact through a parser."""
    from prometheus_client.parser import text_string_to_metric_families

    weird = 'a"b\\c\nd{}=,'
    m = Metrics(lambda: {weird: 3}, buckets=(0.1, 1.0))
    m.started(weird)
    m.observe(weird, "GET", 404, 5, 0.5)
    text = m.render().decode()
    assert 'endpoint="a\\"b\\\\c\\nd{}=,"' in text
    samples = {(s.name, tuple(sorted(s.labels.items()))): s.value
               for family in text_string_to_metric_families(text) for s in family.samples}
    assert samples[("cachekit_http_errors_total", (("endpoint", weird), ("status", "404")))] == 1
    assert samples[("cachekit_caches", (("status", weird),))] == 3
    h = "cachekit_http_request_duration_seconds"
    assert [samples[(f"{h}_bucket", (("endpoint", weird), ("le", le)))] for le in ("0.1", "1.0", "+Inf")] == [0, 1, 1]
    assert samples[(f"{h}_count", (("endpoint", weird),))] == 1 and samples[(f"{h}_sum", (("endpoint", weird),))] == 0.5
    # The same series as in multiprocess mode: no *_created samples.
    assert not [name for name, _ in samples if name.endswith("_created")]
    assert _parse_metrics(text)  # and the test's own parser reads it too


def test_metrics_of_two_apps_are_separate(tmp_path: Path) -> None:
    """No global registry: each app (and each Metrics) counts for itself."""
    a, b = create_app(ServerConfig(root=tmp_path)), create_app(ServerConfig(root=tmp_path))
    a.state.metrics.started("/x")
    a.state.metrics.observe("/x", "GET", 200, 7, 0.01)
    assert (
        'cachekit_http_requests_total{endpoint="/x",method="GET",status="200"} 1.0' in a.state.metrics.render().decode()
    )
    assert b"/x" not in b.state.metrics.render()


# -- Zarr clients open a served cache directly -----------------------------------------------------------


def _local(served_root: Path) -> dict[str, np.ndarray]:
    r = CacheReader(str(served_root / "good.zarr"))
    return r.read_rows(0, r.rows)


def test_zarr_python_over_http(url: str, served_root: Path) -> None:
    import zarr

    local = _local(served_root)
    for name, want in local.items():
        z = zarr.open_array(f"{url}{OBJ}/", path=name, mode="r")
        got = z[:]
        assert got.dtype == want.dtype and np.array_equal(as_bytes(got), as_bytes(want)), name
        assert np.array_equal(as_bytes(z[37:71]), as_bytes(want[37:71]))


def test_tensorstore_over_http(url: str, served_root: Path) -> None:
    import tensorstore as ts

    local = _local(served_root)
    for name, want in local.items():
        arr = ts.open(
            {"driver": "zarr3", "kvstore": {"driver": "http", "base_url": f"{url}{OBJ}/", "path": f"{name}/"}},
            read=True,
        ).result()
        got = arr.read().result()
        assert np.array_equal(as_bytes(got), as_bytes(want)), name
        assert np.array_equal(as_bytes(arr[5:41].read().result()), as_bytes(want[5:41]))


def test_cachekit_reader_over_http(url: str, served_root: Path) -> None:
    local = _local(served_root)
    remote = CacheReader(f"{url}{OBJ}")
    got = remote.read_indices([0, 99, 31, 32, 64])
    for name, want in local.items():
        assert np.array_equal(as_bytes(got[name]), as_bytes(want[[0, 99, 31, 32, 64]])), name


def test_zarr_and_tensorstore_with_token(served_root: Path, tmp_path: Path) -> None:
    import tensorstore as ts
    import zarr

    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    want = _local(served_root)["teacher/hidden"]
    with live_server(ServerConfig(root=served_root, port=0, token_file=token_file)) as base:
        store = f"{base}{OBJ}/"
        z = zarr.open_array(store, path="teacher/hidden", mode="r",
                            storage_options={"headers": {"Authorization": f"Bearer {TOKEN}"}})
        assert np.array_equal(as_bytes(z[:]), as_bytes(want))
        arr = ts.open(
            {
                "driver": "zarr3",
                "kvstore": {
                    "driver": "http",
                    "base_url": store,
                    "path": "teacher/hidden/",
                    "headers": [f"Authorization: Bearer {TOKEN}"],
                },
            },
            read=True,
        ).result()
        assert np.array_equal(as_bytes(arr.read().result()), as_bytes(want))
        reader = CacheReader(store, storage_options={"headers": {"Authorization": f"Bearer {TOKEN}"}})
        assert np.array_equal(as_bytes(reader.read_rows(0, 100, ["teacher/hidden"])["teacher/hidden"]), as_bytes(want))
        import aiohttp

        with pytest.raises(aiohttp.ClientResponseError, match="401"):  # fails loudly, never reads zeros
            zarr.open_array(store, path="teacher/hidden", mode="r")[:]


# -- catalog follows the root ------------------------------------------------------------------------------


def test_rescan_finds_new_and_finished_caches(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    data = random_arrays(rng, 40)
    root = tmp_path / "root"
    root.mkdir()
    with live_server(ServerConfig(root=root, port=0, rescan_seconds=0)) as base, httpx.Client(base_url=base) as c:
        assert c.get("/v1/caches").json() == {"caches": []}
        w = create_writer(root / "late.zarr", data, shard_rows=16, chunk_rows=8)
        for s in w.pending_shards():
            a, b = w.shard_range(s)
            w.write_shard(s, shard_data(data, a, b), source_digest=source_digest(s))
        assert c.get("/v1/caches").json()["caches"][0]["status"] == "incomplete"
        assert_error(c.get("/v1/caches/late.zarr/objects/zarr.json"), 409)
        w.finish()
        w.close()
        assert c.get("/v1/caches/late.zarr/objects/zarr.json").status_code == 200
        assert c.get("/v1/caches").json()["caches"][0]["served"] is True


# -- pure functions: ranges and config ---------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(size=st.integers(0, 300),
       specs=st.lists(st.one_of(st.tuples(st.integers(0, 400), st.one_of(st.none(), st.integers(0, 400))),
                                st.tuples(st.none(), st.integers(0, 400))), min_size=1, max_size=8))
def test_ranges_cover_exactly_the_requested_bytes(size: int, specs: list[tuple[int | None, int | None]]) -> None:
    specs = [(a, b) if a is None or b is None or b >= a else (b, a) for a, b in specs]
    header = "bytes=" + ",".join(f"-{b}" if a is None else f"{a}-{'' if b is None else b}" for a, b in specs)
    parsed = parse_range(header)
    assert parsed == specs
    wanted: set[int] = set()
    for a, b in specs:
        if a is None:
            wanted |= set(range(max(size - int(b or 0), 0), size)) if b else set()
        else:
            wanted |= set(range(a, min(size, (b + 1) if b is not None else size)))
    try:
        ranges = satisfiable_ranges(parsed, size)
    except Unsatisfiable:
        assert not wanted
        return
    covered = [i for r in ranges for i in range(r.start, r.stop)]
    assert covered == sorted(wanted)  # exactly the bytes asked for, in order, each once
    assert all(0 <= r.start < r.stop <= size for r in ranges)
    assert all(x.stop < y.start for x, y in zip(ranges, ranges[1:], strict=False))  # merged: never touching


def test_range_numerals_are_ascii_and_bounded() -> None:
    from cachekit.server.ranges import HUGE, MAX_RANGE_HEADER

    assert parse_range("bytes=\u0661-\u0662") is None  # Arabic-Indic digits: int() would take them, the RFC does not
    assert parse_range("bytes=1-2\n") is None
    assert parse_range("bytes=" + "1" * 30 + "-" + "2" * 30) == [(HUGE, HUGE)]
    assert parse_range("bytes=0-" + "9" * 18) == [(0, 10**18 - 1)]  # 18 significant digits: exact
    assert parse_range("bytes=0-" + "1" * (MAX_RANGE_HEADER - 8)) is not None
    assert parse_range("bytes=0-" + "1" * (MAX_RANGE_HEADER - 7)) is None


def test_byte_range_content_range() -> None:
    assert ByteRange(0, 10).content_range(100) == "bytes 0-9/100"


def test_config_round_trips_through_environment(tmp_path: Path) -> None:
    token = tmp_path / "t"
    token.write_text("x")
    cfg = ServerConfig(root=tmp_path, host="127.0.0.2", port=1234, token_file=token, workers=3, chunk_bytes=1 << 20,
                       rescan_seconds=0.5, access_log=True)
    assert ServerConfig.from_env(cfg.to_env()) == ServerConfig(
        **{**cfg.__dict__, "root": tmp_path.resolve(), "token_file": token.resolve()}
    )
    assert TOKEN not in json.dumps(cfg.to_env())  # the token itself never travels in the environment


# -- the CLI, several workers, 16 concurrent clients -------------------------------------------------------


def test_cli_refuses_a_bad_root(tmp_path: Path) -> None:
    proc = run_cli("serve", str(tmp_path / "missing"), "--workers", "0", check=2)
    assert "is not a directory" in proc.stderr and "workers" in proc.stderr


@pytest.mark.parametrize("workers", ["1", "2"])
def test_cli_refuses_a_missing_metrics_directory(tmp_path: Path, workers: str) -> None:
    proc = run_cli(
        "serve",
        str(tmp_path),
        "--port",
        "0",
        "--workers",
        workers,
        env={MULTIPROC_ENV: str(tmp_path / "nope")},
        check=2,
    )
    assert f"{MULTIPROC_ENV}=" in proc.stderr and "is not a directory" in proc.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def _serve_cli(
    root: Path, *args: str, env: dict[str, str] | None = None
) -> Iterator[tuple[subprocess.Popen[bytes], str]]:
    """``cachekit serve ROOT --workers 2 ARGS`` in a fresh interpreter, as a user runs it; yields the
    supervisor and the base URL once it answers. Stopped as a user stops it, SIGTERM to the supervisor
    (which stops its workers and cleans up); killed only if it is not gone 20 s later."""
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "cachekit", "serve", str(root), "--port", str(port), "--workers", "2", *args],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"{base}/healthz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"server did not start: {proc.stdout.read().decode() if proc.stdout else ''}")
            time.sleep(0.2)
        yield proc, base
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _workers(proc: subprocess.Popen[bytes]) -> list[psutil.Process]:
    """The supervisor's two uvicorn workers (not multiprocessing's resource tracker)."""
    workers = [
        p
        for p in psutil.Process(proc.pid).children(recursive=True)
        if "multiprocessing" not in " ".join(p.cmdline()) or "spawn_main" in " ".join(p.cmdline())
    ]
    workers = [p for p in workers if "resource_tracker" not in " ".join(p.cmdline())]
    assert len(workers) == 2, [p.cmdline() for p in workers]
    return workers


@pytest.fixture(scope="module")
def big_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A cache with shard objects of ~7 MB (large enough to stream in many blocks)."""
    root = tmp_path_factory.mktemp("big") / "root"
    rng = np.random.default_rng(11)
    data = {"teacher/hidden": rng.standard_normal((96, 56, 2048)).astype(np.float32).astype(BF16),
            "index/frame": np.arange(96, dtype=np.int64)}
    write_cache(root / "big.zarr", data, shard_rows=32, chunk_rows=16)
    return root


@pytest.mark.slow
@pytest.mark.timing
def test_two_workers_sixteen_clients(big_root: Path, tmp_path: Path) -> None:
    """`cachekit serve --workers 2`: 16 concurrent clients for a bounded time, every payload verified,
    both workers serving, memory of the server and of the clients bounded."""
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN)
    headers = {"Authorization": f"Bearer {TOKEN}"}
    cache = big_root / "big.zarr"
    keys = sorted(str(p.relative_to(cache)) for p in cache.rglob("*") if p.is_file())
    files = {k: (cache / k).read_bytes() for k in keys}
    with _serve_cli(big_root, "--token-file", str(token_file)) as (proc, base):
        port = int(base.rsplit(":", 1)[1])
        workers = _workers(proc)
        rss_before = {p.pid: p.memory_info().rss for p in workers}
        me = psutil.Process()
        client_rss_before = me.memory_info().rss

        errors: list[str] = []
        served_by: dict[int, int] = {p.pid: 0 for p in workers}
        stats = {"requests": 0, "bytes": 0}
        lock = threading.Lock()
        stop_at = time.monotonic() + 8.0

        def one_client(seed: int) -> None:
            rnd = random.Random(seed)
            while time.monotonic() < stop_at:
                # A new connection now and then, so the kernel spreads them over both workers.
                with httpx.Client(base_url=base, headers=headers, timeout=60) as c:
                    for _ in range(rnd.randint(1, 6)):
                        key = rnd.choice(keys)
                        want = files[key]
                        rng_hdr = {}
                        if rnd.random() < 0.5 and len(want) > 1:
                            a = rnd.randrange(len(want))
                            b = rnd.randrange(a, min(len(want), a + (4 << 20)))
                            rng_hdr = {"Range": f"bytes={a}-{b}"}
                            expect, status = want[a:b + 1], 206
                        else:
                            expect, status = want, 200
                        h = xxhash.xxh3_128()
                        n = 0
                        try:
                            with c.stream("GET", f"/v1/caches/big.zarr/objects/{key}", headers=rng_hdr) as r:
                                for chunk in r.iter_bytes():
                                    h.update(chunk)
                                    n += len(chunk)
                                ok = (
                                    r.status_code == status
                                    and n == len(expect)
                                    and h.hexdigest() == xxhash.xxh3_128_hexdigest(expect)
                                )
                                if (
                                    status == 200
                                    and r.headers.get("x-cachekit-digest")
                                    != f"xxh3-128={xxhash.xxh3_128_hexdigest(want)}"
                                ):
                                    ok = False
                        except httpx.HTTPError as e:
                            with lock:
                                errors.append(f"{key} {rng_hdr}: {type(e).__name__}: {e}")
                            continue
                        with lock:
                            stats["requests"] += 1
                            stats["bytes"] += n
                            if not ok:
                                errors.append(f"{key} {rng_hdr}: status {r.status_code}, {n} bytes")

        def watch_connections() -> None:
            while time.monotonic() < stop_at:
                for p in workers:
                    try:
                        if any(
                            conn.status == psutil.CONN_ESTABLISHED and conn.laddr.port == port
                            for conn in p.net_connections("tcp")
                        ):
                            served_by[p.pid] += 1
                    except psutil.Error:
                        pass
                time.sleep(0.05)

        threads = [threading.Thread(target=one_client, args=(i,)) for i in range(16)]
        threads.append(threading.Thread(target=watch_connections))
        peak_server = dict(rss_before)
        peak_client = client_rss_before
        for t in threads:
            t.start()
        while any(t.is_alive() for t in threads):
            for p in workers:
                peak_server[p.pid] = max(peak_server[p.pid], p.memory_info().rss)
            peak_client = max(peak_client, me.memory_info().rss)
            time.sleep(0.05)
        for t in threads:
            t.join()

        growth = {pid: (peak - rss_before[pid]) >> 20 for pid, peak in peak_server.items()}
        print(
            f"16 clients x 8 s: {stats['requests']} requests, {stats['bytes'] / 1e9:.2f} GB verified; connections seen "
            f"per worker {served_by}; server RSS growth MiB {growth}; client RSS growth "
            f"{(peak_client - client_rss_before) >> 20} MiB"
        )
        assert not errors, errors[:5]
        assert stats["requests"] >= 50, stats
        assert all(n > 0 for n in served_by.values()), served_by  # both workers accepted connections
        # Each open response holds at most ~2 read blocks (8 MiB each); 16 clients over 2 workers.
        for pid, peak in peak_server.items():
            assert peak - rss_before[pid] < 400 * 2**20, (pid, peak - rss_before[pid])
        assert peak_client - client_rss_before < 300 * 2**20


def _get(conn: http.client.HTTPConnection, path: str) -> tuple[int, bytes]:
    conn.request("GET", path)
    r = conn.getresponse()
    return r.status, r.read()


def _answered_by(workers: list[psutil.Process], conn: http.client.HTTPConnection, port: int) -> int:
    """The pid of the worker holding ``conn``'s connection (kept alive after each response)."""
    client_port = conn.sock.getsockname()[1]
    for p in workers:
        if any(c.raddr and c.raddr.port == client_port and c.laddr.port == port for c in p.net_connections("tcp")):
            return p.pid
    raise AssertionError(f"no worker holds the connection from port {client_port}")


@contextlib.contextmanager
def _only(workers: list[psutil.Process], keep: int) -> Iterator[None]:
    """Every worker but ``keep`` stopped (SIGSTOP) for the block, so that ``keep`` accepts every new
    connection: which worker the kernel hands a connection to is otherwise its choice, and on a
    loaded machine one worker can win them all. Blocks stay short: uvicorn's supervisor restarts a
    worker that misses its 5 s health check."""
    others = [w for w in workers if w.pid != keep]
    for w in others:
        w.suspend()
    try:
        yield
    finally:
        for w in others:
            w.resume()


@pytest.mark.parametrize("given_dir", [False, True], ids=["private-dir", "given-dir"])
def test_two_workers_count_together(big_root: Path, tmp_path: Path, given_dir: bool) -> None:
    """`cachekit serve --workers 2`: every scrape, whichever worker answers it, reports exactly the
    requests both workers served; a killed worker's finished requests stay counted and its response
    in flight leaves the in-progress gauge. The multiprocess directory is a private one removed at
    exit, or the user's, used and kept."""
    env = {k: v for k, v in os.environ.items() if k != MULTIPROC_ENV}
    if given_dir:
        env[MULTIPROC_ENV] = str(tmp_path / "prom")
        (tmp_path / "prom").mkdir()
    ep = "/v1/caches/{name}/objects/{key}"
    obj = "/v1/caches/big.zarr/objects"
    with _serve_cli(big_root, env=env) as (proc, base):
        port = int(base.rsplit(":", 1)[1])
        workers = _workers(proc)
        directory = workers[0].environ()[MULTIPROC_ENV]
        assert {w.environ()[MULTIPROC_ENV] for w in workers} == {directory}
        if given_dir:
            assert directory == env[MULTIPROC_ENV]
        else:
            assert (
                Path(directory).name.startswith("cachekit-metrics-") and Path(directory).stat().st_mode & 0o777 == 0o700
            )

        # An exact number of requests over new connections, a different number served by each worker.
        found, missing, listed, body = 0, 0, 0, 0
        for n, worker in enumerate(workers):
            with _only(workers, worker.pid):
                for i in range(3 + 2 * n):
                    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
                    try:
                        for _ in range(1 + i % 3):
                            status, data = _get(conn, f"{obj}/zarr.json")
                            assert status == 200
                            found, body = found + 1, body + len(data)
                            status, data = _get(conn, f"{obj}/missing")
                            assert status == 404
                            missing, body = missing + 1, body + len(data)
                        assert _get(conn, "/v1/caches")[0] == 200
                        listed += 1
                        assert _answered_by(workers, conn, port) == worker.pid
                    finally:
                        conn.close()
        want = {f'cachekit_http_requests_total{{endpoint="{ep}",method="GET",status="200"}}': found,
                f'cachekit_http_requests_total{{endpoint="{ep}",method="GET",status="404"}}': missing,
                f'cachekit_http_errors_total{{endpoint="{ep}",status="404"}}': missing,
                'cachekit_http_requests_total{endpoint="/v1/caches",method="GET",status="200"}': listed,
                f'cachekit_http_response_body_bytes_total{{endpoint="{ep}"}}': body,
                f'cachekit_http_request_duration_seconds_count{{endpoint="{ep}"}}': found + missing,
                f'cachekit_http_request_duration_seconds_bucket{{endpoint="{ep}",le="+Inf"}}': found + missing,
                f'cachekit_http_requests_in_progress{{endpoint="{ep}"}}': 0,
                'cachekit_caches{status="complete"}': 1}

        def scrape_every_worker() -> None:
            """Two scrapes answered by each worker, over new connections: every one has the totals."""
            for worker in workers:
                with _only(workers, worker.pid):
                    for _ in range(2):
                        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
                        try:
                            status, text = _get(conn, "/metrics")
                            assert _answered_by(workers, conn, port) == worker.pid
                        finally:
                            conn.close()
                        assert status == 200
                        got = _parse_metrics(text.decode())
                        assert {k: got.get(k) for k in want} == want, worker.pid

        scrape_every_worker()

        # Kill a worker in the middle of a response: uvicorn starts another, which drops the dead
        # worker's in-progress share; the dead worker's finished requests stay in the totals.
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        conn.request("GET", f"{obj}/teacher/hidden/c/0/0/0")
        conn.getresponse().read(1024)
        victim = _answered_by(workers, conn, port)
        survivor = next(w.pid for w in workers if w.pid != victim)
        psutil.Process(victim).kill()
        conn.close()
        deadline = time.monotonic() + 90
        while True:
            assert time.monotonic() < deadline, "no replacement worker answered"
            time.sleep(0.2)
            try:
                workers = _workers(proc)
            except (AssertionError, psutil.Error):
                continue  # the dead worker not reaped yet, or the new one still starting
            fresh = [w.pid for w in workers if w.pid not in (victim, survivor)]
            if len(fresh) != 1:
                continue
            with contextlib.suppress(OSError, AssertionError, psutil.Error), _only(workers, fresh[0]):
                probe = http.client.HTTPConnection("127.0.0.1", port, timeout=1)
                try:
                    if _get(probe, "/healthz")[0] == 200 and _answered_by(workers, probe, port) == fresh[0]:
                        break  # the replacement serves: its startup has run
                finally:
                    probe.close()
        scrape_every_worker()

    if given_dir:  # kept, with the counters; every worker's live gauges retired
        left = os.listdir(directory)
        assert any(f.startswith("counter_") for f in left) and not any(f.startswith("gauge_live") for f in left), left
    else:
        assert not os.path.exists(directory)
