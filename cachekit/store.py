"""Where a cache lives and how its objects are named: the one place that knows the Zarr layout.

A cache is one Zarr v3 group. Every content array is ``(rows, *row_shape)``, chunked as
``(chunk_rows, *row_shape)`` inside shards of ``(shard_rows, *row_shape)`` (Zarr's sharding codec:
one stored object per array per shard, chunk index at the end, protected by crc32c). Beside the
content arrays, ``checksums/rows`` holds the per-row xxh3-64 digests (rows x arrays) and
``_journal/shard-NNNNNN.json`` one commit record per written shard while a build runs.

Locations are local paths (zarr's ``LocalStore``, atomic writes) or fsspec URLs (``s3://``,
``gs://``, ``file://``; zarr's ``FsspecStore``). ``http(s)://`` locations opened for reading get
cachekit's :class:`~cachekit.remote.RemoteStore` (whole-shard prefetch, retries, disk cache), which
:class:`ObjectStore` calls without zarr's event loop in between.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zarr
import zarr.codecs
from zarr.abc.store import RangeByteRequest, Store, SuffixByteRequest
from zarr.core.buffer import default_buffer_prototype
from zarr.core.sync import sync
from zarr.storage import FsspecStore, LocalStore

from . import dtypes as _dtypes  # noqa: F401  (registers bfloat16 with zarr)
from .errors import CacheNotFoundError
from .remote import RemoteStore
from .schemas import ArraySpec, CodecSpec

__all__ = [
    "CHECKSUM_ARRAY",
    "JOURNAL_PREFIX",
    "ObjectStore",
    "create_content_array",
    "is_url",
    "iter_shards",
    "read_root_attributes",
    "open_store",
    "shard_key",
    "zarr_compressors",
]

CHECKSUM_ARRAY = "checksums/rows"
JOURNAL_PREFIX = "_journal/"
MANIFEST_KEY = "cachekit"
_PROTO = default_buffer_prototype()


def is_url(location: str | os.PathLike[str]) -> bool:
    """True for ``scheme://...`` locations (fsspec), False for plain local paths."""
    return "://" in str(location)


def open_store(location: str | os.PathLike[str], *, read_only: bool, storage_options: dict[str, Any] | None = None) -> Store:
    """A zarr store for ``location``: ``LocalStore`` for paths, ``RemoteStore`` for reading ``http(s)://``,
    ``FsspecStore`` for other URLs."""
    loc = str(location)
    if not is_url(loc):
        return LocalStore(Path(loc), read_only=read_only)
    if read_only and loc.startswith(("http://", "https://")):
        return RemoteStore(loc, storage_options)
    if loc.startswith("file://") and not read_only:
        # Writes to local disk always go through LocalStore: temporary file + rename, so an object
        # is never half-written. Reads of file:// URLs use fsspec like any other URL.
        return LocalStore(Path(loc[len("file://"):]), read_only=False)
    return FsspecStore.from_url(loc, read_only=read_only, storage_options=storage_options or {})


def shard_key(spec_name: str, ndim_row: int, shard: int) -> str:
    """Store key of shard ``shard`` of array ``spec_name`` (default chunk-key encoding, '/')."""
    return f"{spec_name}/c/" + "/".join([str(shard)] + ["0"] * ndim_row)


def zarr_compressors(codec: CodecSpec) -> list[Any] | None:
    """zarr-python codec objects for a :class:`CodecSpec` (None: bytes codec only)."""
    if codec.name == "none":
        return None
    if codec.name == "zstd":
        return [zarr.codecs.ZstdCodec(level=codec.level or 3)]
    cname = codec.name.split("-", 1)[1]
    shuffle = {"none": "noshuffle", "byte": "shuffle", "bit": "bitshuffle"}[codec.shuffle]
    return [zarr.codecs.BloscCodec(cname=cname, clevel=codec.level or 5, shuffle=shuffle, typesize=None)]


def create_content_array(store: Store, spec: ArraySpec, rows: int, shard_rows: int) -> zarr.Array:
    """Create one sharded array of the cache (shape ``(rows, *row_shape)``, zero fill)."""
    row = tuple(spec.row_shape)
    return zarr.create_array(
        store,
        name=spec.name,
        shape=(rows, *row),
        dtype=_dtypes.numpy_dtype(spec.dtype) if spec.dtype == "bfloat16" else spec.dtype,
        chunks=(spec.chunk_rows, *row),
        shards=(shard_rows, *row),
        compressors=zarr_compressors(spec.codec),
        filters=None,
        fill_value=0,
        # Keep all-zero chunks inside a shard (zarr still omits a shard that is entirely zeros, which
        # readers take as fill value; the row digests catch a shard deleted by damage).
        config={"write_empty_chunks": True},
    )


@dataclass
class ObjectStore:
    """Byte-level access to the objects of one store (the fast read path and the journal).

    Thin synchronous wrappers over zarr's async store API, so every backend behaves the same; a
    :class:`~cachekit.remote.RemoteStore` is called directly (blocking HTTP in the calling thread).
    """

    store: Store

    def get(self, key: str) -> bytes | None:
        """The whole object, or None when absent."""
        if isinstance(self.store, RemoteStore):
            got = self.store.read(key)
            return None if got is None else got.tobytes()
        buf = sync(self.store.get(key, _PROTO))
        return None if buf is None else buf.to_bytes()

    def get_array(self, key: str) -> np.ndarray | None:
        """The whole object as a uint8 numpy array (no copy where the backend allows)."""
        if isinstance(self.store, RemoteStore):
            return self.store.read(key)
        buf = sync(self.store.get(key, _PROTO))
        return None if buf is None else buf.as_numpy_array()

    def get_mapped(self, key: str) -> np.ndarray | None:
        """The whole object as a uint8 array, memory-mapped (copy-on-write) on local disk.

        Mapping a page-cached shard costs no copy: uncompressed chunks are then views of the page
        cache. Other backends read the object into memory (:meth:`get_array`); a RemoteStore maps it
        from its disk cache when it has one.
        """
        if not isinstance(self.store, LocalStore):
            return self.get_array(key)
        path = Path(self.store.root) / key
        try:
            if path.stat().st_size == 0:
                return np.empty(0, np.uint8)
            return np.memmap(path, dtype=np.uint8, mode="c").view(np.ndarray)
        except FileNotFoundError:
            return None

    def get_range(self, key: str, start: int, stop: int) -> bytes | None:
        """Bytes ``[start, stop)`` of an object."""
        if isinstance(self.store, RemoteStore):
            got = self.store.read(key, RangeByteRequest(start, stop))
            return None if got is None else got.tobytes()
        buf = sync(self.store.get(key, _PROTO, byte_range=RangeByteRequest(start, stop)))
        return None if buf is None else buf.to_bytes()

    def get_suffix(self, key: str, n: int) -> bytes | None:
        """The last ``n`` bytes of an object."""
        if isinstance(self.store, RemoteStore):
            got = self.store.read(key, SuffixByteRequest(n))
            return None if got is None else got.tobytes()
        buf = sync(self.store.get(key, _PROTO, byte_range=SuffixByteRequest(n)))
        return None if buf is None else buf.to_bytes()

    def set(self, key: str, data: bytes) -> None:
        """Write an object (atomically on LocalStore: temporary file, then rename)."""
        sync(self.store.set(key, _PROTO.buffer.from_bytes(data)))

    def delete(self, key: str) -> None:
        """Delete an object if present."""
        sync(self.store.delete(key))

    def delete_dir(self, prefix: str) -> None:
        """Delete every object under ``prefix`` (and, on local disk, the directory itself)."""
        sync(self.store.delete_dir(prefix))

    def exists(self, key: str) -> bool:
        """True when the object exists."""
        if isinstance(self.store, RemoteStore):
            return self.store.head(key) is not None
        return bool(sync(self.store.exists(key)))

    def list_prefix(self, prefix: str) -> list[str]:
        """Keys under ``prefix``."""

        async def _collect() -> list[str]:
            return [k async for k in self.store.list_prefix(prefix)]

        return sorted(sync(_collect()))

    def is_empty(self) -> bool:
        """True when the store holds no object at all (or does not exist yet)."""
        try:
            return bool(sync(self.store.is_empty("")))
        except FileNotFoundError:
            return True

    def get_json(self, key: str) -> Any:
        """A JSON object, or None when absent."""
        raw = self.get(key)
        return None if raw is None else json.loads(raw)


def read_root_attributes(objects: ObjectStore, location: str) -> dict[str, Any]:
    """The root group's attributes; CacheNotFoundError when there is no Zarr v3 group."""
    try:
        meta = objects.get("zarr.json")
    except CacheNotFoundError:  # a server saying which cache it does not have says it best
        raise
    except (FileNotFoundError, NotADirectoryError):
        meta = None
    if meta is None:
        raise CacheNotFoundError(f"no cache at {location}: no zarr.json (not a Zarr v3 group)")
    try:
        doc = json.loads(meta)
    except ValueError as e:  # a stored object that does not parse is damage, like a digest mismatch
        from .errors import ChecksumError

        raise ChecksumError(f"{location}/zarr.json is not valid JSON ({e})") from None
    if doc.get("node_type") != "group" or doc.get("zarr_format") != 3:
        raise CacheNotFoundError(f"no cache at {location}: zarr.json is not a Zarr v3 group")
    return doc.get("attributes") or {}


def iter_shards(rows: int, shard_rows: int) -> Iterator[tuple[int, int, int]]:
    """``(index, start, stop)`` of every shard."""
    for i, start in enumerate(range(0, rows, shard_rows)):
        yield i, start, min(start + shard_rows, rows)
