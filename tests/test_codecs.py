"""cachekit.codecs: the one table that the writer, the fast reader and the planner share."""

from __future__ import annotations

import json
import typing
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr

from cachekit.codecs import COMPRESSORS, SHUFFLES, decoder_config, numcodecs_compressor, zarr_compressors
from cachekit.schemas import ArraySpec, CodecSpec
from cachekit.shardio import decode_chunk, fast_layout, parse_index
from cachekit.store import create_content_array

#: What zarr.json must say for each spec (written out by hand: the independent reference).
EXPECTED = {
    ("zstd", 0, "none"): {"name": "zstd", "configuration": {"level": 3, "checksum": False}},
    ("zstd", 7, "none"): {"name": "zstd", "configuration": {"level": 7, "checksum": False}},
    ("blosc-lz4", 0, "byte"): {"name": "blosc", "configuration": {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}},
    ("blosc-zstd", 3, "bit"): {"name": "blosc", "configuration": {"cname": "zstd", "clevel": 3, "shuffle": "bitshuffle"}},
    ("blosc-lz4", 0, "none"): {"name": "blosc", "configuration": {"cname": "lz4", "clevel": 5, "shuffle": "noshuffle"}},
}


def test_the_table_covers_exactly_the_schema() -> None:
    names = typing.get_args(CodecSpec.model_fields["name"].annotation)
    shuffles = typing.get_args(CodecSpec.model_fields["shuffle"].annotation)
    assert set(names) == {"none", *COMPRESSORS} and set(shuffles) == set(SHUFFLES)
    assert zarr_compressors(CodecSpec()) is None and numcodecs_compressor(CodecSpec()) is None


@pytest.mark.parametrize("key", list(EXPECTED), ids=lambda k: "-".join(map(str, k)))
def test_written_decoded_and_planned_alike(key: tuple[str, int, str], tmp_path: Path) -> None:
    name, level, shuffle = key
    codec = CodecSpec(name=name, level=level, shuffle=shuffle)  # type: ignore[arg-type]
    spec = ArraySpec(name="teacher/a", dtype="float32", row_shape=(64,), chunk_rows=4, codec=codec)
    store = zarr.storage.LocalStore(tmp_path)
    arr = create_content_array(store, spec, rows=8, shard_rows=8)
    data = np.random.default_rng(0).standard_normal((8, 64)).astype(np.float32).round(1)
    arr[:] = data
    meta = json.loads((tmp_path / "teacher" / "a" / "zarr.json").read_text())
    inner = meta["codecs"][0]["configuration"]["codecs"]
    got = {"name": inner[1]["name"], "configuration": {k: inner[1]["configuration"][k] for k in EXPECTED[key]["configuration"]}}
    assert got == EXPECTED[key]
    layout = fast_layout(meta, np.dtype("float32"))  # the fast path takes every chain the table writes
    assert layout is not None and layout.compressor == decoder_config(inner[1]["name"], inner[1]["configuration"])
    raw = (tmp_path / "teacher" / "a" / "c" / "0" / "0").read_bytes()
    index = parse_index(raw[-layout.index_nbytes:], layout, array="a", shard=0)
    for k in range(2):
        off, n = (int(v) for v in index[k])
        assert np.array_equal(decode_chunk(raw[off:off + n], layout, array="a", shard=0), data[4 * k:4 * k + 4])
    planned = numcodecs_compressor(codec)  # plan measures with the same compressor and level
    cfg = planned.get_config()
    if name == "zstd":
        assert (cfg["id"], cfg["level"]) == ("zstd", EXPECTED[key]["configuration"]["level"])
    else:
        want = EXPECTED[key]["configuration"]
        assert (cfg["id"], cfg["cname"], cfg["clevel"]) == ("blosc", want["cname"], want["clevel"])
        assert cfg["shuffle"] == {"noshuffle": numcodecs.Blosc.NOSHUFFLE, "shuffle": numcodecs.Blosc.SHUFFLE,
                                  "bitshuffle": numcodecs.Blosc.BITSHUFFLE}[want["shuffle"]]
    assert np.array_equal(np.frombuffer(planned.decode(planned.encode(data.tobytes())), np.float32).reshape(8, 64), data)


def test_an_unknown_codec_goes_to_zarr_python() -> None:
    assert decoder_config("gzip", {"level": 5}) is None and decoder_config(None, {}) is None
