"""Decoding Zarr v3 shard objects without zarr-python's per-chunk machinery: the hot read path.

zarr-python is the format's reference (the writer uses it, and any reader may), but its async
per-chunk pipeline is where its reads spend their time (docs/performance.md, "What limits each read
path"). For the codec chains
cachekit writes -- ``sharding_indexed`` with the index at the end protected by ``crc32c``, inner
chunks ``bytes`` (little-endian) optionally followed by one blosc or zstd compressor -- this module
reads a shard as one object, checks its index's crc32c (google-crc32c, as zarr does) and decodes the
chunks with numcodecs (uncompressed chunks are zero-copy views). Arrays with any other codec chain
are read through zarr-python instead (:func:`fast_layout` returns None for them).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import google_crc32c
import numcodecs
import numpy as np

from .codecs import decoder_config
from .errors import ChecksumError

__all__ = ["ShardLayout", "decode_chunk", "fast_layout", "parse_index"]

_MISSING = np.uint64(2**64 - 1)


@dataclass(frozen=True)
class ShardLayout:
    """What the fast path needs to know about one array's shards."""

    chunk_rows: int
    shard_rows: int
    row_shape: tuple[int, ...]
    dtype: np.dtype
    compressor: dict[str, Any] | None  # numcodecs config of the one compressor, or None

    @property
    def chunks_per_shard(self) -> int:
        """Chunk slots in every shard's index (the last shard's unused slots are marked absent)."""
        return self.shard_rows // self.chunk_rows

    @property
    def index_nbytes(self) -> int:
        """Size of the shard index at the end of the object: (offset, nbytes) uint64 pairs + crc32c."""
        return self.chunks_per_shard * 16 + 4

    @property
    def chunk_nbytes(self) -> int:
        """Decoded size of one full chunk."""
        return self.chunk_rows * int(np.prod(self.row_shape, dtype=np.int64)) * self.dtype.itemsize


def fast_layout(meta: dict[str, Any], dtype: np.dtype) -> ShardLayout | None:
    """A :class:`ShardLayout` when ``meta`` (an array's zarr.json) uses a chain this module decodes."""
    codecs = meta.get("codecs") or []
    if len(codecs) != 1 or codecs[0].get("name") != "sharding_indexed":
        return None
    cfg = codecs[0].get("configuration", {})
    if cfg.get("index_location", "end") != "end":
        return None
    index_codecs = [c.get("name") for c in cfg.get("index_codecs", [])]
    if index_codecs != ["bytes", "crc32c"]:
        return None
    inner = cfg.get("codecs", [])
    if not inner or inner[0].get("name") != "bytes":
        return None
    if (inner[0].get("configuration") or {}).get("endian", "little") != "little":
        return None
    compressor: dict[str, Any] | None = None
    if len(inner) == 2:
        compressor = decoder_config(inner[1].get("name"), dict(inner[1].get("configuration") or {}))
        if compressor is None:  # not a compressor cachekit writes: zarr-python reads it
            return None
    elif len(inner) > 2:
        return None
    shard_shape = meta["chunk_grid"]["configuration"]["chunk_shape"]
    chunk_shape = cfg["chunk_shape"]
    if list(shard_shape[1:]) != list(chunk_shape[1:]) or shard_shape[0] % chunk_shape[0]:
        return None
    return ShardLayout(
        chunk_rows=int(chunk_shape[0]),
        shard_rows=int(shard_shape[0]),
        row_shape=tuple(int(d) for d in chunk_shape[1:]),
        dtype=dtype,
        compressor=compressor,
    )


def parse_index(
    index_bytes: bytes | memoryview | np.ndarray, layout: ShardLayout, *, array: str, shard: int
) -> np.ndarray:
    """The (chunks, 2) uint64 offsets/lengths of a shard index, after checking its crc32c."""
    raw = np.frombuffer(index_bytes, dtype=np.uint8)
    if raw.size != layout.index_nbytes:
        raise ChecksumError("shard index has the wrong size (truncated object?)", array=array, shard=shard)
    body, crc = raw[:-4], int(np.frombuffer(raw[-4:], "<u4")[0])
    actual = google_crc32c.value(body.tobytes())
    if actual != crc:
        raise ChecksumError(
            "shard index fails its crc32c", array=array, shard=shard, expected=f"{crc:08x}", actual=f"{actual:08x}"
        )
    # a copy: a view would keep the whole shard object (a mapping or a download) alive while cached
    return np.frombuffer(body, dtype="<u8").reshape(layout.chunks_per_shard, 2).copy()


def decode_chunk(raw: memoryview | bytes | np.ndarray, layout: ShardLayout, *, array: str, shard: int,
                 out: np.ndarray | None = None) -> np.ndarray:
    """One full chunk ``(chunk_rows, *row_shape)`` decoded from its stored bytes.

    With ``out`` (a C-contiguous array of the chunk's shape) the chunk is decoded into it; without,
    an uncompressed chunk comes back as a zero-copy view of ``raw``.
    """
    shape = (layout.chunk_rows, *layout.row_shape)
    try:
        if layout.compressor is None:
            if len(raw) != layout.chunk_nbytes:
                raise ValueError(f"chunk holds {len(raw)} bytes, expected {layout.chunk_nbytes}")
            view = np.frombuffer(raw, dtype=layout.dtype).reshape(shape)
            if out is None:
                return view
            out[...] = view
            return out
        codec = numcodecs.get_codec(layout.compressor)
        if out is not None:
            codec.decode(raw, out=out.reshape(-1).view(np.uint8))
            return out
        data = np.frombuffer(codec.decode(raw), dtype=layout.dtype)
        if data.size * layout.dtype.itemsize != layout.chunk_nbytes:
            raise ValueError(f"decoded {data.size * layout.dtype.itemsize} bytes, expected {layout.chunk_nbytes}")
        return data.reshape(shape)
    except (ValueError, RuntimeError, TypeError) as e:
        raise ChecksumError(f"chunk does not decode ({e})", array=array, shard=shard) from None


def chunk_present(index: np.ndarray, chunk: int) -> bool:
    """False for a chunk slot the index marks as absent (never written)."""
    return not (index[chunk, 0] == _MISSING and index[chunk, 1] == _MISSING)
