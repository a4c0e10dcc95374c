"""Chunk compressors: one table from a :class:`~cachekit.schemas.CodecSpec` to what zarr writes,
what numcodecs decodes and what ``cachekit plan`` measures with.

A cache names each array's compressor by :class:`CodecSpec` (``none``, ``blosc-lz4``,
``blosc-zstd``, ``zstd``; a level, 0 meaning the default; a blosc shuffle). :data:`COMPRESSORS`
says, per name, the zarr codec that stores it (also its numcodecs id), blosc's inner compressor
and the default level; :data:`SHUFFLES` maps the shuffle to zarr's and numcodecs' spellings. The
writer (:func:`zarr_compressors`), the fast reader (:func:`decoder_config`, for
:mod:`cachekit.shardio`) and the planner (:func:`numcodecs_compressor`) all read from here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numcodecs
import zarr.codecs

from .schemas import CodecSpec

__all__ = ["COMPRESSORS", "SHUFFLES", "Compressor", "decoder_config", "numcodecs_compressor", "zarr_compressors"]


@dataclass(frozen=True)
class Compressor:
    """One compressor a :class:`CodecSpec` can name."""

    zarr_codec: str
    """The codec's name in an array's ``zarr.json`` (and its numcodecs id)."""
    cname: str | None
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
SHUFFLES: dict[str, tuple[str, int]] = {
    "none": ("noshuffle", numcodecs.Blosc.NOSHUFFLE),
    "byte": ("shuffle", numcodecs.Blosc.SHUFFLE),
    "bit": ("bitshuffle", numcodecs.Blosc.BITSHUFFLE),
}


def zarr_compressors(codec: CodecSpec) -> list[Any] | None:
    """zarr-python codec objects for a :class:`CodecSpec` (None: bytes codec only)."""
    c = COMPRESSORS.get(codec.name)
    if c is None:
        return None
    level = codec.level or c.default_level
    if c.cname is None:
        return [zarr.codecs.ZstdCodec(level=level)]
    return [zarr.codecs.BloscCodec(cname=c.cname, clevel=level, shuffle=SHUFFLES[codec.shuffle][0], typesize=None)]


def numcodecs_compressor(codec: CodecSpec) -> Any:
    """The numcodecs codec that compresses as :func:`zarr_compressors` does (None for ``none``)."""
    c = COMPRESSORS.get(codec.name)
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
