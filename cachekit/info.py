"""``cachekit info``: what a cache holds, how it is stored, where it came from."""

from __future__ import annotations

from typing import Any

import numpy as np

from .dtypes import numpy_dtype
from .reader import CacheReader
from .schemas import ArrayInfo, CacheInfo

__all__ = ["cache_info", "format_info"]


def cache_info(location: str, *, storage_options: dict[str, Any] | None = None) -> CacheInfo:
    """Rows, arrays (shape, dtype, codec, stored/logical bytes), provenance, fingerprint, status.

    ``storage_options`` go to the store (fsspec's for ``s3://``, cachekit's for ``http(s)://``)."""
    r = CacheReader(location, allow_incomplete=True, storage_options=storage_options)
    m = r.manifest
    arrays = []
    for spec in m.arrays:
        logical = m.rows * int(np.prod(spec.row_shape, dtype=np.int64)) * numpy_dtype(spec.dtype).itemsize
        stored = r.stored_nbytes(spec.name) if m.status == "complete" else None
        arrays.append(
            ArrayInfo(
                name=spec.name, dtype=spec.dtype, shape=[m.rows, *spec.row_shape], chunk_rows=spec.chunk_rows,
                codec=spec.codec, logical_bytes=logical, stored_bytes=stored,
                ratio=round(logical / stored, 3) if stored else None, description=spec.description,
            )
        )
    return CacheInfo(
        location=location, status=m.status, format_version=m.format_version, rows=m.rows, shard_rows=m.shard_rows,
        shards=m.num_shards, fingerprint=m.fingerprint, arrays=arrays, provenance=m.provenance,
    )


def _size(n: int | None) -> str:
    if n is None:
        return "-"
    x = float(n)
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if x < 1000 or unit == "TB":
            return f"{x:.0f} {unit}" if unit == "B" else f"{x:.1f} {unit}"
        x /= 1000
    return str(n)


def format_info(info: CacheInfo) -> str:
    """Human-readable form of :func:`cache_info`."""
    p, d, t = info.provenance, info.provenance.dataset, info.provenance.teacher
    lines = [
        f"cache        {info.location}",
        f"status       {info.status}   format v{info.format_version}",
        f"rows         {info.rows}  in {info.shards} shards of {info.shard_rows}",
        f"fingerprint  {info.fingerprint or '(not sealed)'}",
        f"dataset      {d.repo_id}  ({d.root}), {d.codebase_version}, {d.fps:g} fps, "
        f"source digest {d.source_digest or '-'}",
        f"teacher      {t.name} [{t.family}] weights {t.weights_digest[:16]}",
        f"built        {p.created_at} with cachekit {p.software.get('cachekit')}, torch {p.software.get('torch')}",
        "",
        f"{'array':28} {'dtype':9} {'shape':22} {'chunk':>5} {'codec':12} {'logical':>10} {'stored':>10} {'ratio':>6}",
    ]
    tot_l = tot_s = 0
    for a in info.arrays:
        lines.append(f"{a.name:28} {a.dtype:9} {str(tuple(a.shape)):22} {a.chunk_rows:>5} {a.codec.name:12} "
                     f"{_size(a.logical_bytes):>10} {_size(a.stored_bytes):>10} {a.ratio or '-':>6}")
        tot_l += a.logical_bytes
        tot_s += a.stored_bytes or 0
    lines.append(f"{'total':28} {'':9} {'':22} {'':>5} {'':12} {_size(tot_l):>10} {_size(tot_s or None):>10}")
    return "\n".join(lines)
