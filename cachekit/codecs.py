"""Chunk compressors: one table from a :class:`~cachekit.schemas.CodecSpec` to what zarr writes,
what numcodecs decodes and what ``cachekit plan`` measures with.

A cache names each array's compressor by :class:`CodecSpec` (``none``, ``blosc-lz4``,
``blosc-zstd``, ``zstd``; a level, 0 meaning the default; a blosc shuffle). :data:`COMPRESSORS`
says, per name, the zarr codec that stores it (also its numcodecs id), blosc's inner compressor
and the default level; :data:`SHUFFLES` maps the shuffle to zarr's and numcodecs' spellings. The
writer (:func:`zarr_compressors`), the fast reader (:func:`decoder_config`, for
:mod:`cachekit.shardio`) and the planner (:func:`numcodecs_compressor`) all read from here.

``auto`` (the teachers' declaration for camera frames) is resolved by :func:`choose_codec` before a
cache is created: it encodes a sample of real rows chunk by chunk with each of
:data:`AUTO_CANDIDATES` and applies :data:`AUTO_RULE`. :func:`parse_codec` reads the
``--codec ARRAY=NAME`` spelling.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Literal

import numcodecs
import numpy as np
import zarr.codecs

from .errors import ConfigError
from .schemas import CodecChoice, CodecSpec, CodecTrial

__all__ = ["AUTO_CANDIDATES", "AUTO_MIN_DECODE_GB_S", "AUTO_MIN_SAVING", "AUTO_RULE", "COMPRESSORS", "SHUFFLES",
           "Compressor", "choose_codec", "decoder_config", "numcodecs_compressor", "parse_codec", "zarr_compressors"]


@dataclass(frozen=True)
class Compressor:
    """One compressor a :class:`CodecSpec` can name."""

    zarr_codec: str
    """The codec's name in an array's ``zarr.json`` (and its numcodecs id)."""
    cname: Literal["lz4", "zstd"] | None
    """Blosc's inner compressor; None for a codec that is not blosc."""
    default_level: int
    """The level used when the spec's level is 0."""


#: ``CodecSpec.name`` -> its compressor (``none``: the bytes codec only, no entry).
COMPRESSORS: dict[str, Compressor] = {
    "blosc-lz4": Compressor("blosc", "lz4", 5),
    "blosc-zstd": Compressor("blosc", "zstd", 5),
    "zstd": Compressor("zstd", None, 3),
}
#: ``CodecSpec.shuffle`` -> (zarr's ``BloscCodec`` shuffle name, numcodecs' ``Blosc`` shuffle constant).
SHUFFLES: dict[str, tuple[Literal["noshuffle", "shuffle", "bitshuffle"], int]] = {
    "none": ("noshuffle", numcodecs.Blosc.NOSHUFFLE),
    "byte": ("shuffle", numcodecs.Blosc.SHUFFLE),
    "bit": ("bitshuffle", numcodecs.Blosc.BITSHUFFLE),
}


def _compressor(codec: CodecSpec) -> Compressor | None:
    if codec.name == "auto":
        raise ConfigError(
            "codec 'auto' is resolved by the build (cachekit.codecs.choose_codec) before anything is stored"
        )
    return COMPRESSORS.get(codec.name)


def zarr_compressors(codec: CodecSpec) -> list[Any] | None:
    """zarr-python codec objects for a :class:`CodecSpec` (None: bytes codec only)."""
    c = _compressor(codec)
    if c is None:
        return None
    level = codec.level or c.default_level
    if c.cname is None:
        return [zarr.codecs.ZstdCodec(level=level)]
    return [zarr.codecs.BloscCodec(cname=c.cname, clevel=level, shuffle=SHUFFLES[codec.shuffle][0], typesize=None)]


def numcodecs_compressor(codec: CodecSpec) -> Any:
    """The numcodecs codec that compresses as :func:`zarr_compressors` does (None for ``none``)."""
    c = _compressor(codec)
    if c is None:
        return None
    level = codec.level or c.default_level
    if c.cname is None:
        return numcodecs.Zstd(level=level)
    return numcodecs.Blosc(cname=c.cname, clevel=level, shuffle=SHUFFLES[codec.shuffle][1])


_DECODED = {c.zarr_codec for c in COMPRESSORS.values()}


def decoder_config(name: str | None, configuration: dict[str, Any]) -> dict[str, Any] | None:
    """The numcodecs config that decodes chunks of the zarr codec ``name`` (an inner codec of a
    shard, with its ``configuration``), or None for a codec no :class:`CodecSpec` names."""
    if name not in _DECODED:
        return None
    if name == "zstd":
        return {"id": "zstd", "level": configuration.get("level", 0)}
    return {"id": name}  # blosc frames describe themselves; decoding needs no parameters


#: What ``auto`` tries, cheapest to decode first (a later candidate must be clearly smaller to win).
AUTO_CANDIDATES: tuple[CodecSpec, ...] = (
    CodecSpec(name="blosc-lz4", level=5, shuffle="none"),
    CodecSpec(name="blosc-lz4", level=5, shuffle="byte"),
    CodecSpec(name="zstd", level=1),
    CodecSpec(name="zstd", level=3),
)
#: A candidate must store at most ``1 - AUTO_MIN_SAVING`` of the logical bytes ...
AUTO_MIN_SAVING = 0.20
#: ... and decode at least this many logical GB/s on one thread: slower decoding costs a verified
#: read more than the bytes saved gain it (an uncompressed chunk is a zero-copy view).
AUTO_MIN_DECODE_GB_S = 1.0
#: Beats an earlier (cheaper) candidate only when at least this much smaller.
_CLEARLY_SMALLER = 0.95
AUTO_RULE = (
    f"smallest of {', '.join(f'{c.name}-{c.level}/{c.shuffle}' for c in AUTO_CANDIDATES)} that saves "
    f">= {AUTO_MIN_SAVING:.0%} of the bytes and decodes >= {AUTO_MIN_DECODE_GB_S:g} GB/s (one thread), a later "
    f"candidate winning only when <= {_CLEARLY_SMALLER:g}x the size of an earlier one; else none"
)


def _trial(codec: CodecSpec, chunks: list[np.ndarray]) -> CodecTrial:
    comp = numcodecs_compressor(codec)
    encoded = [comp.encode(c) for c in chunks]
    logical = sum(c.nbytes for c in chunks)
    out = np.empty(max(c.nbytes for c in chunks), np.uint8)
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for e, c in zip(encoded, chunks, strict=True):
            comp.decode(e, out=out[: c.nbytes])
        best = min(best, time.perf_counter() - t0)
    return CodecTrial(
        codec=codec,
        ratio=logical / max(1, sum(len(e) for e in encoded)),
        decode_gb_per_s=logical / max(best, 1e-9) / 1e9,
    )


def choose_codec(sample: np.ndarray, chunk_rows: int) -> CodecChoice:
    """Resolve ``auto`` for one array from ``sample`` (its first rows, as stored: C order) by
    :data:`AUTO_RULE`, encoding it in chunks of ``chunk_rows`` rows as the cache would."""
    rows = sample.shape[0]
    if rows == 0:
        raise ConfigError("codec 'auto' needs at least one row to measure")
    flat = np.ascontiguousarray(sample).reshape(rows, -1).view(np.uint8)
    chunks = [flat[i : i + chunk_rows].reshape(-1) for i in range(0, rows, chunk_rows)]
    trials = [_trial(c, chunks) for c in AUTO_CANDIDATES]
    chosen, ratio = CodecSpec(), 1.0
    for t in trials:
        acceptable = t.ratio >= 1 / (1 - AUTO_MIN_SAVING) and t.decode_gb_per_s >= AUTO_MIN_DECODE_GB_S
        if acceptable and (chosen.name == "none" or 1 / t.ratio <= _CLEARLY_SMALLER / ratio):
            chosen, ratio = t.codec, t.ratio
    return CodecChoice(chosen=chosen, ratio=ratio, sample_rows=rows, rule=AUTO_RULE, trials=trials)


def parse_codec(text: str) -> CodecSpec:
    """``NAME[:LEVEL[:SHUFFLE]]`` (``none``, ``auto``, ``zstd:3``, ``blosc-lz4:5:byte``) as a CodecSpec;
    a ConfigError naming the text otherwise."""
    parts = text.strip().split(":")
    names = ("none", "auto", *COMPRESSORS)
    if parts[0] not in names or len(parts) > 3:
        raise ConfigError(f"codec {text!r}: expected NAME[:LEVEL[:SHUFFLE]] with NAME one of {', '.join(names)}")
    try:
        level = int(parts[1]) if len(parts) > 1 else 0
        return CodecSpec(name=parts[0], level=level, shuffle=parts[2] if len(parts) > 2 else "none")
    except ValueError:
        raise ConfigError(
            f"codec {text!r}: LEVEL must be an integer 0..22 and SHUFFLE one of {', '.join(SHUFFLES)}"
        ) from None
