"""The cache format: round trips, fingerprints, interop with zarr-python and TensorStore, the
manifest's version/completeness/identity checks, and every writer error a user can hit.

Everything is real: caches are written by ``CacheWriter`` into real local Zarr v3 stores under
``tmp_path`` and read back by ``CacheReader``, zarr-python and TensorStore. Equality is always
bitwise (``.view(np.uint8)``), never approximate.
"""

from __future__ import annotations

import json
import multiprocessing
import struct
from pathlib import Path

import ml_dtypes
import numpy as np
import pytest
import tensorstore as ts
import torch
import xxhash
import zarr
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cachekit  # noqa: F401  (registers bfloat16 with zarr-python)
from cachekit.errors import (
    BackwardCompatibilityError,
    CacheExistsError,
    CacheNotFoundError,
    ChecksumError,
    ForwardCompatibilityError,
    IncompleteCacheError,
    ManifestError,
    ShapeError,
    UnknownArrayError,
)
from cachekit.reader import CacheReader
from cachekit.schemas import DTYPES, FORMAT_VERSION
from cachekit.verify import verify
from cachekit.writer import CacheWriter

from ._factories import (
    BF16,
    CODECS,
    as_bytes,
    create_writer,
    random_arrays,
    random_values,
    shard_data,
    source_digest,
    write_cache,
    write_shards_in_process,
)

TORCH_DTYPES = {
    "bool": torch.bool, "uint8": torch.uint8, "int8": torch.int8, "uint16": torch.uint16, "int16": torch.int16,
    "uint32": torch.uint32, "int32": torch.int32, "uint64": torch.uint64, "int64": torch.int64,
    "float16": torch.float16, "bfloat16": torch.bfloat16, "float32": torch.float32, "float64": torch.float64,
}
ROLES = ("inputs", "targets", "teacher", "index")


def assert_bitwise(got: np.ndarray, want: np.ndarray, what: str = "") -> None:
    """Same dtype, same shape, same bytes."""
    assert got.dtype == want.dtype, f"{what}: dtype {got.dtype} != {want.dtype}"
    assert got.shape == want.shape, f"{what}: shape {got.shape} != {want.shape}"
    assert np.array_equal(as_bytes(got), as_bytes(want)), f"{what}: bytes differ"


def torch_bytes(t: torch.Tensor) -> np.ndarray:
    """The bytes of a CPU tensor, bf16 included, without any numeric conversion."""
    t = t.contiguous()
    if t.dtype == torch.bfloat16:
        return t.view(torch.int16).numpy().reshape(-1).view(np.uint8)
    return t.numpy().reshape(-1).view(np.uint8)


def all_dtypes_data(rng: np.random.Generator, rows: int) -> dict[str, np.ndarray]:
    """One array of every format dtype, with varied row shapes (0, 1 and 2 dims)."""
    shapes = [(), (3,), (2, 3)]
    return {f"{ROLES[i % 4]}/{d}": random_values(rng, d, (rows, *shapes[i % 3])) for i, d in enumerate(DTYPES)}


def read_manifest_doc(path: Path) -> dict:
    return json.loads((path / "zarr.json").read_text())


def edit_manifest(path: Path, **changes: object) -> None:
    """Rewrite the root zarr.json with top-level manifest fields changed (the digest is NOT resealed)."""
    doc = read_manifest_doc(path)
    doc["attributes"]["cachekit"].update(changes)
    (path / "zarr.json").write_text(json.dumps(doc, indent=1))


# -- round trip (property tests) ----------------------------------------------------------------

CODEC_NAMES = list(CODECS)


@st.composite
def cache_layouts(draw: st.DrawFn) -> dict:
    """A random cache: arrays of random format dtypes, row shapes, chunking and codecs."""
    shard_rows = draw(st.sampled_from([1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 64]))
    rows = draw(st.integers(1, min(200, 20 * shard_rows)))  # at most 20 shards keeps examples fast
    divisors = [c for c in range(1, shard_rows + 1) if shard_rows % c == 0]
    n_arrays = draw(st.integers(1, 4))
    arrays = []
    for i in range(n_arrays):
        arrays.append(
            {
                "name": f"{draw(st.sampled_from(ROLES))}/a{i}",
                "dtype": draw(st.sampled_from(DTYPES)),
                "row_shape": tuple(draw(st.lists(st.integers(1, 4), min_size=0, max_size=2))),
                "chunk_rows": draw(st.sampled_from(divisors)),
                "codec": draw(st.sampled_from(CODEC_NAMES)),
            }
        )
    return {"rows": rows, "shard_rows": shard_rows, "arrays": arrays, "seed": draw(st.integers(0, 2**32 - 1))}


def build_from_layout(path: Path, layout: dict) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(layout["seed"])
    data = {a["name"]: random_values(rng, a["dtype"], (layout["rows"], *a["row_shape"])) for a in layout["arrays"]}
    write_cache(
        path,
        data,
        shard_rows=layout["shard_rows"],
        chunk_rows={a["name"]: a["chunk_rows"] for a in layout["arrays"]},
        codecs={a["name"]: CODECS[a["codec"]] for a in layout["arrays"]},
    )
    return data


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(layout=cache_layouts(), draws=st.data())
def test_round_trip_is_bitwise(tmp_path_factory: pytest.TempPathFactory, layout: dict, draws: st.DataObject) -> None:
    path = tmp_path_factory.mktemp("rt") / "cache.zarr"
    data = build_from_layout(path, layout)
    rows, S = layout["rows"], layout["shard_rows"]
    r = CacheReader(str(path))
    assert r.rows == rows and r.num_shards == -(-rows // S)
    assert r.array_names == [a["name"] for a in layout["arrays"]]

    for s in range(r.num_shards):  # every shard, every array
        out = r.read_shard(s)
        assert set(out) == set(data)
        for name, want in data.items():
            assert_bitwise(out[name], want[s * S:min((s + 1) * S, rows)], f"{name} shard {s}")

    for _ in range(3):  # random row ranges (empty ones included)
        a = draws.draw(st.integers(0, rows), label="start")
        b = draws.draw(st.integers(a, rows), label="stop")
        out = r.read_rows(a, b)
        for name, want in data.items():
            assert_bitwise(out[name], want[a:b], f"{name} rows [{a},{b})")

    idx = np.array(
        draws.draw(st.lists(st.integers(0, rows - 1), min_size=0, max_size=60), label="indices"), dtype=np.int64
    )
    names = draws.draw(st.lists(st.sampled_from(sorted(data)), min_size=1, unique=True), label="names")
    out = r.read_indices(idx, names)
    assert sorted(out) == sorted(names)
    for name in names:
        assert_bitwise(out[name], data[name][idx], f"{name} indices {idx.tolist()}")

    tensors = r.read_indices(idx, torch=True)
    for name, want in data.items():
        t = tensors[name]
        assert isinstance(t, torch.Tensor)
        assert t.dtype == TORCH_DTYPES[r.specs[name].dtype], name
        assert tuple(t.shape) == want[idx].shape
        assert np.array_equal(torch_bytes(t), as_bytes(want[idx])), f"{name}: torch bytes differ"

    report = verify(str(path), workers=2)  # and no false alarm on any valid cache
    assert report.ok and report.problems == [] and report.recomputed_fingerprint == r.fingerprint


@pytest.mark.parametrize("codec", CODEC_NAMES)
def test_every_dtype_round_trips_with_every_codec(tmp_path: Path, codec: str) -> None:
    """Deterministic coverage of all 13 format dtypes (bf16 and bool included) under each codec, with
    a short last shard and partially read chunks."""
    rng = np.random.default_rng(7)
    rows, S = 45, 12  # 4 shards, the last one 9 rows (a partial chunk of 4 and of 6)
    data = all_dtypes_data(rng, rows)
    chunk = {name: (2, 3, 4, 6, 12)[i % 5] for i, name in enumerate(data)}
    write_cache(tmp_path / "c.zarr", data, shard_rows=S, chunk_rows=chunk, codecs={n: CODECS[codec] for n in data})
    r = CacheReader(str(tmp_path / "c.zarr"))
    for s in range(r.num_shards):
        out = r.read_shard(s, torch=True)
        for name, want in data.items():
            t = out[name]
            assert t.dtype == TORCH_DTYPES[r.specs[name].dtype]
            assert np.array_equal(torch_bytes(t), as_bytes(want[s * S:(s + 1) * S])), f"{name} shard {s}"
    idx = np.array([44, 0, 13, 13, 44, 7, 36, 35, 1, 0], dtype=np.int64)
    out = r.read_indices(idx)
    for name, want in data.items():
        assert_bitwise(out[name], want[idx], name)
    out = r.read_rows(10, 38)
    for name, want in data.items():
        assert_bitwise(out[name], want[10:38], name)


def test_all_zero_shards_round_trip(tmp_path: Path) -> None:
    """Shards whose content is entirely the fill value (zarr may store nothing for them) still read
    back exactly, verified."""
    rows, S = 20, 8
    data = {
        "inputs/mask": np.zeros((rows, 3), dtype=np.bool_),
        "targets/x": np.zeros((rows,), dtype=np.float32),
        "teacher/h": np.zeros((rows, 2, 2), dtype=BF16),
    }
    data["inputs/mask"][17, 1] = True  # the last shard is not all zero
    write_cache(tmp_path / "z.zarr", data, shard_rows=S, chunk_rows=4)
    r = CacheReader(str(tmp_path / "z.zarr"))
    for s in range(r.num_shards):
        out = r.read_shard(s)
        for name, want in data.items():
            assert_bitwise(out[name], want[s * S:(s + 1) * S], f"{name} shard {s}")
    out = r.read_indices([19, 17, 0, 9])
    for name, want in data.items():
        assert_bitwise(out[name], want[[19, 17, 0, 9]], name)
    assert verify(str(tmp_path / "z.zarr")).ok


# -- fingerprints -------------------------------------------------------------------------------

FP_ROWS = 70  # not a multiple of any shard size used below


@pytest.fixture(scope="module")
def fp_data() -> dict[str, np.ndarray]:
    return random_arrays(np.random.default_rng(11), FP_ROWS)


@pytest.fixture(scope="module")
def fp_base_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fp") / "base.zarr"


@pytest.fixture(scope="module")
def fp_base(fp_data: dict[str, np.ndarray], fp_base_path: Path):
    """The reference cache: shard_rows 16, chunk_rows 8, no compression."""
    return write_cache(fp_base_path, fp_data, shard_rows=16, chunk_rows=8)


def independent_row_digests(arr: np.ndarray) -> list[int]:
    return [xxhash.xxh3_64_intdigest(np.ascontiguousarray(arr[i:i + 1]).tobytes()) for i in range(arr.shape[0])]


def independent_array_fingerprint(name: str, dtype: str, arr: np.ndarray) -> str:
    """The documented algorithm, written out with xxhash directly: a header, then every row's xxh3_64
    as a little-endian uint64, all through one xxh3_128."""
    dims = ", ".join(str(d) for d in arr.shape[1:])
    h = xxhash.xxh3_128()
    h.update(f"{name}|{dtype}|[{dims}]|{arr.shape[0]}\n".encode())
    for d in independent_row_digests(arr):
        h.update(struct.pack("<Q", d))
    return h.hexdigest()


def independent_cache_fingerprint(fps: dict[str, str]) -> str:
    return xxhash.xxh3_128_hexdigest("".join(f"{k}={fps[k]}\n" for k in sorted(fps)).encode())


def test_fingerprints_match_an_independent_xxhash_computation(fp_base, fp_data) -> None:
    hidden = fp_data["teacher/hidden"]
    h = xxhash.xxh3_128()
    h.update(f"teacher/hidden|bfloat16|[4, 8]|{FP_ROWS}\n".encode())  # the header, literally
    for i in range(FP_ROWS):
        h.update(xxhash.xxh3_64_digest(hidden[i].tobytes())[::-1])  # big-endian digest bytes -> little-endian uint64
    assert fp_base.array_fingerprints["teacher/hidden"] == h.hexdigest()

    for spec in fp_base.arrays:
        assert fp_base.array_fingerprints[spec.name] == independent_array_fingerprint(
            spec.name, spec.dtype, fp_data[spec.name]
        )
    assert fp_base.fingerprint == independent_cache_fingerprint(fp_base.array_fingerprints)
    for rec in fp_base.shards:  # shard fingerprints: xxh3_128 of the shard's little-endian row digests
        for name, arr in fp_data.items():
            want = xxhash.xxh3_128_hexdigest(
                struct.pack(f"<{rec.stop - rec.start}Q", *independent_row_digests(arr[rec.start : rec.stop]))
            )
            assert rec.fingerprints[name] == want, (name, rec.index)


def test_stored_row_digests_are_xxh3_64_of_each_row(fp_base, fp_data, fp_base_path: Path) -> None:
    stored = zarr.open_array(str(fp_base_path), path="checksums/rows", mode="r")[:]
    assert stored.dtype == np.uint64 and stored.shape == (FP_ROWS, len(fp_data))
    for j, spec in enumerate(fp_base.arrays):
        assert stored[:, j].tolist() == independent_row_digests(fp_data[spec.name]), spec.name


@pytest.mark.parametrize(
    "shard_rows, chunk_rows, codecs",
    [
        pytest.param(16, 8, "zstd", id="same-shards-zstd"),
        pytest.param(
            16,
            {
                "teacher/hidden": 16,
                "inputs/image": 2,
                "targets/token_ids": 4,
                "inputs/mask": 1,
                "targets/actions": 8,
                "index/frame": 16,
            },
            "mixed",
            id="same-shards-other-chunks-mixed-codecs",
        ),
        pytest.param(32, 32, "blosc-lz4-byteshuffle", id="bigger-shards-blosc"),
        pytest.param(7, 7, "blosc-zstd", id="odd-shards-blosc-zstd"),
        pytest.param(70, 5, "none", id="one-shard"),
    ],
)
def test_fingerprints_do_not_depend_on_storage(
    fp_base, fp_data, tmp_path: Path, shard_rows, chunk_rows, codecs
) -> None:
    names = list(fp_data)
    if codecs == "mixed":
        codec_map = {n: CODECS[c] for n, c in zip(names, [*CODEC_NAMES, *CODEC_NAMES], strict=False)}
    else:
        codec_map = {n: CODECS[codecs] for n in names}
    m = write_cache(tmp_path / "c.zarr", fp_data, shard_rows=shard_rows, chunk_rows=chunk_rows, codecs=codec_map)
    assert m.array_fingerprints == fp_base.array_fingerprints
    assert m.fingerprint == fp_base.fingerprint
    assert CacheReader(str(tmp_path / "c.zarr")).fingerprint == fp_base.fingerprint
    if shard_rows == fp_base.shard_rows:
        assert [r.fingerprints for r in m.shards] == [r.fingerprints for r in fp_base.shards]
    else:
        assert len(m.shards) == -(-FP_ROWS // shard_rows)


def test_array_order_does_not_change_fingerprints(fp_base, fp_data, tmp_path: Path) -> None:
    reordered = dict(reversed(list(fp_data.items())))
    m = write_cache(tmp_path / "r.zarr", reordered, shard_rows=16, chunk_rows=8)
    assert m.array_fingerprints == fp_base.array_fingerprints and m.fingerprint == fp_base.fingerprint


def _flip_one_byte(arr: np.ndarray, row: int) -> np.ndarray:
    """A copy with the first byte of ``row`` XOR 1: the lowest mantissa bit of a float/bf16 (stays
    finite), True<->False for a bool, +-1 for an integer."""
    out = arr.copy()
    out[row:row + 1].view(np.uint8).reshape(-1)[0] ^= 1
    return out


@pytest.mark.parametrize("position", ["first", "middle", "last"])
@pytest.mark.parametrize(
    "array", ["teacher/hidden", "inputs/image", "targets/token_ids", "inputs/mask", "targets/actions", "index/frame"]
)
def test_one_changed_byte_changes_exactly_its_fingerprints(
    fp_base, fp_data, tmp_path: Path, array: str, position: str
) -> None:
    row = {"first": 0, "middle": FP_ROWS // 2, "last": FP_ROWS - 1}[position]
    changed = dict(fp_data)
    changed[array] = _flip_one_byte(fp_data[array], row)
    assert np.count_nonzero(as_bytes(changed[array]) != as_bytes(fp_data[array])) == 1
    m = write_cache(tmp_path / "c.zarr", changed, shard_rows=16, chunk_rows=8)
    assert m.fingerprint != fp_base.fingerprint
    for name in fp_data:
        if name == array:
            assert m.array_fingerprints[name] != fp_base.array_fingerprints[name]
            spec = next(a for a in m.arrays if a.name == name)
            assert m.array_fingerprints[name] == independent_array_fingerprint(name, spec.dtype, changed[name])
        else:
            assert m.array_fingerprints[name] == fp_base.array_fingerprints[name], name
    shard = row // 16
    for rec, base in zip(m.shards, fp_base.shards, strict=True):
        for name in fp_data:
            assert (rec.fingerprints[name] != base.fingerprints[name]) == (name == array and rec.index == shard), (
                name,
                rec.index,
            )
    r = CacheReader(str(tmp_path / "c.zarr"))
    assert_bitwise(r.read_indices([row], [array])[array], changed[array][row:row + 1], array)


# -- interop ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def interop_cache(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    rng = np.random.default_rng(5)
    data = all_dtypes_data(rng, 37)
    data["teacher/hidden"] = rng.standard_normal((37, 4, 8)).astype(np.float32).astype(BF16)
    codecs = {n: CODECS[CODEC_NAMES[i % 4]] for i, n in enumerate(data)}
    path = tmp_path_factory.mktemp("interop") / "c.zarr"
    write_cache(path, data, shard_rows=10, chunk_rows=5, codecs=codecs)
    return path, data


def test_zarr_python_reads_every_array_bitwise(interop_cache) -> None:
    path, data = interop_cache
    for name, want in data.items():
        z = zarr.open_array(str(path), path=name, mode="r")
        got = z[:]
        assert_bitwise(got, want, name)
        assert_bitwise(z[3:27], want[3:27], name)


def test_tensorstore_reads_every_array_bitwise(interop_cache) -> None:
    path, data = interop_cache
    for name, want in data.items():
        t = ts.open(
            {"driver": "zarr3", "kvstore": {"driver": "file", "path": str(path / name)}}, open=True, read=True
        ).result()
        assert tuple(t.shape) == want.shape
        got = np.asarray(t.read().result())
        assert_bitwise(got, want, name)
        if want.dtype == BF16:
            assert got.dtype == np.dtype(ml_dtypes.bfloat16)


def test_bf16_is_the_registered_zarr_extension_type(interop_cache) -> None:
    path, data = interop_cache
    bf16 = [n for n, a in data.items() if a.dtype == BF16]
    assert len(bf16) == 2
    for name in bf16:
        meta = json.loads((path / name / "zarr.json").read_text())
        assert meta["data_type"] == "bfloat16"
        assert meta["zarr_format"] == 3 and meta["node_type"] == "array"


# -- manifest: versions, completeness, identity ----------------------------------------------------

@pytest.fixture()
def small_cache(tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    data = random_arrays(np.random.default_rng(3), 40)
    path = tmp_path / "small.zarr"
    write_cache(path, data, shard_rows=16, chunk_rows=8)
    return path, data


def test_newer_format_version_asks_to_upgrade(small_cache) -> None:
    path, _ = small_cache
    edit_manifest(path, format_version=FORMAT_VERSION + 1)  # not resealed: the version check comes first
    with pytest.raises(ForwardCompatibilityError, match="upgrade cachekit") as e:
        CacheReader(str(path))
    assert f"v{FORMAT_VERSION + 1}" in str(e.value)
    with pytest.raises(ForwardCompatibilityError):
        CacheWriter.open(str(path))


def test_older_format_version_asks_to_rebuild(small_cache) -> None:
    path, _ = small_cache
    edit_manifest(path, format_version=0)
    with pytest.raises(BackwardCompatibilityError, match="rebuild") as e:
        CacheReader(str(path))
    assert "v0" in str(e.value)


def test_non_integer_format_version_is_a_manifest_error(small_cache) -> None:
    path, _ = small_cache
    edit_manifest(path, format_version="1")
    with pytest.raises(ManifestError, match="format_version"):
        CacheReader(str(path))


def test_edited_manifest_without_reseal_fails_its_digest(small_cache) -> None:
    path, _ = small_cache
    doc = read_manifest_doc(path)
    doc["attributes"]["cachekit"]["provenance"]["dataset"]["repo_id"] = "someone/else"  # still schema-valid
    (path / "zarr.json").write_text(json.dumps(doc, indent=1))
    with pytest.raises(ChecksumError, match="manifest does not match its digest"):
        CacheReader(str(path))


def test_untouched_manifest_rewrite_is_accepted(small_cache) -> None:
    """Re-serialising the same manifest (other whitespace) is not an edit: the digest is over content."""
    path, data = small_cache
    doc = read_manifest_doc(path)
    (path / "zarr.json").write_text(json.dumps(doc))
    out = CacheReader(str(path)).read_shard(2)
    for name, want in data.items():
        assert_bitwise(out[name], want[32:40], name)


def test_unknown_manifest_field_is_a_manifest_error(small_cache) -> None:
    path, _ = small_cache
    edit_manifest(path, colour="blue")
    with pytest.raises(ManifestError, match="colour"):
        CacheReader(str(path))


def test_root_metadata_that_is_not_json_is_damage(small_cache) -> None:
    path, _ = small_cache
    (path / "zarr.json").write_bytes(b'{"zarr_format": 3, "node_type": "gr')
    with pytest.raises(ChecksumError, match="not valid JSON"):
        CacheReader(str(path))


@pytest.mark.parametrize("committed", [0, 2])
def test_building_cache_is_incomplete(tmp_path: Path, committed: int) -> None:
    data = random_arrays(np.random.default_rng(4), 40)
    path = tmp_path / "b.zarr"
    w = create_writer(path, data, shard_rows=16, chunk_rows=8)
    with w:
        for s in range(committed):
            w.write_shard(s, shard_data(data, *w.shard_range(s)), source_digest=source_digest(s))
    with pytest.raises(IncompleteCacheError, match=f"{committed} of 3 shards"):
        CacheReader(str(path))


def test_directory_that_is_not_a_zarr_group(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(CacheNotFoundError, match="not a Zarr v3 group"):
        CacheReader(str(tmp_path / "empty"))
    (tmp_path / "files").mkdir()
    (tmp_path / "files" / "data.txt").write_text("hello")
    with pytest.raises(CacheNotFoundError):
        CacheReader(str(tmp_path / "files"))
    zarr.create_array(str(tmp_path / "array.zarr"), shape=(3,), dtype="int32")  # a Zarr array, not a group
    with pytest.raises(CacheNotFoundError, match="not a Zarr v3 group"):
        CacheReader(str(tmp_path / "array.zarr"))


def test_path_that_does_not_exist_is_cache_not_found(tmp_path: Path) -> None:
    """A missing cache is CacheNotFoundError (errors.py: 'No cache ... at the given location'), which a
    caller catches as CachekitError or FileNotFoundError alike."""
    with pytest.raises(CacheNotFoundError):
        CacheReader(str(tmp_path / "no-such-cache.zarr"))


def test_zarr_group_without_manifest(tmp_path: Path) -> None:
    g = zarr.open_group(str(tmp_path / "g.zarr"), mode="w")
    g.attrs["something"] = "else"
    with pytest.raises(CacheNotFoundError, match="not a cachekit cache"):
        CacheReader(str(tmp_path / "g.zarr"))


def test_unknown_array_names(small_cache) -> None:
    path, _ = small_cache
    r = CacheReader(str(path))
    for call in (
        lambda: r.read_shard(0, ["teacher/nope"]),
        lambda: r.read_indices([1, 2], ["teacher/hidden", "teacher/nope"]),
        lambda: r.read_rows(0, 3, ["teacher/nope"]),
    ):
        with pytest.raises(UnknownArrayError, match="'teacher/nope'") as e:
            call()
        assert "teacher/hidden" in str(e.value)  # it says what the cache does hold


def test_out_of_range_rows_and_shards(small_cache) -> None:
    path, _ = small_cache
    r = CacheReader(str(path))
    assert r.num_shards == 3 and r.shard_range(2) == (32, 40)
    for call in (lambda: r.read_shard(3), lambda: r.read_shard(-1), lambda: r.shard_range(3),
                 lambda: r.read_rows(0, 41), lambda: r.read_rows(-1, 2), lambda: r.read_rows(5, 4),
                 lambda: r.read_indices([0, 40]), lambda: r.read_indices([-1])):
        with pytest.raises(IndexError):
            call()
    assert r.read_rows(40, 40)["teacher/hidden"].shape == (0, 4, 8)
    assert r.read_indices([])["index/frame"].shape == (0,)


# -- writer errors --------------------------------------------------------------------------------

@pytest.fixture()
def writer_data() -> dict[str, np.ndarray]:
    return random_arrays(np.random.default_rng(8), 40)


def test_create_on_non_empty_path(tmp_path: Path, writer_data) -> None:
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "keep.txt").write_text("precious")
    with pytest.raises(CacheExistsError, match="already exists"):
        create_writer(tmp_path / "out", writer_data, shard_rows=16, chunk_rows=8)
    assert (tmp_path / "out" / "keep.txt").read_text() == "precious"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["keep.txt"]
    write_cache(tmp_path / "c.zarr", writer_data, shard_rows=16, chunk_rows=8)
    with pytest.raises(CacheExistsError):
        create_writer(tmp_path / "c.zarr", writer_data, shard_rows=16, chunk_rows=8)
    with pytest.raises(CacheExistsError, match="already complete"):
        CacheWriter.open(str(tmp_path / "c.zarr"))


def test_create_on_an_existing_file_is_cache_exists(tmp_path: Path, writer_data) -> None:
    """An existing file is a non-empty output path too: CacheExistsError, and the file is untouched."""
    (tmp_path / "out.zarr").write_text("precious")
    with pytest.raises(CacheExistsError):
        create_writer(tmp_path / "out.zarr", writer_data, shard_rows=16, chunk_rows=8)
    assert (tmp_path / "out.zarr").read_text() == "precious"


def test_create_on_empty_directory_is_allowed(tmp_path: Path, writer_data) -> None:
    (tmp_path / "out").mkdir()
    m = write_cache(tmp_path / "out", writer_data, shard_rows=16, chunk_rows=8)
    assert m.status == "complete" and m.rows == 40


@pytest.mark.parametrize(
    "mutate, what",
    [
        pytest.param(lambda d: d["teacher/hidden"][:-1], "(15, 4, 8)", id="too-few-rows"),
        pytest.param(lambda d: d["teacher/hidden"][:, :3], "(16, 3, 8)", id="wrong-row-shape"),
        pytest.param(lambda d: d["teacher/hidden"].astype(np.float32), "float32", id="float32-for-bf16"),
        pytest.param(lambda d: d["teacher/hidden"].view(np.uint16), "uint16", id="same-bytes-other-dtype"),
    ],
)
def test_write_shard_with_wrong_shape_or_dtype(tmp_path: Path, writer_data, mutate, what: str) -> None:
    with create_writer(tmp_path / "c.zarr", writer_data, shard_rows=16, chunk_rows=8) as w:
        shard = shard_data(writer_data, 16, 32)
        shard["teacher/hidden"] = mutate(shard)
        for call in (w.write_shard, w.submit_shard):
            with pytest.raises(ShapeError) as e:
                call(1, shard, source_digest=source_digest(1))
            msg = str(e.value)
            assert "teacher/hidden" in msg and "shard 1" in msg and what in msg, msg
        assert w.pending_shards() == [0, 1, 2]  # nothing was committed


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("array", ["teacher/hidden", "targets/actions"])
def test_non_finite_values_name_the_row(tmp_path: Path, writer_data, array: str, bad: float) -> None:
    with create_writer(tmp_path / "c.zarr", writer_data, shard_rows=16, chunk_rows=8) as w:
        shard = shard_data(writer_data, 16, 32)
        arr = shard[array].copy()
        arr[5, 2, 3] = bad  # global row 21
        shard[array] = arr
        with pytest.raises(ShapeError, match=r"row 21\b") as e:
            w.write_shard(1, shard, source_digest=source_digest(1))
        assert array in str(e.value) and "shard 1" in str(e.value)
        assert w.pending_shards() == [0, 1, 2]


def test_non_finite_float16_scalar_rows(tmp_path: Path) -> None:
    data = {"targets/v": np.arange(10, dtype=np.float16)}
    with create_writer(tmp_path / "c.zarr", data, shard_rows=4, chunk_rows=2) as w:
        bad = data["targets/v"][8:10].copy()
        bad[1] = np.inf
        with pytest.raises(ShapeError, match=r"targets/v.*row 9\b"):
            w.write_shard(2, {"targets/v": bad}, source_digest=source_digest(2))


def test_missing_and_extra_arrays(tmp_path: Path, writer_data) -> None:
    with create_writer(tmp_path / "c.zarr", writer_data, shard_rows=16, chunk_rows=8) as w:
        shard = shard_data(writer_data, 0, 16)
        missing = {k: v for k, v in shard.items() if k != "inputs/mask"}
        with pytest.raises(ShapeError, match=r"shard 0: no data for arrays \['inputs/mask'\]"):
            w.write_shard(0, missing, source_digest=source_digest(0))
        extra = {**shard, "teacher/logits": np.zeros((16, 3), np.float32)}
        with pytest.raises(UnknownArrayError, match="teacher/logits"):
            w.write_shard(0, extra, source_digest=source_digest(0))
        with pytest.raises(UnknownArrayError, match="teacher/logits"):
            w.submit_shard(0, extra, source_digest=source_digest(0))
        with pytest.raises(IndexError):
            w.write_shard(3, shard, source_digest=source_digest(3))
        assert w.pending_shards() == [0, 1, 2]


def test_finish_with_a_missing_shard_keeps_the_cache_unreadable(tmp_path: Path, writer_data) -> None:
    path = tmp_path / "c.zarr"
    with create_writer(path, writer_data, shard_rows=16, chunk_rows=8) as w:
        for s in (0, 2):
            w.submit_shard(s, shard_data(writer_data, *w.shard_range(s)), source_digest=source_digest(s))
        with pytest.raises(IncompleteCacheError, match=r"1 of 3 shards not committed \(first missing: 1\)"):
            w.finish()
    assert read_manifest_doc(path)["attributes"]["cachekit"]["status"] == "building"
    with pytest.raises(IncompleteCacheError, match="2 of 3 shards"):
        CacheReader(str(path))
    # and the build can still be completed
    w = CacheWriter.open(str(path))
    with w:
        assert w.pending_shards() == [1]
        w.write_shard(1, shard_data(writer_data, 16, 32), source_digest=source_digest(1))
        m = w.finish()
    assert m.fingerprint == write_cache(tmp_path / "ref.zarr", writer_data, shard_rows=16, chunk_rows=8).fingerprint


def test_two_processes_write_disjoint_shards(tmp_path: Path) -> None:
    data = random_arrays(np.random.default_rng(9), 75)  # 5 shards of 16, the last 11 rows
    path = tmp_path / "mp.zarr"
    create_writer(path, data, shard_rows=16, chunk_rows=8).close()  # create only; children write
    ctx = multiprocessing.get_context("spawn")
    procs = [
        ctx.Process(target=write_shards_in_process, args=(str(path), shards, data)) for shards in ([0, 2, 4], [1, 3])
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0, 0]
    w = CacheWriter.open(str(path))
    with w:
        assert w.pending_shards() == []
        m = w.finish()
    ref = write_cache(tmp_path / "ref.zarr", data, shard_rows=16, chunk_rows=8)
    assert m.fingerprint == ref.fingerprint and m.array_fingerprints == ref.array_fingerprints
    assert [r.fingerprints for r in m.shards] == [r.fingerprints for r in ref.shards]
    assert m.provenance.dataset.source_digest == ref.provenance.dataset.source_digest
    r = CacheReader(str(path))
    for s in range(r.num_shards):
        out = r.read_shard(s)
        for name, want in data.items():
            assert_bitwise(out[name], want[s * 16:(s + 1) * 16], f"{name} shard {s}")
