"""Serving one stored object: validators, integrity digest, ranges, and a fast streaming response.

Why a custom response instead of Starlette's ``FileResponse``: ``FileResponse`` reads 64 KiB at a
time through anyio's thread pool, one thread hop and one event-loop round trip per 64 KiB, which
caps its throughput (docs/server.md, "Performance"). :class:`ObjectResponse` maps ``chunk_bytes`` (8 MiB by default) of
the file at a time on the server's I/O threads (``mmap`` with ``MAP_POPULATE``: the page tables are
filled there, not in the event loop) and hands uvicorn a ``memoryview`` of the mapping. Under
uvicorn's httptools protocol the view goes to asyncio's transport untouched and the kernel copies
the page cache straight into the socket: one copy per byte, as with nginx's ``sendfile``, where
``pread`` into a ``bytes`` object made two (and h11 would make a third: it joins each body into new
``bytes``; :func:`cachekit.server.app.uvicorn_options` therefore selects httptools). The next block
is mapped while the transport still sends the previous one, and at most ~2 blocks per response are
mapped. Small blocks (multipart parts, Zarr's chunk-sized ranges under 1 MiB) and TLS connections
use ``pread`` (see :func:`map_block` for why TLS must).

ETag
    ``"<cache fingerprint>-<xxh3_64(manifest_digest, key, size)>"``, strong. A complete cache never
    changes, so the fingerprint plus the key identify the content; the manifest digest changes
    when the cache is re-encoded under the same fingerprint (codec, chunking and every array's
    metadata are in the manifest), and the size guards against a file replaced behind the
    manifest's back. No mtime: replicas of one cache give the same ETags.
Integrity digest
    ``X-Cachekit-Digest: xxh3-128=<hex>`` of the object's stored bytes (the whole object, also on
    206). It costs one full read of the object, so it is computed once per object identity
    (inode, size, mtime) and remembered in a bounded LRU: on every 200, HEAD and 304 (computed on
    first use: one pass of xxh3 over the object), and on a 206 only when
    already known, so a Zarr client reading 7 MB of a 200 MB shard never pays for the rest.
    Trailers (digest computed while streaming) were rejected: they need chunked encoding (no
    Content-Length), and curl, fsspec and TensorStore ignore them.
"""

from __future__ import annotations

import asyncio
import mmap
import os
import secrets
from collections import OrderedDict
from collections.abc import Awaitable, Callable
from concurrent.futures import Executor
from typing import Any

import xxhash
from starlette.responses import Response

from .paths import OpenObject
from .ranges import ByteRange

__all__ = ["DigestCache", "ObjectResponse", "content_type_for", "object_etag"]

DIGEST_HEADER = "x-cachekit-digest"
DIGEST_ALGORITHM = "xxh3-128"
_DIGEST_BLOCK = 4 << 20

Ident = tuple[str, str, int, int, int]  # (cache path, key, inode, size, mtime_ns)


def object_etag(fingerprint: str, manifest_digest: str, key: str, size: int) -> str:
    """The strong entity tag of an object of a complete cache (see the module docstring)."""
    return f'"{fingerprint}-{xxhash.xxh3_64_hexdigest(f"{manifest_digest}|{key}|{size}".encode())}"'


def content_type_for(key: str) -> str:
    """``application/json`` for Zarr metadata, ``application/octet-stream`` for everything else."""
    return "application/json" if key.endswith(".json") else "application/octet-stream"


def _digest_fd(fd: int, size: int) -> str:
    """xxh3-128 of the first ``size`` bytes of ``fd`` (closes ``fd``)."""
    try:
        h = xxhash.xxh3_128()
        buf = bytearray(min(_DIGEST_BLOCK, max(size, 1)))
        view = memoryview(buf)
        off = 0
        while off < size:
            n = os.preadv(fd, [view[: min(len(buf), size - off)]], off)
            if n <= 0:
                raise OSError(f"object shrank while being hashed ({off} of {size} bytes)")
            h.update(view[:n])
            off += n
        return h.hexdigest()
    finally:
        os.close(fd)


class DigestCache:
    """Integrity digests of objects, by identity; bounded LRU, one computation per object at a time.

    Used from the event loop only; the hashing itself runs on the executor.
    """

    def __init__(self, capacity: int, executor: Executor):
        self.capacity = capacity
        self._executor = executor
        self._known: OrderedDict[Ident, str] = OrderedDict()
        self._inflight: dict[Ident, asyncio.Future[str]] = {}

    def __len__(self) -> int:
        return len(self._known)

    def known(self, ident: Ident) -> str | None:
        """The digest if already computed."""
        digest = self._known.get(ident)
        if digest is not None:
            self._known.move_to_end(ident)
        return digest

    async def get(self, ident: Ident, obj: OpenObject) -> str:
        """The digest of ``obj`` (computed on a duplicate descriptor, so ``obj`` may close meanwhile)."""
        digest = self.known(ident)
        if digest is not None:
            return digest
        fut = self._inflight.get(ident)
        if fut is None:
            loop = asyncio.get_running_loop()
            fut = asyncio.wrap_future(self._executor.submit(_digest_fd, os.dup(obj.fd), obj.size), loop=loop)
            self._inflight[ident] = fut
            fut.add_done_callback(lambda f: self._settle(ident, f))
        return await asyncio.shield(fut)

    def _settle(self, ident: Ident, fut: asyncio.Future[str]) -> None:
        self._inflight.pop(ident, None)
        if fut.cancelled() or fut.exception() is not None or self.capacity <= 0:
            return
        self._known[ident] = fut.result()
        self._known.move_to_end(ident)
        while len(self._known) > self.capacity:
            self._known.popitem(last=False)


def _pread_exact(fd: int, n: int, offset: int) -> bytes:
    data = os.pread(fd, n, offset)
    if len(data) != n:
        # The file shrank after its size was sent: abort the response (the client sees a short body
        # and reports it) rather than pad or lie.
        raise OSError(f"short read: {len(data)} of {n} bytes at offset {offset} (object changed while served)")
    return data


_GRAIN = mmap.ALLOCATIONGRANULARITY
_MAP_FLAGS = mmap.MAP_SHARED | getattr(mmap, "MAP_POPULATE", 0)
#: Blocks smaller than this are read with ``pread`` (a copy costs less than a mapping).
MAP_MIN_BYTES = 1 << 20


def map_block(fd: int, n: int, offset: int) -> memoryview:
    """``n`` bytes of ``fd`` at ``offset`` as a read-only view of the page cache (no copy).

    The mapping is released when the last view of it is dropped, i.e. once the transport has sent
    it. Only the kernel may read the view: if the file is truncated meanwhile, the kernel's copy
    into the socket fails with ``EFAULT`` (the connection breaks, the client sees a short body),
    whereas a read in user space would kill the process with ``SIGBUS``.
    """
    base = offset - offset % _GRAIN
    try:
        mm = mmap.mmap(fd, n + offset - base, flags=_MAP_FLAGS, prot=mmap.PROT_READ, offset=base)
    except ValueError:  # mmap checks the length against the file's size now
        raise OSError(
            f"short object: {n} bytes at offset {offset} are not there (object changed while served)"
        ) from None
    return memoryview(mm)[offset - base:]


class ObjectResponse(Response):
    """Streams byte ranges of an open object; closes it when done, whatever happens.

    ``parts`` is a list of ``(prefix, range)``: the prefix (multipart part headers, or b"") is sent
    before the range's bytes; ``tail`` after the last part. ``head_only`` sends headers alone.
    """

    def __init__(
        self,
        obj: OpenObject,
        *,
        status_code: int,
        headers: dict[str, str],
        parts: list[tuple[bytes, ByteRange]],
        tail: bytes,
        content_length: int,
        head_only: bool,
        chunk_bytes: int,
        executor: Executor,
    ):
        self.obj = obj
        self.status_code = status_code
        self.parts = parts
        self.tail = tail
        self.content_length = content_length
        self.head_only = head_only
        self.chunk_bytes = chunk_bytes
        self.executor = executor
        self.background = None
        self.body = b""
        raw = {k.lower(): v for k, v in headers.items()}
        raw["content-length"] = str(content_length)
        self.raw_headers = [(k.encode("latin-1"), v.encode("latin-1")) for k, v in raw.items()]

    async def __call__(
        self, scope: Any, receive: Callable[[], Awaitable[Any]], send: Callable[[Any], Awaitable[None]]
    ) -> None:
        watcher: asyncio.Task[None] | None = None
        try:
            await send({"type": "http.response.start", "status": self.status_code, "headers": self.raw_headers})
            if self.head_only or self.content_length == 0:
                await send({"type": "http.response.body", "body": b"", "more_body": False})
                return
            watcher = asyncio.ensure_future(_wait_disconnect(receive))
            loop = asyncio.get_running_loop()
            # TLS encrypts in user space, where a read of a mapping of a file truncated meanwhile
            # is SIGBUS: copy blocks there instead.
            zero_copy = scope.get("scheme") != "https"
            for prefix, rng in self.parts:
                if prefix:
                    await send({"type": "http.response.body", "body": prefix, "more_body": True})
                off = rng.start
                while off < rng.stop:
                    if watcher.done():
                        return  # the client went away: stop reading the disk for nobody
                    n = min(self.chunk_bytes, rng.stop - off)
                    read = map_block if zero_copy and n >= MAP_MIN_BYTES else _pread_exact
                    data = await loop.run_in_executor(self.executor, read, self.obj.fd, n, off)
                    off += n
                    await send({"type": "http.response.body", "body": data, "more_body": True})
                    del data
            await send({"type": "http.response.body", "body": self.tail, "more_body": False})
        finally:
            if watcher is not None:
                watcher.cancel()
            self.obj.close()


async def _wait_disconnect(receive: Callable[[], Awaitable[Any]]) -> None:
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            return


def new_boundary() -> str:
    """A multipart boundary that cannot occur in the part headers."""
    return "cachekit-" + secrets.token_hex(12)
