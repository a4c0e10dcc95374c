"""Content fingerprints: what a cache holds, independent of how it is stored.

Three levels, all xxh3 (the xxhash package), all over *decoded logical bytes* (C order,
little-endian), so codecs, chunk sizes and shard sizes never change a fingerprint:

- row digest: ``xxh3_64`` of one row of one array. Stored in ``checksums/rows`` (rows x arrays,
  uint64) and checked on every read, so a single row, a chunk or a whole shard can be verified alone.
- shard fingerprint: ``xxh3_128`` of the shard's row digests for one array (per-shard records).
- array fingerprint: ``xxh3_128`` of a header (name, dtype, row shape, rows) and all row digests.
- cache fingerprint: ``xxh3_128`` of the sorted ``name=array_fingerprint`` lines.

A changed byte anywhere changes its row digest and therefore every fingerprint above it.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np
import xxhash

__all__ = [
    "array_fingerprint",
    "cache_fingerprint",
    "canonical_json",
    "combine_hex",
    "digest_json",
    "row_digests",
    "shard_fingerprint",
]


def row_digests(data: np.ndarray) -> np.ndarray:
    """``xxh3_64`` of every row of ``data`` (axis 0) as a uint64 vector.

    ``data`` is made C-contiguous first (a view when it already is), so a row's digest depends only
    on its logical bytes.
    """
    data = np.ascontiguousarray(data)
    n = data.shape[0]
    out = np.empty(n, dtype=np.uint64)
    if n == 0:
        return out
    flat = data.reshape(n, -1).view(np.uint8)
    h = xxhash.xxh3_64_intdigest
    for i in range(n):
        out[i] = h(flat[i])
    return out


def shard_fingerprint(digests: np.ndarray) -> str:
    """xxh3-128 (hex) of one array's row digests over a shard."""
    return xxhash.xxh3_128_hexdigest(np.ascontiguousarray(digests, dtype="<u8").tobytes())


def array_fingerprint(name: str, dtype: str, row_shape: Sequence[int], digests: np.ndarray) -> str:
    """xxh3-128 (hex) of an array: its header then every row digest in row order."""
    h = xxhash.xxh3_128()
    h.update(f"{name}|{dtype}|{list(row_shape)}|{len(digests)}\n".encode())
    h.update(np.ascontiguousarray(digests, dtype="<u8").tobytes())
    return h.hexdigest()


def cache_fingerprint(array_fingerprints: Mapping[str, str]) -> str:
    """xxh3-128 (hex) over the sorted ``name=fingerprint`` lines of every array."""
    lines = "".join(f"{k}={array_fingerprints[k]}\n" for k in sorted(array_fingerprints))
    return xxhash.xxh3_128_hexdigest(lines.encode())


def canonical_json(obj: Any) -> bytes:
    """JSON with sorted keys and no whitespace: the form every config digest is taken over."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False, default=str).encode()


def digest_json(obj: Any) -> str:
    """xxh3-128 (hex) of :func:`canonical_json`."""
    return xxhash.xxh3_128_hexdigest(canonical_json(obj))


def combine_hex(parts: Iterable[str]) -> str:
    """xxh3-128 (hex) of a sequence of hex digests, in order."""
    h = xxhash.xxh3_128()
    for p in parts:
        h.update(bytes.fromhex(p))
    return h.hexdigest()
