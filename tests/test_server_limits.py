"""The server's connection limits against real sockets and a real uvicorn (issue: 21,000 idle sockets,
sent without a token, made ``/healthz`` and authenticated requests time out; a 1 MB header and 10,000
headers were accepted; every failed ``accept()`` logged a traceback).

The first test reproduces the original failure in its own terms: ``cachekit serve`` as a user runs it,
in a process whose descriptor limit is far below the number of idle sockets opened against it.
"""

from __future__ import annotations

import logging
import os
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from cachekit.schemas import ErrorBody, Health
from cachekit.server import ServerConfig
from cachekit.server.protocol import RateLimitFilter

from ._factories import live_server, random_arrays, write_cache
from .conftest import REPO

TOKEN = "limits-token"


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    base = tmp_path_factory.mktemp("limits")
    write_cache(base / "root" / "c.zarr", random_arrays(np.random.default_rng(3), 40), shard_rows=16, chunk_rows=8)
    (base / "token").write_text(TOKEN)
    return base


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _idle_sockets(port: int, n: int) -> list[socket.socket]:
    out = []
    for _ in range(n):
        try:
            out.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        except OSError:  # the backlog may be full for a moment while the server closes others
            time.sleep(0.01)
    return out


def _closed_by_server(s: socket.socket, wait: float) -> bool:
    s.settimeout(wait)
    try:
        return s.recv(1 << 16) == b""
    except TimeoutError:
        return False
    except OSError:  # reset
        return True


def _authed_get(base: str, path: str) -> httpx.Response:
    return httpx.get(base + path, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)


def test_idle_sockets_do_not_stop_an_authenticated_client(root: Path) -> None:
    """600 sockets that never send a request, against ``cachekit serve`` limited to 384 descriptors:
    before the connection limit, accept() ran out of descriptors and every client timed out."""
    port = _free_port()

    def low_limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (384, 384))

    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "cachekit", "serve", str(root / "root"), "--port", str(port),
                             "--token-file", str(root / "token"), "--header-timeout", "3"],
                            cwd=REPO, env=env, preexec_fn=low_limit, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}"
    idle: list[socket.socket] = []
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(base + "/healthz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert proc.poll() is None and time.monotonic() < deadline, "server did not start"
            time.sleep(0.2)
        idle = _idle_sockets(port, 600)
        assert len(idle) >= 550
        for _ in range(5):  # served while the idle sockets are open, every time
            t = time.monotonic()
            r = _authed_get(base, "/v1/caches/c.zarr/objects/zarr.json")
            assert r.status_code == 200 and r.json()["zarr_format"] == 3
            assert time.monotonic() - t < 5
        assert httpx.get(base + "/healthz", timeout=5).status_code == 200
        assert httpx.get(base + "/v1/caches", timeout=5).status_code == 401  # and the token still matters
    finally:
        for s in idle:
            s.close()
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    log = (out + err).decode(errors="replace")
    assert "Traceback" not in log and len(log) < 20_000, log[-3000:]


@pytest.fixture()
def small(root: Path):
    cfg = ServerConfig(root=root / "root", port=0, header_timeout=1.0, keep_alive_timeout=1.0, max_connections=16,
                       max_header_bytes=4096, max_headers=20)
    with live_server(cfg) as base:
        yield base, int(base.rsplit(":", 1)[1])


def test_waiting_connections_are_closed_oldest_first_at_the_limit(root: Path) -> None:
    cfg = ServerConfig(root=root / "root", port=0, header_timeout=60, max_connections=16)
    with live_server(cfg) as base:
        port = int(base.rsplit(":", 1)[1])
        first = _idle_sockets(port, 10)
        time.sleep(0.3)
        later = _idle_sockets(port, 10)  # 20 > 16: the 4 oldest waiting ones make room
        time.sleep(0.3)
        assert [_closed_by_server(s, 0.1) for s in first] == [True] * 4 + [False] * 6
        with httpx.Client(base_url=base, timeout=5) as c:  # one more connection: the next oldest goes
            assert c.get("/healthz").status_code == 200
            assert c.get("/v1/caches").status_code == 200  # the same kept-alive connection, not evicted
        assert [_closed_by_server(s, 0.1) for s in first[4:]] == [True] + [False] * 5
        assert not any(_closed_by_server(s, 0.05) for s in later)
        for s in first + later:
            s.close()


def test_silent_and_slow_heads_are_cut_at_the_header_deadline(small) -> None:
    _, port = small
    silent = socket.create_connection(("127.0.0.1", port))
    slow = socket.create_connection(("127.0.0.1", port))
    slow.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: ")
    t = time.monotonic()
    answer = b""
    slow.settimeout(0.25)
    while time.monotonic() - t < 5:  # one byte every 0.25 s: each byte used to reset uvicorn's timer
        try:
            slow.sendall(b"a")
            chunk = slow.recv(4096)
            if not chunk:
                break
            answer += chunk
        except TimeoutError:
            continue
        except OSError:
            break
    elapsed = time.monotonic() - t
    assert 0.7 < elapsed < 2.5, elapsed
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 408 "), answer
    assert ErrorBody.model_validate_json(body).error.status == 408
    assert _closed_by_server(silent, 2.0)  # nothing sent: closed without a word
    silent.close()
    slow.close()


def test_keep_alive_then_the_deadline_applies_again(small) -> None:
    _, port = small
    s = socket.create_connection(("127.0.0.1", port), timeout=5)
    for _ in range(2):  # the same connection serves two requests
        s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        got = b""
        while b"\r\n\r\n" not in got or not got.rstrip().endswith(b"}"):
            got += s.recv(4096)
        assert got.startswith(b"HTTP/1.1 200 ")
    assert _closed_by_server(s, 3.0)  # then idle: closed after the keep-alive / header deadline
    s.close()


@pytest.mark.parametrize("headers, status, limit", [
    ({"X-Big": "a" * 1_000_000}, 431, "exceed 4096 bytes"),
    ({f"x-h{i}": "v" for i in range(10_000)}, 431, "more than 20 header fields"),  # the count trips first
    ({"X-Big": "a" * 5000}, 431, "exceed 4096 bytes"),
    ({f"x-h{i}": "v" for i in range(21)}, 431, "more than 20 header fields"),
    ({"X-Fits": "a" * 3000}, 200, None),
    ({f"x-h{i}": "v" for i in range(15)}, 200, None),
], ids=["1MB", "10k-fields", "5KB", "21-fields", "3KB", "15-fields"])
def test_request_heads_are_bounded(small, headers: dict[str, str], status: int, limit: str | None) -> None:
    base, _ = small
    r = httpx.get(base + "/healthz", headers=headers, timeout=10)
    assert r.status_code == status, r.text[:200]
    if limit is None:
        assert Health.model_validate_json(r.content).status == "ok"
    else:
        err = ErrorBody.model_validate_json(r.content).error
        assert err.status == 431 and err.code == "bad_request" and limit in err.message, err.message


def test_repeated_log_messages_are_rate_limited() -> None:
    records: list[logging.LogRecord] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    log = logging.getLogger("cachekit.test.ratelimit")
    handler = Keep()
    handler.addFilter(RateLimitFilter(interval=0.5))
    log.addHandler(handler)
    log.propagate = False
    try:
        err = OSError(24, "Too many open files")
        for _ in range(1000):
            try:
                raise err
            except OSError:
                log.error("socket.accept() out of system resource\nsocket: <listening socket>", exc_info=True)
        log.warning("another message")
        time.sleep(0.6)
        log.error("socket.accept() out of system resource\nsocket: <listening socket>", exc_info=(OSError, err, None))
    finally:
        log.removeHandler(handler)
    assert [r.getMessage().split("\n")[0] for r in records][:2] == [
        "socket.accept() out of system resource",
        "another message",
    ]
    assert len(records) == 3
    assert all(r.exc_info is None for r in records)  # resource errors: one line, no traceback
    assert "OSError: [Errno 24] Too many open files" in records[0].getMessage()
    assert "(999 similar message(s) in the last" in records[2].getMessage()


def test_limit_settings_are_validated(tmp_path: Path) -> None:
    from cachekit.errors import ConfigError

    with pytest.raises(ConfigError) as e:
        ServerConfig(root=tmp_path, header_timeout=0, keep_alive_timeout=-1, max_connections=0, max_header_bytes=10,
                     max_headers=1)
    assert len(e.value.problems) == 5, e.value.problems
