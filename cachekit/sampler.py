"""Deterministic, chunk-aware shuffled epochs over a cache: the batch sampler behind ``CacheDataset``.

    sampler = CacheSampler(dataset, batch_size=32, seed=0, num_workers=2)   # rank/world from torch.distributed
    loader = DataLoader(dataset, batch_sampler=sampler, num_workers=2, collate_fn=collate)
    sampler.set_epoch(epoch)
    state = sampler.state_dict(batches_consumed=k)   # or CacheLoader.state_dict(), which counts for you

An epoch's order is a pure function of (seed, epoch, world size, rank, workers, batch size, window,
the dataset's rows): the same inputs give the same batches on any machine and any numpy or torch
version (the random keys come from splitmix64 over counters here, not from a library generator).

The policy, step by step (``N`` rows, ``W`` ranks, ``nw`` DataLoader workers, batch ``B``):

1. **Shards are permuted** (random keys from ``(seed, epoch)``); their rows are laid end to end, each
   shard's rows in row order. Every rank computes the same sequence.
2. **Remainder across ranks**, as torch's ``DistributedSampler``: by default (``drop_last=False``) the
   sequence is padded to ``ceil(N / W) * W`` rows by repeating rows from its start; with
   ``drop_last=True`` it is cut to ``floor(N / W) * W`` (the dropped rows change every epoch).
3. **Rank ``r`` takes the ``r``-th contiguous block**: whole shards, except where a block boundary
   splits one shard between two ranks.
4. **Batches go to workers round-robin** (DataLoader's own dispatch: batch ``i`` to worker
   ``i % nw``). The rank's block is cut into ``nw`` contiguous *streams*, stream ``j`` holding
   exactly the rows of the batches worker ``j`` will fetch, so a worker reads only its own shards.
5. **Within a stream, rows are shuffled in a sliding window** of ``window_shards`` (``k``) shards
   (random keys from ``(seed, epoch, rank, stream)``): each shard's rows are spread uniformly over
   about ``k`` shards' worth of the stream, staggered so that ``k`` shards are open at any point and
   one opens as another closes (:func:`_sliding_window_order`). The stream is cut into batches of
   ``B`` rows in that order; each batch's indices are sorted (a batch is a set; sorted rows copy in
   runs).
6. The rank's batch ``i`` is batch ``i // nw`` of stream ``i % nw``. Every rank gets the same number
   of batches, ``ceil(rows_per_rank / B)`` (``floor`` with ``drop_last_batch=True``).

The union over ranks and workers is every row exactly once per epoch (plus the padding repeats).
Each batch carries hints (:class:`PlannedBatch`): which shards its stream uses again later, and, at
a shard's first batch, every position the stream will take from it. The dataset reads such a shard
once (whole, or only those rows' chunks where a stream or rank boundary gives it part of the shard)
and keeps it until its last batch; a shard used by one batch is read for that batch alone. A worker
therefore holds about ``k + 1`` shards of the selected arrays, reads one new shard every
``shard_rows`` rows or so (no burst at a window boundary), and decodes each chunk about once per
epoch. Each pass over a sampler numbers its batches with a new ``run``, so what a stream held in an
earlier pass (one cut short, say) is never used again. The hints only steer caching: the rows of a
batch never depend on them.

Resume: ``state_dict(batches_consumed=k)`` records the cache fingerprint, the row selection and
every setting above, plus (epoch, k); ``load_state_dict`` on a sampler built the same way makes its
next iteration yield batches ``k..`` of that epoch exactly, in any process. A state from another
cache, a cache changed since, another world size, worker count, seed, batch size or window raises
:class:`~cachekit.errors.ResumeMismatchError` naming every difference. All ranks consume the same
number of batches, so one rank's state restores every rank.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch.distributed as dist
from torch.utils.data import Sampler

from .errors import ConfigError, ResumeMismatchError

__all__ = [
    "STATE_KIND",
    "CacheSampler",
    "EpochPlan",
    "PlannedBatch",
    "SamplingLayout",
    "permutation",
    "plan_epoch",
    "random_keys",
    "shuffle_quality",
]

STATE_KIND = "cachekit.CacheSampler"
STATE_VERSION = 1

_MASK = (1 << 64) - 1
_GOLDEN = 0x9E3779B97F4A7C15
# Domain tags, so the shard permutation, the window shuffles and subsets never share a key stream.
TAG_SHARDS, TAG_WINDOWS, TAG_SUBSET = 1, 2, 3
_RUNS = itertools.count(1)  # passes over any sampler of this process (PlannedBatch.run; 0: none)


# -- deterministic randomness ---------------------------------------------------------------------


def _mix(z: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer on a uint64 array (wrapping arithmetic)."""
    z = z ^ (z >> np.uint64(30))
    z = z * np.uint64(0xBF58476D1CE4E5B9)
    z = z ^ (z >> np.uint64(27))
    z = z * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _base(words: Sequence[int]) -> int:
    h = 0
    for w in words:
        h = int(_mix(np.array([(h ^ (int(w) & _MASK)) + _GOLDEN & _MASK], dtype=np.uint64))[0])
    return h


def random_keys(n: int, *words: int) -> np.ndarray:
    """``n`` pseudo-random uint64 keys determined by ``words`` alone (splitmix64 over a counter).

    Sorting by them gives a uniform random permutation; the stream never changes across numpy or
    torch versions, which is what makes an epoch's order reproducible anywhere.
    """
    base = np.uint64(_base(words))
    with np.errstate(over="ignore"):
        return _mix(base + (np.arange(1, n + 1, dtype=np.uint64) * np.uint64(_GOLDEN)))


def permutation(n: int, *words: int) -> np.ndarray:
    """A uniform random permutation of ``range(n)`` determined by ``words``."""
    return np.argsort(random_keys(n, *words), kind="stable")


# -- what the sampler needs to know about a dataset -----------------------------------------------


@dataclass(frozen=True)
class SamplingLayout:
    """How a dataset's positions sit in the cache's shards (``CacheDataset.sampling_layout()``)."""

    shard_of: np.ndarray
    """Shard of each dataset position (int64, one per position)."""
    shard_sizes: np.ndarray
    """Rows of each shard of the cache (not only those the dataset selects)."""
    fingerprint: str
    """The cache fingerprint: a sampler state is only valid for the cache it was made on."""
    selection: str
    """A digest of the dataset's row selection ("all" for every row in order)."""


class _HasLayout(Protocol):
    def sampling_layout(self) -> SamplingLayout: ...


class PlannedBatch(list):  # a list, so DataLoader and default fetchers treat it as indices
    """The dataset positions of one batch, plus caching hints for the dataset.

    ``stream`` is the worker stream it belongs to; ``hold`` the shards that stream uses again after
    this batch (keep what was read of them); ``need`` maps each held shard whose first batch this is
    to every position the stream will take from it, so that one read covers them all (the whole
    shard, or just those rows' chunks where the stream has only part of it). ``run`` names the pass
    over the sampler that yielded it (unique within the process): what a stream held in another
    pass, e.g. one abandoned mid-epoch, is never used for this one. Plain lists of indices work too:
    they just get no caching.
    """

    def __init__(
        self,
        positions: Sequence[int],
        stream: int,
        hold: frozenset[int],
        need: dict[int, list[int]] | None = None,
        run: int = 0,
    ):
        super().__init__(positions)
        self.stream = stream
        self.hold = hold
        self.need = need or {}
        self.run = run

    def __reduce__(self) -> tuple[Any, ...]:
        return (PlannedBatch, (list(self), self.stream, self.hold, self.need, self.run))


@dataclass
class EpochPlan:
    """One rank's batches of one epoch."""

    batches: list[np.ndarray] = field(default_factory=list)
    """Dataset positions of every batch, in the order the rank consumes them (each sorted)."""
    streams: list[int] = field(default_factory=list)
    """The worker stream of each batch (``i % nw``)."""
    holds: list[frozenset[int]] = field(default_factory=list)
    """Per batch: shards its stream keeps after it (see :class:`PlannedBatch`)."""
    needs: list[dict[int, np.ndarray]] = field(default_factory=list)
    """Per batch: positions its stream will take from each held shard first used here."""
    padded: int = 0
    """Rows delivered twice this epoch (padding to a multiple of the world size), all ranks together."""
    dropped: int = 0
    """Rows no rank delivers this epoch (``drop_last``, ``drop_last_batch``), all ranks together."""

    def batch(self, i: int, run: int = 0) -> PlannedBatch:
        """Batch ``i`` with its hints, for the pass ``run`` (see :class:`PlannedBatch`)."""
        return PlannedBatch(self.batches[i].tolist(), self.streams[i], self.holds[i],
                            {s: p.tolist() for s, p in self.needs[i].items()}, run)


def rows_per_rank(n: int, world_size: int, drop_last: bool) -> int:
    """Rows each rank gets per epoch (DistributedSampler's rule)."""
    return n // world_size if drop_last else -(-n // world_size)


def batches_per_rank(n: int, world_size: int, batch_size: int, drop_last: bool, drop_last_batch: bool) -> int:
    """Batches each rank gets per epoch."""
    ns = rows_per_rank(n, world_size, drop_last)
    return ns // batch_size if drop_last_batch else -(-ns // batch_size)


def plan_epoch(
    layout: SamplingLayout, *, seed: int, epoch: int, batch_size: int, world_size: int = 1, rank: int = 0,
    num_workers: int = 0, window_shards: int = 4, shuffle: bool = True, drop_last: bool = False,
    drop_last_batch: bool = False,
) -> EpochPlan:
    """The batches of ``rank`` for ``epoch`` (see the module docstring for the policy)."""
    shard_of = np.asarray(layout.shard_of, dtype=np.int64)
    n = shard_of.size
    ns = rows_per_rank(n, world_size, drop_last)
    if ns == 0:
        if n:
            raise ConfigError(f"{n} rows cannot be split over {world_size} ranks with drop_last=True")
        return EpochPlan()
    # 1. shard order; positions of each shard in position order (stable sort by shard)
    present = np.unique(shard_of)
    shard_rank = np.empty(int(layout.shard_sizes.size), dtype=np.int64)
    order = permutation(present.size, seed, epoch, TAG_SHARDS) if shuffle else np.arange(present.size)
    shard_rank[present[order]] = np.arange(present.size)
    seq = np.argsort(shard_rank[shard_of], kind="stable")
    # 2. remainder across ranks (DistributedSampler: pad by repeating from the start, or drop the tail)
    total = ns * world_size
    padded = total - n if total > n else 0
    seq = np.concatenate([seq, np.resize(seq, padded)]) if padded else seq[:total]
    # 3. this rank's contiguous block
    block = seq[rank * ns:(rank + 1) * ns]
    nb = batches_per_rank(n, world_size, batch_size, drop_last, drop_last_batch)
    dropped = max(0, n - total) + world_size * (ns - min(ns, nb * batch_size))
    block = block[: min(ns, nb * batch_size)]
    sizes = np.full(nb, batch_size, dtype=np.int64)
    if nb:
        sizes[-1] = block.size - (nb - 1) * batch_size
    # 4. one contiguous stream per worker, holding exactly the rows of its round-robin batches
    nw = max(1, num_workers)
    stream_rows = [int(sizes[j::nw].sum()) for j in range(nw)]
    bounds = np.concatenate([[0], np.cumsum(stream_rows)])
    plan = EpochPlan(
        batches=[np.empty(0, np.int64)] * nb,
        streams=[i % nw for i in range(nb)],
        holds=[frozenset()] * nb,
        needs=[{} for _ in range(nb)],
        padded=padded,
        dropped=dropped,
    )
    for j in range(nw):
        rows = block[bounds[j]:bounds[j + 1]]
        ids = list(range(j, nb, nw))
        if not ids:
            continue
        # 5. shuffle within a sliding window of window_shards shard runs
        if shuffle and rows.size:
            rows = rows[
                _sliding_window_order(
                    shard_of[rows], window_shards, random_keys(rows.size, seed, epoch, TAG_WINDOWS, rank, j)
                )
            ]
        cuts = np.cumsum(sizes[ids])[:-1]
        parts = np.split(rows, cuts)
        for i, part in zip(ids, parts, strict=True):
            plan.batches[i] = np.sort(part)
        _hold_hints(plan, ids, parts, shard_of)
    return plan


def _sliding_window_order(shards: np.ndarray, k: int, keys: np.ndarray) -> np.ndarray:
    """The order of a stream's rows: each run ``j`` of one shard (of ``J``) is spread uniformly over
    the interval ``[a_j, b_j)`` of a virtual time axis, ``a_j = 0 if j < k else j``, ``b_j = min(j + k, J)``,
    and rows are sorted by their time.

    At any point exactly ``k`` runs are open (fewer only when ``J < k``, where it is a uniform
    shuffle of the stream), a new run opens as an old one closes, so a worker reads one shard at a
    time, every ``shard_rows`` rows or so, instead of a whole window at once; rows of a run land
    across about ``k`` shards' worth of the stream.
    """
    run = np.concatenate([[0], np.cumsum(shards[1:] != shards[:-1])])
    J = int(run[-1]) + 1
    a = np.where(run < k, 0, run).astype(np.float64)
    b = np.minimum(run + k, J).astype(np.float64)
    u = (keys >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))  # uniform in [0, 1), exact
    return np.argsort(a + (b - a) * u, kind="stable")


def _hold_hints(plan: EpochPlan, ids: list[int], parts: list[np.ndarray], shard_of: np.ndarray) -> None:
    """Mark, per batch of one stream, the shards to keep after it, and what to read of them first.

    A shard the stream uses in more than one batch is read once, at its first batch: every
    position the stream takes from it (``need``), which the dataset reads as the whole shard or, for
    the part of a shard at a stream's edge, as just the chunks of those rows; it is kept until its
    last batch. A shard used by one batch is read for that batch alone.
    """
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for t, part in enumerate(parts):
        for s in np.unique(shard_of[part]).tolist():
            first.setdefault(s, t)
            last[s] = t
    rows = np.unique(np.concatenate(parts)) if parts else np.empty(0, np.int64)
    sh = shard_of[rows]
    order = np.argsort(sh, kind="stable")
    rows, sh = rows[order], sh[order]
    cuts = np.flatnonzero(np.diff(sh)) + 1
    of_shard = (
        dict(zip(sh[np.concatenate([[0], cuts])].tolist(), np.split(rows, cuts), strict=True)) if rows.size else {}
    )
    holds: list[set[int]] = [set() for _ in ids]
    for s, t0 in first.items():
        t1 = last[s]
        if t1 > t0:
            for t in range(t0, t1):
                holds[t].add(s)
            plan.needs[ids[t0]][s] = of_shard[s]
    for i, h in zip(ids, holds, strict=True):
        plan.holds[i] = frozenset(h)


# -- the sampler ----------------------------------------------------------------------------------


class CacheSampler(Sampler[list[int]]):
    """A batch sampler: pass it as ``DataLoader(dataset, batch_sampler=sampler, num_workers=...)``.

    ``num_workers`` must be the DataLoader's (it shapes the order: one stream of shards per worker);
    ``world_size``/``rank`` default to torch.distributed's when it is initialized, else 1/0.
    See the module docstring for the policy and :meth:`state_dict` for exact resume.
    """

    def __init__(
        self, dataset: _HasLayout, batch_size: int, *, seed: int = 0, shuffle: bool = True, window_shards: int = 4,
        num_workers: int = 0, world_size: int | None = None, rank: int | None = None, drop_last: bool = False,
        drop_last_batch: bool = False,
    ):
        if world_size is None:
            world_size = dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1
        if rank is None:
            rank = dist.get_rank() if dist.is_available() and dist.is_initialized() else 0
        problems = []
        for name, v, lo in (
            ("batch_size", batch_size, 1),
            ("window_shards", window_shards, 1),
            ("num_workers", num_workers, 0),
            ("world_size", world_size, 1),
        ):
            if not isinstance(v, int) or isinstance(v, bool) or v < lo:
                problems.append(f"{name} must be an integer >= {lo}, got {v!r}")
        if isinstance(world_size, int) and isinstance(rank, int) and not 0 <= rank < world_size:
            problems.append(f"rank {rank} outside 0..{world_size - 1}")
        if not isinstance(seed, int) or isinstance(seed, bool):
            problems.append(f"seed must be an integer, got {seed!r}")
        if problems:
            raise ConfigError(problems)
        self.layout = dataset.sampling_layout()
        self.batch_size, self.seed, self.shuffle, self.window_shards = batch_size, seed, bool(shuffle), window_shards
        self.num_workers, self.world_size, self.rank = num_workers, world_size, rank
        self.drop_last, self.drop_last_batch = bool(drop_last), bool(drop_last_batch)
        self.epoch = 0
        self._start = 0  # batches of self.epoch to skip on the next iteration (set by load_state_dict)
        self._plan: tuple[int, EpochPlan] | None = None
        if self.rows and rows_per_rank(self.rows, world_size, self.drop_last) == 0:
            raise ConfigError(f"{self.rows} rows cannot be split over {world_size} ranks with drop_last=True")

    @property
    def rows(self) -> int:
        """Dataset rows (positions) the sampler draws from."""
        return int(self.layout.shard_of.size)

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch of the next iteration. A restored position is kept only for its own epoch."""
        if epoch != self.epoch:
            self._start = 0
        self.epoch = int(epoch)

    def plan(self, epoch: int | None = None) -> EpochPlan:
        """This rank's plan for ``epoch`` (default: the current one); the last plan is reused."""
        epoch = self.epoch if epoch is None else epoch
        if self._plan is None or self._plan[0] != epoch:
            self._plan = (epoch, plan_epoch(
                self.layout, seed=self.seed, epoch=epoch, batch_size=self.batch_size, world_size=self.world_size,
                rank=self.rank, num_workers=self.num_workers, window_shards=self.window_shards, shuffle=self.shuffle,
                drop_last=self.drop_last, drop_last_batch=self.drop_last_batch,
            ))
        return self._plan[1]

    def __len__(self) -> int:
        """Batches of this rank per epoch (the same on every rank)."""
        return batches_per_rank(self.rows, self.world_size, self.batch_size, self.drop_last, self.drop_last_batch)

    def __iter__(self) -> Iterator[PlannedBatch]:
        plan = self.plan()
        start, self._start = self._start, 0
        run = next(_RUNS)
        for i in range(start, len(plan.batches)):
            yield plan.batch(i, run)

    # -- exact resume -----------------------------------------------------------------------------

    def _config(self) -> dict[str, Any]:
        return {
            "fingerprint": self.layout.fingerprint,
            "rows": self.rows,
            "selection": self.layout.selection,
            "seed": self.seed,
            "shuffle": self.shuffle,
            "window_shards": self.window_shards,
            "batch_size": self.batch_size,
            "world_size": self.world_size,
            "num_workers": self.num_workers,
            "drop_last": self.drop_last,
            "drop_last_batch": self.drop_last_batch,
        }

    def state_dict(self, batches_consumed: int) -> dict[str, Any]:
        """The position after ``batches_consumed`` batches of the current epoch (JSON-serialisable).

        All ranks of a DDP run consume the same number of batches, so a state saved on any rank
        restores every rank (``rank`` is recorded for information only).
        """
        if not _is_int(batches_consumed) or not 0 <= batches_consumed <= len(self):
            raise ConfigError(
                f"batches_consumed {batches_consumed!r} is not an integer in 0..{len(self)} (batches per epoch)"
            )
        return {"kind": STATE_KIND, "version": STATE_VERSION, **self._config(), "rank": self.rank, "epoch": self.epoch,
                "batches_consumed": int(batches_consumed)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Continue from ``state``: the next iteration yields exactly the remaining batches of its epoch.

        Raises :class:`ResumeMismatchError` naming every field that differs from this sampler (another
        cache, a cache changed since the state was saved, another world size, seed, batch size, ...),
        and :class:`ConfigError` for something that is not a sampler state at all.
        """
        if not isinstance(state, dict) or state.get("kind") != STATE_KIND:
            raise ConfigError(
                f"not a {STATE_KIND} state (kind "
                f"{state.get('kind') if isinstance(state, dict) else type(state).__name__!r})"
            )
        if state.get("version") != STATE_VERSION:
            raise ConfigError(f"sampler state version {state.get('version')!r}, this cachekit reads {STATE_VERSION}")
        mine = self._config()
        missing = [k for k in [*mine, "epoch", "batches_consumed"] if k not in state]
        if missing:
            raise ConfigError([f"sampler state has no {k!r}" for k in missing])
        problems = []
        for k, v in mine.items():
            if state[k] != v:
                why = {
                    "fingerprint": " (another cache, or the cache changed since the state was saved)",
                    "selection": " (another row selection of the cache)",
                }.get(k, "")
                problems.append(f"{k}: state {state[k]!r}, sampler {v!r}{why}")
        if problems:
            raise ResumeMismatchError("sampler state does not match this sampler: " + "; ".join(problems))
        epoch, k = state["epoch"], state["batches_consumed"]
        if not _is_int(epoch) or not _is_int(k) or epoch < 0 or not 0 <= k <= len(self):
            raise ConfigError(
                f"sampler state has epoch {epoch!r}, batches_consumed {k!r} (0..{len(self)} batches per epoch)"
            )
        self.epoch, self._start = epoch, k

    @property
    def resume_offset(self) -> int:
        """Batches the next iteration skips (nonzero only after :meth:`load_state_dict`)."""
        return self._start


def _is_int(v: Any) -> bool:
    """An integer, and not a bool (``True`` is an ``int`` to Python, never a batch count)."""
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


# -- shuffle quality ------------------------------------------------------------------------------


def shuffle_quality(
    order: Sequence[int] | np.ndarray, batch_size: int | None = None, group_rows: int | None = None
) -> dict[str, float]:
    """How close a delivered row order is to a uniform shuffle (1.0 = as a uniform shuffle, 0 = none).

    ``order`` lists the rows in delivery order (a permutation of ``range(n)``).
    - ``displacement``: mean |delivered position - row| over rows, divided by its value for a uniform
      permutation, ``(n^2 - 1) / (3n)``. Measures global reach.
    - ``neighbour_separation``: mean |position(i) - position(i+1)| over originally adjacent rows,
      divided by the uniform value ``(n + 1) / 3``. Measures local mixing (a shard permutation alone
      scores ~0 here, a uniform shuffle ~1).
    - ``batch_groups`` (with ``batch_size`` and ``group_rows``): mean distinct groups of
      ``group_rows`` consecutive rows (e.g. episodes) per batch, divided by its uniform expectation.
    """
    order = np.asarray(order, dtype=np.int64)
    n = order.size
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n)
    out = {
        "displacement": float(np.abs(pos - np.arange(n)).mean() / ((n * n - 1) / (3 * n))) if n > 1 else 1.0,
        "neighbour_separation": float(np.abs(np.diff(pos)).mean() / ((n + 1) / 3)) if n > 1 else 1.0,
    }
    if batch_size and group_rows:
        groups = order // group_rows
        nb = n // batch_size
        distinct = (
            np.mean([np.unique(groups[b * batch_size : (b + 1) * batch_size]).size for b in range(nb)]) if nb else 0.0
        )
        g = -(-n // group_rows)
        # expected distinct groups in a uniform sample of batch_size rows without replacement (equal groups)
        p_absent = (
            math.exp(
                math.lgamma(n - group_rows + 1)
                + math.lgamma(n - batch_size + 1)
                - math.lgamma(n - group_rows - batch_size + 1)
                - math.lgamma(n + 1)
            )
            if n - group_rows >= batch_size
            else 0.0
        )
        out["batch_groups"] = float(distinct / (g * (1 - p_absent))) if nb else 1.0
    return out
