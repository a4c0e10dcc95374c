"""CacheDataset, CacheSampler and CacheLoader: rows, partitions, resume, URLs, memory, bad input.

Caches are real (written by CacheWriter through tests/_factories.py); DataLoader workers are real
processes. Every cache carries ``index/row`` = row number + 1, so a delivered batch names its rows.
The multi-process (torchrun) checks are in test_dataset_ddp.py.
"""

from __future__ import annotations

import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch
from torch.utils.data import DataLoader

from cachekit import CacheDataset, CacheLoader
from cachekit.dataset import RowBatch, collate
from cachekit.errors import ChecksumError, ConfigError, ResumeMismatchError, UnknownArrayError
from cachekit.sampler import CacheSampler, plan_epoch, shuffle_quality

from ._factories import BF16, random_arrays, write_cache

SHARD = 16

# DataLoader forks its workers while zarr's I/O thread runs in this process; zarr resets its event
# loop in the child (os.register_at_fork), so Python 3.12's warning about forking threads is moot.
pytestmark = pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")


def make_data(rows: int, seed: int = 0, big: int = 0) -> dict[str, np.ndarray]:
    """random_arrays plus ``index/row`` (row + 1); ``big`` adds a uint8 array of that many bytes a row."""
    rng = np.random.default_rng(seed)
    data = random_arrays(rng, rows)
    data["index/row"] = np.arange(1, rows + 1, dtype=np.int64)
    if big:
        data["inputs/big"] = rng.integers(0, 256, size=(rows, big), dtype=np.uint8)
    return data


def build(
    path: Path, rows: int, *, seed: int = 0, big: int = 0, shard_rows: int = SHARD
) -> tuple[str, dict[str, np.ndarray]]:
    data = make_data(rows, seed, big)
    chunks = {k: (shard_rows if k.startswith("index/") else 4) for k in data}
    write_cache(path, data, shard_rows=shard_rows, chunk_rows=chunks)
    return str(path), data


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, dict[str, np.ndarray]]:
    """203 rows (does not divide 2, 4 or 16), 13 shards of 16 rows."""
    return build(tmp_path_factory.mktemp("ds") / "c.zarr", 203)


def as_bits(t: torch.Tensor) -> np.ndarray:
    return t.view(torch.uint16).numpy() if t.dtype == torch.bfloat16 else t.numpy()


def source_bits(data: dict[str, np.ndarray], name: str, rows: np.ndarray) -> np.ndarray:
    a = data[name][rows]
    return a.view(np.uint16) if a.dtype == BF16 else a


def rows_of(batch: dict[str, torch.Tensor]) -> np.ndarray:
    return batch["index/row"].numpy() - 1


def check_batch(
    batch: dict[str, torch.Tensor], data: dict[str, np.ndarray], names: list[str] | None = None
) -> np.ndarray:
    rows = rows_of(batch)
    for name in names or list(data):
        assert np.array_equal(as_bits(batch[name]), source_bits(data, name, rows)), name
    return rows


def digest(batch: dict[str, torch.Tensor]) -> list[bytes]:
    return [as_bits(batch[k]).tobytes() for k in sorted(batch)]


# -- the dataset ----------------------------------------------------------------------------------


def test_rows_are_dicts_of_tensors_with_bf16(cache):
    path, data = cache
    ds = CacheDataset(path)
    assert len(ds) == 203 and ds.arrays == list(data)
    row = ds[57]
    assert row["teacher/hidden"].dtype == torch.bfloat16 and row["teacher/hidden"].shape == (4, 8)
    assert row["index/frame"].shape == () and row["inputs/mask"].dtype == torch.bool
    for name in data:
        assert np.array_equal(as_bits(row[name]), source_bits(data, name, np.array([57]))[0]), name
    with pytest.raises(IndexError):
        ds[203]


def test_getitems_returns_rows_and_a_collated_batch(cache):
    path, data = cache
    ds = CacheDataset(path)
    idx = [200, 3, 3, 77, 16, 15]
    batch = ds.__getitems__(idx)
    assert isinstance(batch, RowBatch) and len(batch) == 6
    assert list(rows_of(batch.collated)) == idx
    check_batch(batch.collated, data)
    assert np.array_equal(as_bits(batch[1]["teacher/hidden"]), as_bits(ds[3]["teacher/hidden"]))
    # torch's default_collate on the RowBatch and cachekit's collate give the same batch
    plain = next(iter(DataLoader(ds, batch_size=6, sampler=idx)))
    fast = next(iter(DataLoader(ds, batch_size=6, sampler=idx, collate_fn=collate)))
    assert digest(plain) == digest(fast) == digest(batch.collated)


def test_array_selection_by_name_and_role(cache):
    path, data = cache
    ds = CacheDataset(path, arrays=["inputs/", "targets/actions", "index"])
    assert ds.arrays == ["inputs/image", "inputs/mask", "targets/actions", "index/frame", "index/row"]
    assert set(ds[0]) == set(ds.arrays)
    assert ds.row_nbytes == sum(data[n][0].nbytes for n in ds.arrays)
    with pytest.raises(UnknownArrayError, match="no array 'teacher/states'"):
        CacheDataset(path, arrays=["teacher/states"])
    with pytest.raises(UnknownArrayError, match="no array 'hidden'"):
        CacheDataset(path, arrays="hidden")


def test_dataset_pickles_before_and_after_use(cache):
    path, data = cache
    ds = CacheDataset(path, arrays=["index/row"])
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._reader is None and int(clone[5]["index/row"]) == 6
    ds[1]  # opens a reader in this process
    again = pickle.loads(pickle.dumps(ds))
    assert again._reader is None and int(again[9]["index/row"]) == 10


def test_subset_is_reproducible_and_distinct(cache):
    path, _ = cache
    ds = CacheDataset(path, arrays=["index/row"])
    a, b, c = ds.subset(50, seed=7), ds.subset(50, seed=7), ds.subset(50, seed=8)
    assert np.array_equal(a.row_index, b.row_index) and not np.array_equal(a.row_index, c.row_index)
    assert len(a) == 50 and np.unique(a.row_index).size == 50 and np.all(np.diff(a.row_index) > 0)
    assert [int(a[i]["index/row"]) - 1 for i in range(50)] == a.row_index.tolist()
    nested = a.subset(10, seed=1)
    assert set(nested.row_index) <= set(a.row_index)
    explicit = CacheDataset(path, arrays=["index/row"], rows=[5, 9, 200])
    assert [int(explicit[i]["index/row"]) for i in range(3)] == [6, 10, 201]
    with pytest.raises(ConfigError):
        CacheDataset(path, rows=[0, 203])
    with pytest.raises(ConfigError):
        ds.subset(204)


# -- the sampler's policy (plans only, no reads) ---------------------------------------------------

# splitmix64.c (Vigna, https://prng.di.unimi.it/splitmix64.c) from state 1234567: its first five
# outputs as published (Rosetta Code's "Pseudo-random numbers/Splitmix64" task quotes the same five)
SPLITMIX64_1234567 = [6457827717110365317, 3203168211198807973, 9817491932198370423, 4593380528125082431,
                      16408922859458223821]


def splitmix64(state: int, n: int) -> list[int]:
    """The reference generator in plain Python integers: ``state += golden; return mix(state)``."""
    out, mask = [], (1 << 64) - 1
    for _ in range(n):
        state = (state + 0x9E3779B97F4A7C15) & mask
        z = ((state ^ (state >> 30)) * 0xBF58476D1CE4E5B9) & mask
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & mask
        out.append(z ^ (z >> 31))
    return out


def test_random_keys_are_splitmix64_known_answers():
    from cachekit.sampler import random_keys

    assert splitmix64(1234567, 5) == SPLITMIX64_1234567  # the reference is the published generator
    # one word w seeds the stream at splitmix64's first output from state w; keys k = 1..n follow it
    assert random_keys(5, 1234567).tolist() == splitmix64(SPLITMIX64_1234567[0], 5)
    assert random_keys(3, 0).tolist() == splitmix64(splitmix64(0, 1)[0], 3)
    assert splitmix64(0, 1) == [0xE220A8397B1DCDAF]  # splitmix64.c from state 0
    # more words chain: each is xored into the state and stepped once
    h = 0
    for w in (7, 2**64 - 1, 3):
        h = splitmix64(h ^ w, 1)[0]
    assert random_keys(4, 7, -1, 3).tolist() == splitmix64(h, 4)  # -1: words are taken mod 2**64


@pytest.mark.parametrize("rows", [192, 203, 7, 3])  # 3: fewer rows than ranks (world 4)
@pytest.mark.parametrize("world,workers", [(1, 0), (2, 2), (3, 1), (4, 3)])
@pytest.mark.parametrize("drop_last", [False, True])
def test_every_row_once_per_epoch(cache, rows, world, workers, drop_last):
    path, _ = cache
    ds = CacheDataset(path, arrays=["index/row"], rows=np.arange(rows))
    layout = ds.sampling_layout()
    if drop_last and rows < world:  # nothing to give every rank the same number of rows: refused, not an empty epoch
        with pytest.raises(ConfigError, match=f"^{rows} rows cannot be split over {world} ranks with drop_last=True$"):
            plan_epoch(
                layout, seed=3, epoch=1, batch_size=5, world_size=world, rank=0, num_workers=workers, drop_last=True
            )
        return
    plans = [plan_epoch(layout, seed=3, epoch=1, batch_size=5, world_size=world, rank=r, num_workers=workers,
                        window_shards=2, drop_last=drop_last) for r in range(world)]
    per_rank = [np.concatenate(p.batches) for p in plans]
    assert len({len(p.batches) for p in plans}) == 1, "every rank must take the same number of steps"
    ns = rows // world if drop_last else -(-rows // world)
    assert all(r.size == ns for r in per_rank)
    got = np.concatenate(per_rank)
    counts = np.bincount(got, minlength=rows)
    if drop_last:
        assert counts.max() == 1 and counts.sum() == ns * world
    else:
        assert counts.min() >= 1 and counts.sum() == ns * world  # every row, the remainder padded by repeats
        assert (counts > 1).sum() == ns * world - rows
    for p in plans:  # batches are sets (sorted) of batch_size rows, the last may be short
        assert all(np.all(np.diff(b) >= 0) for b in p.batches)
        assert all(b.size == 5 for b in p.batches[:-1])


def test_order_depends_on_seed_and_epoch_only(cache):
    path, _ = cache
    layout = CacheDataset(path, arrays=["index/row"]).sampling_layout()

    def order(seed, epoch):
        return np.concatenate(plan_epoch(layout, seed=seed, epoch=epoch, batch_size=8, num_workers=2).batches).tolist()

    assert order(0, 0) == order(0, 0)
    assert order(0, 0) != order(0, 1) and order(0, 0) != order(1, 0)
    assert sorted(order(5, 3)) == list(range(203))
    # the order is fixed by the algorithm, not by a library's random generator: a golden prefix
    assert order(0, 0)[:8] == GOLDEN_PREFIX


GOLDEN_PREFIX = [85, 93, 148, 150, 155, 169, 170, 171]


def test_shuffle_moves_shards_and_rows_within_windows(cache):
    path, _ = cache
    layout = CacheDataset(path, arrays=["index/row"]).sampling_layout()
    plan = plan_epoch(layout, seed=1, epoch=0, batch_size=8, num_workers=1, window_shards=2)
    order = np.concatenate(plan.batches)
    shards = order // SHARD
    # rows of one window (2 shards) stay together
    first = set(shards[: 2 * SHARD].tolist())
    assert len(first) <= 3
    q = shuffle_quality(order)
    assert q["displacement"] > 0.5 and 0 < q["neighbour_separation"] < 0.5
    unshuffled = np.concatenate(plan_epoch(layout, seed=1, epoch=0, batch_size=8, shuffle=False).batches)
    assert unshuffled.tolist() == list(range(203))


# -- real DataLoader workers ----------------------------------------------------------------------


def test_loader_two_ranks_two_workers_every_row_once_bitwise(cache):
    path, data = cache
    ds = CacheDataset(path)
    seen = []
    for rank in range(2):
        loader = CacheLoader(ds, 8, seed=4, num_workers=2, world_size=2, rank=rank)
        batches = list(loader)
        assert len(batches) == len(loader) == 13
        seen += [check_batch(b, data) for b in batches]
        stats = loader.read_stats()
        # ~51 rows a stream: the edges of streams cost whole chunks (16-row index chunks here); the
        # benchmark has amplification at real sizes
        assert 0.99 < stats.amplification <= 1.2
    counts = np.bincount(np.concatenate(seen), minlength=203)
    assert counts.min() == 1 and counts.sum() == 204  # 203 rows, one repeated to fill rank 1


def test_loader_without_slots_and_with_new_workers_each_epoch_agree(cache):
    path, _ = cache
    ds = CacheDataset(path, arrays=["index/row", "teacher/hidden"])
    ref = [digest(b) for b in CacheLoader(ds, 16, seed=2, num_workers=2)]
    assert [digest(b) for b in CacheLoader(ds, 16, seed=2, num_workers=2, slots=0)] == ref
    fresh = CacheLoader(ds, 16, seed=2, num_workers=2, persistent_workers=False)
    assert not fresh.persistent_workers and [digest(b) for b in fresh] == ref
    fresh.set_epoch(1)
    assert [digest(b) for b in fresh] != ref
    # the order is made for the number of workers (one stream of shards each): in-process reads of
    # the same plan give the same batches
    sampler = CacheSampler(ds, 16, seed=2, num_workers=2)
    assert [digest(ds.__getitems__(b).collated) for b in sampler] == ref


@pytest.mark.parametrize("persistent", [True, False])
def test_worker_error_stops_the_workers_at_once_and_the_loader_recovers(tmp_path, persistent):
    """A damaged shard: the ChecksumError names it, the loader's workers are gone by the time the
    trainer sees it (not left to garbage collection, which took torch 5 s per worker), and once the
    shard is repaired the same loader delivers a whole epoch again."""
    path, data = build(tmp_path / "c.zarr", 128)
    key = Path(path) / "teacher/hidden/c/7/0/0"  # the last shard of worker 1's stream (rows 112-127)
    intact = key.read_bytes()
    damaged = bytearray(intact)
    damaged[len(damaged) // 2] ^= 0x40
    key.write_bytes(bytes(damaged))
    loader = CacheLoader(CacheDataset(path), 8, seed=0, shuffle=False, window_shards=1, num_workers=2,
                         persistent_workers=persistent, slots=2)
    others = {p.pid for p in psutil.Process().children()}  # e.g. persistent workers of earlier tests' loaders
    workers: list[psutil.Process] = []
    caught, kept = None, None
    try:
        for batch in loader:
            workers = workers or [p for p in psutil.Process().children() if p.pid not in others]
            kept = batch  # the trainer still holds the last batch it got when the error comes
    except ChecksumError as e:  # (no ExceptionInfo kept: its traceback would hold the iterator's frames)
        caught = (e.array, e.shard, e.row, str(e))
    assert caught is not None and caught[:3] == ("teacher/hidden", 7, 120) and len(workers) >= 2
    assert caught[3].startswith("row does not match its digest: array teacher/hidden, shard 7, row 120 ")
    assert not [w for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE], workers
    assert kept is not None
    kept_bits = {k: as_bits(v).copy() for k, v in kept.items()}
    key.write_bytes(intact)
    loader.set_epoch(1)
    assert sorted(np.concatenate([rows_of(b) for b in loader]).tolist()) == list(range(128))
    # the new workers never refilled the slot behind the batch still held
    assert all(np.array_equal(as_bits(v), kept_bits[k]) for k, v in kept.items())
    check_batch(kept, data)


def test_worker_error_through_a_custom_collate_fn(tmp_path):
    """A collate_fn of the user's own: a worker's ChecksumError still arrives as a ChecksumError
    (torch's copy of it), never as an error of the collate function."""
    path, _ = build(tmp_path / "c.zarr", 64)
    key = Path(path) / "teacher/hidden/c/3/0/0"
    damaged = bytearray(key.read_bytes())
    damaged[len(damaged) // 2] ^= 0x40
    key.write_bytes(bytes(damaged))

    def mine(batch):
        return {**collate(batch), "step": torch.zeros(1)}

    for workers in (0, 2):
        loader = CacheLoader(CacheDataset(path), 8, seed=0, num_workers=workers, collate_fn=mine)
        with pytest.raises(ChecksumError, match="shard 3"):
            for batch in loader:
                assert "step" in batch


def test_pin_memory_gives_the_same_batches_every_epoch(cache):
    """pin_memory=True with the default persistent workers: the same batches as without, epoch after
    epoch; pinned where an accelerator exists, and on a CPU-only machine a warning (as torch's own
    DataLoader gives) instead of a failure."""
    path, _ = cache
    ref = CacheLoader(CacheDataset(path), 16, seed=4, num_workers=2)
    if torch.accelerator.is_available():
        pinned = CacheLoader(CacheDataset(path), 16, seed=4, num_workers=2, pin_memory=True)
    else:
        with pytest.warns(UserWarning, match="pin_memory=True, but no accelerator is available"):
            pinned = CacheLoader(CacheDataset(path), 16, seed=4, num_workers=2, pin_memory=True)
    for epoch in range(2):
        ref.set_epoch(epoch)
        pinned.set_epoch(epoch)
        batches = list(pinned)
        assert [digest(b) for b in batches] == [digest(b) for b in ref]
        assert all(t.is_pinned() == torch.accelerator.is_available() for b in batches for t in b.values())


def test_lent_batches_are_never_overwritten_while_referenced(cache):
    path, data = cache
    ds = CacheDataset(path)
    loader = CacheLoader(ds, 8, seed=6, num_workers=2)
    held, views = [], []
    for i, b in enumerate(loader):
        if i == 0:
            assert b["teacher/hidden"].is_shared()  # lent from a worker's slot, not copied
        if i % 3 == 0:
            held.append(b)  # a trainer that keeps whole batches
        else:
            # or parts of them
            views.append((rows_of(b).copy(), b["teacher/hidden"][1:3], b["inputs/image"].numpy()[:2]))
    for b in held:
        check_batch(b, data)
    for rows, hidden, image in views:
        assert np.array_equal(as_bits(hidden), source_bits(data, "teacher/hidden", rows[1:3]))
        assert np.array_equal(image, source_bits(data, "inputs/image", rows[:2]))
    rows = np.concatenate([rows_of(b) for b in held] + [v[0] for v in views])
    assert sorted(rows.tolist()) == list(range(203))


def test_persistent_workers_keep_their_slots_across_epochs_even_one_cut_short(cache):
    path, data = cache
    ds = CacheDataset(path)
    kw = dict(seed=5, num_workers=2, slots=4)
    loader = CacheLoader(ds, 8, **kw)
    assert loader.persistent_workers  # the default with workers
    it = iter(loader)
    kept = [next(it) for _ in range(3)][-1]  # the trainer still holds a lent batch from the cut epoch
    kept_rows = rows_of(kept).copy()
    it.close()  # epoch 0 cut short: torch discards the batches the workers had prefetched, slots and all
    pids = [w.pid for w in loader._iterator._workers]
    slot_of = {st.data_ptr(): (w, s) for w, sts in enumerate(loader._slots.storages) for s, st in enumerate(sts)}
    for epoch in (1, 2):
        ref = CacheLoader(CacheDataset(path), 8, persistent_workers=False, **kw)
        ref.set_epoch(epoch)
        want = [digest(b) for b in ref]
        loader.set_epoch(epoch)
        got, used, prev = [], [], None
        for b in loader:  # a trainer that holds the batch before, too
            got.append(digest(b))
            used.append(slot_of.get(b["teacher/hidden"].untyped_storage().data_ptr()))
            prev = b  # noqa: F841
        assert got == want
        # every batch lent from a slot, and each worker cycles through several: a slot torch
        # discarded with the cut epoch's batches is free again (else a worker has one, and waits)
        assert None not in used and all(len({s for w_, s in used if w_ == w}) >= 2 for w in (0, 1)), used
        assert [w.pid for w in loader._iterator._workers] == pids
        assert loader.read_stats().rows_delivered == 203  # this epoch's counts, not the workers' lifetime
    check_batch(kept, data)  # never overwritten while held
    assert np.array_equal(rows_of(kept), kept_rows)


def test_a_pass_cut_short_leaves_no_window_for_the_next(cache):
    path, _ = cache
    kw = dict(seed=1, num_workers=0, world_size=2, rank=0)  # a rank's edges take part of a shard
    ds = CacheDataset(path)
    loader = CacheLoader(ds, 8, **kw)
    for epoch, k in [(3, 10), (0, 4), (1, 7)]:
        loader.set_epoch(epoch)
        it = iter(loader)
        for _ in range(k):
            next(it)
        it.close()  # what the window held stays in the dataset (in-process reads)
        ref = CacheLoader(CacheDataset(path), 8, **kw)
        ref.set_epoch(epoch + 1)
        loader.set_epoch(epoch + 1)
        assert [digest(b) for b in loader] == [digest(b) for b in ref]


def test_plain_dataloader_with_the_batch_sampler(cache):
    path, data = cache
    ds = CacheDataset(path)
    sampler = CacheSampler(ds, 10, seed=1, num_workers=2)
    loader = DataLoader(ds, batch_sampler=sampler, num_workers=2, collate_fn=collate)
    rows = np.concatenate([check_batch(b, data) for b in loader])
    assert sorted(rows.tolist()) == list(range(203))
    assert np.concatenate(sampler.plan().batches).tolist() == rows.tolist()


# -- exact resume ---------------------------------------------------------------------------------


@pytest.mark.parametrize("workers,k", [(0, 0), (0, 1), (0, 6), (2, 5), (0, 13), (2, 12)])
def test_resume_after_k_batches_yields_the_rest_bitwise(cache, workers, k):
    path, _ = cache
    ds = CacheDataset(path)
    kw = dict(seed=9, num_workers=workers, world_size=2, rank=1, drop_last_batch=False)
    ref_loader = CacheLoader(ds, 8, **kw)
    ref_loader.set_epoch(3)
    ref = [digest(b) for b in ref_loader]
    first = CacheLoader(ds, 8, **kw)
    first.set_epoch(3)
    it = iter(first)
    for _ in range(k):
        next(it)
    state = json.loads(json.dumps(first.state_dict()))  # a checkpoint is JSON
    assert state["epoch"] == 3 and state["batches_consumed"] == k
    it.close()
    second = CacheLoader(CacheDataset(path), 8, **kw)  # a new loader, as in a new process
    second.load_state_dict(state)
    second.set_epoch(3)  # the trainer's loop sets the epoch again: the position is kept
    assert [digest(b) for b in second] == ref[k:]
    assert second.state_dict()["batches_consumed"] == len(ref)
    second.set_epoch(4)
    assert second.state_dict()["batches_consumed"] == 0 and len(list(second)) == len(ref)


def test_state_mismatches_are_named(cache, tmp_path):
    path, _ = cache
    ds = CacheDataset(path)
    state = CacheLoader(ds, 8, seed=1, world_size=2, rank=0).state_dict()
    with pytest.raises(ResumeMismatchError, match=r"world_size: state 2, sampler 4"):
        CacheLoader(ds, 8, seed=1, world_size=4, rank=0).load_state_dict(state)
    with pytest.raises(ResumeMismatchError, match=r"seed: state 1, sampler 2.*batch_size: state 8, sampler 4"):
        CacheLoader(ds, 4, seed=2, world_size=2, rank=0).load_state_dict(state)
    # a state saved on rank 0 restores rank 1 (all ranks consume the same number of batches)
    CacheLoader(ds, 8, seed=1, world_size=2, rank=1).load_state_dict(state)
    other_path, _ = build(tmp_path / "other.zarr", 203, seed=1)
    with pytest.raises(ResumeMismatchError, match="fingerprint.*another cache"):
        CacheLoader(CacheDataset(other_path), 8, seed=1, world_size=2, rank=0).load_state_dict(state)
    with pytest.raises(ResumeMismatchError, match="selection"):
        CacheLoader(ds.subset(100), 8, seed=1, world_size=2, rank=0).load_state_dict(
            CacheLoader(ds.subset(100, seed=5), 8, seed=1, world_size=2, rank=0).state_dict())
    with pytest.raises(ConfigError, match="not a cachekit.CacheSampler state"):
        CacheLoader(ds, 8).load_state_dict({"epoch": 1})
    with pytest.raises(ConfigError, match="batches_consumed"):
        CacheLoader(ds, 8, seed=1, world_size=2, rank=0).load_state_dict({**state, "batches_consumed": 99})


def test_cache_changed_since_state_or_dataset(tmp_path):
    path, _ = build(tmp_path / "c.zarr", 64)
    ds = CacheDataset(path)
    state = CacheLoader(ds, 8, seed=0).state_dict()
    shutil.rmtree(path)
    build(tmp_path / "c.zarr", 64, seed=5)  # rebuilt in place with other content
    with pytest.raises(ResumeMismatchError, match="fingerprint.*changed since the state was saved"):
        CacheLoader(CacheDataset(path), 8, seed=0).load_state_dict(state)
    with pytest.raises(ChecksumError, match="changed since this dataset was created"):
        ds[0]  # the old dataset's first read in this process: never rows of another cache
    with pytest.raises(ChecksumError, match="changed since this dataset was created"):
        list(CacheLoader(ds, 8, num_workers=1))


# -- other locations ------------------------------------------------------------------------------


def test_fsspec_file_url(cache):
    path, data = cache
    ds = CacheDataset(Path(path).resolve().as_uri())
    assert ds.location.startswith("file://")
    rows = np.concatenate([check_batch(b, data) for b in CacheLoader(ds, 16, seed=0, num_workers=2)])
    assert sorted(rows.tolist()) == list(range(203))


def test_s3_via_local_moto_server(cache):
    pytest.importorskip("s3fs", reason="s3fs is not installed (s3:// needs it)")
    boto3 = pytest.importorskip("boto3")
    from moto.server import ThreadedMotoServer

    path, data = cache
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    try:
        host, port = server.get_host_and_port()
        url = f"http://{host}:{port}"
        creds = {"aws_access_key_id": "test", "aws_secret_access_key": "test", "region_name": "us-east-1"}
        s3 = boto3.client("s3", endpoint_url=url, **creds)
        s3.create_bucket(Bucket="caches")
        for f in Path(path).rglob("*"):
            if f.is_file():
                s3.upload_file(str(f), "caches", f"c.zarr/{f.relative_to(path).as_posix()}")
        opts = {"endpoint_url": url, "key": "test", "secret": "test", "client_kwargs": {"region_name": "us-east-1"}}
        ds = CacheDataset("s3://caches/c.zarr", storage_options=opts)
        rows = np.concatenate([check_batch(b, data) for b in CacheLoader(ds, 16, seed=0, num_workers=2)])
        assert sorted(rows.tolist()) == list(range(203))
    finally:
        server.stop()


# -- memory ---------------------------------------------------------------------------------------


@pytest.mark.timing
def test_memory_stays_bounded_on_a_cache_larger_than_the_window(tmp_path):
    psutil = pytest.importorskip("psutil")
    row = 96 * 1024
    path, _ = build(tmp_path / "big.zarr", 64 * SHARD, big=row)  # 1024 rows, ~100 MB
    ds = CacheDataset(path, arrays=["inputs/big", "index/row"])
    shard_bytes = SHARD * ds.row_nbytes
    loader = CacheLoader(ds, 8, seed=0, num_workers=2, window_shards=1)
    me = psutil.Process()
    rss = []
    seen = 0
    for i, b in enumerate(loader):
        seen += len(b["index/row"])
        if i % 8 == 0:
            rss.append(sum(c.memory_info().rss for c in me.children()) + me.memory_info().rss)
    assert seen == 1024
    per_worker = list(loader._worker_stats.values())
    assert len(per_worker) == 2
    assert max(s.peak_window_bytes for s in per_worker) <= 2 * shard_bytes  # one window, two while straddling
    assert loader.read_stats().amplification <= 1.1
    growth = max(rss) - rss[1]
    assert growth < 30 * 2**20, (
        f"resident memory grew by {growth / 2**20:.0f} MiB over a {64 * shard_bytes / 2**20:.0f} MiB epoch"
    )
