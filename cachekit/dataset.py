"""A torch Dataset over a cache: selected arrays, batched reads, shuffled epochs, exact resume.

    from cachekit.dataset import CacheDataset, CacheLoader

    ds = CacheDataset("cache.zarr", arrays=["inputs/", "targets/"])     # SFT; KD adds "teacher/hidden"
    ds = CacheDataset("s3://bucket/cache.zarr", storage_options={"endpoint_url": url})
    loader = CacheLoader(ds, batch_size=32, seed=0, num_workers=4)       # rank/world from torch.distributed
    loader.load_state_dict(ckpt["loader"])                               # optional: exact mid-epoch resume
    for epoch in range(ckpt_epoch, epochs):
        loader.set_epoch(epoch)
        for batch in loader:               # dict name -> tensor (batch, *row_shape); hidden states bfloat16
            ...
            ckpt["loader"] = loader.state_dict()
    calib = ds.subset(512, seed=0)         # a fixed, reproducible set of rows (e.g. pruning calibration)

Rows. ``CacheDataset`` is a normal map-style dataset: ``ds[i]`` is a dict of per-row tensors
(``torch.bfloat16`` for bf16 arrays, bit for bit). ``ds.__getitems__(indices)``, which DataLoader
calls once per batch, reads the whole batch with each needed chunk decoded once into one tensor per
array, and returns a :class:`RowBatch`: a sequence of per-row dicts (so torch's ``default_collate``
works on it, at the cost of a copy) that also holds the collated batch, which :func:`collate` passes
through as is.

Processes. Each process opens its own :class:`~cachekit.reader.CacheReader` on first use: the
dataset pickles without one, and a forked copy sees the new process id and reopens. Nothing is
cached beyond the dataset instance. A reader that finds another fingerprint than the one the dataset
was created with raises :class:`~cachekit.errors.ChecksumError`, so a cache rebuilt in place never
mixes rows.

Windows. Batches from :class:`~cachekit.sampler.CacheSampler` (which :class:`CacheLoader` sets up)
say which shards their worker's stream uses again and, at a shard's first batch, every row the
stream will take from it. The dataset reads those rows once (the whole shard in one object per
array, or just their chunks for the part of a shard at a stream's edge), keeps them until the
stream's last batch that uses them, then drops them; a shard used by one batch is read for it alone.
A worker therefore holds about ``window_shards + 1`` shards of the selected arrays and decodes each
chunk about once per epoch. Windows belong to one pass over the sampler (``PlannedBatch.run``): a
pass cut short leaves nothing that a later pass could use. With any other sampler every batch is
read on its own, each chunk it touches decoded once. ``stats`` counts bytes decoded and delivered
(:class:`ReadStats`; read amplification = decoded / delivered).

Transport. A DataLoader worker normally returns each batch in freshly allocated shared memory, and
first-touch page faults on it cost more than reading the rows (~0.9 GB/s on the benchmark machine);
copying it once more in the main process would cost as much again. ``CacheLoader`` instead gives
each worker a few shared-memory batch slots that it reuses. A worker fills a slot the main process
has given back and returns a small ``_Delivery``; the main process lends the slot's tensors to the
trainer as they are (no copy) and gives the slot back through the worker's pipe only once torch
counts no tensor, view or numpy array referring to it any more. A slot is therefore never rewritten
while anything can still read it. A trainer that keeps more than a couple of batches gets the
further ones copied out (so workers never run out of slots), ``pin_memory=True`` copies into pinned
memory, and a worker that finds no free slot returns ordinary shared-memory tensors.

Workers. ``CacheLoader`` keeps its workers from epoch to epoch (``persistent_workers``), with their
readers, keep-alive connections, receive buffers and slots. New processes would get all of it anew
each epoch, in memory the kernel must first zero: over HTTP that doubled the workers' CPU per byte
(docs/performance.md, "Remote client").
"""

from __future__ import annotations

import copy
import math
import os
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import xxhash
from torch.utils.data import DataLoader, Dataset, default_collate, get_worker_info

from . import dtypes
from .errors import ChecksumError, ConfigError, UnknownArrayError
from .reader import CacheReader
from .sampler import TAG_SUBSET, CacheSampler, PlannedBatch, SamplingLayout, permutation

__all__ = ["CacheDataset", "CacheLoader", "ReadStats", "RowBatch", "collate"]

_ROLES = ("inputs", "targets", "teacher", "index")


@dataclass
class ReadStats:
    """What one process's dataset read, for read amplification and memory checks."""

    bytes_decoded: int = 0
    """Decoded bytes of every chunk read (whole chunks, even where only some rows were used)."""
    bytes_delivered: int = 0
    """Bytes of the rows returned."""
    rows_delivered: int = 0
    """Rows returned."""
    shards_whole: int = 0
    """Shards read whole (into a window)."""
    chunk_reads: int = 0
    """Reads of chosen rows (their chunks), for a batch or a window."""
    window_bytes: int = 0
    """Decoded bytes held in windows now."""
    peak_window_bytes: int = 0
    """The most decoded bytes ever held in windows at once (while serving a batch)."""

    @property
    def amplification(self) -> float:
        """Bytes decoded / bytes delivered (1.0 = every decoded byte was delivered once)."""
        return self.bytes_decoded / self.bytes_delivered if self.bytes_delivered else 0.0

    def add(self, other: ReadStats) -> ReadStats:
        """The sum of two processes' counts (peaks add: they coexist)."""
        return ReadStats(*(getattr(self, f) + getattr(other, f) for f in self.__dataclass_fields__))


class RowBatch(Sequence[dict[str, torch.Tensor]]):
    """A fetched batch: a sequence of per-row dicts (views) that also holds the collated batch."""

    def __init__(self, collated: dict[str, torch.Tensor], n: int):
        self.collated = collated
        self._n = n

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:  # type: ignore[override]
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return {k: v[i] for k, v in self.collated.items()}


def collate(batch: Any) -> Any:
    """``DataLoader`` collate for :class:`CacheDataset`: a :class:`RowBatch` passes through as its
    collated dict (no copy); anything else goes to torch's ``default_collate``."""
    if isinstance(batch, RowBatch):
        return batch.collated
    if isinstance(batch, _Delivery):
        return batch
    return default_collate(batch)


def _select(reader: CacheReader, arrays: Iterable[str] | str | None) -> list[str]:
    if arrays is None:
        return reader.array_names
    if isinstance(arrays, str):
        arrays = [arrays]
    out: list[str] = []
    for a in arrays:
        role = a.rstrip("/")
        if a in reader.specs:
            picked = [a]
        elif role in _ROLES:
            picked = [n for n in reader.array_names if n.split("/", 1)[0] == role]
            if not picked:
                raise UnknownArrayError(f"{reader.location} has no {role}/ arrays; it holds {reader.array_names}")
        else:
            raise UnknownArrayError(f"{reader.location} has no array {a!r}; it holds {reader.array_names} "
                                    f"(or select a role: {', '.join(r + '/' for r in _ROLES)})")
        out += [n for n in picked if n not in out]
    if not out:
        raise ConfigError("no arrays selected")
    return out


def _shared_empty(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised tensor in shared memory (what default_collate does in workers, minus the copy)."""
    nbytes = math.prod(shape) * torch.empty(0, dtype=dtype).element_size()
    storage = torch.UntypedStorage._new_shared(nbytes)
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape)


def _np_view(t: torch.Tensor) -> np.ndarray:
    """A writable numpy view of a CPU tensor (bf16 as uint16 bits)."""
    return t.view(torch.uint16).numpy() if t.dtype == torch.bfloat16 else t.numpy()


def _bits(a: np.ndarray) -> np.ndarray:
    return a.view(np.uint16) if a.dtype == dtypes.numpy_dtype("bfloat16") else a


class CacheDataset(Dataset[dict[str, torch.Tensor]]):
    """Rows of one cache as dicts of tensors. See the module docstring.

    ``location``: a path or fsspec URL; ``arrays``: names and/or roles (``"inputs/"``) to load
    (default all); ``rows``: the cache rows this dataset exposes, in order (default all), e.g. a
    calibration subset; ``verify`` and ``storage_options`` go to the reader.
    """

    def __init__(
        self, location: str | os.PathLike[str], arrays: Iterable[str] | str | None = None, *,
        rows: Sequence[int] | np.ndarray | None = None, verify: bool = True, storage_options: dict[str, Any] | None = None,
    ):
        reader = CacheReader(str(location), verify=verify, storage_options=storage_options)
        self.location = reader.location
        self.verify = verify
        self.storage_options = dict(storage_options) if storage_options else None
        self.arrays = _select(reader, arrays)
        self.specs = {n: reader.specs[n] for n in self.arrays}
        self.fingerprint: str = reader.fingerprint or ""
        self.cache_rows = reader.rows
        self.shard_rows = reader.manifest.shard_rows
        self.num_shards = reader.num_shards
        self.row_index = self._check_rows(rows)
        self._row_nbytes = {n: math.prod(s.row_shape) * dtypes.numpy_dtype(s.dtype).itemsize for n, s in self.specs.items()}
        self._torch_dtype = {n: dtypes.to_torch(np.empty(0, dtypes.numpy_dtype(s.dtype))).dtype for n, s in self.specs.items()}
        self._reader: CacheReader | None = None
        self._pid: int | None = None
        # stream -> shard -> (cache rows held, sorted; None: the whole shard), arrays of those rows,
        # all for the sampler pass ``_run`` (PlannedBatch.run)
        self._windows: dict[int, dict[int, tuple[np.ndarray | None, dict[str, np.ndarray]]]] = {}
        self._run: int | None = None
        self.stats = ReadStats()

    def _check_rows(self, rows: Sequence[int] | np.ndarray | None) -> np.ndarray | None:
        if rows is None:
            return None
        idx = np.asarray(rows)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise ConfigError(f"rows must be a 1-D sequence of integers, got shape {idx.shape} dtype {idx.dtype}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.cache_rows):
            raise ConfigError(f"rows must lie in 0..{self.cache_rows - 1} (the cache has {self.cache_rows} rows)")
        return idx

    # -- pickling and per-process reader ------------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_reader=None, _pid=None, _windows={}, _run=None, stats=ReadStats())
        return state

    @property
    def reader(self) -> CacheReader:
        """This process's reader (opened on first use; reopened after a fork)."""
        if self._reader is None or self._pid != os.getpid():
            r = CacheReader(self.location, verify=self.verify, storage_options=self.storage_options)
            if r.fingerprint != self.fingerprint:
                raise ChecksumError(f"{self.location} changed since this dataset was created (another cache fingerprint)",
                                    expected=self.fingerprint, actual=r.fingerprint)
            self._reader, self._pid, self._windows, self._run, self.stats = r, os.getpid(), {}, None, ReadStats()
        return self._reader

    # -- description ------------------------------------------------------------------------------

    def __len__(self) -> int:
        return self.cache_rows if self.row_index is None else int(self.row_index.size)

    def __repr__(self) -> str:
        sel = "all rows" if self.row_index is None else f"{len(self)} of {self.cache_rows} rows"
        return f"CacheDataset({self.location!r}, {sel}, arrays={self.arrays})"

    @property
    def row_nbytes(self) -> int:
        """Bytes of one row of the selected arrays."""
        return sum(self._row_nbytes.values())

    def cache_rows_of(self, positions: Sequence[int] | np.ndarray) -> np.ndarray:
        """Cache row of each dataset position."""
        pos = np.asarray(positions, dtype=np.int64).reshape(-1)
        n = len(self)
        if pos.size and (pos.min() < 0 or pos.max() >= n):
            raise IndexError(f"dataset index outside 0..{n - 1}")
        return pos if self.row_index is None else self.row_index[pos]

    def sampling_layout(self) -> SamplingLayout:
        """What :class:`~cachekit.sampler.CacheSampler` needs: the shard of each position, shard sizes, identity."""
        S, N = self.shard_rows, self.cache_rows
        rows = np.arange(N, dtype=np.int64) if self.row_index is None else self.row_index
        sizes = np.minimum(S, N - np.arange(self.num_shards, dtype=np.int64) * S)
        selection = "all" if self.row_index is None else xxhash.xxh3_128_hexdigest(self.row_index.astype("<i8").tobytes())
        return SamplingLayout(shard_of=rows // S, shard_sizes=sizes, fingerprint=self.fingerprint, selection=selection)

    def subset(self, n: int, seed: int = 0) -> CacheDataset:
        """``n`` distinct rows of this dataset chosen from ``seed`` alone (same rows on any machine),
        in cache order: e.g. the calibration rows for pruning."""
        if not 0 <= n <= len(self):
            raise ConfigError(f"subset of {n} rows asked from a dataset of {len(self)} rows")
        positions = np.sort(permutation(len(self), seed, TAG_SUBSET)[:n])
        out = copy.copy(self)
        out.__dict__.update(self.__getstate__())
        out.row_index = self.cache_rows_of(positions)
        return out

    # -- reads ------------------------------------------------------------------------------------

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        if not isinstance(index, int | np.integer):
            raise TypeError(f"CacheDataset indices are integers, got {type(index).__name__}")
        return {k: v[0] for k, v in self.fetch([int(index)]).items()}

    def __getitems__(self, indices: Sequence[int]) -> RowBatch:
        """The rows at ``indices`` (dataset positions) as one batch; see the module docstring."""
        out = self.fetch(indices)
        return RowBatch(out, len(indices))

    def fetch(self, indices: Sequence[int], out: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """The rows at ``indices`` as one tensor per array, written into ``out`` when given (tensors
        of ``len(indices)`` rows); in a DataLoader worker new tensors are placed in shared memory."""
        reader = self.reader
        rows = self.cache_rows_of(indices)
        n = rows.size
        if out is None:
            alloc = _shared_empty if get_worker_info() is not None else torch.empty
            out = {name: alloc((n, *self.specs[name].row_shape), dtype=self._torch_dtype[name]) for name in self.arrays}
        views = {name: _np_view(out[name]) for name in self.arrays}
        hint = indices if isinstance(indices, PlannedBatch) else None
        if hint is not None and hint.run != self._run:  # another pass: what the streams held is not for it
            self._windows, self._run = {}, hint.run
        window = self._windows.setdefault(hint.stream, {}) if hint is not None else None
        S = self.shard_rows
        shard = rows // S
        direct: list[np.ndarray] = []
        if window is not None:  # remote stores start downloading the window's coming whole shards now
            reader.prefetch([s for s in hint.hold if s not in window and self._window_rows(s, hint.need.get(s)) is None],
                            self.arrays)
        for s in np.unique(shard).tolist():
            sel = np.flatnonzero(shard == s)
            if window is None or (s not in window and s not in hint.hold):
                direct.append(sel)
                continue
            if s not in window:
                window[s] = self._read_for_window(s, hint.need.get(s))
            have, data = window[s]
            local = rows[sel] - s * S if have is None else np.searchsorted(have, rows[sel])
            for name in self.arrays:
                _gather(views[name], sel, _bits(data[name]), local)
        if window is not None:
            held = sum(self._window_nbytes(w) for w in self._windows.values())
            self.stats.peak_window_bytes = max(self.stats.peak_window_bytes, held)
            for s in [s for s in window if s not in hint.hold]:
                del window[s]
            self.stats.window_bytes = sum(self._window_nbytes(w) for w in self._windows.values())
        if direct:
            sel = np.concatenate(direct)
            got = reader.read_indices(rows[sel], self.arrays)
            for name in self.arrays:
                views[name][sel] = _bits(got[name])
            self.stats.chunk_reads += 1
            self.stats.bytes_decoded += self._decoded_chunks(rows[sel])
        self.stats.rows_delivered += n
        self.stats.bytes_delivered += n * self.row_nbytes
        return out

    def _read_for_window(self, shard: int, need: Sequence[int] | None) -> tuple[np.ndarray | None, dict[str, np.ndarray]]:
        """One read of what a stream takes from ``shard``: the whole shard (one object per array),
        or, when it takes only part of it, just those rows (each of their chunks decoded once)."""
        rows = self._window_rows(shard, need)
        if rows is None:
            self.stats.shards_whole += 1
            self.stats.bytes_decoded += self._decoded_whole(shard)
            return None, self.reader.read_shard(shard, self.arrays)
        self.stats.chunk_reads += 1
        self.stats.bytes_decoded += self._decoded_chunks(rows)
        return rows, self.reader.read_indices(rows, self.arrays)

    def _window_rows(self, shard: int, need: Sequence[int] | None) -> np.ndarray | None:
        """The cache rows of ``shard`` a window reads for ``need`` (sorted, unique); None: the whole shard."""
        rows = None if need is None else np.unique(self.cache_rows_of(need))
        return None if rows is None or rows.size == self._shard_len(shard) else rows

    def _window_nbytes(self, window: dict[int, tuple[np.ndarray | None, dict[str, np.ndarray]]]) -> int:
        return sum(a.nbytes for _, arrays in window.values() for a in arrays.values())

    def _shard_len(self, s: int) -> int:
        return min(self.shard_rows, self.cache_rows - s * self.shard_rows)

    def _decoded_whole(self, s: int) -> int:
        total = 0
        for name, spec in self.specs.items():
            c = spec.chunk_rows
            total += -(-self._shard_len(s) // c) * c * self._row_nbytes[name]
        return total

    def _decoded_chunks(self, rows: np.ndarray) -> int:
        """Bytes the reader decodes for ``rows`` (whole chunks, each once; see read_indices)."""
        total = 0
        for name, spec in self.specs.items():
            c = spec.chunk_rows
            total += np.unique(rows // c).size * c * self._row_nbytes[name]
        return total


def _gather(dst: np.ndarray, sel: np.ndarray, src: np.ndarray, local: np.ndarray) -> None:
    """``dst[sel] = src[local]`` in one copy per byte. Large rows go one ``copyto`` each (memcpy speed;
    numpy's ``take`` and fancy indexing run at a third of it); small rows in one ``take``."""
    if src[0:1].nbytes >= 4096:
        for i, j in zip(sel.tolist(), local.tolist(), strict=True):
            np.copyto(dst[i], src[j])
    elif sel.size and sel[-1] - sel[0] + 1 == sel.size:
        np.take(src, local, axis=0, out=dst[sel[0]:sel[-1] + 1])
    else:
        dst[sel] = src[local]


# -- the loader: reused shared-memory slots (see the module docstring) ---------------------------


@dataclass
class _Delivery:
    """What a worker returns through the DataLoader: a filled slot (or tensors) and its ReadStats."""

    worker: int
    slot: int | None
    n: int
    tensors: dict[str, torch.Tensor] | None
    stats: ReadStats


# torch's count of references to a storage (tensors and views of it): how the main process knows
# that the trainer has dropped every tensor of a lent slot. Private in torch; without it slots are
# copied out instead of lent.
_storage_refs = getattr(torch._C, "_storage_Use_Count", None)


class _Slots:
    """Per worker: reusable batch buffers in shared memory, and a pipe that gives freed ones back.

    Worker side: :meth:`take` a slot the main process has given back (all are free at first).
    Main side: :meth:`lend` a filled slot to the trainer as views (no copy) and :meth:`reclaim` it
    once no tensor refers to it any more, or :meth:`copy_out` it and give it back at once.
    Persistent workers keep their slots from pass to pass: the main process announces each pass
    with the slots still lent (:meth:`new_run`), and at the pass's first batch a worker takes every
    other slot as free again, those of batches torch discarded when the last pass was cut short too.
    """

    def __init__(self, dataset: CacheDataset, batch_size: int, workers: int, slots: int):
        import multiprocessing as mp

        self.buffers = [[_carve(dataset, batch_size) for _ in range(slots)] for _ in range(workers)]
        self.storages = [[next(iter(b.values())).untyped_storage() for b in w] for w in self.buffers]
        self.idle_refs = _storage_refs(self.storages[0][0]._cdata) if _storage_refs else None
        pipes = [mp.Pipe(duplex=False) for _ in range(workers)]
        self.freed = [r for r, _ in pipes]      # read by worker w
        self.give_back = [w for _, w in pipes]  # written by the main process
        self.batch_size = batch_size
        self.lent: list[tuple[int, int]] = []   # main side: slots the trainer may still hold
        self._free: set[int] = set()            # worker side: free slots
        self._next: set[int] | None = None      # worker side: the free slots for the next pass
        self._run: int | None = None            # worker side: the pass of the last batch
        self._pid: int | None = None

    def take(self, worker: int, timeout: float, run: int | None = None) -> int | None:
        """A free slot of ``worker`` for a batch of pass ``run`` (called in the worker), or None when
        none came back in time."""
        if self._pid != os.getpid():
            self._free, self._next, self._run, self._pid = set(range(len(self.buffers[worker]))), None, run, os.getpid()
        conn = self.freed[worker]
        while conn.poll(0):
            self._receive(worker, conn.recv())
        if run != self._run:
            self._run = run
            if self._next is not None:
                self._free, self._next = self._next, None
        deadline = time.monotonic() + timeout
        while not self._free and conn.poll(max(0.0, deadline - time.monotonic())):
            self._receive(worker, conn.recv())
        return self._free.pop() if self._free else None

    def _receive(self, worker: int, msg: int | tuple[int, ...]) -> None:
        """A slot given back (int), or a new pass announced with the slots still lent (tuple)."""
        if isinstance(msg, int):
            self._free.add(msg)
            if self._next is not None:
                self._next.add(msg)
        else:
            self._next = set(range(len(self.buffers[worker]))) - set(msg)

    def new_run(self) -> None:
        """Announce a pass to persistent workers (main side, before it starts): see the class docstring."""
        for w, conn in enumerate(self.give_back):
            conn.send(tuple(s for ww, s in self.lent if ww == w))

    def lend(self, worker: int, slot: int, n: int) -> dict[str, torch.Tensor]:
        """The batch in a slot as views; the slot stays out until :meth:`reclaim` finds it unreferenced."""
        self.lent.append((worker, slot))
        return {k: v[:n] for k, v in self.buffers[worker][slot].items()}

    def held(self, worker: int) -> int:
        """Slots of ``worker`` lent and not yet reclaimed."""
        return sum(1 for w, _ in self.lent if w == worker)

    def reclaim(self) -> None:
        """Give back every lent slot that no tensor refers to any more."""
        keep = []
        for w, s in self.lent:
            if _storage_refs(self.storages[w][s]._cdata) <= self.idle_refs:
                self.give_back[w].send(s)
            else:
                keep.append((w, s))
        self.lent = keep

    def copy_out(self, worker: int, slot: int, n: int, pin: bool) -> dict[str, torch.Tensor]:
        """The batch in a slot copied into new tensors (pinned if asked); the slot goes back at once."""
        out = {}
        for k, v in self.buffers[worker][slot].items():
            out[k] = torch.empty((n, *v.shape[1:]), dtype=v.dtype, pin_memory=pin)
            out[k].copy_(v[:n])
        self.give_back[worker].send(slot)
        return out


def _carve(dataset: CacheDataset, batch_size: int) -> dict[str, torch.Tensor]:
    """One batch buffer (a tensor per array) carved from one shared-memory block (one fd)."""
    offsets, total = {}, 0
    for name in dataset.arrays:
        offsets[name] = total
        total += -(-batch_size * dataset._row_nbytes[name] // 64) * 64  # 64-byte aligned
    storage = torch.UntypedStorage._new_shared(max(total, 1))
    out = {}
    for name, off in offsets.items():
        dt = dataset._torch_dtype[name]
        out[name] = torch.empty(0, dtype=dt).set_(storage, off // torch.empty(0, dtype=dt).element_size(),
                                                  (batch_size, *dataset.specs[name].row_shape))
    return out


class _LoaderView(Dataset[dict[str, torch.Tensor]]):
    """What CacheLoader hands to DataLoader: the dataset, plus the worker side of the slots."""

    def __init__(self, dataset: CacheDataset):
        self.dataset = dataset
        self.slots: _Slots | None = None
        self._run: int | None = None  # worker side: the pass of the last batch

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.dataset[index]

    def __getitems__(self, indices: Sequence[int]) -> Any:
        info = get_worker_info()
        run = getattr(indices, "run", None)
        if info is not None and run != self._run:  # a persistent worker's next pass: its stats start over
            self._run, self.dataset.stats = run, ReadStats()
        slots = self.slots
        if slots is None or info is None or len(indices) > slots.batch_size:
            return self.dataset.__getitems__(indices)
        n = len(indices)
        slot = slots.take(info.id, timeout=0.25, run=run)
        if slot is None:
            return _Delivery(info.id, None, n, self.dataset.fetch(indices), copy.copy(self.dataset.stats))
        buf = slots.buffers[info.id][slot]
        self.dataset.fetch(indices, {k: v[:n] for k, v in buf.items()})
        return _Delivery(info.id, slot, n, None, copy.copy(self.dataset.stats))


class CacheLoader(DataLoader):
    """A torch ``DataLoader`` over a :class:`CacheDataset` with :class:`~cachekit.sampler.CacheSampler`,
    :func:`collate`, reused shared-memory batch slots, and exact mid-epoch resume.

    ``state_dict()`` records the batches delivered so far in the current epoch; a loader built the
    same way (same cache, arguments and world size, in any process) and given ``load_state_dict``
    yields exactly the remaining batches of that epoch, bit for bit. Other keyword arguments go to
    ``DataLoader`` (``pin_memory``, ``prefetch_factor``, ...). Workers are persistent by default
    (``persistent_workers=False`` starts new ones every epoch): they keep their readers, connections
    and receive buffers from epoch to epoch. With workers and the default collate, batches travel
    through ``slots`` reused shared-memory buffers per worker (default ``prefetch_factor + 3``;
    ``slots=0``: torch's usual transport); see the module docstring. ``loader.dataset`` is a thin
    view whose ``.dataset`` is yours (also at ``loader.cache_dataset``).
    """

    def __init__(
        self, dataset: CacheDataset, batch_size: int, *, seed: int = 0, shuffle: bool = True, window_shards: int = 4,
        num_workers: int = 0, world_size: int | None = None, rank: int | None = None, drop_last: bool = False,
        drop_last_batch: bool = False, slots: int | None = None, **kwargs: Any,
    ):
        sampler = CacheSampler(dataset, batch_size, seed=seed, shuffle=shuffle, window_shards=window_shards,
                               num_workers=num_workers, world_size=world_size, rank=rank, drop_last=drop_last,
                               drop_last_batch=drop_last_batch)
        self._use_slots = num_workers > 0 and kwargs.get("collate_fn") in (None, collate) and slots != 0
        self._pin = bool(kwargs.pop("pin_memory", False)) if self._use_slots else False
        self._n_slots = slots or (kwargs.get("prefetch_factor") or 2) + 3
        kwargs.setdefault("collate_fn", collate)
        kwargs.setdefault("persistent_workers", num_workers > 0)
        super().__init__(_LoaderView(dataset), batch_sampler=sampler, num_workers=num_workers, **kwargs)
        self._slots: _Slots | None = None  # kept from pass to pass with persistent workers
        self.cache_dataset = dataset
        self._delivered = 0
        self._iter_epoch: int | None = None
        self._worker_stats: dict[int, ReadStats] = {}

    @property
    def cache_sampler(self) -> CacheSampler:
        """The batch sampler (its ``plan()`` shows the epoch's batches)."""
        return self.batch_sampler  # type: ignore[return-value]

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch of the next iteration (call it before each epoch, as with DistributedSampler)."""
        self.cache_sampler.set_epoch(epoch)

    def __iter__(self) -> Iterator[Any]:  # type: ignore[override]
        s = self.cache_sampler
        view: _LoaderView = self.dataset  # type: ignore[assignment]
        self._iter_epoch, self._delivered = s.epoch, s.resume_offset
        self._worker_stats = {}
        slots = self._slots
        if slots is None and self._use_slots:
            slots = _Slots(self.cache_dataset, s.batch_size, self.num_workers, self._n_slots)
        if slots is not None and self.persistent_workers:
            self._slots = slots
            slots.new_run()  # (before the workers see the pass's first batch)
        view.slots = slots
        lend = slots is not None and _storage_refs is not None and not self._pin
        it = super().__iter__()
        try:
            while True:
                if lend:
                    slots.reclaim()  # type: ignore[union-attr]
                try:
                    got = next(it)
                except StopIteration:
                    return
                if isinstance(got, _Delivery):
                    self._worker_stats[got.worker] = got.stats
                    if got.slot is None:
                        got = {k: v.pin_memory() if self._pin else v for k, v in (got.tensors or {}).items()}
                    elif lend and slots.held(got.worker) < 2:  # type: ignore[union-attr]
                        # A trainer holds the batch it works on (and the one before, until its loop
                        # variable moves on); holding more, it keeps batches: copy those out, so
                        # the worker never waits for a slot.
                        got = slots.lend(got.worker, got.slot, got.n)  # type: ignore[union-attr]
                    else:
                        got = slots.copy_out(got.worker, got.slot, got.n, self._pin)  # type: ignore[union-attr]
                self._delivered += 1
                yield got
                del got  # the trainer's reference is the only one left, so reclaim() can see it go
        finally:
            view.slots = None

    def read_stats(self) -> ReadStats:
        """What the current (or last) iteration's workers decoded and delivered, summed (in-process
        reads with ``num_workers=0``: the dataset's own counts)."""
        total = ReadStats() if self._worker_stats else copy.copy(self.cache_dataset.stats)
        for st in self._worker_stats.values():
            total = total.add(st)
        return total

    def state_dict(self) -> dict[str, Any]:
        """The position after the batches delivered so far in the current epoch (JSON-serialisable)."""
        s = self.cache_sampler
        return s.state_dict(self._delivered if self._iter_epoch == s.epoch else s.resume_offset)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from ``state`` (see :meth:`CacheSampler.load_state_dict` for the checks)."""
        self.cache_sampler.load_state_dict(state)
        self._iter_epoch = None
