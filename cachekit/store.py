"""Where a cache lives and how its objects are named: the one place that knows the Zarr layout.

A cache is one Zarr v3 group. Every content array is ``(rows, *row_shape)``, chunked as
``(chunk_rows, *row_shape)`` inside shards of ``(shard_rows, *row_shape)`` (Zarr's sharding codec:
one stored object per array per shard, chunk index at the end, protected by crc32c). Beside the
content arrays, ``checksums/rows`` holds the per-row xxh3-64 digests (rows x arrays) and
``_journal/shard-NNNNNN.json`` one commit record per written shard while a build runs.

Locations are local paths (zarr's ``LocalStore``, atomic writes) or fsspec URLs (``s3://``,
``gs://``, ``file://``; zarr's ``FsspecStore``). ``http(s)://`` locations opened for reading get
cachekit's :class:`~cachekit.remote.RemoteStore` (whole-shard prefetch, retries, disk cache).

Two small contracts say what a store can do beyond zarr's async API, so no caller asks which class
it holds: :class:`BlockingReads` (reads in the calling thread, without zarr's event loop in
between; :class:`ObjectStore` uses it where a store offers it and runs zarr's API otherwise) and
:class:`Prefetching` (downloads ahead and fetches damaged objects again; the reader's hints and
retries). :class:`~cachekit.remote.RemoteStore` implements both.
"""

from __future__ import annotations

import errno
import json
import os
import re
import shutil
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import zarr
from zarr.abc.store import ByteRequest, RangeByteRequest, Store, SuffixByteRequest
from zarr.buffer import default_buffer_prototype
from zarr.storage import FsspecStore, LocalStore

from . import dtypes as _dtypes  # also registers bfloat16 with zarr
from .codecs import zarr_compressors
from .compat import zarr_sync as sync  # zarr.core.sync: internal to zarr
from .errors import ConfigError, StorageError
from .remote import RemoteStore
from .schemas import ArraySpec

__all__ = [
    "CHECKSUM_ARRAY",
    "JOURNAL_PREFIX",
    "BlockingReads",
    "ObjectStore",
    "Prefetching",
    "create_content_array",
    "describe_os_error",
    "expected_keys",
    "format_bytes",
    "free_bytes",
    "is_temporary",
    "is_url",
    "iter_shards",
    "open_store",
    "parse_storage_options",
    "shard_key",
    "storage_error",
    "stray_keys",
    "zarr_compressors",  # cachekit.codecs', kept here too
]

CHECKSUM_ARRAY = "checksums/rows"
JOURNAL_PREFIX = "_journal/"
_PROTO = default_buffer_prototype()
#: zarr's LocalStore writes ``path.with_suffix(".<uuid4 hex>.partial")`` and renames it into place;
#: one left behind is a torn write, never content.
_TEMPORARY = re.compile(r"\.[0-9a-f]{32}\.partial$")


def is_temporary(key: str) -> bool:
    """True for the temporary file of an atomic write (``*.<32 hex>.partial``): never content."""
    return bool(_TEMPORARY.search(key))


def format_bytes(n: float | None) -> str:
    """``1.23 GB (1,234,567,890 bytes)``: readable and exact."""
    if n is None:
        return "unknown"
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if abs(n) >= size:
            return f"{n / size:.2f} {unit} ({int(n):,} bytes)"
    return f"{int(n):,} bytes"


def free_bytes(path: str | os.PathLike[str]) -> int | None:
    """Free bytes (for an unprivileged writer) on the file system holding ``path`` or its nearest
    existing parent; None for URLs and paths that cannot be examined."""
    if is_url(path):
        return None
    p = Path(path).absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return int(shutil.disk_usage(p).free)
    except OSError:
        return None


def describe_os_error(e: OSError, path: str | os.PathLike[str] | None = None, *, needed: int | None = None,
                      what: str | None = None) -> str:
    """One line for an I/O failure: what failed, on which path (``what``: e.g. the shard being
    written), and for a full disk how many bytes were ``needed`` (still to write, at most) and how
    many are free."""
    where = str(e.filename) if getattr(e, "filename", None) else (str(path) if path is not None else None)
    at = (f" {where}" if where else "") + (f" ({what})" if what else "")
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        free = free_bytes(where) if where else None
        sizes = [f"up to {format_bytes(needed)} still to write"] if needed is not None else []
        sizes += [f"{format_bytes(free)} free there"] if free is not None else []
        return f"disk full writing{at}: {', '.join(sizes) or 'no space left on device'} (free some, or write elsewhere)"
    if e.errno in (errno.EACCES, errno.EPERM):
        return f"permission denied:{at or ' (no path given)'}"
    if e.errno == errno.EROFS:
        return f"read-only file system:{at}"
    reason = e.strerror or str(e) or type(e).__name__
    return f"{reason}:{at}" if where else f"{type(e).__name__}: {reason}"


def storage_error(e: OSError, path: str | os.PathLike[str] | None = None, *, needed: int | None = None,
                  what: str | None = None) -> StorageError:
    """The :class:`StorageError` (exit 74) for an ``OSError`` met while reading or writing ``path``."""
    err = StorageError(describe_os_error(e, path, needed=needed, what=what))
    err.errno, err.filename = e.errno, e.filename or (str(path) if path is not None else None)
    return err


def is_url(location: str | os.PathLike[str]) -> bool:
    """True for ``scheme://...`` locations (fsspec), False for plain local paths."""
    return "://" in str(location)


def parse_storage_options(pairs: Iterable[str] = (), file: str | os.PathLike[str] | None = None) -> dict[str, Any]:
    """Storage options from the CLI: the JSON object in ``file``, then each ``KEY=VALUE`` of ``pairs``
    (a later key replaces an earlier one). A value is read as JSON when it parses (``retries=8``,
    ``client_kwargs={"region_name": "eu-west-1"}``, ``anon=true``), else kept as a string
    (``endpoint_url=http://127.0.0.1:9000``). ConfigError lists every malformed item."""
    out: dict[str, Any] = {}
    problems = []
    if file is not None:
        try:
            loaded = json.loads(Path(file).expanduser().read_text())
        except OSError as e:
            problems.append(f"--storage-options {file} cannot be read ({e.strerror or e})")
        except ValueError as e:
            problems.append(f"--storage-options {file} is not JSON ({e})")
        else:
            if isinstance(loaded, dict):
                out.update(loaded)
            else:
                problems.append(f"--storage-options {file} must hold a JSON object, got {type(loaded).__name__}")
    for item in pairs:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            problems.append(f"--storage-option expects KEY=VALUE, got {item!r}")
            continue
        try:
            out[key.strip()] = json.loads(value)
        except ValueError:
            out[key.strip()] = value
    if problems:
        raise ConfigError(problems)
    return out


def open_store(
    location: str | os.PathLike[str], *, read_only: bool, storage_options: dict[str, Any] | None = None
) -> Store:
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


@runtime_checkable
class BlockingReads(Protocol):
    """A store that reads in the calling thread (:class:`~cachekit.remote.RemoteStore`: blocking HTTP)."""

    def read(self, key: str, byte_range: ByteRequest | None = None) -> np.ndarray | None:
        """An object (or the part ``byte_range`` names) as a uint8 array; None when absent."""
        ...

    def has(self, key: str) -> bool:
        """True when the object exists."""
        ...


@runtime_checkable
class Prefetching(Protocol):
    """A store that downloads whole objects ahead of use and can fetch damaged ones again."""

    @property
    def refetch_attempts(self) -> int:
        """Times a reader may read an object whose bytes fail a check before giving up (>= 1)."""
        ...

    def prefetch(self, keys: Iterable[str]) -> None:
        """Start downloading these whole objects in the background; returns at once."""
        ...

    def refetch(self, keys: Iterable[str], failures: int) -> None:
        """Forget these objects after ``failures`` damaged reads, so the next read downloads them again."""
        ...


class _ZarrReads:
    """:class:`BlockingReads` for any zarr store: its async API, run on zarr's event loop."""

    def __init__(self, store: Store):
        self.store = store

    def read(self, key: str, byte_range: ByteRequest | None = None) -> np.ndarray | None:
        buf = sync(self.store.get(key, _PROTO, byte_range=byte_range))
        return None if buf is None else buf.as_numpy_array()

    def has(self, key: str) -> bool:
        return bool(sync(self.store.exists(key)))


@dataclass
class ObjectStore:
    """Byte-level access to the objects of one store (the fast read path and the journal).

    Synchronous: a store with :class:`BlockingReads` is called directly (a RemoteStore: blocking HTTP
    in the calling thread), any other through thin wrappers over zarr's async API, so every backend
    behaves the same.
    """

    store: Store
    _reads: BlockingReads = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._reads = self.store if isinstance(self.store, BlockingReads) else _ZarrReads(self.store)

    def get(self, key: str) -> bytes | None:
        """The whole object, or None when absent."""
        got = self._reads.read(key)
        return None if got is None else got.tobytes()

    def get_array(self, key: str) -> np.ndarray | None:
        """The whole object as a uint8 numpy array (no copy where the backend allows)."""
        return self._reads.read(key)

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
        got = self._reads.read(key, RangeByteRequest(start, stop))
        return None if got is None else got.tobytes()

    def get_suffix(self, key: str, n: int) -> bytes | None:
        """The last ``n`` bytes of an object."""
        got = self._reads.read(key, SuffixByteRequest(n))
        return None if got is None else got.tobytes()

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
        return self._reads.has(key)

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


def expected_keys(manifest: Any) -> set[str]:
    """Every object a complete cache is made of: the root zarr.json, every metadata document the
    manifest lists, and the shard objects of every array (the row digests included)."""
    keys = {"zarr.json", *manifest.metadata_digests}
    arrays = [(a.name, len(a.row_shape)) for a in manifest.arrays] + [(CHECKSUM_ARRAY, 1)]
    for name, ndim in arrays:
        keys.update(shard_key(name, ndim, s) for s in range(manifest.num_shards))
    return keys


def stray_keys(objects: ObjectStore, manifest: Any) -> list[str]:
    """Objects in a complete cache that are no part of it: a journal left by a crash after sealing,
    torn temporary files (``*.partial``), anything else put there. Empty for stores that cannot list."""
    try:
        present = objects.list_prefix("")
    except (NotImplementedError, OSError):
        return []
    known = expected_keys(manifest)
    # caches sealed before metadata digests were recorded: their metadata documents are theirs too
    legacy = not manifest.metadata_digests
    return [k for k in present if k not in known
            and not (legacy and k.endswith("zarr.json") and not k.startswith(JOURNAL_PREFIX) and not is_temporary(k))]


def iter_shards(rows: int, shard_rows: int) -> Iterator[tuple[int, int, int]]:
    """``(index, start, stop)`` of every shard."""
    for i, start in enumerate(range(0, rows, shard_rows)):
        yield i, start, min(start + shard_rows, rows)
