"""Shared helpers for tests that build real caches from in-memory numpy arrays.

Everything here drives the real writer (``CacheWriter.create`` -> ``submit_shard``/``write_shard``
-> ``finish``) on a real local Zarr store; nothing is mocked. Array names follow the format's
``'<inputs|targets|teacher|index>/<name>'`` rule, and the manifest dtype of every array is derived
from its numpy dtype (``ml_dtypes.bfloat16`` -> ``"bfloat16"``).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import ml_dtypes
import numpy as np
import xxhash

from cachekit.schemas import (
    ArraySpec,
    BuildConfig,
    CodecSpec,
    DatasetProvenance,
    Manifest,
    Provenance,
    TeacherProvenance,
)
from cachekit.writer import CacheWriter

__all__ = [
    "BF16",
    "CODECS",
    "as_bytes",
    "create_writer",
    "dtype_name",
    "make_provenance",
    "make_specs",
    "random_arrays",
    "random_values",
    "shard_data",
    "source_digest",
    "write_cache",
    "write_shards_in_process",
]

BF16 = np.dtype(ml_dtypes.bfloat16)

#: Every codec the format offers, in the configurations the tests use.
CODECS: dict[str, CodecSpec] = {
    "none": CodecSpec(name="none"),
    "blosc-lz4-byteshuffle": CodecSpec(name="blosc-lz4", level=5, shuffle="byte"),
    "blosc-zstd": CodecSpec(name="blosc-zstd", level=3),
    "zstd": CodecSpec(name="zstd", level=3),
}


def dtype_name(dtype: np.dtype) -> str:
    """The manifest dtype name of a numpy dtype."""
    dtype = np.dtype(dtype)
    return "bfloat16" if dtype == BF16 else dtype.name


def as_bytes(a: np.ndarray) -> np.ndarray:
    """The logical bytes of ``a`` (C order) as a uint8 array, for bitwise comparisons."""
    a = np.ascontiguousarray(a)
    return a.reshape(-1).view(np.uint8)


def source_digest(shard: int) -> str:
    """A deterministic, valid (32 lowercase hex) source digest for ``shard``."""
    return xxhash.xxh3_128_hexdigest(f"test-source-shard-{shard}".encode())


def make_provenance(
    rows: int,
    shard_rows: int,
    *,
    repo_id: str = "tests/in-memory",
    batch_size: int = 8,
    num_workers: int = 0,
    world_size: int = 1,
) -> Provenance:
    """A valid provenance with dummy values for a cache of ``rows`` rows."""
    return Provenance(
        dataset=DatasetProvenance(
            repo_id=repo_id, codebase_version="v3.0", fps=10, total_frames=rows, key_map={}, action_horizon=8
        ),
        teacher=TeacherProvenance(
            name="in-memory", family="synthetic-oft", weights_digest="0" * 32, config={}, config_digest="0" * 32
        ),
        preprocessing={},
        build=BuildConfig(shard_rows=shard_rows, batch_size=batch_size, num_workers=num_workers, world_size=world_size),
        software={},
        created_at="2025-01-01T00:00:00Z",
    )


def make_specs(
    data: Mapping[str, np.ndarray],
    *,
    chunk_rows: int | Mapping[str, int],
    codecs: Mapping[str, CodecSpec] | None = None,
) -> list[ArraySpec]:
    """One :class:`ArraySpec` per array of ``data`` (in dict order)."""
    specs = []
    for name, arr in data.items():
        c = chunk_rows if isinstance(chunk_rows, int) else chunk_rows[name]
        codec = (codecs or {}).get(name, CodecSpec())
        specs.append(
            ArraySpec(name=name, dtype=dtype_name(arr.dtype), row_shape=tuple(arr.shape[1:]), chunk_rows=c, codec=codec)
        )
    return specs


def _rows_of(data: Mapping[str, np.ndarray]) -> int:
    rows = {arr.shape[0] for arr in data.values()}
    assert len(rows) == 1, f"arrays of different lengths: {rows}"
    return rows.pop()


def create_writer(
    path: str | Path,
    data: Mapping[str, np.ndarray],
    *,
    shard_rows: int,
    chunk_rows: int | Mapping[str, int],
    codecs: Mapping[str, CodecSpec] | None = None,
    threads: int = 2,
) -> CacheWriter:
    """A fresh writer (status ``building``) for a cache shaped like ``data``; no shard written yet."""
    rows = _rows_of(data)
    return CacheWriter.create(
        str(path),
        arrays=make_specs(data, chunk_rows=chunk_rows, codecs=codecs),
        rows=rows,
        shard_rows=shard_rows,
        provenance=make_provenance(rows, shard_rows),
        threads=threads,
    )


def shard_data(data: Mapping[str, np.ndarray], start: int, stop: int) -> dict[str, np.ndarray]:
    """Rows ``[start, stop)`` of every array."""
    return {k: v[start:stop] for k, v in data.items()}


def write_cache(
    path: str | Path,
    data: Mapping[str, np.ndarray],
    *,
    shard_rows: int,
    chunk_rows: int | Mapping[str, int],
    codecs: Mapping[str, CodecSpec] | None = None,
    threads: int = 2,
) -> Manifest:
    """Write ``data`` as a complete cache at ``path``: every pending shard submitted, then finish()."""
    with create_writer(path, data, shard_rows=shard_rows, chunk_rows=chunk_rows, codecs=codecs, threads=threads) as w:
        for s in w.pending_shards():
            a, b = w.shard_range(s)
            w.submit_shard(s, shard_data(data, a, b), source_digest=source_digest(s))
        return w.finish()


def write_shards_in_process(path: str, shards: Iterable[int], data: Mapping[str, np.ndarray]) -> list[int]:
    """Child-process body: reopen the building cache and write (commit) the given shards."""
    w = CacheWriter.open(path)
    done = []
    with w:
        for s in shards:
            a, b = w.shard_range(s)
            w.write_shard(s, shard_data(data, a, b), source_digest=source_digest(s))
            done.append(s)
    return done


def random_values(rng: np.random.Generator, dtype: str | np.dtype, shape: tuple[int, ...]) -> np.ndarray:
    """Random values of a format dtype covering its whole bit space (floats: every finite pattern,
    including -0.0 and subnormals; ints: the full range; bool: 0/1)."""
    dt = BF16 if dtype == "bfloat16" else np.dtype(dtype)
    if dt == np.bool_:
        return rng.integers(0, 2, size=shape).astype(np.bool_)
    if dt.kind in "iu":
        info = np.iinfo(dt)
        return rng.integers(info.min, info.max, size=shape, dtype=dt, endpoint=True)
    # floats (float16/32/64, bfloat16): random bit patterns, non-finite ones replaced by finite values
    ubits = np.dtype(f"<u{dt.itemsize}")
    bits = rng.integers(0, np.iinfo(ubits).max, size=shape, dtype=ubits, endpoint=True)
    vals = bits.view(dt)
    with np.errstate(invalid="ignore", over="ignore"):
        bad = ~np.isfinite(vals.astype(np.float64))
    if bad.any():
        vals = vals.copy()
        vals[bad] = np.asarray(rng.standard_normal(int(bad.sum())), dtype=np.float32).astype(dt)
    return vals


def random_arrays(rng: np.random.Generator, rows: int) -> dict[str, np.ndarray]:
    """A realistic set of cache arrays: bf16 hidden states, uint8 images, int32 ids, bool masks,
    float32 actions and int64 per-row scalars (row_shape ``()``)."""
    return {
        "teacher/hidden": rng.standard_normal((rows, 4, 8)).astype(np.float32).astype(BF16),
        "inputs/image": rng.integers(0, 256, size=(rows, 6, 6, 3), dtype=np.uint8),
        "targets/token_ids": rng.integers(-(2**31), 2**31 - 1, size=(rows, 7), dtype=np.int32),
        "inputs/mask": rng.integers(0, 2, size=(rows, 5)).astype(np.bool_),
        "targets/actions": rng.standard_normal((rows, 4, 7)).astype(np.float32),
        "index/frame": rng.integers(0, 2**40, size=rows, dtype=np.int64),
    }


@contextlib.contextmanager
def live_server(config: Any, **uvicorn_overrides: Any) -> Iterator[str]:
    """``create_app(config)`` under a real uvicorn on a free loopback port; yields the base URL
    (``https://`` when ``uvicorn_overrides`` name an ``ssl_certfile``)."""
    import uvicorn

    from cachekit.server import create_app, uvicorn_options

    options = {**uvicorn_options(config), "host": "127.0.0.1", "port": 0, "log_level": "warning", **uvicorn_overrides}
    scheme = "https" if options.get("ssl_certfile") else "http"
    server = uvicorn.Server(uvicorn.Config(create_app(config), **options))
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"{scheme}://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
    finally:
        server.should_exit = True
        thread.join(timeout=20)
