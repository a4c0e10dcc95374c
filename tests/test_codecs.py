"""cachekit.codecs: the one table that the writer, the fast reader and the planner share."""

from __future__ import annotations

import json
import typing
from pathlib import Path

import numcodecs
import numpy as np
import pytest
import zarr

from cachekit.codecs import (
    AUTO_CANDIDATES,
    COMPRESSORS,
    SHUFFLES,
    choose_codec,
    decoder_config,
    numcodecs_compressor,
    parse_codec,
    zarr_compressors,
)
from cachekit.errors import ConfigError
from cachekit.schemas import ArraySpec, CodecSpec
from cachekit.shardio import decode_chunk, fast_layout, parse_index
from cachekit.store import create_content_array

#: What zarr.json must say for each spec (written out by hand: the independent reference).
EXPECTED = {
    ("zstd", 0, "none"): {"name": "zstd", "configuration": {"level": 3, "checksum": False}},
    ("zstd", 7, "none"): {"name": "zstd", "configuration": {"level": 7, "checksum": False}},
    ("blosc-lz4", 0, "byte"): {"name": "blosc", "configuration": {"cname": "lz4", "clevel": 5, "shuffle": "shuffle"}},
    ("blosc-zstd", 3, "bit"): {
        "name": "blosc",
        "configuration": {"cname": "zstd", "clevel": 3, "shuffle": "bitshuffle"},
    },
    ("blosc-lz4", 0, "none"): {"name": "blosc", "configuration": {"cname": "lz4", "clevel": 5, "shuffle": "noshuffle"}},
}


def test_the_table_covers_exactly_the_schema() -> None:
    names = typing.get_args(CodecSpec.model_fields["name"].annotation)
    shuffles = typing.get_args(CodecSpec.model_fields["shuffle"].annotation)
    assert set(names) == {"none", "auto", *COMPRESSORS} and set(shuffles) == set(SHUFFLES)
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
    got = {
        "name": inner[1]["name"],
        "configuration": {k: inner[1]["configuration"][k] for k in EXPECTED[key]["configuration"]},
    }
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
    assert np.array_equal(
        np.frombuffer(planned.decode(planned.encode(data.tobytes())), np.float32).reshape(8, 64), data
    )


def test_an_unknown_codec_goes_to_zarr_python() -> None:
    assert decoder_config("gzip", {"level": 5}) is None and decoder_config(None, {}) is None


def _frames(rows: int, *, noise: float, seed: int = 0) -> np.ndarray:
    """224x224 RGB frames: a lit gradient background, a textured table that pans, two shaded discs that
    move, plus gaussian sensor noise of ``noise`` grey levels (0: a noiseless render, as a simulator's
    PNG frames are)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:224, 0:224].astype(np.float32)
    texture = rng.integers(0, 2, (8, 8)).astype(np.float32).repeat(28, 0).repeat(28, 1) * 30
    out = np.empty((rows, 224, 224, 3), np.uint8)
    for t in range(rows):
        img = np.empty((224, 224, 3), np.float32)
        img[...] = (90 + 0.3 * y + 0.1 * x)[..., None] * np.array([1.0, 0.95, 0.85], np.float32)
        table = y > 140
        img[table] = (120 + np.roll(texture, t, axis=1)[table])[:, None]
        for cx, cy, r, col in ((60 + 2 * t, 100, 25, (200, 40, 40)), (150, 90 + t, 18, (40, 60, 200))):
            disc = (x - cx) ** 2 + (y - cy) ** 2 < r * r
            shade = 1 - 0.4 * ((x - cx + r / 3) ** 2 + (y - cy + r / 3) ** 2)[disc] / (2 * r * r)
            img[disc] = np.array(col, np.float32) * shade[:, None]
        if noise:
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(noise)
        out[t] = np.clip(np.rint(img), 0, 255)
    return out


def test_auto_keeps_noisy_camera_frames_uncompressed() -> None:
    frames = _frames(32, noise=1.5)
    choice = choose_codec(frames, chunk_rows=16)
    assert choice.chosen == CodecSpec(name="none") and choice.ratio == 1.0 and choice.sample_rows == 32
    assert [t.codec for t in choice.trials] == list(AUTO_CANDIDATES)
    # lz4 saves nothing on sensor noise; zstd saves some, decoding far below 1 GB/s
    assert all(t.ratio < 1.25 or t.decode_gb_per_s < 1.0 for t in choice.trials)
    assert all(t.ratio < 1.1 for t in choice.trials[:2]), choice.trials


def test_auto_compresses_rendered_frames_and_its_ratio_is_the_stored_one() -> None:
    frames = _frames(32, noise=0.0)
    choice = choose_codec(frames, chunk_rows=16)
    assert choice.chosen.name != "none" and choice.ratio >= 1.25
    comp = numcodecs_compressor(choice.chosen)  # an independent measure: encode each 16-row chunk
    stored = sum(len(comp.encode(np.ascontiguousarray(frames[i:i + 16]).tobytes())) for i in (0, 16))
    assert choice.ratio == pytest.approx(frames.nbytes / stored, rel=1e-9)
    assert choice.chosen in [t.codec for t in choice.trials if t.decode_gb_per_s >= 1.0]
    # byte shuffle gains nothing on uint8 (same size): the cheaper candidate listed first stays
    lz4 = [t for t in choice.trials if t.codec.name == "blosc-lz4"]
    assert lz4[0].ratio == lz4[1].ratio and choice.chosen != AUTO_CANDIDATES[1]


def test_parse_codec_and_auto_is_never_stored() -> None:
    assert parse_codec("none") == CodecSpec() and parse_codec("auto") == CodecSpec(name="auto")
    assert parse_codec("zstd:3") == CodecSpec(name="zstd", level=3)
    assert parse_codec("blosc-lz4:5:byte") == CodecSpec(name="blosc-lz4", level=5, shuffle="byte")
    for bad, text in (("gzip", "NAME one of none, auto"), ("zstd:x", "LEVEL must be an integer"), ("zstd:30", "LEVEL"),
                      ("blosc-lz4:5:half", "SHUFFLE one of"), ("zstd:1:none:9", "NAME[:LEVEL[:SHUFFLE]]")):
        with pytest.raises(ConfigError, match=text.replace("[", r"\[")):
            parse_codec(bad)
    with pytest.raises(ConfigError, match="resolved by the build"):
        zarr_compressors(CodecSpec(name="auto"))
