"""Reading a cache: whole shards, row ranges or arbitrary rows, verified on every read.

    cache = CacheReader("cache.zarr")                       # or "s3://bucket/cache.zarr", "file:///..."
    shard = cache.read_shard(0, ["teacher/hidden"])         # dict name -> numpy array
    for shard in cache.iter_shards():                       # every shard, the next one verified meanwhile
        ...
    batch = cache.read_indices([5, 17, 3])                  # rows in the order asked
    tensors = cache.read_indices([5, 17], torch=True)       # bf16 arrives as torch.bfloat16

Integrity chain, checked lazily and once per object: the manifest matches its own digest and every
array's zarr.json matches the digest the manifest recorded; a shard's row digests
(``checksums/rows``) match the manifest's per-shard fingerprints; every row delivered matches its
row digest. Any mismatch raises :class:`~cachekit.errors.ChecksumError` naming array, shard and row
(over HTTP only after the shard was downloaded again, up to the remote store's attempts).
A reader holds no global state: open one per process or DataLoader worker (it opens lazily and is
cheap to pickle before first use).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np
import xxhash
import zarr
from zarr.storage import LocalStore

from . import dtypes
from .compat import zarr_sync
from .errors import ChecksumError, IncompleteCacheError, UnknownArrayError
from .fingerprint import row_digests, shard_fingerprint
from .manifest import parse_manifest, read_manifest
from .schemas import ArraySpec
from .shardio import ShardLayout, chunk_present, decode_chunk, fast_layout, parse_index
from .store import CHECKSUM_ARRAY, JOURNAL_PREFIX, ObjectStore, Prefetching, open_store, shard_key

__all__ = ["CacheReader", "parse_manifest", "row_indices"]  # parse_manifest: cachekit.manifest's, kept here too

#: Threads that verify a shard's rows (xxh3 releases the GIL): one per core, at most 4.
VERIFY_THREADS = min(4, os.cpu_count() or 1)
#: A shard read of fewer bytes is verified in the calling thread (threads cost more than they save).
_PARALLEL_VERIFY_BYTES = 8 << 20
_verify_pool: tuple[int, ThreadPoolExecutor] | None = None
_ahead_pool: tuple[int, ThreadPoolExecutor] | None = None


def _pool() -> ThreadPoolExecutor:
    """The process's verification threads (made again in a forked child, whose parent's threads are gone)."""
    global _verify_pool
    if _verify_pool is None or _verify_pool[0] != os.getpid():
        _verify_pool = (os.getpid(), ThreadPoolExecutor(VERIFY_THREADS, thread_name_prefix="cachekit-verify"))
    return _verify_pool[1]


def _read_ahead() -> ThreadPoolExecutor:
    """The thread of :meth:`CacheReader.iter_shards` (one per process; its reads use the verify pool)."""
    global _ahead_pool
    if _ahead_pool is None or _ahead_pool[0] != os.getpid():
        _ahead_pool = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="cachekit-read-ahead"))
    return _ahead_pool[1]


def row_indices(
    indices: Sequence[int] | np.ndarray, n: int, what: str = "row", *, negative: bool = False
) -> np.ndarray:
    """``indices`` as int64 positions in ``0..n-1``. TypeError for anything but integers (floats,
    bools, None: a ``1.7`` must not silently read row 1); IndexError, naming the index, for one
    outside the range (however large: no OverflowError). ``negative=True``: negative indices count
    from the end, as in a Python sequence (``-1`` is the last); otherwise they are refused by name."""
    idx = np.asarray(indices)
    if idx.size == 0:
        return np.empty(0, np.int64)
    flat = idx.reshape(-1)
    if idx.dtype.kind == "O":  # Python ints too large for int64, or mixed / non-numeric values
        bad = [v for v in flat if isinstance(v, bool | np.bool_) or not isinstance(v, int | np.integer)]
        if bad:
            raise TypeError(f"{what} indices must be integers, got {bad[0]!r} ({type(bad[0]).__name__})")
        values = [int(v) for v in flat]
        lo, hi = min(values), max(values)
    elif idx.dtype.kind not in "iu":
        raise TypeError(f"{what} indices must be integers, got {idx.dtype} values such as {flat[0]!r}")
    else:
        lo, hi = int(flat.min()), int(flat.max())  # Python ints: uint64 values beyond int64 compare right
    if lo < 0 and not negative:
        raise IndexError(f"{what} index {lo} is negative: indices here count from 0 (0..{n - 1}); "
                         "CacheDataset[i] also takes negative ones, counting from the end")
    if lo < -n or hi >= n:
        raise IndexError(f"{what} index {lo if lo < -n else hi} outside 0..{n - 1}"
                         + (f" (or -{n}..-1 from the end)" if negative else ""))
    flat = flat.astype(np.int64)
    return np.where(flat < 0, flat + n, flat) if lo < 0 else flat


class CacheReader:
    """A read-only view of one complete cache. See the module docstring."""

    def __init__(
        self,
        location: str,
        *,
        verify: bool = True,
        storage_options: dict[str, Any] | None = None,
        allow_incomplete: bool = False,
    ):
        self.location = str(location)
        self.verify = verify
        self._store = open_store(self.location, read_only=True, storage_options=storage_options)
        # a store that downloads ahead and can fetch damaged shards again (remote), else None
        self._fetcher: Prefetching | None = self._store if isinstance(self._store, Prefetching) else None
        self.objects = ObjectStore(self._store)
        self.manifest = read_manifest(self.objects, self.location)
        if self.manifest.status != "complete" and not allow_incomplete:
            done = len([k for k in self.objects.list_prefix(JOURNAL_PREFIX) if k.endswith(".json")])
            raise IncompleteCacheError(
                f"cache {self.location} is incomplete: {done} of {self.manifest.num_shards} shards committed "
                "(its build is running or was interrupted; finish it with `cachekit build ... --resume`)"
            )
        self.specs: dict[str, ArraySpec] = {a.name: a for a in self.manifest.arrays}
        self._column = {a.name: j for j, a in enumerate(self.manifest.arrays)}
        self._layouts: dict[str, ShardLayout | None] = {}
        self._zarr: dict[str, zarr.Array] = {}
        self._indices: dict[tuple[str, int], np.ndarray] = {}
        self._digests: dict[int, np.ndarray] = {}
        self._meta_checked = False

    # -- description ------------------------------------------------------------------------------

    @property
    def rows(self) -> int:
        """Rows of every array."""
        return self.manifest.rows

    @property
    def num_shards(self) -> int:
        """Number of shards."""
        return self.manifest.num_shards

    @property
    def fingerprint(self) -> str | None:
        """The cache fingerprint (None while building)."""
        return self.manifest.fingerprint

    @property
    def array_names(self) -> list[str]:
        """Content array names, in manifest order."""
        return list(self.specs)

    def shard_range(self, shard: int) -> tuple[int, int]:
        """``(start, stop)`` rows of ``shard``."""
        if not 0 <= shard < self.num_shards:
            raise IndexError(f"shard {shard} out of range 0..{self.num_shards - 1}")
        start = shard * self.manifest.shard_rows
        return start, min(start + self.manifest.shard_rows, self.rows)

    def _names(self, names: Iterable[str] | None) -> list[str]:
        if names is None:
            return self.array_names
        names = list(names)
        unknown = [n for n in names if n not in self.specs]
        if unknown:
            raise UnknownArrayError(f"{self.location} has no array {unknown[0]!r}; it holds {self.array_names}")
        return names

    # -- metadata and digests ---------------------------------------------------------------------

    def check_metadata(self) -> None:
        """Check every metadata document (each array's ``zarr.json``) against the manifest's digests
        and learn each array's shard layout; a :class:`~cachekit.errors.ChecksumError` names the
        first that is missing or differs. Done once per reader, on first read; ``verify`` calls it
        up front to report metadata damage on its own."""
        if self._meta_checked:
            return
        arrays = [*self.specs, CHECKSUM_ARRAY]
        keys = sorted(set(self.manifest.metadata_digests) | {f"{n}/zarr.json" for n in arrays})
        docs: dict[str, bytes] = {}
        for key in keys:
            raw = self.objects.get(key)
            name = key.removesuffix("/zarr.json")
            if raw is None:
                raise ChecksumError(f"{self.location}: metadata {key} is missing", array=name)
            want = self.manifest.metadata_digests.get(key)
            got = xxhash.xxh3_128_hexdigest(raw)
            if self.verify and want is not None and want != got:
                raise ChecksumError(
                    f"metadata {key} does not match the manifest", array=name, expected=want, actual=got
                )
            docs[name] = raw
        for name in arrays:
            dtype = dtypes.numpy_dtype(self.specs[name].dtype) if name in self.specs else np.dtype("uint64")
            try:
                meta = json.loads(docs[name])
            except ValueError:
                raise ChecksumError(f"metadata {name}/zarr.json is not valid JSON", array=name) from None
            self._layouts[name] = fast_layout(meta, dtype)
        self._meta_checked = True

    def row_digests(self, shard: int) -> np.ndarray:
        """The stored (rows, arrays) digests of ``shard``, verified against the manifest."""
        if shard in self._digests:
            return self._digests[shard]
        self.check_metadata()
        start, stop = self.shard_range(shard)
        digests = self._read_array_chunks(CHECKSUM_ARRAY, shard, None, check=False)[: stop - start]
        if self.verify and self.manifest.shards:
            rec = self.manifest.shards[shard]
            for name, j in self._column.items():
                got = shard_fingerprint(digests[:, j])
                if got != rec.fingerprints[name]:
                    raise ChecksumError(
                        "row digests do not match the manifest",
                        array=name,
                        shard=shard,
                        expected=rec.fingerprints[name],
                        actual=got,
                    )
        self._digests[shard] = digests
        return digests

    # -- chunk access -----------------------------------------------------------------------------

    def _zarr_array(self, name: str) -> zarr.Array:
        if name not in self._zarr:
            self._zarr[name] = zarr.open_array(self._store, path=name, mode="r")
        return self._zarr[name]

    def _shard_index(self, name: str, shard: int, layout: ShardLayout, whole: np.ndarray | None = None) -> np.ndarray:
        key = (name, shard)
        if key not in self._indices:
            okey = shard_key(name, len(layout.row_shape), shard)
            tail = (
                whole[-layout.index_nbytes :]
                if whole is not None
                else self.objects.get_suffix(okey, layout.index_nbytes)
            )
            if tail is None or (whole is not None and whole.size == 0):
                # Zarr omits a shard that is all fill value: every chunk slot absent (zeros). Row
                # digests still guard against a deleted shard that held anything else.
                self._indices[key] = np.full((layout.chunks_per_shard, 2), np.uint64(2**64 - 1), dtype=np.uint64)
            else:
                self._indices[key] = parse_index(tail, layout, array=name, shard=shard)
        return self._indices[key]

    def decode_shard(self, name: str, shard: int) -> np.ndarray:
        """Every row of ``shard`` of array ``name``, decoded but not checked against the row digests
        (``verify`` recomputes and compares them itself, to report every damaged row). Damage below
        the rows (a chunk outside its shard object, a chunk that does not decode) raises
        :class:`~cachekit.errors.ChecksumError`."""
        start, stop = self.shard_range(shard)
        return self._read_array_chunks(self._names([name])[0], shard, None)[: stop - start]

    def _read_array_chunks(
        self, name: str, shard: int, chunks: Sequence[int] | None, *, check: bool = True
    ) -> np.ndarray:
        """Rows of ``shard`` for the given chunk slots (None: all), decoded, as one array.

        The result holds ``len(chunks) * chunk_rows`` rows (or the whole shard's slots), in the order
        of ``chunks``; the caller trims rows past the end of the array.
        """
        self.check_metadata()
        layout = self._layouts[name]
        start, stop = self.shard_range(shard)
        if layout is None:  # unrecognised codec chain: zarr-python reads it
            arr = np.asarray(self._zarr_array(name)[start:stop])
            if chunks is None:
                return arr
            c = arr.shape[0] and self.specs[name].chunk_rows
            return np.concatenate([arr[k * c:(k + 1) * c] for k in chunks])
        n_slots = -(-(stop - start) // layout.chunk_rows)
        wanted = list(range(n_slots)) if chunks is None else list(chunks)
        okey = shard_key(name, len(layout.row_shape), shard)
        whole = None
        # Most of the shard, or a local file (mapping it reads nothing; ranged reads copy twice): the whole object.
        if chunks is None or len(wanted) * 2 > n_slots or isinstance(self._store, LocalStore):
            whole = self.objects.get_mapped(okey)
            if whole is None:
                whole = np.empty(0, np.uint8)
        index = self._shard_index(name, shard, layout, whole)
        C = layout.chunk_rows
        if whole is not None and layout.compressor is None and wanted:
            # Uncompressed chunks laid out back to back (as zarr writes a whole shard): one view.
            offs = index[wanted, 0].astype(np.int64)
            lens = index[wanted, 1].astype(np.int64)
            first = int(offs[0])
            if (
                np.all(lens == layout.chunk_nbytes)
                and np.all(offs == first + np.arange(len(wanted)) * layout.chunk_nbytes)
                and first + len(wanted) * layout.chunk_nbytes <= whole.size - layout.index_nbytes
            ):
                return (
                    whole[first : first + len(wanted) * layout.chunk_nbytes]
                    .view(layout.dtype)
                    .reshape(len(wanted) * C, *layout.row_shape)
                )
        out = np.empty((len(wanted) * C, *layout.row_shape), dtype=layout.dtype)
        for pos, k in enumerate(wanted):
            if not chunk_present(index, k):  # never written: the fill value (0), as Zarr reads it
                out[pos * layout.chunk_rows:(pos + 1) * layout.chunk_rows] = 0
                continue
            off, nbytes = int(index[k, 0]), int(index[k, 1])
            raw: np.ndarray | bytes | None
            if whole is not None:
                if off + nbytes > whole.size - layout.index_nbytes:
                    raise ChecksumError(
                        f"chunk {k} lies outside the shard object (truncated?)", array=name, shard=shard
                    )
                raw = whole[off:off + nbytes]
            else:
                raw = self.objects.get_range(okey, off, off + nbytes)
                if raw is None or len(raw) != nbytes:
                    raise ChecksumError(f"chunk {k} could not be read whole", array=name, shard=shard)
            decode_chunk(raw, layout, array=name, shard=shard, out=out[pos * C:(pos + 1) * C])
        return out

    def _verify_rows(self, name: str, shard: int, rows: np.ndarray, data: np.ndarray) -> None:
        """Check ``data`` (rows ``rows`` of ``shard``, shard-local indices) against the row digests."""
        if not self.verify:
            return
        expected = self.row_digests(shard)[rows, self._column[name]]
        actual = row_digests(data)
        bad = np.flatnonzero(expected != actual)
        if bad.size:
            i = int(bad[0])
            start, _ = self.shard_range(shard)
            raise ChecksumError(
                "row does not match its digest", array=name, shard=shard, row=start + int(rows[i]),
                expected=f"{int(expected[i]):016x}", actual=f"{int(actual[i]):016x}",
            )

    # -- remote stores: prefetch hints and refetching damaged shards ------------------------------

    def _object_keys(self, shard: int, names: Iterable[str]) -> list[str]:
        """Store keys of ``shard``'s objects: its row digests first, then the named arrays."""
        return [
            shard_key(CHECKSUM_ARRAY, 1, shard),
            *(shard_key(n, len(self.specs[n].row_shape), shard) for n in names),
        ]

    def prefetch(self, shards: Iterable[int], names: Iterable[str] | None = None) -> None:
        """Hint that these shards of the named arrays (default all) will be read whole soon.

        A remote store (:class:`~cachekit.remote.RemoteStore`) starts downloading them in parallel in
        the background, each checked as it arrives and every row verified when read as always; local
        and fsspec stores ignore the hint.
        """
        if self._fetcher is None:
            return
        names = self._names(names)
        keys: list[str] = []
        for s in shards:
            self.shard_range(s)
            keys += self._object_keys(s, names)[0 if self.verify and s not in self._digests else 1:]
        self._fetcher.prefetch(keys)

    def _refetching(self, read: Callable[[], dict[str, Any]]) -> dict[str, Any]:
        """``read()``; where the store can fetch again (remote), a shard whose bytes fail a check is
        dropped everywhere and read again, up to the store's attempts, before the error is raised.

        Errors the store raised after its own retries (they carry ``attempts``) are final at once.
        """
        fetcher = self._fetcher
        attempts = 1 if fetcher is None else fetcher.refetch_attempts
        for attempt in range(1, attempts + 1):
            try:
                return read()
            except ChecksumError as e:
                if e.shard is None or hasattr(e, "attempts") or fetcher is None:
                    raise
                if attempt == attempts:
                    if attempts == 1:
                        raise
                    err = ChecksumError(f"{e} (the same in all {attempts} downloads from {self.location})")
                    err.array, err.shard, err.row, err.expected, err.actual = (
                        e.array,
                        e.shard,
                        e.row,
                        e.expected,
                        e.actual,
                    )
                    raise err from e
                for name in [*self.specs, CHECKSUM_ARRAY]:
                    self._indices.pop((name, e.shard), None)
                self._digests.pop(e.shard, None)
                fetcher.refetch(self._object_keys(e.shard, self.specs), attempt)
        raise AssertionError("unreachable")

    # -- public reads -----------------------------------------------------------------------------

    def read_shard(self, shard: int, names: Iterable[str] | None = None, *, torch: bool = False) -> dict[str, Any]:
        """Every row of ``shard`` for the named arrays (default: all)."""
        return self._refetching(lambda: self._read_shard(shard, names, torch))

    def _read_shard(self, shard: int, names: Iterable[str] | None, torch: bool) -> dict[str, Any]:
        start, stop = self.shard_range(shard)
        names = self._names(names)
        self.prefetch([shard], names)  # remote: every array of the shard at once
        local = np.arange(stop - start)
        out: dict[str, Any] = {name: self._read_array_chunks(name, shard, None)[: stop - start] for name in names}
        self._verify_shard(shard, local, out)
        return _maybe_torch(out, torch)

    def _verify_shard(self, shard: int, local: np.ndarray, arrays: dict[str, np.ndarray]) -> None:
        """:meth:`_verify_rows` for every array of a shard read, on :data:`VERIFY_THREADS` threads
        (large arrays split in row blocks) when it is large; the error raised is the first in array
        order, then row order, as a one-thread check would raise it."""
        if not self.verify:
            return
        total = sum(a.nbytes for a in arrays.values())
        if VERIFY_THREADS < 2 or total < _PARALLEL_VERIFY_BYTES:
            for name, data in arrays.items():
                self._verify_rows(name, shard, local, data)
            return
        self.row_digests(shard)  # read and checked once, before the threads use it
        block = max(1, -(-total // (2 * VERIFY_THREADS)))  # bytes per task: two tasks per thread
        futures: list[Future[None]] = []
        for name, data in arrays.items():
            row_bytes = max(1, data.nbytes // max(1, len(data)))
            step = max(1, block // row_bytes)
            for a in range(0, len(data), step):
                part = (local[a:a + step], data[a:a + step])
                futures.append(_pool().submit(self._verify_rows, name, shard, *part))
        for f in futures:
            f.result()

    def read_rows(
        self, start: int, stop: int, names: Iterable[str] | None = None, *, torch: bool = False, views: bool = False
    ) -> dict[str, Any]:
        """Rows ``[start, stop)``, each array a fresh array the caller owns.

        ``views=True``: when the range lies in one shard, its arrays are views of the decoded shard,
        as :meth:`read_shard` returns them (uncompressed arrays: copy-on-write views of the mapped
        file, so writes never reach the cache), verified, without the copy (read_shard's speed); a
        range across shards is copied as without it."""
        if not 0 <= start <= stop <= self.rows:
            raise IndexError(f"row range [{start}, {stop}) outside 0..{self.rows}")
        S = self.manifest.shard_rows
        if views and stop > start and start // S == (stop - 1) // S:
            return self._refetching(lambda: self._read_view(start, stop, names, torch))
        return self.read_indices(np.arange(start, stop), names, torch=torch)

    def _read_view(self, start: int, stop: int, names: Iterable[str] | None, torch: bool) -> dict[str, Any]:
        shard = start // self.manifest.shard_rows
        first = start - shard * self.manifest.shard_rows
        names = self._names(names)
        self.prefetch([shard], names)
        local = np.arange(first, first + stop - start)
        out: dict[str, Any] = {n: self._read_array_chunks(n, shard, None)[first:first + stop - start] for n in names}
        self._verify_shard(shard, local, out)
        return _maybe_torch(out, torch)

    def iter_shards(
        self, names: Iterable[str] | None = None, *, shards: Iterable[int] | None = None, torch: bool = False
    ) -> Iterator[dict[str, Any]]:
        """:meth:`read_shard` of each of ``shards`` (default: all) in order, the next one read and
        verified on a thread while the caller holds this one: a sequential pass whose verification
        overlaps the caller's work (remote stores: downloads of the next shard start instead, see
        :meth:`prefetch`). An error reading a shard is raised when the caller asks for it; the
        shards before it were delivered intact."""
        names = self._names(names)
        order = list(range(self.num_shards) if shards is None else shards)
        for s in order:
            self.shard_range(s)  # IndexError before anything is read
        if self._fetcher is not None:
            for i, s in enumerate(order):
                self.prefetch(order[i + 1:i + 2], names)
                yield self.read_shard(s, names, torch=torch)
            return
        pool = _read_ahead()
        ahead = [pool.submit(self.read_shard, s, names, torch=torch) for s in order[:1]]
        for i in range(len(order)):
            ahead += [pool.submit(self.read_shard, s, names, torch=torch) for s in order[i + 1:i + 2]]
            yield ahead.pop(0).result()

    def read_indices(
        self, indices: Sequence[int] | np.ndarray, names: Iterable[str] | None = None, *, torch: bool = False
    ) -> dict[str, Any]:
        """Rows at ``indices`` (any order, repeats allowed), each chunk read and decoded once.
        TypeError for non-integer indices, IndexError for negative ones or ones past the end."""
        return self._refetching(lambda: self._read_indices(indices, names, torch))

    def _read_indices(
        self, indices: Sequence[int] | np.ndarray, names: Iterable[str] | None, torch: bool
    ) -> dict[str, Any]:
        idx = row_indices(indices, self.rows)
        names = self._names(names)
        S = self.manifest.shard_rows
        out = {
            n: np.empty((idx.size, *self.specs[n].row_shape), dtype=dtypes.numpy_dtype(self.specs[n].dtype))
            for n in names
        }
        if idx.size == 0:
            return _maybe_torch(out, torch)
        shard_of = idx // S
        ascending = bool(np.all(idx[1:] >= idx[:-1]))
        order = None if ascending else np.argsort(shard_of, kind="stable")  # positions grouped by shard, in order
        grouped = shard_of if order is None else shard_of[order]
        cuts = [0, *(np.flatnonzero(grouped[1:] != grouped[:-1]) + 1).tolist(), idx.size]
        for a, b in zip(cuts[:-1], cuts[1:], strict=True):
            shard = int(grouped[a])
            positions: slice | np.ndarray = slice(a, b) if order is None else order[a:b]
            local = idx[positions] - shard * S
            for name in names:
                self._gather_rows(name, shard, local, out[name], positions)
        return _maybe_torch(out, torch)

    def _gather_rows(
        self, name: str, shard: int, local: np.ndarray, dest: np.ndarray, positions: slice | np.ndarray
    ) -> None:
        """Verify rows ``local`` of ``shard`` (shard-local, as asked) and write them to ``dest[positions]``:
        one copy from the decoded chunks, no intermediate. ``positions`` is a slice when the rows ascend.

        A contiguous run is a view of the decoded chunks, verified, then copied in one piece; other
        ascending rows are gathered straight into their slice of ``dest``; rows in any order go row
        by row (large rows: twice as fast as a fancy-index copy) or by one fancy-index assignment
        (small ones). Each distinct row is hashed once; a mismatch names the first bad row in the
        order asked, as before.
        """
        C = self.specs[name].chunk_rows
        chunk_ids = np.unique(local // C)
        n_slots = -(-(self.shard_range(shard)[1] - shard * self.manifest.shard_rows) // C)
        every = len(chunk_ids) == n_slots
        data = self._read_array_chunks(name, shard, None if every else chunk_ids.tolist())
        rows = local if every else np.searchsorted(chunk_ids, local // C) * C + local % C  # rows of ``data``
        row_nbytes = max(1, dest.dtype.itemsize * int(np.prod(dest.shape[1:], dtype=np.int64)))
        if isinstance(positions, slice) and (local.size == 1 or bool(np.all(local[1:] - local[:-1] == 1))):
            view = data[int(rows[0]) : int(rows[0]) + local.size]
            target = dest[positions]
            if VERIFY_THREADS < 2 or view.nbytes < _PARALLEL_VERIFY_BYTES:
                self._verify_rows(name, shard, local, view)
                target[...] = view  # one bulk copy (faster than row by row or cache-sized blocks)
                return
            self.row_digests(shard)  # read and checked once, before the threads use it
            step = max(1, -(-len(view) // (2 * VERIFY_THREADS)))  # verify and copy in row blocks, on the threads
            futures = [
                _pool().submit(
                    self._verify_and_copy, name, shard, local[a : a + step], view[a : a + step], target[a : a + step]
                )
                for a in range(0, len(view), step)
            ]
            for f in futures:  # the first bad row in the order asked raises
                f.result()
            return
        self._verify_at(name, shard, local, data, rows)
        if isinstance(positions, slice):
            np.take(data, rows, axis=0, out=dest[positions], mode="clip")  # rows are in range: no buffered copy
        elif row_nbytes >= _ROW_LOOP_BYTES:
            for p, r in zip(positions.tolist(), rows.tolist(), strict=True):
                dest[p] = data[r]
        else:
            dest[positions] = data[rows]

    def _verify_and_copy(self, name: str, shard: int, local: np.ndarray, view: np.ndarray, target: np.ndarray) -> None:
        self._verify_rows(name, shard, local, view)
        target[...] = view  # numpy releases the GIL for a plain copy

    def _verify_at(self, name: str, shard: int, local: np.ndarray, data: np.ndarray, rows: np.ndarray) -> None:
        """Check rows ``rows`` of ``data`` (shard-local rows ``local``) against the row digests, each
        distinct row hashed once in place; the error names the first bad row in the order of ``local``."""
        if not self.verify:
            return
        uniq, at, inverse = np.unique(local, return_index=True, return_inverse=True)
        flat = np.ascontiguousarray(data).reshape(len(data), -1).view(np.uint8)
        h = xxhash.xxh3_64_intdigest
        actual = np.fromiter((h(flat[r]) for r in rows[at].tolist()), dtype=np.uint64, count=uniq.size)
        expected = self.row_digests(shard)[uniq, self._column[name]]
        bad = expected != actual
        if bad.any():
            i = int(np.flatnonzero(bad[inverse.reshape(-1)])[0])
            j = int(inverse.reshape(-1)[i])
            start, _ = self.shard_range(shard)
            raise ChecksumError(
                "row does not match its digest",
                array=name,
                shard=shard,
                row=start + int(local[i]),
                expected=f"{int(expected[j]):016x}",
                actual=f"{int(actual[j]):016x}",
            )

    def stored_nbytes(self, name: str) -> int:
        """Bytes the array's shard objects occupy in storage."""
        spec = self.specs[name]
        total = 0
        for shard in range(self.num_shards):
            try:
                total += int(zarr_sync(self._store.getsize(shard_key(name, len(spec.row_shape), shard))))
            except FileNotFoundError:  # an all-fill shard is not stored at all
                pass
        return total


_ROW_LOOP_BYTES = 64 << 10  # rows in any order at least this large are copied one by one, no temporary


def _maybe_torch(out: dict[str, np.ndarray], torch: bool) -> dict[str, Any]:
    return {k: dtypes.to_torch(v) for k, v in out.items()} if torch else out
