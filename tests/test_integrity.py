"""Integrity: damage to any stored object is caught -- by ``verify`` and by every read -- and never
turns into wrong data; plus the ``verify`` and ``diff`` commands as a user runs them.

One small complete cache (5 arrays: bf16, blosc-lz4 uint8 images, zstd float32, blosc-zstd int64
scalars, uncompressed bool; 4 shards of 16 rows, the last one 8) is written once; every test damages a
private copy of it. The rows of the last shard fill whole chunks of every content array, so every
stored byte of a content chunk is content (bytes past the array's last row in an edge chunk are
padding that no reader returns; flipping those is harmless and not what these tests are about).

What each kind of damage is expected to produce, and why:

- root ``zarr.json`` (the manifest, the root of trust): opening raises -- ``ChecksumError`` when the
  JSON still parses (the manifest no longer matches its own digest) or ``ManifestError`` when it
  does not; ``verify`` raises the same, since nothing else can be checked without a trusted manifest.
- an array's ``zarr.json`` (content arrays and ``checksums/rows``): its xxh3-128 is recorded in the
  manifest, so ``verify`` reports one ``metadata`` problem naming the array and every read raises
  ``ChecksumError``.
- a shard object of a content array, in a chunk or in the shard index: ``verify`` reports exactly one
  problem, naming that array and shard; reading that shard raises ``ChecksumError`` naming both
  (row digests for a chunk, the index's crc32c for the index); other shards still read exactly.
- a ``checksums/rows`` shard: the row digests no longer match the manifest's shard fingerprints (or
  the index its crc32c): one problem for that shard, and reading the shard raises ``ChecksumError``.
- an intermediate group's ``zarr.json`` (``teacher/``, ``inputs/``, ...): no data depends on it, so
  reads must stay exact, but it is a stored object of the Zarr hierarchy that zarr-python walks
  (``zarr.open_group(cache)["teacher"]``), so ``verify`` must not call the cache OK.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cachekit.errors import CachekitError, ChecksumError, ManifestError
from cachekit.reader import CacheReader
from cachekit.verify import verify

from ._factories import CODECS, as_bytes, random_arrays, write_cache
from .conftest import run_cli

ROWS, S = 56, 16
NUM_SHARDS = 4
ARRAYS = ["teacher/hidden", "inputs/image", "targets/actions", "index/frame", "inputs/mask"]
CHUNK_ROWS = {"teacher/hidden": 8, "inputs/image": 8, "targets/actions": 4, "index/frame": 8, "inputs/mask": 2}
CODEC_OF = {"inputs/image": "blosc-lz4-byteshuffle", "targets/actions": "zstd", "index/frame": "blosc-zstd"}
ROW_NDIM = {"teacher/hidden": 2, "inputs/image": 3, "targets/actions": 2, "index/frame": 0, "inputs/mask": 1}
CHECKSUMS = "checksums/rows"


def shard_object(name: str, shard: int) -> str:
    """Key of a shard object under Zarr v3's default chunk key encoding ('/')."""
    ndim = 1 if name == CHECKSUMS else ROW_NDIM[name]
    return "/".join([name, "c", str(shard), *["0"] * ndim])


def expected_objects() -> list[str]:
    """Every object the cache must consist of (checked against the directory by a test below)."""
    out = ["zarr.json"]
    for name in [*ARRAYS, CHECKSUMS]:
        out.append(f"{name}/zarr.json")
        out += [shard_object(name, s) for s in range(NUM_SHARDS)]
    out += sorted({f"{n.split('/')[0]}/zarr.json" for n in [*ARRAYS, CHECKSUMS]})
    return sorted(out)


OBJECTS = expected_objects()
SHARD_OBJECTS = [o for o in OBJECTS if "/c/" in o]


def object_kind(obj: str) -> tuple[str, str | None, int | None]:
    """(kind, array, shard) of an object key."""
    if obj == "zarr.json":
        return "manifest", None, None
    if "/c/" in obj:
        name, rest = obj.split("/c/")
        return "shard", name, int(rest.split("/")[0])
    parent = obj.rsplit("/", 1)[0]
    return ("array-metadata" if parent in [*ARRAYS, CHECKSUMS] else "group-metadata"), parent, None


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    data = {k: v for k, v in random_arrays(np.random.default_rng(1), ROWS).items() if k in ARRAYS}
    path = tmp_path_factory.mktemp("pristine") / "cache.zarr"
    write_cache(path, data, shard_rows=S, chunk_rows=CHUNK_ROWS, codecs={n: CODECS[c] for n, c in CODEC_OF.items()})
    return path, data


@pytest.fixture()
def cache(pristine, tmp_path: Path) -> tuple[Path, dict[str, np.ndarray]]:
    """A private copy of the pristine cache, to damage."""
    src, data = pristine
    dst = tmp_path / "cache.zarr"
    shutil.copytree(src, dst)
    return dst, data


def rows_of(shard: int) -> tuple[int, int]:
    return shard * S, min((shard + 1) * S, ROWS)


def assert_shard_exact(path: Path, data: dict[str, np.ndarray], shard: int, names: list[str] | None = None) -> None:
    out = CacheReader(str(path)).read_shard(shard, names)
    a, b = rows_of(shard)
    for name in names or ARRAYS:
        assert np.array_equal(as_bytes(out[name]), as_bytes(data[name][a:b])), f"{name} shard {shard}"


def assert_never_wrong(path: Path, data: dict[str, np.ndarray]) -> int:
    """Every (array, shard) read either raises a CachekitError or returns exactly the data written.
    Returns how many reads raised."""
    raised = 0
    for shard in range(NUM_SHARDS):
        for name in ARRAYS:
            try:
                out = CacheReader(str(path)).read_shard(shard, [name])[name]
            except CachekitError:
                raised += 1
                continue
            a, b = rows_of(shard)
            assert np.array_equal(as_bytes(out), as_bytes(data[name][a:b])), (
                f"wrong data returned silently: {name} shard {shard}"
            )
    return raised


def index_layout(path: Path, obj: str) -> tuple[int, int, np.ndarray]:
    """(object size, index size, (chunks, 2) offsets/lengths) of a shard object."""
    _, name, _ = object_kind(obj)
    chunk = S if name == CHECKSUMS else CHUNK_ROWS[name]
    index_nbytes = (S // chunk) * 16 + 4
    raw = (path / obj).read_bytes()
    return len(raw), index_nbytes, np.frombuffer(raw[-index_nbytes:-4], "<u8").reshape(-1, 2)


def damage_position(path: Path, obj: str, where: str, data: dict[str, np.ndarray]) -> int:
    """The byte to flip, chosen deterministically.

    JSON objects: the middle byte. Shard objects, ``chunk``: the middle of the first chunk's
    meaningful bytes (all of its stored bytes when compressed; its rows inside the array when not);
    ``index``: the lowest byte of the first chunk's length field in the shard index.
    """
    if "/c/" not in obj:
        return (path / obj).stat().st_size // 2
    size, index_nbytes, index = index_layout(path, obj)
    if where == "index":
        return size - index_nbytes + 8
    _, name, shard = object_kind(obj)
    offset, nbytes = int(index[0, 0]), int(index[0, 1])
    if name == CHECKSUMS:
        row_nbytes, chunk, compressed = 8 * len(ARRAYS), S, False
    else:
        row_nbytes = data[name][0:1].nbytes
        chunk, compressed = CHUNK_ROWS[name], name in CODEC_OF
    a, b = rows_of(shard)
    meaningful = nbytes if compressed else min(chunk, b - a) * row_nbytes
    return offset + meaningful // 2


def flip(path: Path, obj: str, pos: int) -> None:
    raw = bytearray((path / obj).read_bytes())
    raw[pos] ^= 0x01
    (path / obj).write_bytes(bytes(raw))


DAMAGE = [pytest.param(o, "chunk", id=f"{o}@chunk") for o in SHARD_OBJECTS]
DAMAGE += [pytest.param(o, "index", id=f"{o}@index") for o in SHARD_OBJECTS]
DAMAGE += [pytest.param(o, "middle", id=f"{o}@middle") for o in OBJECTS if "/c/" not in o]


def test_the_parametrization_covers_every_stored_object(pristine) -> None:
    path, _ = pristine
    on_disk = sorted(str(p.relative_to(path)) for p in path.rglob("*") if p.is_file())
    assert on_disk == OBJECTS
    assert len(OBJECTS) == 1 + 6 * (1 + NUM_SHARDS) + 5  # manifest, 6 arrays x (zarr.json + 4 shards), 5 groups
    assert verify(str(path)).ok


@pytest.mark.parametrize("obj, where", DAMAGE)
def test_a_flipped_byte_is_caught(cache, obj: str, where: str) -> None:
    path, data = cache
    kind, name, shard = object_kind(obj)
    pos = damage_position(path, obj, where, data)
    before = (path / obj).read_bytes()
    flip(path, obj, pos)
    assert (path / obj).read_bytes() != before

    if kind == "manifest":
        with pytest.raises((ChecksumError, ManifestError)) as opened:
            CacheReader(str(path))
        with pytest.raises(type(opened.value)):
            verify(str(path))
        return

    report = verify(str(path))
    assert not report.ok, f"verify calls the cache OK with {obj} damaged at byte {pos}"
    assert report.recomputed_fingerprint is None
    problems = [(p.array, p.shard, p.kind) for p in report.problems]

    if kind == "group-metadata":
        # no data depends on a group's zarr.json, but it is a stored object: reads refuse the damage too
        assert [k for _, _, k in problems] == ["metadata"]
        assert assert_never_wrong(path, data) == NUM_SHARDS * len(ARRAYS)
        return

    if kind == "array-metadata":
        assert problems == [(name, None, "metadata")]
        for s in range(NUM_SHARDS):
            with pytest.raises(ChecksumError) as e:
                CacheReader(str(path)).read_shard(s)
            assert e.value.array == name
        return

    # a shard object
    assert len(problems) == 1 and problems[0][1] == shard, problems
    if name != CHECKSUMS:
        assert problems[0][0] == name
    with pytest.raises(ChecksumError) as e:
        CacheReader(str(path)).read_shard(shard)
    assert e.value.shard == shard
    if name != CHECKSUMS:
        assert e.value.array == name
        assert f"array {name}" in str(e.value) and f"shard {shard}" in str(e.value)
        # the first chunk again, through read_indices (a local cache maps the shard whole; the chunk-by-chunk
        # path of partly wanted shards is tested over file:// URLs in tests/test_row_reads.py)
        a, _ = rows_of(shard)
        with pytest.raises(ChecksumError):
            CacheReader(str(path)).read_indices(np.arange(a, a + CHUNK_ROWS[name]), [name])
        others = [n for n in ARRAYS if n != name]
        assert_shard_exact(path, data, shard, others)  # damage stays local
    for s in range(NUM_SHARDS):
        if s != shard:
            assert_shard_exact(path, data, s)
    assert assert_never_wrong(path, data) >= 1


CUT = [("teacher/hidden", 1), ("inputs/image", 3), ("index/frame", 0), ("inputs/mask", 2)]


@pytest.mark.parametrize("name, shard", CUT, ids=[f"{n}-shard{s}" for n, s in CUT])
@pytest.mark.parametrize("damage", ["truncated", "deleted"])
def test_truncated_or_deleted_shard_object(cache, name: str, shard: int, damage: str) -> None:
    path, data = cache
    obj = path / shard_object(name, shard)
    if damage == "truncated":
        raw = obj.read_bytes()
        obj.write_bytes(raw[: len(raw) // 2])
    else:
        obj.unlink()
    report = verify(str(path))
    assert not report.ok
    assert [(p.array, p.shard) for p in report.problems] == [(name, shard)]
    (problem,) = report.problems
    a, b = rows_of(shard)
    if damage == "truncated":  # the tail is no longer a shard index: crc32c fails, or too short
        assert problem.kind == "decode" and "shard index" in problem.detail
    else:  # absent reads as zeros, which the row digests refuse (rows holding only zeros aside)
        assert problem.kind == "checksum" and problem.rows and all(a <= r < b for r in problem.rows)
    for names in (None, [name]):
        with pytest.raises(ChecksumError) as e:
            CacheReader(str(path)).read_shard(shard, names)
        assert (e.value.array, e.value.shard) == (name, shard)
        assert f"array {name}" in str(e.value) and f"shard {shard}" in str(e.value)
    with pytest.raises(ChecksumError) as e:
        CacheReader(str(path)).read_indices([a + 1], [name])
    assert (e.value.array, e.value.shard) == (name, shard)
    assert_never_wrong(path, data)


def test_verify_of_an_empty_cache(tmp_path: Path) -> None:
    """A 0-row cache is writable and readable; verify must check it (trivially OK), not crash."""
    m = write_cache(tmp_path / "empty.zarr", {"teacher/x": np.zeros((0, 3), np.float32)}, shard_rows=4, chunk_rows=2)
    assert m.rows == 0 and CacheReader(str(tmp_path / "empty.zarr")).read_rows(0, 0)["teacher/x"].shape == (0, 3)
    report = verify(str(tmp_path / "empty.zarr"))
    assert report.ok and report.recomputed_fingerprint == m.fingerprint


# -- the CLI ----------------------------------------------------------------------------------------

def no_traceback(proc: subprocess.CompletedProcess[str]) -> None:
    assert "Traceback" not in proc.stdout + proc.stderr, proc.stderr


def test_cli_verify_intact(pristine) -> None:
    path, _ = pristine
    proc = run_cli("verify", str(path), "--workers", "2", check=0, subprocess_=True)  # python -m cachekit
    no_traceback(proc)
    assert proc.stderr == ""
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("verify OK:") and "4 shards x 5 arrays" in lines[0]
    rep = json.loads(run_cli("verify", str(path), "--json", check=0).stdout)
    assert rep["ok"] is True and rep["problems"] == [] and rep["shards"] == 4 and rep["arrays"] == 5
    assert rep["fingerprint"] == rep["recomputed_fingerprint"] == CacheReader(str(path)).fingerprint


def test_cli_verify_corrupted(cache) -> None:
    path, data = cache
    flip(
        path, shard_object("teacher/hidden", 1), damage_position(path, shard_object("teacher/hidden", 1), "chunk", data)
    )
    flip(path, shard_object("inputs/image", 3), damage_position(path, shard_object("inputs/image", 3), "index", data))
    proc = run_cli("verify", str(path), check=1, subprocess_=True)  # python -m cachekit
    no_traceback(proc)
    assert proc.stderr == ""
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 3, proc.stdout  # one line per problem, then the verdict
    assert lines[0].startswith("teacher/hidden shard 1: checksum:")
    assert lines[1].startswith("inputs/image shard 3: decode:")
    assert lines[2].startswith("verify FAILED:")
    rep = json.loads(run_cli("verify", str(path), "--json", check=1).stdout)
    assert rep["ok"] is False
    assert [(p["array"], p["shard"]) for p in rep["problems"]] == [("teacher/hidden", 1), ("inputs/image", 3)]


def test_cli_verify_damaged_manifest_is_one_line_exit_1(cache) -> None:
    path, _ = cache
    flip(path, "zarr.json", (path / "zarr.json").stat().st_size // 2)
    proc = run_cli("verify", str(path), check=1)  # ChecksumError: found damage -> 1
    no_traceback(proc)
    assert proc.stdout == "" and len(proc.stderr.strip().splitlines()) == 1
    assert proc.stderr.startswith("cachekit verify: error:")


@pytest.mark.parametrize("target", ["empty-dir", "missing"])
def test_cli_verify_not_a_cache(tmp_path: Path, target: str) -> None:
    path = tmp_path / "not-a-cache"
    if target == "empty-dir":
        path.mkdir()
    proc = run_cli("verify", str(path), check=2, subprocess_=(target == "empty-dir"))  # python -m cachekit
    no_traceback(proc)
    assert proc.stdout == ""
    err = proc.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cachekit verify: error:") and str(path) in err[0]


def test_cli_diff_same_content_other_storage(pristine, tmp_path: Path) -> None:
    path, data = pristine
    other = tmp_path / "other.zarr"
    write_cache(other, data, shard_rows=8, chunk_rows=4, codecs={n: CODECS["zstd"] for n in ARRAYS})
    proc = run_cli("diff", str(path), str(other), "--json", check=0)
    no_traceback(proc)
    rep = json.loads(proc.stdout)
    assert rep["identical"] is True and rep["fingerprint_a"] == rep["fingerprint_b"]
    assert sorted(d["array"] for d in rep["arrays"]) == sorted(ARRAYS) and all(d["identical"] for d in rep["arrays"])


@pytest.mark.parametrize(
    "name, row, flat, base",
    [("inputs/image", 37, 50, None), ("teacher/hidden", 9, 5, None), ("index/frame", 20, 0, 2**60)],
    ids=["uint8-blosc", "bf16", "int64-beyond-2**53"],
)
def test_cli_diff_one_changed_byte(pristine, tmp_path: Path, name: str, row: int, flat: int, base: int | None) -> None:
    """One byte of one element differs: diff names the array, the shard, the row and the exact
    |difference| (for integers too: int64 values such as nanosecond timestamps exceed 2**53)."""
    path, data = pristine
    layout = dict(shard_rows=S, chunk_rows=CHUNK_ROWS, codecs={n: CODECS[c] for n, c in CODEC_OF.items()})
    if base is not None:  # large values in both caches
        data = {**data, name: (base + np.arange(ROWS)).astype(data[name].dtype)}
        path = tmp_path / "base.zarr"
        write_cache(path, data, **layout)
    arr = data[name].copy()
    element = arr[row:row + 1].reshape(-1)  # a view of the row's elements
    element.view(np.uint8)[flat * arr.itemsize] ^= 0x10  # one byte of one element
    old, new = data[name][row:row + 1].reshape(-1)[flat], element[flat]
    exact = np.issubdtype(arr.dtype, np.integer)
    want_diff = abs(int(new) - int(old)) if exact else abs(float(new) - float(old))
    assert want_diff > 0 and np.count_nonzero(as_bytes(arr) != as_bytes(data[name])) == 1
    other = tmp_path / "changed.zarr"
    write_cache(other, {**data, name: arr}, **layout)
    proc = run_cli("diff", str(path), str(other), "--json", check=1)
    no_traceback(proc)
    rep = json.loads(proc.stdout)
    assert rep["identical"] is False and rep["fingerprint_a"] != rep["fingerprint_b"]
    by_name = {d["array"]: d for d in rep["arrays"]}
    assert sorted(by_name) == sorted(ARRAYS)
    assert [n for n, d in by_name.items() if not d["identical"]] == [name]
    d = by_name[name]
    assert d["differing_rows"] == 1
    assert d["differing_shards"] == [row // S]
    assert d["first_rows"] == [row]
    assert d["max_abs_diff"] == want_diff, f"max |diff| {d['max_abs_diff']}, introduced {want_diff}"


# -- diff compares verified content ----------------------------------------------------------------

def test_cli_diff_names_the_damaged_copy(pristine, tmp_path: Path) -> None:
    """The reported defect: a copy with one flipped byte in a teacher/hidden shard was called identical
    (exit 0) because diff compared manifest fingerprints only. Now it names the damaged side, the
    array, shard and row, and exits 1."""
    path, data = pristine
    copy = tmp_path / "copy.zarr"
    shutil.copytree(path, copy)
    obj = shard_object("teacher/hidden", 1)
    flip(copy, obj, damage_position(copy, obj, "chunk", data))
    for args, damaged in (((str(path), str(copy)), "second"), ((str(copy), str(path)), "first")):
        proc = run_cli("diff", *args, check=1)
        no_traceback(proc)
        lines = proc.stdout.strip().splitlines()
        assert lines[0].startswith(f"damaged ({damaged} cache, {copy}): teacher/hidden shard 1: checksum:"), lines
        assert lines[-1].startswith(f"not identical: the {damaged} cache is damaged"), lines
        rep = json.loads(run_cli("diff", *args, "--json", check=1).stdout)
        problems = rep[f"damaged_{'ab'[damaged == 'second']}"]
        assert rep["identical"] is False and rep[f"damaged_{'ba'[damaged == 'second']}"] == []
        assert [(p["array"], p["shard"], p["kind"]) for p in problems] == [("teacher/hidden", 1, "checksum")]
        (hidden,) = [d for d in rep["arrays"] if d["array"] == "teacher/hidden"]
        row = problems[0]["rows"][0]
        assert hidden["identical"] is False and hidden["first_rows"] == [row] and rows_of(1)[0] <= row < rows_of(1)[1]
        assert all(d["identical"] for d in rep["arrays"] if d["array"] != "teacher/hidden")


def test_cli_diff_both_damaged_manifest(pristine, tmp_path: Path) -> None:
    """A damaged manifest (the root of trust) on one side: diff reports that side, exit 1, one line each."""
    path, _ = pristine
    copy = tmp_path / "copy.zarr"
    shutil.copytree(path, copy)
    raw = json.loads((copy / "zarr.json").read_text())
    raw["attributes"]["cachekit"]["provenance"]["build"]["batch_size"] = 9  # valid JSON, no longer its digest
    (copy / "zarr.json").write_text(json.dumps(raw))
    proc = run_cli("diff", str(path), str(copy), check=1)
    no_traceback(proc)
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 2 and lines[0].startswith(f"damaged (second cache, {copy}): ") and "manifest" in lines[0], (
        lines
    )
    assert lines[1].startswith("not identical: the second cache is damaged")


def _random_flips(path: Path, rng: np.random.Generator, per_object: int) -> list[tuple[str, int, int]]:
    """(object, position, xor mask) for ``per_object`` distinct random positions in every stored object."""
    out = []
    for obj in OBJECTS:
        size = (path / obj).stat().st_size
        for pos in rng.choice(size, size=min(per_object, size), replace=False):
            out.append((obj, int(pos), int(rng.integers(1, 256))))
    return out


def _is_padding(path: Path, obj: str, pos: int, data: dict[str, np.ndarray]) -> bool:
    """Whether ``pos`` lies past the array's last row inside an uncompressed edge chunk: bytes no reader
    returns (only ``checksums/rows`` has them here: its 16-row chunk holds the last shard's 8 rows)."""
    kind, name, shard = object_kind(obj)
    if kind != "shard" or name in CODEC_OF:
        return False
    size, index_nbytes, index = index_layout(path, obj)
    if pos >= size - index_nbytes:
        return False
    row_nbytes = 8 * len(ARRAYS) if name == CHECKSUMS else data[name][0:1].nbytes
    chunk = S if name == CHECKSUMS else CHUNK_ROWS[name]
    a, b = rows_of(shard)
    for c, (offset, nbytes) in enumerate(index):
        if offset <= pos < offset + nbytes:
            valid = max(0, min(chunk, b - a - c * chunk)) * row_nbytes
            return pos - int(offset) >= valid
    return False


@pytest.mark.slow
def test_fuzz_diff_and_verify_refuse_every_random_byte_flip(pristine, tmp_path: Path) -> None:
    """Random single-byte changes (any xor mask, any position) in every kind of stored object: the manifest,
    group and array metadata, content shards (chunks and shard indices), row-digest shards. verify and
    diff against the pristine original (both orders) must be non-zero on every change of content, and
    zero on the few that change only padding (bytes past the last row of an edge chunk)."""
    path, data = pristine
    flips = _random_flips(path, np.random.default_rng(2026), per_object=3)
    kinds = {object_kind(o)[0] for o, _, _ in flips}
    assert kinds == {"manifest", "group-metadata", "array-metadata", "shard"}
    copy = tmp_path / "copy.zarr"
    shutil.copytree(path, copy)
    wrong: list[str] = []
    padding = 0
    for obj, pos, mask in flips:
        before = (copy / obj).read_bytes()
        damaged = bytearray(before)
        damaged[pos] ^= mask
        (copy / obj).write_bytes(bytes(damaged))
        try:
            codes = [run_cli(*args, check=None) for args in
                     (("verify", str(copy)), ("diff", str(path), str(copy)), ("diff", str(copy), str(path)))]
            for proc in codes:
                no_traceback(proc)
            harmless = _is_padding(copy, obj, pos, data)
            padding += harmless
            if any((c.returncode == 0) != harmless for c in codes):
                wrong.append(f"{obj}@{pos}^{mask:#x} ({'padding' if harmless else 'content'}): "
                             f"verify {codes[0].returncode}, diff {codes[1].returncode}/{codes[2].returncode}")
        finally:
            (copy / obj).write_bytes(before)
    assert not wrong, f"{len(wrong)} of {len(flips)} flips judged wrongly:\n" + "\n".join(wrong)
    assert padding < len(flips) // 10  # the draw exercises content, not padding
    assert run_cli("diff", str(path), str(copy), check=0).stdout.strip() == "identical content"
