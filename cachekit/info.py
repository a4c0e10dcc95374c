"""``cachekit info``: what a cache holds, how it is stored, where it came from."""

from __future__ import annotations

from typing import Any

import numpy as np

from .dtypes import numpy_dtype
from .reader import CacheReader

__all__ = ["cache_info", "format_info"]


def cache_info(location: str) -> dict[str, Any]:
    """Rows, arrays (shape, dtype, codec, stored/logical bytes), provenance, fingerprint, status."""
    r = CacheReader(location, allow_incomplete=True)
    m = r.manifest
    arrays = []
    for spec in m.arrays:
        logical = m.rows * int(np.prod(spec.row_shape, dtype=np.int64)) * numpy_dtype(spec.dtype).itemsize
        stored = r.stored_nbytes(spec.name) if m.status == "complete" else None
        arrays.append({
            "name": spec.name, "dtype": spec.dtype, "shape": [m.rows, *spec.row_shape], "chunk_rows": spec.chunk_rows,
            "codec": spec.codec.model_dump(), "logical_bytes": logical, "stored_bytes": stored,
            "ratio": round(logical / stored, 3) if stored else None, "description": spec.description,
        })
    p = m.provenance
    return {
        "location": location, "status": m.status, "format_version": m.format_version, "rows": m.rows,
        "shard_rows": m.shard_rows, "shards": m.num_shards, "fingerprint": m.fingerprint, "arrays": arrays,
        "provenance": p.model_dump(mode="json"),
    }


def _size(n: int | None) -> str:
    if n is None:
        return "-"
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1000 or unit == "TB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return str(n)


def format_info(info: dict[str, Any]) -> str:
    """Human-readable form of :func:`cache_info`."""
    p = info["provenance"]
    lines = [
        f"cache        {info['location']}",
        f"status       {info['status']}   format v{info['format_version']}",
        f"rows         {info['rows']}  in {info['shards']} shards of {info['shard_rows']}",
        f"fingerprint  {info['fingerprint'] or '(not sealed)'}",
        f"dataset      {p['dataset']['repo_id']}  ({p['dataset']['root']}), {p['dataset']['codebase_version']}, "
        f"{p['dataset']['fps']:g} fps, source digest {p['dataset']['source_digest'] or '-'}",
        f"teacher      {p['teacher']['name']} [{p['teacher']['family']}] weights {p['teacher']['weights_digest'][:16]}",
        f"built        {p['created_at']} with cachekit {p['software'].get('cachekit')}, torch {p['software'].get('torch')}",
        "",
        f"{'array':28} {'dtype':9} {'shape':22} {'chunk':>5} {'codec':12} {'logical':>10} {'stored':>10} {'ratio':>6}",
    ]
    tot_l = tot_s = 0
    for a in info["arrays"]:
        codec = a["codec"]["name"]
        lines.append(f"{a['name']:28} {a['dtype']:9} {str(tuple(a['shape'])):22} {a['chunk_rows']:>5} {codec:12} "
                     f"{_size(a['logical_bytes']):>10} {_size(a['stored_bytes']):>10} {a['ratio'] or '-':>6}")
        tot_l += a["logical_bytes"]
        tot_s += a["stored_bytes"] or 0
    lines.append(f"{'total':28} {'':9} {'':22} {'':>5} {'':12} {_size(tot_l):>10} {_size(tot_s or None):>10}")
    return "\n".join(lines)
