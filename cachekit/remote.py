"""Reading caches over HTTP: a read-only Zarr v3 store with whole-shard prefetch, retries and a disk cache.

    reader = CacheReader("http://host:8000/v1/caches/oft.zarr/objects/")     # token from CACHEKIT_TOKEN(_FILE)
    ds = CacheDataset(url, storage_options={"token_file": "~/.ck-token", "cache_dir": "/scratch/ck", "retries": 8})

``open_store`` gives every ``http(s)://`` location opened for reading a :class:`RemoteStore`, used by the
reader, the Dataset and zarr-python alike: one keep-alive ``http.client`` connection per thread, whole
objects received by ``readinto`` into reused numpy buffers and checked against ``X-Cachekit-Digest``,
fetched by ``parallel`` threads when the reader announces them, retried with backoff; the reader has
shards whose rows fail their digests fetched again. Design, policies and numbers: docs/server.md.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import logging
import os
import random
import re
import ssl
import threading
import time
from collections import Counter, OrderedDict
from collections.abc import AsyncIterator, Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, NamedTuple
from urllib.parse import quote, urlsplit

import numpy as np
import xxhash
from pydantic import BeforeValidator, Field, field_validator, model_validator
from pydantic_settings import SettingsConfigDict
from zarr.abc.buffer import Buffer, BufferPrototype
from zarr.abc.store import ByteRequest, OffsetByteRequest, RangeByteRequest, Store

from .compat import only_the_list_holds
from .diskcache import DiskCache
from .errors import CacheNotFoundError, ChecksumError, IncompleteCacheError, RemoteError
from .options import EnvOptions, Size

__all__ = ["ENV_CACHE_BYTES", "ENV_CACHE_DIR", "ENV_TOKEN", "ENV_TOKEN_FILE", "DiskCache", "RemoteOptions",
           "RemoteStats", "RemoteStore"]

log = logging.getLogger("cachekit.remote")
ENV_TOKEN, ENV_TOKEN_FILE = "CACHEKIT_TOKEN", "CACHEKIT_TOKEN_FILE"
ENV_CACHE_DIR, ENV_CACHE_BYTES = "CACHEKIT_CACHE_DIR", "CACHEKIT_CACHE_BYTES"
DIGEST_HEADER, FINGERPRINT_HEADER = "x-cachekit-digest", "x-cachekit-fingerprint"
_RETRY_STATUS = {408, 429, 500, 502, 503, 504}


def _not_bool(value: Any) -> Any:
    if isinstance(value, bool):  # pydantic's lax mode reads True as 1: a flag given where a number belongs
        raise ValueError(f"must be a number, got {value!r}")
    return value


_Number = BeforeValidator(_not_bool)


class _UnreadableTokenFile(str):
    """A token file that could not be read: kept as the value of ``token_file`` so that its field
    reports it beside every other problem."""

    reason = ""


class RemoteOptions(EnvOptions):
    """A :class:`RemoteStore`'s settings: ``storage_options`` keys, else ``CACHEKIT_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="CACHEKIT_", frozen=True)
    _env_fields = frozenset({"token", "token_file", "cache_dir", "cache_bytes"})
    _unknown = "unknown storage option for an http(s) cache:"

    token: str | None = None
    """``token`` or the contents of ``token_file``; else $CACHEKIT_TOKEN or the file $CACHEKIT_TOKEN_FILE names."""
    token_file: Path | None = None
    """File holding the bearer token (surrounding whitespace stripped), read when ``token`` is not given."""
    headers: dict[str, str] = Field(default_factory=dict)
    """Extra request headers (as fsspec's ``headers``)."""
    retries: Annotated[int, _Number, Field(ge=1)] = 5
    """Tries per request in all (1: no retry)."""
    backoff: Annotated[float, _Number, Field(ge=0)] = 0.1
    """Seconds before the second try, doubled before each further one."""
    backoff_max: Annotated[float, _Number, Field(ge=0)] = 2.0
    """The longest wait between two tries (before jitter)."""
    parallel: Annotated[int, _Number, Field(ge=1)] = 4
    """Threads fetching announced whole objects at once."""
    memory_bytes: Size = 128 << 20
    """Objects kept after a read (LRU); idle receive buffers."""
    cache_dir: Path | None = None
    """The disk cache (None: none); else $CACHEKIT_CACHE_DIR."""
    cache_bytes: Size = 64 << 30
    """The disk cache's size limit ("200G" works); else $CACHEKIT_CACHE_BYTES."""
    timeout: Annotated[float, _Number, Field(ge=0.001)] = 60.0
    """Seconds a connection may stay silent before the try fails."""

    @model_validator(mode="before")
    @classmethod
    def _read_token_file(cls, data: Any) -> Any:
        if isinstance(data, dict) and data.get("token") is None and data.get("token_file"):
            path = Path(str(data["token_file"])).expanduser()
            try:
                data = {**data, "token": path.read_text().strip()}
            except OSError as e:
                bad = _UnreadableTokenFile(path)
                bad.reason = str(e.strerror or e)
                data = {**data, "token_file": bad}
        return data

    @field_validator("token_file", mode="before")
    @classmethod
    def _token_file_was_read(cls, value: Any) -> Any:
        if isinstance(value, _UnreadableTokenFile):
            raise ValueError(f"token file {value} cannot be read ({value.reason})")
        return value

    @field_validator("token")
    @classmethod
    def _token_is_sendable(cls, token: str | None) -> str | None:
        if token is not None and (not token or any(not 0x21 <= ord(c) <= 0x7E for c in token)):
            raise ValueError("the bearer token is empty or holds whitespace or non-ASCII characters")
        return token

    @field_validator("cache_dir")
    @classmethod
    def _expand(cls, path: Path | None) -> Path | None:
        return path.expanduser() if path is not None else None

    @classmethod
    def parse(cls, options: Mapping[str, Any] | None, environ: Mapping[str, str] | None = None) -> RemoteOptions:
        """The options from ``storage_options`` and the environment; ConfigError lists every problem.

        A ``token`` or ``token_file`` option replaces both token variables; a key set to None (or
        ``""``) means its default, as if absent."""
        opts = {k: v for k, v in (options or {}).items() if v is not None and v != ""}
        env = cls.env_values(environ)
        if "token" in opts or "token_file" in opts:
            env = {k: v for k, v in env.items() if k not in ("token", "token_file")}
        return cls(**{**env, **opts})

    def delay(self, failures: int) -> float:
        """Seconds to wait after ``failures`` failed tries (jittered, so clients do not retry in step)."""
        return min(self.backoff_max, self.backoff * 2.0 ** (failures - 1)) * random.uniform(0.5, 1.5)


@dataclass
class RemoteStats:
    """What one store (in one process) did: for tests, benchmarks and the curious."""

    bytes: int = 0  # body bytes received
    retries: int = 0  # failed tries that were tried again
    disk_hits: int = 0  # whole objects served from the disk cache
    refetches: int = 0  # shards dropped and fetched again because the reader found a damaged row
    downloads: Counter[str] = field(default_factory=Counter)  # whole-object downloads per key


class _Retry(Exception):
    """A failed try worth another one; a digest mismatch adds (expected, actual) as a second argument."""


class _Response(NamedTuple):
    status: int
    headers: http.client.HTTPMessage
    body: np.ndarray


class _Buffers:
    """Receive buffers of >= 1 MiB, reused once no numpy view holds them (:func:`~cachekit.compat.only_the_list_holds`):
    fresh pages cost more CPU than the receive itself (docs/performance.md, "Remote client")."""

    def __init__(self, idle_limit: int):
        self.bufs: list[np.ndarray] = []
        self.idle_limit, self.lock = idle_limit, threading.Lock()

    def take(self, n: int) -> np.ndarray:
        with self.lock:
            idle = [i for i in range(len(self.bufs)) if only_the_list_holds(self.bufs, i)]
            if fit := [i for i in idle if n <= self.bufs[i].size <= n + n // 2]:
                return self.bufs[fit[0]][:n]
            spare = sum(self.bufs[i].size for i in idle) + n
            for i in reversed(idle):  # idle buffers of other sizes go while over the limit
                if spare > self.idle_limit:
                    spare -= self.bufs.pop(i).size
            buf = np.empty(n, np.uint8)
            if n >= 1 << 20:
                self.bufs.append(buf)
            return buf[:n]


class _State:
    """What a store holds at run time, rebuilt in a forked child (threads, locks, sockets do not fork)."""

    def __init__(self, parallel: int, memory_bytes: int):
        self.pid, self.lock, self.buffers = os.getpid(), threading.Lock(), _Buffers(memory_bytes)
        self.pool = ThreadPoolExecutor(max_workers=parallel, thread_name_prefix="cachekit-fetch")
        self.lru: OrderedDict[str, np.ndarray] = OrderedDict()  # read before: kept, up to memory_bytes
        self.ready: dict[str, np.ndarray] = {}  # announced and fetched, not read yet: kept until read
        self.inflight: dict[str, Future[np.ndarray | None]] = {}


class RemoteStore(Store):
    """A read-only Zarr v3 store over HTTP(S) at ``url`` (``http://host:port/v1/caches/NAME/objects/``),
    ``storage_options`` as :class:`RemoteOptions`. Beside zarr's async API: blocking :meth:`read` and
    :meth:`has` (:class:`~cachekit.store.BlockingReads`, what cachekit's ObjectStore calls), and
    :meth:`prefetch`, :meth:`refetch` (:class:`~cachekit.store.Prefetching`, the reader's hints and retries).
    """

    supports_writes = supports_deletes = supports_listing = False  # the server lists caches, not keys

    def __init__(self, url: str, storage_options: Mapping[str, Any] | None = None):
        super().__init__(read_only=True)
        self.url = url if url.endswith("/") else url + "/"
        self.storage_options = dict(storage_options or {})
        self.options = o = RemoteOptions.parse(self.storage_options)
        self.headers = {"User-Agent": "cachekit-remote", "Accept-Encoding": "identity", **o.headers}
        if o.token is not None:
            self.headers["Authorization"] = f"Bearer {o.token}"
        parts = urlsplit(self.url)
        self._connect = (http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection,
                         parts.hostname or "", parts.port, parts.path)
        self._local = threading.local()  # per thread: (pid, keep-alive connection)
        self._disk = DiskCache(o.cache_dir, o.cache_bytes) if o.cache_dir else None
        self._identity: tuple[str | None, str | None] | None = None  # (disk namespace, fingerprint), from zarr.json
        self._rt: _State | None = None
        self.stats = RemoteStats()

    def __eq__(self, other: object) -> bool:
        return isinstance(other, RemoteStore) and (other.url, other.storage_options) == (self.url, self.storage_options)

    def __reduce__(self) -> tuple[Any, ...]:  # threads, locks and sockets stay behind
        return RemoteStore, (self.url, self.storage_options)

    async def get(self, key: str, prototype: BufferPrototype, byte_range: ByteRequest | None = None) -> Buffer | None:
        data = await asyncio.to_thread(self.read, key, byte_range)
        return None if data is None else prototype.buffer.from_array_like(data)

    async def get_partial_values(self, prototype: BufferPrototype,
                                 key_ranges: Iterable[tuple[str, ByteRequest | None]]) -> list[Buffer | None]:
        return list(await asyncio.gather(*(self.get(k, prototype, r) for k, r in key_ranges)))

    async def exists(self, key: str) -> bool:
        return await asyncio.to_thread(self.head, key) is not None

    async def getsize(self, key: str) -> int:
        if (size := await asyncio.to_thread(self.head, key)) is None:
            raise FileNotFoundError(f"{self.url}{key}")
        return size

    async def set(self, key: str, value: Buffer) -> None:
        self._check_writable()  # read-only: raises

    async def delete(self, key: str) -> None:
        self._check_writable()

    async def list(self) -> AsyncIterator[str]:  # no listing (supports_listing): nothing
        empty: tuple[str, ...] = ()
        for k in empty:
            yield k

    def list_prefix(self, prefix: str) -> AsyncIterator[str]:
        return self.list()

    list_dir = list_prefix

    def close(self) -> None:
        """Stop the fetch threads and let go of every object held (and of the disk files it mapped)."""
        rt, self._rt = self._rt, None
        if rt is not None and rt.pid == os.getpid():
            rt.pool.shutdown(wait=False, cancel_futures=True)
            rt.lru, rt.ready = OrderedDict(), {}
        super().close()

    @property
    def refetch_attempts(self) -> int:
        """Times the reader may fetch a shard whose rows fail their digests (see :meth:`refetch`)."""
        return self.options.retries

    def read(self, key: str, byte_range: ByteRequest | None = None) -> np.ndarray | None:
        """An object (or part of it) as a uint8 array; None when the server has no such object."""
        if byte_range is None:
            return self._object(key)
        rt = self._state()
        held = any(key in d for d in (rt.lru, rt.ready, rt.inflight))  # (one dict look-up each: atomic)
        ns = self._namespace() if not held and self._disk is not None and "/c/" in key else None
        if held or (ns and self._disk.path(ns, key).exists()):  # type: ignore[union-attr]
            whole = self._object(key)  # held, on its way, or on disk: no request for a part of it
            return None if whole is None else _slice(whole, byte_range)
        header = _range_header(byte_range)
        return np.empty(0, np.uint8) if header is None else self._fetch(key, "GET", {"Range": header}, whole=False)

    def head(self, key: str) -> int | None:
        """The object's size, or None when absent."""
        resp = self._fetch(key, "HEAD", {}, whole=False, response=True)
        return None if resp is None else int(resp.headers.get("content-length", 0))

    def has(self, key: str) -> bool:
        """True when the server has the object (a HEAD request)."""
        return self.head(key) is not None

    def prefetch(self, keys: Iterable[str]) -> None:
        """Start fetching these whole objects in the background (parallel threads); returns at once."""
        rt = self._state()
        for key in keys:
            with rt.lock:
                if key in rt.lru or key in rt.ready or key in rt.inflight:
                    continue
                fut: Future[np.ndarray | None] = Future()
                rt.inflight[key] = fut
            rt.pool.submit(self._fill, rt, key, fut)

    def refetch(self, keys: Iterable[str], failures: int) -> None:
        """Forget these objects (memory and disk) after ``failures`` damaged reads, then wait the retry
        backoff: the next read downloads them again."""
        rt, ns = self._state(), self._namespace() if self._disk is not None else None
        self.stats.refetches += 1
        for key in keys:
            for held in (rt.lru, rt.ready):
                held.pop(key, None)  # (one dict operation: atomic)
            if ns:
                self._disk.path(ns, key).unlink(missing_ok=True)  # type: ignore[union-attr]
        time.sleep(self.options.delay(failures))

    def _state(self) -> _State:
        if self._rt is None or self._rt.pid != os.getpid():
            self._rt = _State(self.options.parallel, self.options.memory_bytes)
        return self._rt

    def _object(self, key: str) -> np.ndarray | None:
        """A whole object: from memory, from a fetch in flight, from disk, or downloaded (single flight)."""
        rt = self._state()
        with rt.lock:
            if (data := rt.lru.get(key)) is not None:
                rt.lru.move_to_end(key)
            elif (data := rt.ready.pop(key, None)) is not None:
                self._keep(rt, key, data)
            fut = rt.inflight.get(key)
            mine = data is None and fut is None
            if mine:
                fut = rt.inflight[key] = Future()
        if data is not None:
            return data
        if not mine:  # on its way (a prefetch, another thread): its outcome, or its final error
            data = fut.result()  # type: ignore[union-attr]
            with rt.lock:
                if rt.ready.pop(key, None) is not None:
                    self._keep(rt, key, data)  # type: ignore[arg-type]
            return data
        return self._fill(rt, key, fut, report=True)  # type: ignore[arg-type]

    def _keep(self, rt: _State, key: str, data: np.ndarray) -> None:
        """Keep an object that was read, dropping the least recently used beyond memory_bytes (lock held)."""
        rt.lru[key] = data
        while sum(a.size for a in rt.lru.values()) > self.options.memory_bytes:
            rt.lru.popitem(last=False)

    def _fill(self, rt: _State, key: str, fut: Future[np.ndarray | None], report: bool = False) -> np.ndarray | None:
        """Load ``key`` for everyone waiting on ``fut``: kept if read now (``report``: errors raised too),
        else ready until read."""
        try:
            data = self._load(key)
        except BaseException as e:
            with rt.lock:
                rt.inflight.pop(key, None)
            fut.set_exception(e)
            if report:
                raise
            log.debug("prefetch of %s%s failed: %s", self.url, key, e)
            return None
        with rt.lock:
            if data is not None and report:
                self._keep(rt, key, data)
            elif data is not None:
                rt.ready[key] = data
            rt.inflight.pop(key, None)
        fut.set_result(data)
        return data

    def _load(self, key: str) -> np.ndarray | None:
        ns = self._namespace() if self._disk is not None and "/c/" in key else None
        if ns and (data := self._disk.open(ns, key)) is not None:  # type: ignore[union-attr]
            self.stats.disk_hits += 1
            return data
        resp = self._fetch(key, "GET", {}, whole=True, response=True)
        if resp is None:
            return None
        self.stats.downloads[key] += 1
        if key == "zarr.json" and self._identity is None:
            self._identity = _identity(resp.body)
        if ns:  # the server's digest (checked above), or one of our own
            digest = _digest_of(resp) or xxhash.xxh3_128_hexdigest(resp.body)
            self._disk.put(ns, key, resp.body, digest)  # type: ignore[union-attr]
        return resp.body

    def _namespace(self) -> str | None:
        """The disk-cache folder of this cache (fingerprint + manifest digest); None: not a cachekit cache."""
        if self._identity is None:
            resp = self._fetch("zarr.json", "GET", {}, whole=True, response=True)
            self._identity = _identity(resp.body) if resp is not None else (None, None)
        return self._identity[0]

    def _drop(self) -> None:
        held, self._local.conn = getattr(self._local, "conn", None), None
        if held is not None and held[0] == os.getpid():
            held[1].close()

    def _try(self, method: str, key: str, headers: dict[str, str]) -> _Response:
        """One try on this thread's keep-alive connection; transport failures raise :class:`_Retry`."""
        cls, host, port, path = self._connect
        while True:
            held = getattr(self._local, "conn", None)
            reused = held is not None and held[0] == os.getpid()
            conn = held[1] if reused else cls(host, port, timeout=self.options.timeout)  # type: ignore[index]
            self._local.conn = (os.getpid(), conn)
            try:
                conn.request(method, path + quote(key, safe="/"), headers={**self.headers, **headers})
                resp = conn.getresponse()
                break
            except (OSError, http.client.HTTPException) as e:
                self._drop()
                if isinstance(e, ssl.SSLCertVerificationError):  # no retry will make it trusted
                    # 62: wrong host
                    hint = "" if e.verify_code == 62 else "; set SSL_CERT_FILE to a CA bundle that signs it"
                    raise _final(RemoteError(f"{self.url}: the server's TLS certificate is not trusted "
                                             f"({e.verify_message}){hint}", usage=True), 1) from None
                if not reused:  # a reused connection may just have been closed by the server while idle
                    raise _Retry(f"{type(e).__name__}: {e}") from None
        try:
            if method == "HEAD" or resp.length is None or resp.status >= 300:
                body = np.frombuffer(resp.read(), np.uint8)
            else:  # straight into one buffer: the kernel's copy is the only one
                body, got = self._state().buffers.take(resp.length), 0
                view = memoryview(body)
                while got < body.size:
                    if not (n := resp.readinto(view[got:])):
                        raise _Retry(f"truncated body: {got} of {body.size} bytes")
                    got += n
        except (OSError, http.client.HTTPException, _Retry) as e:
            self._drop()
            raise e if isinstance(e, _Retry) else _Retry(f"body cut short ({type(e).__name__}: {e})") from None
        if resp.will_close:
            self._drop()
        self.stats.bytes += body.size
        return _Response(resp.status, resp.headers, body)

    def _fetch(self, key: str, method: str, headers: dict[str, str], *, whole: bool, response: bool = False) -> Any:
        """The body (or response) of a request, None for a missing key (404). Tried again: connection errors,
        timeouts, 408/429/5xx, short bodies, digest mismatches. Final: 401/403/409, other 4xx."""
        o, failures = self.options, 0
        while True:
            try:
                resp = self._try(method, key, headers)
                if resp.status in (200, 206):
                    if whole and method == "GET" and resp.status == 200:
                        self._check(resp)
                    return resp if response else resp.body
                if resp.status == 404:
                    if _error(resp)[0] == "cache_not_found":  # not a missing key: no such cache at all
                        raise CacheNotFoundError(f"no cache at {self.url}{_error(resp)[1]}")
                    return None
                if resp.status == 416:
                    return np.empty(0, np.uint8)
                if resp.status in _RETRY_STATUS:
                    raise _Retry(f"HTTP {resp.status}{_error(resp)[1]}")
                raise self._refused(key, resp)
            except _Retry as e:
                failures += 1
                if failures >= o.retries:
                    raise self._gave_up(key, e, failures) from None
                self.stats.retries += 1
                log.info("%s%s: %s; trying again (%d of %d)", self.url, key, e, failures + 1, o.retries)
                time.sleep(o.delay(failures))

    def _check(self, resp: _Response) -> None:
        """The body against the server's digest, and the cache against the fingerprint this store knows."""
        want = _digest_of(resp)
        if want is not None and (got := xxhash.xxh3_128_hexdigest(resp.body)) != want:
            raise _Retry("body does not match the server's digest", (want, got))
        known, served = self._identity[1] if self._identity else None, resp.headers.get(FINGERPRINT_HEADER)
        if known and served and served != known:
            raise _final(ChecksumError(f"{self.url}: the server now serves another cache under this name "
                                       "(fingerprint changed)", expected=known, actual=served), 1)

    def _gave_up(self, key: str, e: _Retry, attempts: int) -> Exception:
        name, sep, rest = key.partition("/c/")
        where: dict[str, Any] = {}
        if sep and rest.split("/")[0].isdigit():
            where = {"array": name, "shard": int(rest.split("/")[0])}
        if len(e.args) > 1:
            err: Exception = ChecksumError(f"{self.url}{key}: all {attempts} downloads differ from the server's digest "
                                           "(damaged in transit?)", expected=e.args[1][0], actual=e.args[1][1], **where)
        else:
            what = f" (array {where['array']}, shard {where['shard']})" if where else ""
            err = RemoteError(f"{self.url}{key}{what}: {attempts} attempts failed; last: {e}")
        return _final(err, attempts)

    def _refused(self, key: str, resp: _Response) -> Exception:
        msg = _error(resp)[1]
        if resp.status in (401, 403):
            hint = (f"; set {ENV_TOKEN} or {ENV_TOKEN_FILE}, or storage_options token/token_file"
                    if "Authorization" not in self.headers else " (the token was refused)")
            err: Exception = RemoteError(f"{self.url}: HTTP {resp.status}{msg}{hint}", usage=True)
        elif resp.status == 409 and "incomplete" in msg:
            err = IncompleteCacheError(f"{self.url}: the server does not serve this cache yet{msg}")
        else:
            err = RemoteError(f"{self.url}{key}: HTTP {resp.status}{msg}", usage=resp.status < 500)
        return _final(err, 1)


def _final(err: Exception, attempts: int) -> Exception:
    """Mark an error as final: made after ``attempts`` tries, so the reader does not try again."""
    err.attempts = attempts  # type: ignore[attr-defined]
    return err


def _identity(raw: np.ndarray) -> tuple[str | None, str | None]:
    """(disk namespace, fingerprint) from the root zarr.json; Nones when it is not a cachekit cache."""
    try:
        m = json.loads(raw.tobytes())["attributes"]["cachekit"]
        fp, md = m["fingerprint"], m["manifest_digest"]
        ok = re.fullmatch(r"[0-9a-f]{8,64}", fp + md[:16]) is not None  # TypeError while building (None)
    except (ValueError, KeyError, TypeError):
        return None, None
    return (f"{fp}-{md[:16]}" if ok else None), fp


def _digest_of(resp: _Response) -> str | None:
    algo, _, value = resp.headers.get(DIGEST_HEADER, "").partition("=")
    ok = algo.strip().lower() == "xxh3-128" and re.fullmatch(r"[0-9a-fA-F]{32}", value.strip())
    return value.strip().lower() if ok else None


def _error(resp: _Response) -> tuple[str | None, str]:
    """The code of the server's ``ErrorBody`` and ": <its message>" (None and "" without one)."""
    try:
        detail = json.loads(resp.body.tobytes())["error"]
        return str(detail.get("code")), f": {detail['message']}" if detail.get("message") else ""
    except (ValueError, KeyError, TypeError, AttributeError):
        return None, ""


def _range_header(r: ByteRequest) -> str | None:
    """The ``Range`` header for ``r``; None for an empty range (no request needed)."""
    if isinstance(r, RangeByteRequest):
        return f"bytes={r.start}-{r.end - 1}" if r.end > r.start else None
    return f"bytes={r.offset}-" if isinstance(r, OffsetByteRequest) else f"bytes=-{r.suffix}" if r.suffix > 0 else None


def _slice(data: np.ndarray, r: ByteRequest) -> np.ndarray:
    if isinstance(r, RangeByteRequest):
        return data[r.start:max(r.start, r.end)]
    return data[r.offset:] if isinstance(r, OffsetByteRequest) else data[data.size - min(r.suffix, data.size):]
