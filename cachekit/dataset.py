"""A torch Dataset over a cache: selected arrays, batched reads, shuffled epochs, exact resume.

    from cachekit import CacheDataset, CacheLoader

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

Loading. :class:`~cachekit.loader.CacheLoader` (``cachekit/loader.py``) is the DataLoader that sets
the sampler up, moves batches through reused shared-memory slots and keeps its workers from epoch
to epoch. It builds on this module; this module does not know it (``from cachekit.dataset import
CacheLoader`` still works, with a DeprecationWarning: import it from ``cachekit``).
"""

from __future__ import annotations

import copy
import importlib
import math
import os
import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import xxhash
from torch.utils.data import Dataset, default_collate, get_worker_info

from . import dtypes
from .compat import new_shared_storage
from .errors import ChecksumError, ConfigError, UnknownArrayError
from .reader import CacheReader, row_indices
from .sampler import TAG_SUBSET, PlannedBatch, SamplingLayout, permutation

__all__ = ["CacheDataset", "ReadStats", "RowBatch", "collate"]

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
    collated dict (no copy); anything else goes to torch's ``default_collate``.
    (:class:`~cachekit.loader.CacheLoader` uses it through its own collate, which also passes its
    workers' deliveries through.)"""
    if isinstance(batch, RowBatch):
        return batch.collated
    return default_collate(batch)


def _select(reader: CacheReader, arrays: Iterable[str] | str | None) -> list[str]:
    if arrays is None:
        return reader.array_names
    if isinstance(arrays, str):
        arrays = [arrays]
    out: list[str] = []
    for a in arrays:
        if not isinstance(a, str):
            raise ConfigError(f"arrays are selected by name or role (strings), got {a!r} ({type(a).__name__})")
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
    storage = new_shared_storage(nbytes)
    return torch.empty(0, dtype=dtype).set_(storage, 0, shape)  # type: ignore[call-overload]  # stride: contiguous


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
        self,
        location: str | os.PathLike[str],
        arrays: Iterable[str] | str | None = None,
        *,
        rows: Sequence[int] | np.ndarray | None = None,
        verify: bool = True,
        storage_options: dict[str, Any] | None = None,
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
        self._row_nbytes = {
            n: math.prod(s.row_shape) * dtypes.numpy_dtype(s.dtype).itemsize for n, s in self.specs.items()
        }
        self._torch_dtype = {
            n: dtypes.to_torch(np.empty(0, dtypes.numpy_dtype(s.dtype))).dtype for n, s in self.specs.items()
        }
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
                raise ChecksumError(
                    f"{self.location} changed since this dataset was created (another cache fingerprint)",
                    expected=self.fingerprint,
                    actual=r.fingerprint,
                )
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
        """Cache row of each dataset position (negative positions count from the end, as in a list)."""
        pos = row_indices(positions, len(self), "dataset", negative=True)
        return pos if self.row_index is None else self.row_index[pos]

    def sampling_layout(self) -> SamplingLayout:
        """What :class:`~cachekit.sampler.CacheSampler` needs: the shard of each position, shard sizes, identity."""
        S, N = self.shard_rows, self.cache_rows
        rows = np.arange(N, dtype=np.int64) if self.row_index is None else self.row_index
        sizes = np.minimum(S, N - np.arange(self.num_shards, dtype=np.int64) * S)
        selection = (
            "all" if self.row_index is None else xxhash.xxh3_128_hexdigest(self.row_index.astype("<i8").tobytes())
        )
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
        if not isinstance(index, int | np.integer) or isinstance(index, bool | np.bool_):
            raise TypeError(f"CacheDataset indices are integers, got {type(index).__name__}")
        return {k: v[0] for k, v in self.fetch([index]).items()}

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
        hold, need = (hint.hold, hint.need) if hint is not None else (frozenset(), {})
        S = self.shard_rows
        shard = rows // S
        direct: list[np.ndarray] = []
        if window is not None:  # remote stores start downloading the window's coming whole shards now
            reader.prefetch(
                [s for s in hold if s not in window and self._window_rows(s, need.get(s)) is None],
                self.arrays,
            )
        for s in np.unique(shard).tolist():
            sel = np.flatnonzero(shard == s)
            if window is None or (s not in window and s not in hold):
                direct.append(sel)
                continue
            if s not in window:
                window[s] = self._read_for_window(s, need.get(s))
            have, data = window[s]
            local = rows[sel] - s * S if have is None else np.searchsorted(have, rows[sel])
            for name in self.arrays:
                _gather(views[name], sel, _bits(data[name]), local)
        if window is not None:
            held = sum(self._window_nbytes(w) for w in self._windows.values())
            self.stats.peak_window_bytes = max(self.stats.peak_window_bytes, held)
            for s in [s for s in window if s not in hold]:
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

    def _read_for_window(
        self, shard: int, need: Sequence[int] | None
    ) -> tuple[np.ndarray | None, dict[str, np.ndarray]]:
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


def __getattr__(name: str) -> Any:
    """The old import path ``from cachekit.dataset import CacheLoader``, kept working: the loader
    lives in :mod:`cachekit.loader` (which builds on this module), so it is looked up by name, on
    first use, and never imported by this module's code."""
    if name == "CacheLoader":
        warnings.warn("import CacheLoader from cachekit (or cachekit.loader), not cachekit.dataset",
                      DeprecationWarning, stacklevel=2)
        return importlib.import_module("cachekit.loader").CacheLoader
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
