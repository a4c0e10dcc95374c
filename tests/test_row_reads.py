"""Row reads (``read_rows`` / ``read_indices``) against whole-shard reads, bit for bit.

Each row set takes its own path through the reader (a contiguous run copied block by block, other
ascending rows gathered into their slice of the output, rows in any order copied row by row or by
one fancy-index assignment), so every kind of set is compared with slices of ``read_shard`` for
arrays with large rows (past the block and row-loop sizes) and small ones, stored uncompressed
(whole-shard views) and compressed (decoded chunks), from a local path (shard objects mapped
whole) and a file:// URL (fsspec: partly wanted shards read chunk by chunk). A damaged row is
named as before: the first bad row in the order asked.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import cachekit  # noqa: F401  (registers bfloat16 with zarr-python)
from cachekit.errors import ChecksumError
from cachekit.reader import CacheReader
from cachekit.store import shard_key

from ._factories import BF16, CODECS, as_bytes, write_cache

ROWS, S = 50, 16  # shards of 16, 16, 16 and 2 rows


def make_data(rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "teacher/hidden": rng.standard_normal((ROWS, 160, 256)).astype(np.float32).astype(BF16),  # 80 KiB rows
        "inputs/image": rng.integers(0, 256, size=(ROWS, 32, 32, 3), dtype=np.uint8),  # 3 KiB rows
        "targets/actions": rng.standard_normal((ROWS, 4, 7)).astype(np.float32),
        "index/frame": rng.integers(0, 2**40, size=ROWS, dtype=np.int64),
    }


CHUNKS = {"teacher/hidden": 4, "inputs/image": 8, "targets/actions": 16, "index/frame": 16}

ROW_SETS = {
    "one row": [17],
    "contiguous in a chunk": list(range(4, 7)),
    "contiguous whole shard": list(range(16, 32)),
    "contiguous spanning shards and chunks": list(range(13, 49)),
    "contiguous to the end": list(range(30, 50)),
    "everything": list(range(50)),
    "sorted with gaps": [0, 2, 3, 9, 15, 16, 31, 40, 49],
    "sorted with repeats": [5, 5, 6, 6, 6, 20, 20, 48, 49, 49],
    "reversed": list(range(49, -1, -1)),
    "reversed in a shard": [12, 11, 10, 9],
    "shuffled with repeats": [44, 0, 13, 13, 44, 7, 36, 35, 1, 0, 49, 18],
    "repeated one row": [33] * 5,
}


@pytest.fixture(scope="module", params=["none", "zstd"])
def cache(request, tmp_path_factory) -> tuple[Path, dict[str, np.ndarray]]:
    path = tmp_path_factory.mktemp(f"rows-{request.param}") / "c.zarr"
    data = make_data(np.random.default_rng(13))
    write_cache(path, data, shard_rows=S, chunk_rows=CHUNKS, codecs={n: CODECS[request.param] for n in data})
    return path, data


def shard_reference(r: CacheReader) -> dict[str, np.ndarray]:
    """Every row, as whole-shard reads concatenated."""
    shards = [r.read_shard(s) for s in range(r.num_shards)]
    return {n: np.concatenate([sh[n] for sh in shards]) for n in r.array_names}


@pytest.mark.parametrize("url", [False, True], ids=["path", "file-url"])
@pytest.mark.parametrize("rows", ROW_SETS.values(), ids=ROW_SETS.keys())
def test_read_indices_equal_slices_of_read_shard(cache, rows: list[int], url: bool) -> None:
    """A local path maps whole shard objects; a file:// URL (fsspec) reads partly wanted shards chunk by chunk."""
    path, data = cache
    path = f"file://{path}" if url else path
    r = CacheReader(str(path))
    want = shard_reference(r)
    for name in want:  # the reference itself is the data written
        assert np.array_equal(as_bytes(want[name]), as_bytes(data[name])), name
    idx = np.array(rows, dtype=np.int64)
    got = CacheReader(str(path)).read_indices(idx)
    for name, w in want.items():
        assert got[name].dtype == w.dtype and got[name].shape == (len(rows), *w.shape[1:]), name
        assert np.array_equal(as_bytes(got[name]), as_bytes(w[idx])), f"{name} rows {rows}"
        assert got[name].flags.c_contiguous and got[name].flags.writeable, name
    if rows == list(range(rows[0], rows[-1] + 1)):
        ranged = CacheReader(str(path)).read_rows(rows[0], rows[-1] + 1)
        for name, w in want.items():
            assert np.array_equal(as_bytes(ranged[name]), as_bytes(w[rows[0]:rows[-1] + 1])), f"{name} read_rows"


def test_read_rows_is_a_copy(cache) -> None:
    """Writing into what read_rows returned changes neither the cache nor a later read."""
    path, data = cache
    r = CacheReader(str(path))
    first = r.read_rows(16, 32, ["teacher/hidden"])["teacher/hidden"]
    first[...] = 0
    again = r.read_rows(16, 32, ["teacher/hidden"])["teacher/hidden"]
    assert np.array_equal(as_bytes(again), as_bytes(data["teacher/hidden"][16:32]))


def damage_rows(path: Path, name: str, rows: list[int]) -> None:
    """Flip one byte of each of ``rows`` (shard 1, uncompressed) in the stored shard object."""
    r = CacheReader(str(path))
    r.check_metadata()
    layout = r._layouts[name]
    index = r._shard_index(name, 1, layout)
    obj = path / shard_key(name, len(layout.row_shape), 1)
    raw = bytearray(obj.read_bytes())
    row_nbytes = layout.chunk_nbytes // layout.chunk_rows
    for row in rows:
        k, i = divmod(row - S, layout.chunk_rows)
        raw[int(index[k, 0]) + i * row_nbytes + 7] ^= 0xFF
    obj.write_bytes(bytes(raw))


@pytest.mark.parametrize("url", [False, True], ids=["path", "file-url"])
@pytest.mark.parametrize("rows, first_bad", [
    ([16, 17, 18, 19, 20, 21, 22, 23, 24], 18),  # contiguous: the lowest
    ([16, 18, 18, 23, 30], 18),                   # ascending with a repeat
    ([30, 23, 18, 16], 23),                       # any order: the first asked
    ([23, 0, 18, 23], 23),
])
def test_damaged_row_is_named_in_the_order_asked(tmp_path: Path, rows: list[int], first_bad: int, url: bool) -> None:
    data = make_data(np.random.default_rng(5))
    path = tmp_path / "c.zarr"
    write_cache(path, data, shard_rows=S, chunk_rows=CHUNKS)
    damage_rows(path, "inputs/image", [18, 23])
    location = f"file://{path}" if url else str(path)
    with pytest.raises(ChecksumError) as e:
        CacheReader(location).read_indices(rows)
    assert (e.value.array, e.value.shard, e.value.row) == ("inputs/image", 1, first_bad)
    ok = CacheReader(location).read_indices([31, 16, 17], ["inputs/image"])["inputs/image"]
    assert np.array_equal(ok, data["inputs/image"][[31, 16, 17]])  # the undamaged rows still read


@pytest.mark.parametrize("threads", [1, 2, 3], ids=lambda t: f"{t}-threads")
def test_views_and_threaded_verification_match_the_one_thread_copy(tmp_path: Path, monkeypatch, threads: int) -> None:
    """read_rows(views=True) inside a shard equals the copy; the verification threads (forced on for these
    small shards) raise the same first bad row as one thread, for read_shard, read_rows and views."""
    import cachekit.reader as reader

    monkeypatch.setattr(reader, "VERIFY_THREADS", threads)
    monkeypatch.setattr(reader, "_PARALLEL_VERIFY_BYTES", 0)
    data = make_data(np.random.default_rng(7))
    path = tmp_path / "c.zarr"
    write_cache(path, data, shard_rows=S, chunk_rows=CHUNKS)
    r = CacheReader(str(path))
    for start, stop in ((16, 32), (18, 27), (0, 1), (48, 50), (13, 40)):  # the last spans shards: copied
        got = r.read_rows(start, stop, views=True)
        for name, want in data.items():
            assert np.array_equal(as_bytes(got[name]), as_bytes(want[start:stop])), (name, start, stop)
    assert np.array_equal(as_bytes(r.read_shard(1)["teacher/hidden"]), as_bytes(data["teacher/hidden"][16:32]))
    damage_rows(path, "teacher/hidden", [21, 29])
    damage_rows(path, "inputs/image", [18])
    for read in (lambda x: x.read_shard(1), lambda x: x.read_rows(16, 32), lambda x: x.read_rows(16, 32, views=True),
                 lambda x: x.read_rows(20, 32, views=True)):
        with pytest.raises(ChecksumError) as e:
            read(CacheReader(str(path)))
        assert (e.value.array, e.value.shard, e.value.row) == ("teacher/hidden", 1, 21)  # first array, then first row
    with pytest.raises(ChecksumError) as e:
        CacheReader(str(path)).read_rows(16, 20, ["inputs/image", "teacher/hidden"], views=True)
    assert (e.value.array, e.value.row) == ("inputs/image", 18)


@pytest.mark.parametrize("url", [False, True], ids=["path", "file-url"])
def test_iter_shards_is_every_shard_in_order(cache, url: bool) -> None:
    """The sequential pass with read-ahead delivers exactly the data written, shard after shard, in the
    order asked, for any subset of shards and arrays, as numpy or torch."""
    import torch

    path, data = cache
    location = f"file://{path}" if url else str(path)
    got = list(CacheReader(location).iter_shards())
    assert [len(g["index/frame"]) for g in got] == [16, 16, 16, 2]
    for name, want in data.items():
        assert np.array_equal(as_bytes(np.concatenate([g[name] for g in got])), as_bytes(want)), name
    some = list(CacheReader(location).iter_shards(["inputs/image"], shards=[3, 0, 3]))
    assert [sorted(g) for g in some] == [["inputs/image"]] * 3
    for g, s in zip(some, [3, 0, 3], strict=True):
        assert np.array_equal(g["inputs/image"], data["inputs/image"][s * S:(s + 1) * S]), s
    (t,) = CacheReader(location).iter_shards(["teacher/hidden"], shards=[1], torch=True)
    assert t["teacher/hidden"].dtype == torch.bfloat16
    got = as_bytes(t["teacher/hidden"].view(torch.int16).numpy())
    assert np.array_equal(got, as_bytes(data["teacher/hidden"][16:32]))
    assert list(CacheReader(location).iter_shards(shards=[])) == []


@pytest.mark.parametrize("url", [False, True], ids=["path", "file-url"])
def test_torch_reads_are_the_callers_to_write(cache, url: bool) -> None:
    """``torch=True`` tensors can be written (a local mapping's copy-on-write pages, a remote read's copy),
    without a warning, and a write reaches neither the cache nor the next read."""
    import warnings

    import torch

    path, data = cache
    reader = CacheReader(f"file://{path}" if url else str(path))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # torch warns when it is handed a read-only array
        t = reader.read_shard(1, ["inputs/image", "teacher/hidden"], torch=True)
        t["inputs/image"] += 1
        t["teacher/hidden"].zero_()
    again = reader.read_shard(1, ["inputs/image", "teacher/hidden"])
    assert np.array_equal(again["inputs/image"], data["inputs/image"][S:2 * S])
    assert np.array_equal(as_bytes(again["teacher/hidden"]), as_bytes(data["teacher/hidden"][S:2 * S]))
    assert isinstance(t["inputs/image"], torch.Tensor)


def test_iter_shards_delivers_the_shards_before_a_damaged_one(tmp_path: Path) -> None:
    """A damaged row is raised when its shard is asked for (the one read ahead is not raised early); a
    shard out of range fails before anything is read."""
    data = make_data(np.random.default_rng(5))
    path = tmp_path / "c.zarr"
    write_cache(path, data, shard_rows=S, chunk_rows=CHUNKS)
    damage_rows(path, "inputs/image", [18, 23])
    it = CacheReader(str(path)).iter_shards()
    first = next(it)  # shard 1 is being read (and fails) on the read-ahead thread meanwhile
    assert np.array_equal(first["inputs/image"], data["inputs/image"][:16])
    with pytest.raises(ChecksumError) as e:
        next(it)
    assert (e.value.array, e.value.shard, e.value.row) == ("inputs/image", 1, 18)
    with pytest.raises(IndexError, match="shard 4 out of range"):
        next(CacheReader(str(path)).iter_shards(shards=[0, 4]))
