"""The cache writer: whole shards at a time, a commit journal, the manifest written last.

Lifecycle::

    with CacheWriter.create(out, arrays=specs, rows=n, shard_rows=S, provenance=prov) as w:
        for shard in w.pending_shards():
            w.write_shard(shard, {name: array, ...}, source_digest=...)   # or submit_shard(...)
        manifest = w.finish()

A shard is committed when its journal record ``_journal/shard-NNNNNN.json`` exists; the record is
written (atomically) only after every array's shard object and the row digests are stored. A crash
therefore loses at most the shards in flight, and ``CacheWriter.open`` + ``pending_shards`` resume
from the journal. Shards are the unit of ownership: writers in different processes may write
disjoint shards of one cache concurrently (two writers of one Zarr shard would lose data). The
manifest is rewritten with ``status="complete"`` only by :meth:`finish`, after all shards are
committed; until then every reader refuses the cache as incomplete.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np
import xxhash
import zarr

from . import dtypes
from .errors import CacheExistsError, CachekitError, IncompleteCacheError, ShapeError, UnknownArrayError
from .fingerprint import (
    array_fingerprint,
    cache_fingerprint,
    combine_hex,
    row_digests,
    shard_fingerprint,
)
from .manifest import manifest_digest, read_manifest, write_manifest
from .schemas import FORMAT_NAME, FORMAT_VERSION, ArraySpec, CodecChoice, Manifest, Provenance, ShardRecord
from .store import (
    CHECKSUM_ARRAY,
    JOURNAL_PREFIX,
    ObjectStore,
    create_content_array,
    is_temporary,
    iter_shards,
    open_store,
    shard_key,
    storage_error,
)

if TYPE_CHECKING:
    from zarr.core.array_spec import ArrayConfigParams

# write_manifest and manifest_digest are cachekit.manifest's, kept importable from here
__all__ = ["CacheWriter", "manifest_digest", "remove_leftovers", "row_bytes", "write_manifest"]


def _journal_key(shard: int) -> str:
    return f"{JOURNAL_PREFIX}shard-{shard:06d}.json"


def row_bytes(arrays: Sequence[ArraySpec]) -> int:
    """Logical bytes of one row of every array of a cache, its row digests included."""
    n = sum(int(np.prod(a.row_shape, dtype=np.int64)) * dtypes.numpy_dtype(a.dtype).itemsize for a in arrays)
    return n + 8 * len(arrays)


_EXPONENT = {"bfloat16": (np.uint16, 0x7F80), "float16": (np.uint16, 0x7C00), "float32": (np.uint32, 0x7F800000),
             "float64": (np.uint64, 0x7FF0000000000000)}
_BLOCK = 1 << 20  # elements per block: no full-size temporaries


def first_non_finite_row(arr: np.ndarray) -> int | None:
    """Row (axis 0) of the first NaN or inf in a float array (bf16 included), else None.

    Tests the exponent bits (all ones means inf or NaN) block by block: no float32 copy of a bf16
    array, and no temporaries the size of the array.
    """
    bf16 = arr.dtype == dtypes.numpy_dtype("bfloat16")
    if arr.dtype.kind != "f" and not bf16 or arr.size == 0:
        return None
    uint, mask = _EXPONENT["bfloat16" if bf16 else arr.dtype.name]
    flat = np.ascontiguousarray(arr).reshape(-1).view(uint)
    per_row = max(1, arr.size // max(1, arr.shape[0]))
    for b in range(0, flat.size, _BLOCK):
        hit = np.flatnonzero((flat[b:b + _BLOCK] & uint(mask)) == uint(mask))
        if hit.size:
            return int((b + hit[0]) // per_row)
    return None


def remove_leftovers(objects: ObjectStore, *, journal: bool) -> list[str]:
    """Delete what a crashed build left that no record owns: torn temporary files (``*.partial``) and,
    with ``journal=True`` (a sealed cache: the manifest owns everything now), the journal. Returns
    the keys removed."""
    keys = objects.list_prefix("")
    gone = [k for k in keys if is_temporary(k) or (journal and k.startswith(JOURNAL_PREFIX))]
    for k in gone:
        objects.delete(k)
    if journal and any(k.startswith(JOURNAL_PREFIX) for k in gone):
        objects.delete_dir(JOURNAL_PREFIX.rstrip("/"))
    return gone


def _create_arrays(store: Any, objects: ObjectStore, manifest: Manifest) -> None:
    """Create every array's metadata that does not exist yet (idempotent: resumable creation)."""
    n = len(manifest.arrays)
    for spec in manifest.arrays:
        if not objects.exists(f"{spec.name}/zarr.json"):
            create_content_array(store, spec, manifest.rows, manifest.shard_rows)
    if not objects.exists(f"{CHECKSUM_ARRAY}/zarr.json"):
        zarr.create_array(
            store, name=CHECKSUM_ARRAY, shape=(manifest.rows, n), dtype="uint64",
            chunks=(manifest.shard_rows, n), shards=(manifest.shard_rows, n),
            compressors=None, filters=None, fill_value=0, config={"write_empty_chunks": True},
        )


class CacheWriter:
    """Writes the shards of one cache; see the module docstring for the lifecycle."""

    def __init__(
        self, location: str, manifest: Manifest, *, storage_options: dict[str, Any] | None = None, threads: int = 2
    ):
        self.location = str(location)
        self.manifest = manifest
        self._store = open_store(self.location, read_only=False, storage_options=storage_options)
        self._objects = ObjectStore(self._store)
        # write_empty_chunks lives on the array object, not in its metadata: say it again on reopening
        keep: ArrayConfigParams = {"write_empty_chunks": True}
        self._arrays = {
            a.name: zarr.open_array(self._store, path=a.name, mode="r+", config=keep) for a in manifest.arrays
        }
        self._checksums = zarr.open_array(self._store, path=CHECKSUM_ARRAY, mode="r+", config=keep)
        self._pool = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="cachekit-write")
        # Bounded in-flight work: a producer faster than storage blocks instead of filling memory.
        self._slots = threading.BoundedSemaphore(threads + 1)
        self._futures: list[Future[ShardRecord]] = []

    # -- creation and reopening ------------------------------------------------------------------

    @classmethod
    def create(
        cls,
        location: str,
        *,
        arrays: Sequence[ArraySpec],
        rows: int,
        shard_rows: int,
        provenance: Provenance,
        storage_options: dict[str, Any] | None = None,
        threads: int = 2,
        codec_choices: Mapping[str, CodecChoice] | None = None,
    ) -> CacheWriter:
        """Create an empty cache (status ``building``) at ``location``, which must not exist or be empty.

        ``codec_choices`` records how ``auto`` chose array codecs (the arrays already name the codec chosen)."""
        manifest = Manifest(
            format=FORMAT_NAME,
            format_version=FORMAT_VERSION,
            status="building",
            rows=rows,
            shard_rows=shard_rows,
            arrays=list(arrays),
            provenance=provenance,
            codec_choices=dict(codec_choices or {}),
        )
        if "://" not in str(location) and os.path.exists(location) and not os.path.isdir(location):
            raise CacheExistsError(
                f"output {location} exists and is a file, not a directory: choose another output path"
            )
        store = open_store(str(location), read_only=False, storage_options=storage_options)
        objects = ObjectStore(store)
        if not objects.is_empty():
            raise CacheExistsError(
                f"output {location} already exists and is not empty: pass --resume to continue that build, "
                "or choose another output path"
            )
        try:
            write_manifest(objects, manifest)  # first: the location is visibly an (incomplete) cache
            _create_arrays(store, objects, manifest)
        except OSError as e:  # disk full or read-only already: name the path and the size of the whole cache
            if isinstance(e, CachekitError) or not e.errno or isinstance(e, FileNotFoundError | NotADirectoryError):
                raise
            raise storage_error(e, location, needed=rows * row_bytes(arrays), what="creating the cache") from e
        return cls(location, manifest, storage_options=storage_options, threads=threads)

    @classmethod
    def open(
        cls, location: str, *, storage_options: dict[str, Any] | None = None, threads: int = 2, repair: bool = False
    ) -> CacheWriter:
        """Reopen a cache that is still ``building`` (to resume, or as one of several writers).

        ``repair=True`` (one process only, before the others open) also creates array metadata a
        crash during :meth:`create` left unwritten, and removes what the journal does not own: torn
        temporary files and the stored objects of every uncommitted shard (a shard in flight when
        the build died; it is rewritten whole, and an all-zero rewrite stores no object that would
        replace the stale one).
        """
        store = open_store(str(location), read_only=False, storage_options=storage_options)
        objects = ObjectStore(store)
        manifest = read_manifest(objects, str(location))
        if manifest.status == "complete":
            raise CacheExistsError(f"cache {location} is already complete; nothing to resume")
        if repair:
            _create_arrays(store, objects, manifest)
        writer = cls(location, manifest, storage_options=storage_options, threads=threads)
        if repair:
            remove_leftovers(objects, journal=False)
            arrays = [(a.name, len(a.row_shape)) for a in manifest.arrays] + [(CHECKSUM_ARRAY, 1)]
            for shard in writer.pending_shards():
                for name, ndim in arrays:
                    objects.delete(shard_key(name, ndim, shard))
        return writer

    # -- shards -----------------------------------------------------------------------------------

    def committed(self) -> dict[int, ShardRecord]:
        """Journal records of the shards committed so far, by shard index."""
        out: dict[int, ShardRecord] = {}
        for key in self._objects.list_prefix(JOURNAL_PREFIX):
            if not key.endswith(".json"):
                continue  # a temporary file of an interrupted atomic write
            raw = self._objects.get(key)
            if raw is None:
                continue
            rec = ShardRecord.model_validate_json(raw)
            out[rec.index] = rec
        return out

    def pending_shards(self) -> list[int]:
        """Shard indices not yet committed, in order."""
        done = self.committed()
        return [i for i, _, _ in iter_shards(self.manifest.rows, self.manifest.shard_rows) if i not in done]

    def shard_range(self, shard: int) -> tuple[int, int]:
        """``(start, stop)`` rows of ``shard``."""
        if not 0 <= shard < self.manifest.num_shards:
            raise IndexError(f"shard {shard} out of range 0..{self.manifest.num_shards - 1}")
        start = shard * self.manifest.shard_rows
        return start, min(start + self.manifest.shard_rows, self.manifest.rows)

    def _check(self, shard: int, data: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        start, stop = self.shard_range(shard)
        names = [a.name for a in self.manifest.arrays]
        missing, extra = sorted(set(names) - set(data)), sorted(set(data) - set(names))
        if extra:
            raise UnknownArrayError(f"shard {shard}: arrays {extra} are not in this cache (it holds {names})")
        if missing:
            raise ShapeError(f"shard {shard}: no data for arrays {missing}")
        out: dict[str, np.ndarray] = {}
        for spec in self.manifest.arrays:
            arr = np.asarray(data[spec.name])
            want_shape = (stop - start, *spec.row_shape)
            want_dtype = dtypes.numpy_dtype(spec.dtype)
            if arr.shape != want_shape or arr.dtype != want_dtype:
                raise ShapeError(
                    f"{spec.name}, shard {shard}: got {arr.shape} {arr.dtype}, expected {want_shape} {spec.dtype}"
                )
            out[spec.name] = np.ascontiguousarray(arr)
        return out

    def _check_finite(self, shard: int, data: dict[str, np.ndarray]) -> None:
        """NaN or inf in any float array (bf16 included): an error naming array and row."""
        start, _ = self.shard_range(shard)
        for spec in self.manifest.arrays:
            row = first_non_finite_row(data[spec.name])
            if row is not None:
                raise ShapeError(f"{spec.name}: non-finite value (NaN or inf) at row {start + row} (shard {shard})")

    def write_shard(self, shard: int, data: Mapping[str, np.ndarray], *, source_digest: str) -> ShardRecord:
        """Store one whole shard of every array, then commit it in the journal. Returns its record."""
        checked = self._check(shard, data)
        return self._write(shard, checked, source_digest)

    def _write(self, shard: int, data: dict[str, np.ndarray], source_digest: str) -> ShardRecord:
        self._check_finite(shard, data)  # on the writer's thread: the producer does not wait for it
        try:
            return self._store_shard(shard, data, source_digest)
        except OSError as e:  # disk full, permission denied, I/O error: one line naming path and sizes
            if isinstance(e, CachekitError) or not e.errno:
                raise
            raise storage_error(e, self.location, needed=self.pending_bytes(), what=f"shard {shard}") from e

    def pending_bytes(self) -> int:
        """Logical bytes of the shards not yet committed: an upper bound of the space the rest of
        the build stores (the codecs only shrink; their worst-case growth is a few bytes per chunk)."""
        done = self.committed()
        rows = sum(
            stop - start
            for i, start, stop in iter_shards(self.manifest.rows, self.manifest.shard_rows)
            if i not in done
        )
        return rows * row_bytes(self.manifest.arrays)

    def _store_shard(self, shard: int, data: dict[str, np.ndarray], source_digest: str) -> ShardRecord:
        start, stop = self.shard_range(shard)
        digests = np.stack([row_digests(data[a.name]) for a in self.manifest.arrays], axis=1)
        for spec in self.manifest.arrays:
            self._arrays[spec.name][start:stop] = data[spec.name]
        self._checksums[start:stop] = digests
        record = ShardRecord(
            index=shard,
            start=start,
            stop=stop,
            fingerprints={a.name: shard_fingerprint(digests[:, j]) for j, a in enumerate(self.manifest.arrays)},
            source_digest=source_digest,
        )
        self._objects.set(_journal_key(shard), record.model_dump_json().encode())  # the commit point
        return record

    def submit_shard(self, shard: int, data: Mapping[str, np.ndarray], *, source_digest: str) -> Future[ShardRecord]:
        """Like :meth:`write_shard`, but hashing, encoding and I/O run on the writer's threads.

        Names, shapes and dtypes are checked here, in the caller's thread, so bad data fails fast;
        the NaN/inf scan runs on the writer's thread (its error surfaces from :meth:`flush`). Blocks
        while the writer already has its maximum of shards in flight.
        """
        checked = self._check(shard, data)
        self._slots.acquire()
        fut = self._pool.submit(self._write, shard, checked, source_digest)
        fut.add_done_callback(lambda _f: self._slots.release())
        self._futures.append(fut)
        return fut

    def flush(self) -> list[ShardRecord]:
        """Wait for every submitted shard; re-raises the first write error."""
        futures, self._futures = self._futures, []
        return [f.result() for f in futures]

    # -- finishing ----------------------------------------------------------------------------------

    def finish(self) -> Manifest:
        """Seal the cache: all shards must be committed. Writes the complete manifest, last."""
        self.flush()
        records = self.committed()
        missing = [i for i, _, _ in iter_shards(self.manifest.rows, self.manifest.shard_rows) if i not in records]
        if missing:
            raise IncompleteCacheError(
                f"cannot finish {self.location}: {len(missing)} of {self.manifest.num_shards} shards not committed "
                f"(first missing: {missing[0]})"
            )
        digests = np.asarray(self._checksums[:])
        shards = [records[i] for i in range(self.manifest.num_shards)]
        for j, spec in enumerate(self.manifest.arrays):  # the journal must agree with what is stored
            for rec in shards:
                if shard_fingerprint(digests[rec.start:rec.stop, j]) != rec.fingerprints[spec.name]:
                    raise IncompleteCacheError(
                        f"cannot finish {self.location}: stored row digests of {spec.name} in shard {rec.index} "
                        "disagree with its journal record (rewrite that shard)"
                    )
        fps = {
            a.name: array_fingerprint(a.name, a.dtype, a.row_shape, digests[:, j])
            for j, a in enumerate(self.manifest.arrays)
        }
        dataset = self.manifest.provenance.dataset.model_copy(
            update={"source_digest": combine_hex(r.source_digest for r in shards)}
        )
        provenance = self.manifest.provenance.model_copy(update={"dataset": dataset})
        remove_leftovers(self._objects, journal=False)  # torn writes of shards rewritten since: never sealed in
        # Every metadata document but the root's (which holds this manifest): arrays and groups.
        meta_digests = {
            key: xxhash.xxh3_128_hexdigest(self._objects.get(key) or b"")
            for key in self._objects.list_prefix("")
            if key.endswith("zarr.json") and key != "zarr.json" and not key.startswith(JOURNAL_PREFIX)
        }
        complete = self.manifest.model_copy(
            update={
                "status": "complete",
                "shards": shards,
                "array_fingerprints": fps,
                "fingerprint": cache_fingerprint(fps),
                "provenance": provenance,
                "metadata_digests": meta_digests,
            }
        )
        complete = Manifest.model_validate(complete.model_dump())  # re-run the consistency checks
        self.manifest = write_manifest(self._objects, complete)
        self._objects.delete_dir(JOURNAL_PREFIX.rstrip("/"))  # redundant once the manifest is sealed
        return self.manifest

    def close(self) -> None:
        """Wait for in-flight shards (so what was written is committed) and release threads."""
        try:
            self.flush()
        finally:
            self._pool.shutdown(wait=True)

    def __enter__(self) -> CacheWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
