"""``CacheLoader``: the DataLoader for a :class:`~cachekit.dataset.CacheDataset`.

    from cachekit import CacheDataset, CacheLoader

    loader = CacheLoader(ds, batch_size=32, seed=0, num_workers=4)       # rank/world from torch.distributed

It builds the :class:`~cachekit.sampler.CacheSampler` (shuffle, ranks, workers, exact resume) and
moves batches from the workers to the trainer.

Transport. A DataLoader worker normally returns each batch in freshly allocated shared memory, and
first-touch page faults on it cost more than reading the rows (docs/performance.md, "Shuffled
epochs"); copying it once more in the main process would cost as much again. ``CacheLoader`` instead gives
each worker a few shared-memory batch slots that it reuses. A worker fills a slot the main process
has given back and returns a small ``_Delivery``; the main process lends the slot's tensors to the
trainer as they are (no copy) and gives the slot back through the worker's pipe only once torch
counts no tensor, view or numpy array referring to it any more. A slot is therefore never rewritten
while anything can still read it. A trainer that keeps more than a couple of batches gets the
further ones copied out (so workers never run out of slots), ``pin_memory=True`` copies into pinned
memory, and a worker that finds no free slot returns ordinary shared-memory tensors. The count of
references comes from torch's private API, through :func:`cachekit.compat.storage_use_count`.

Workers. ``CacheLoader`` keeps its workers from epoch to epoch (``persistent_workers``), with their
readers, keep-alive connections, receive buffers and slots. New processes would get all of it anew
each epoch, in memory the kernel must first zero, which over HTTP costs the workers CPU per byte
(docs/performance.md, "Remote client").

Errors. With cachekit's collate (the default, or :func:`~cachekit.dataset.collate`), a cachekit error in a
worker (a damaged shard's :class:`~cachekit.errors.ChecksumError`, a server that went away) reaches
the trainer as itself, with its attributes (``shard``, ``row``, ...) and its one-line message;
torch would re-raise a new exception of the same type from the worker's traceback text (which is
what a collate_fn of your own gets). Before raising, the loader shuts its workers down
(:func:`cachekit.compat.shutdown_workers`): left to torch's garbage collection, the teardown of the
iterator takes seconds per worker (docs/performance.md, "Remote client", "Found while measuring").
A persistent loader starts new workers at its next iteration.
"""

from __future__ import annotations

import copy
import os
import time
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch.utils.data import DataLoader, Dataset, get_worker_info

from .compat import drop_persistent_iterator, new_shared_storage, shutdown_workers, storage_use_count
from .dataset import CacheDataset, ReadStats
from .dataset import collate as dataset_collate
from .errors import CachekitError
from .sampler import CacheSampler
from .workers import WorkerInit

__all__ = ["CacheLoader"]


@dataclass
class _Delivery:
    """What a worker returns through the DataLoader: a filled slot (or tensors) and its ReadStats, or
    the cachekit error its read raised (pickled whole: torch would re-raise only its message)."""

    worker: int
    slot: int | None
    n: int
    tensors: dict[str, torch.Tensor] | None
    stats: ReadStats
    error: CachekitError | None = None


def _collate(batch: Any) -> Any:
    """The loader's collate: a worker's :class:`_Delivery` passes through (the main process unpacks
    it); anything else as :func:`cachekit.dataset.collate`."""
    if isinstance(batch, _Delivery):
        return batch
    return dataset_collate(batch)


class _Slots:
    """Per worker: reusable batch buffers in shared memory, and a pipe that gives freed ones back.

    Worker side: :meth:`take` a slot the main process has given back (all are free at first).
    Main side: :meth:`lend` a filled slot to the trainer as views (no copy) and :meth:`reclaim` it
    once no tensor refers to it any more, or :meth:`copy_out` it and give it back at once.
    Which slots the trainer may still hold is also kept in a shared ``lent`` mask (workers × slots,
    written by the main process only). A worker process's first batch, and the first batch of each
    pass of a persistent worker, take every slot the mask does not mark as free: that recovers the
    slots of batches torch discarded when the last pass was cut short, and a worker started anew
    (after an error) never reuses a slot behind a batch the trainer still holds. Nothing is sent
    per pass, so a worker that gets no batch for many passes has nothing piling up in its pipe.
    """

    def __init__(self, dataset: CacheDataset, batch_size: int, workers: int, slots: int):
        import multiprocessing as mp

        self.buffers = [[_carve(dataset, batch_size) for _ in range(slots)] for _ in range(workers)]
        self.storages = [[next(iter(b.values())).untyped_storage() for b in w] for w in self.buffers]
        self.idle_refs = storage_use_count(self.storages[0][0])  # torch's count: tensors and views of it
        pipes = [mp.Pipe(duplex=False) for _ in range(workers)]
        self.freed = [r for r, _ in pipes]      # read by worker w
        self.give_back = [w for _, w in pipes]  # written by the main process
        self.batch_size = batch_size
        self.lent: list[tuple[int, int]] = []   # main side: slots the trainer may still hold
        self.lent_mask = torch.zeros((workers, slots), dtype=torch.bool).share_memory_()  # the same, shared
        self._free: set[int] = set()            # worker side: free slots
        self._run: int | None = None            # worker side: the pass of the last batch
        self._pid: int | None = None

    def take(self, worker: int, timeout: float, run: int | None = None) -> int | None:
        """A free slot of ``worker`` for a batch of pass ``run`` (called in the worker), or None when
        none came back in time."""
        conn = self.freed[worker]
        while conn.poll(0):
            self._free.add(conn.recv())
        if self._pid != os.getpid() or run != self._run:  # a new process, or a new pass: see the class docstring
            self._pid, self._run = os.getpid(), run
            self._free = {s for s, lent in enumerate(self.lent_mask[worker].tolist()) if not lent}
        deadline = time.monotonic() + timeout
        while not self._free and conn.poll(max(0.0, deadline - time.monotonic())):
            self._free.add(conn.recv())
        return self._free.pop() if self._free else None

    def untake(self, slot: int) -> None:
        """Give back a slot this worker took but did not fill (its read failed)."""
        self._free.add(slot)

    def lend(self, worker: int, slot: int, n: int) -> dict[str, torch.Tensor]:
        """The batch in a slot as views; the slot stays out until :meth:`reclaim` finds it unreferenced."""
        self.lent.append((worker, slot))
        self.lent_mask[worker, slot] = True
        return {k: v[:n] for k, v in self.buffers[worker][slot].items()}

    def held(self, worker: int) -> int:
        """Slots of ``worker`` lent and not yet reclaimed."""
        return sum(1 for w, _ in self.lent if w == worker)

    def reclaim(self) -> None:
        """Give back every lent slot that no tensor refers to any more."""
        keep = []
        for w, s in self.lent:
            if storage_use_count(self.storages[w][s]) <= self.idle_refs:
                self.lent_mask[w, s] = False  # (before the slot is sent: a worker reading the mask may take it)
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
    storage = new_shared_storage(max(total, 1))
    out = {}
    for name, off in offsets.items():
        dt = dataset._torch_dtype[name]
        out[name] = torch.empty(0, dtype=dt).set_(  # type: ignore[call-overload]  # stride: contiguous
            storage, off // torch.empty(0, dtype=dt).element_size(), (batch_size, *dataset.specs[name].row_shape)
        )
    return out


class _LoaderView(Dataset[dict[str, torch.Tensor]]):
    """What CacheLoader hands to DataLoader: the dataset, plus the worker side of the slots."""

    def __init__(self, dataset: CacheDataset):
        self.dataset = dataset
        self.slots: _Slots | None = None
        self.deliver_errors = False  # the loader's collate is cachekit's, which passes a _Delivery through
        self._run: int | None = None  # worker side: the pass of the last batch

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.dataset[index]

    def __getitems__(self, indices: Sequence[int]) -> Any:
        info = get_worker_info()
        if info is None or not self.deliver_errors:
            return self._items(info, indices)
        try:
            return self._items(info, indices)
        except CachekitError as e:  # to the main process whole, with its attributes (shard, row, ...)
            return _Delivery(info.id, None, 0, None, copy.copy(self.dataset.stats), error=e)

    def _items(self, info: Any, indices: Sequence[int]) -> Any:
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
        try:
            self.dataset.fetch(indices, {k: v[:n] for k, v in buf.items()})
        except BaseException:
            slots.untake(slot)
            raise
        return _Delivery(info.id, slot, n, None, copy.copy(self.dataset.stats))


class CacheLoader(DataLoader):
    """A torch ``DataLoader`` over a :class:`CacheDataset` with :class:`~cachekit.sampler.CacheSampler`,
    cachekit's collate, reused shared-memory batch slots, and exact mid-epoch resume.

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
        if kwargs.get("collate_fn") in (None, dataset_collate, _collate):
            kwargs["collate_fn"] = _collate  # cachekit's collate, and the worker side's deliveries
        self._use_slots = num_workers > 0 and kwargs["collate_fn"] is _collate and slots != 0
        self._pin = bool(kwargs.pop("pin_memory", False)) if self._use_slots else False
        if self._pin and not torch.accelerator.is_available():  # as torch's DataLoader: warn, do not pin
            warnings.warn("pin_memory=True, but no accelerator is available: batches are not pinned", stacklevel=2)
            self._pin = False
        self._n_slots = slots or (kwargs.get("prefetch_factor") or 2) + 3
        kwargs.setdefault("persistent_workers", num_workers > 0)
        if num_workers > 0:  # workers exit when this process dies, even by SIGKILL (cachekit.workers); a
            # polling watch, not the kernel's parent-death signal: any thread may start persistent workers
            kwargs["worker_init_fn"] = WorkerInit(kwargs.get("worker_init_fn"), kernel=False)
        super().__init__(_LoaderView(dataset), batch_sampler=sampler, num_workers=num_workers, **kwargs)
        self.dataset.deliver_errors = self.collate_fn is _collate  # type: ignore[attr-defined]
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
        view.slots = slots
        lend = slots is not None and not self._pin
        it = super().__iter__()
        try:
            while True:
                if lend:
                    slots.reclaim()  # type: ignore[union-attr]
                try:
                    got = next(it)
                except StopIteration:
                    return
                except Exception:
                    self._shut_down(it)
                    raise
                if isinstance(got, _Delivery):
                    if got.error is not None:
                        self._shut_down(it)
                        raise got.error
                    self._worker_stats[got.worker] = got.stats
                    slot = got.slot
                    if slot is None:
                        got = {k: v.pin_memory() if self._pin else v for k, v in (got.tensors or {}).items()}
                    elif lend and slots.held(got.worker) < 2:  # type: ignore[union-attr]
                        # A trainer holds the batch it works on (and the one before, until its loop
                        # variable moves on); holding more, it keeps batches: copy those out, so
                        # the worker never waits for a slot.
                        got = slots.lend(got.worker, slot, got.n)  # type: ignore[union-attr]
                    else:
                        got = slots.copy_out(got.worker, slot, got.n, self._pin)  # type: ignore[union-attr]
                self._delivered += 1
                yield got
                del got  # the trainer's reference is the only one left, so reclaim() can see it go
        finally:
            view.slots = None

    def _shut_down(self, it: Any) -> None:
        """Stop the workers of iterator ``it`` now, after one of them raised (see the module docstring);
        a persistent loader starts new ones at its next iteration."""
        shutdown_workers(it)
        if self.persistent_workers:
            drop_persistent_iterator(self)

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
