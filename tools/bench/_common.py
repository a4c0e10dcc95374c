"""Shared pieces of the cachekit benchmarks (tools/bench/read.py, tools/bench/write.py).

Not a benchmark itself: it makes the OFT-shaped synthetic rows, the cachekit array specs for each
codec variant, a throw-away provenance, and small timing/printing helpers. The scripts import it
from their own folder (``python tools/bench/read.py`` puts tools/bench on ``sys.path``).
"""

from __future__ import annotations

import gc
import os
import platform
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import ml_dtypes
import numpy as np
import xxhash

BF16 = np.dtype(ml_dtypes.bfloat16)

#: name -> (row_shape, numpy dtype, manifest dtype name)
LAYOUT: dict[str, tuple[tuple[int, ...], np.dtype, str]] = {
    "teacher/hidden": ((56, 4096), BF16, "bfloat16"),
    "inputs/image_primary": ((224, 224, 3), np.dtype("uint8"), "uint8"),
    "inputs/image_wrist": ((224, 224, 3), np.dtype("uint8"), "uint8"),
    "inputs/token_ids": ((64,), np.dtype("int32"), "int32"),
    "targets/actions": ((8, 7), np.dtype("float32"), "float32"),
    "index/episode_index": ((), np.dtype("int64"), "int64"),
    "index/frame_index": ((), np.dtype("int64"), "int64"),
    "index/source_row": ((), np.dtype("int64"), "int64"),
}
NAMES = list(LAYOUT)
FRAMES = ("inputs/image_primary", "inputs/image_wrist")
ROW_BYTES = sum(int(np.prod(s, dtype=np.int64)) * d.itemsize for s, d, _ in LAYOUT.values())
EPISODE_LEN = 50


def flat_name(name: str) -> str:
    """``teacher/hidden`` -> ``teacher__hidden`` (for formats whose keys cannot hold '/')."""
    return name.replace("/", "__")


# -- synthetic data -------------------------------------------------------------------------------


def _normal_table(bits: int) -> np.ndarray:
    """Inverse-CDF table: ``table[u]`` for uniform ``u`` in ``[0, 2**bits)`` is N(0, 1) distributed."""
    from scipy.special import ndtri

    return ndtri((np.arange(2**bits, dtype=np.float64) + 0.5) / 2**bits).astype(np.float32)


_TABLES: dict[str, np.ndarray] = {}


def _uniform(rng: np.random.Generator, n: int, bits: int) -> np.ndarray:
    """``n`` uniform integers in ``[0, 2**bits)`` (uint32), from raw random bytes (fast)."""
    u = np.frombuffer(rng.bytes(4 * n), dtype=np.uint32)
    return u >> np.uint32(32 - bits)


def bf16_normal(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """bf16 of N(0, 1) samples (20-bit inverse-CDF sampling: ~10x faster than standard_normal here,
    the same distribution at bf16 resolution, so it compresses like real bf16 activations)."""
    if "bf16" not in _TABLES:
        _TABLES["bf16"] = _normal_table(20).astype(BF16).view(np.uint16)
    n = int(np.prod(shape))
    return _TABLES["bf16"][_uniform(rng, n, 20)].view(BF16).reshape(shape)


def _render(rng: np.random.Generator, n: int, size: int, t0: int, zoom: float, noise: float = 1.0) -> np.ndarray:
    """``n`` smooth, rendered-looking RGB frames: a lit gradient background, a table edge, four
    shaded coloured discs that drift along a trajectory, and mild sensor noise (gaussian, ``noise``
    grey levels std; 0 gives noiseless renders, which compress far better)."""
    if "noise" not in _TABLES:
        _TABLES["noise"] = _normal_table(16)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / size
    out = np.empty((n, size, size, 3), dtype=np.uint8)
    base = np.stack([0.55 + 0.25 * xx, 0.50 + 0.20 * yy, 0.45 + 0.15 * (1 - xx)], axis=-1) * 255
    base[yy > 0.62] *= 0.7  # a table edge
    colors = np.array([[220, 40, 40], [40, 200, 60], [50, 70, 220], [230, 210, 40]], np.float32)
    img = np.empty_like(base)
    for i in range(n):
        t = (t0 + i) % EPISODE_LEN
        ep = (t0 + i) // EPISODE_LEN
        np.copyto(img, base)
        for k in range(4):
            phase = ep * 1.7 + k * 1.3
            cx = 0.5 + 0.3 * np.cos(phase) * min(zoom, 1.3) + 0.004 * t * (k - 1.5)
            cy = 0.5 + 0.3 * np.sin(phase) * min(zoom, 1.3) - 0.003 * t
            r = 0.07 * zoom
            r0, r1 = max(int((cy - r) * size), 0), min(int((cy + r) * size) + 2, size)
            c0, c1 = max(int((cx - r) * size), 0), min(int((cx + r) * size) + 2, size)
            if r0 >= r1 or c0 >= c1:
                continue
            d2 = ((xx[r0:r1, c0:c1] - cx) ** 2 + (yy[r0:r1, c0:c1] - cy) ** 2) / (r * r)
            inside = d2 < 1.0
            shade = (1.0 - 0.35 * d2[inside])[:, None]
            img[r0:r1, c0:c1][inside] = colors[k] * shade
        if noise > 0:
            img += _TABLES["noise"][_uniform(rng, img.size, 16)].reshape(img.shape) * np.float32(noise)
        np.clip(img, 0, 255, out=img)
        out[i] = img
    return out


def make_rows(rows: int, seed: int = 0, *, noise: float = 1.0, progress: bool = True) -> dict[str, np.ndarray]:
    """The benchmark rows, all in memory: ~760 KB a row (``ROW_BYTES``).

    hidden: bf16 of N(0, 1) (realistic to compress: bf16 activations are close to incompressible);
    frames: rendered scenes (see :func:`_render`); the small arrays: plausible ranges.
    """
    rng = np.random.default_rng(seed)
    data = {n: np.empty((rows, *s), dtype=d) for n, (s, d, _) in LAYOUT.items()}
    step = 64
    t = time.perf_counter()
    for a in range(0, rows, step):
        b = min(a + step, rows)
        data["teacher/hidden"][a:b] = bf16_normal(rng, (b - a, 56, 4096))
        data["inputs/image_primary"][a:b] = _render(rng, b - a, 224, a, 1.0, noise)
        data["inputs/image_wrist"][a:b] = _render(rng, b - a, 224, a, 2.5, noise)
    data["inputs/token_ids"][:] = rng.integers(0, 32000, (rows, 64), dtype=np.int32)
    data["targets/actions"][:] = rng.uniform(-1, 1, (rows, 8, 7)).astype(np.float32)
    r = np.arange(rows, dtype=np.int64)
    data["index/episode_index"][:] = r // EPISODE_LEN  # all zeros over the first chunk, as in real data
    data["index/frame_index"][:] = r % EPISODE_LEN
    data["index/source_row"][:] = r
    if progress:
        print(f"generated {rows} rows ({rows * ROW_BYTES / 1e9:.2f} GB) in {time.perf_counter() - t:.1f}s", flush=True)
    return data


def delivery(x: Any) -> str:
    """How an array was delivered: ``"mmap view"`` when its memory is a mapping of a file (its bytes
    need not have been read yet), else ``"in memory"``."""
    import mmap

    base = x
    while base is not None:
        if isinstance(base, (mmap.mmap, np.memmap)):
            return "mmap view"
        base = getattr(base, "base", None)
    return "in memory"


def row_digest(x: np.ndarray) -> int:
    """xxh3-64 of one row's bytes (used to check that a reader delivered the right rows)."""
    return xxhash.xxh3_64_intdigest(np.ascontiguousarray(x).view(np.uint8).reshape(-1))


def reference_digests(data: dict[str, np.ndarray]) -> dict[str, tuple[int, int, int]]:
    """Per array: digests of the first row, the middle row and the last row."""
    n = len(next(iter(data.values())))
    return {k: (row_digest(v[0]), row_digest(v[n // 2]), row_digest(v[n - 1])) for k, v in data.items()}


# -- cachekit specs -------------------------------------------------------------------------------


def specs(
    hidden: str, frames: str, chunk_rows: int, shard_rows: int, data: dict[str, np.ndarray] | None = None
) -> list[Any]:
    """cachekit ArraySpecs; ``hidden`` in {none, zstd}, ``frames`` in {none, lz4, auto}.

    As docs/format.md lays a cache out: rows of >= 16 KiB (hidden, frames) in ``chunk_rows`` chunks;
    the small arrays (tokens, actions, index) one chunk per shard, uncompressed. ``auto`` (what
    ``cachekit build`` does for frames) is resolved as the build resolves it, by
    :func:`cachekit.codecs.choose_codec` on the first ``AUTO_SAMPLE_ROWS`` rows of ``data``.
    """
    from cachekit.build import AUTO_SAMPLE_ROWS
    from cachekit.codecs import choose_codec
    from cachekit.schemas import ArraySpec, CodecSpec

    codec = {
        "none": CodecSpec(name="none"),
        "zstd": CodecSpec(name="zstd", level=3),
        "lz4": CodecSpec(name="blosc-lz4", level=5, shuffle="none"),
    }
    out = []
    for name, (shape, dt, mdt) in LAYOUT.items():
        big = int(np.prod(shape, dtype=np.int64)) * dt.itemsize >= 16 * 1024
        if name in FRAMES and frames == "auto":
            if data is None:
                raise ValueError("frames 'auto' needs the data to measure")
            c = choose_codec(data[name][: min(AUTO_SAMPLE_ROWS, shard_rows)], chunk_rows).chosen
        else:
            c = codec[hidden] if name == "teacher/hidden" else codec[frames] if name in FRAMES else codec["none"]
        out.append(
            ArraySpec(name=name, dtype=mdt, row_shape=shape, chunk_rows=chunk_rows if big else shard_rows, codec=c)
        )
    return out


def codec_label(spec_list: list[Any]) -> str:
    """``frames none, hidden none``: the codecs a spec list stores frames and hidden states with."""

    def one(c: Any) -> str:
        return (
            c.name
            if c.name == "none"
            else f"{c.name}-{c.level or 'default'}" + (f"/{c.shuffle}" if c.name.startswith("blosc") else "")
        )

    by = {s.name: s.codec for s in spec_list}
    return f"frames {one(by[FRAMES[0]])}, hidden {one(by['teacher/hidden'])}"


def touch(x: Any) -> int:
    """What a trainer does to a delivered array, reduced to its cheapest form: read every byte once
    (xxh3-64 over the array's memory, which releases the GIL). A memmap view and a copy then cost
    what reading their bytes costs, not what creating them costs."""
    a = np.asarray(x)
    if not a.flags.c_contiguous:
        a = np.ascontiguousarray(a)
    return xxhash.xxh3_64_intdigest(a.reshape(-1).view(np.uint8)) if a.size else 0


def resident_fraction(path: str) -> float:
    """Share of the pages of every file under ``path`` that are in the page cache now (mincore(2)),
    to show that a warm-cache benchmark read from a warm cache."""
    import ctypes
    import mmap

    libc = ctypes.CDLL(None, use_errno=True)
    page = mmap.PAGESIZE
    files = [path] if os.path.isfile(path) else [os.path.join(r, f) for r, _, fs in os.walk(path) for f in fs]
    total = resident = 0
    for f in files:
        size = os.path.getsize(f)
        if size == 0:
            continue
        with open(f, "rb") as fh:
            mm = mmap.mmap(fh.fileno(), size, prot=mmap.PROT_READ)
            view = np.frombuffer(mm, dtype=np.uint8)
            try:
                n = (size + page - 1) // page
                vec = np.zeros(n, np.uint8)
                if (
                    libc.mincore(
                        ctypes.c_void_p(view.ctypes.data), ctypes.c_size_t(size), ctypes.c_void_p(vec.ctypes.data)
                    )
                    != 0
                ):
                    raise OSError(ctypes.get_errno(), "mincore failed", f)
                resident += int(np.count_nonzero(vec & 1))
                total += n
            finally:
                del view
                mm.close()
    return resident / total if total else 1.0


def provenance(rows: int, shard_rows: int) -> Any:
    """A syntactically valid provenance for a synthetic cache."""
    from cachekit.schemas import BuildConfig, DatasetProvenance, Provenance, TeacherProvenance

    return Provenance(
        dataset=DatasetProvenance(
            repo_id="bench/synthetic", codebase_version="v3.0", fps=10, total_frames=rows, key_map={}, action_horizon=8
        ),
        teacher=TeacherProvenance(
            name="bench", family="synthetic-oft", weights_digest="0" * 32, config={}, config_digest="0" * 32
        ),
        preprocessing={},
        build=BuildConfig(shard_rows=shard_rows, batch_size=shard_rows, num_workers=0),
        software={},
        created_at="bench",
    )


def write_cachekit(
    path: str, data: dict[str, np.ndarray], spec_list: list[Any], shard_rows: int, threads: int = 2
) -> Any:
    """Build a cachekit cache at ``path`` from ``data`` (the public writer API); returns the manifest."""
    from cachekit.writer import CacheWriter

    rows = len(data[NAMES[0]])
    with CacheWriter.create(
        path,
        arrays=spec_list,
        rows=rows,
        shard_rows=shard_rows,
        provenance=provenance(rows, shard_rows),
        threads=threads,
    ) as w:
        for s in w.pending_shards():
            a, b = w.shard_range(s)
            w.submit_shard(s, {k: v[a:b] for k, v in data.items()}, source_digest="0" * 32)
        return w.finish()


# -- timing and output ----------------------------------------------------------------------------


def timed(fn: Callable[[], Any], repeats: int, warmup: int = 1) -> tuple[list[float], list[float], Any]:
    """Run ``fn`` ``warmup`` times untimed, then ``repeats`` times timed.

    Returns (wall seconds per run, process CPU seconds per run -- all threads --, last result).
    """
    res = None
    for _ in range(warmup):
        res = fn()
    walls, cpus = [], []
    for _ in range(repeats):
        gc.collect()
        c = time.process_time()
        t = time.perf_counter()
        res = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return walls, cpus, res


def du(path: str) -> int:
    """Bytes of all files under ``path``."""
    if os.path.isfile(path):
        return os.path.getsize(path)
    total = 0
    for root, _, files in os.walk(path):
        for f in files:
            total += os.path.getsize(os.path.join(root, f))
    return total


def drop_path(path: str) -> None:
    """Remove a file or folder if present."""
    if os.path.isdir(path):
        shutil.rmtree(path)
    elif os.path.exists(path):
        os.remove(path)


def pressure() -> str:
    """Load average and the kernel's pressure-stall figures (share of the last 60 s in which some
    task waited for CPU / IO / memory): how busy the machine was apart from this benchmark."""
    out = [f"load average {os.getloadavg()[0]:.2f}"]
    for res in ("cpu", "io", "memory"):
        try:
            with open(f"/proc/pressure/{res}") as f:
                some = f.readline().split()
            out.append(f"{res} pressure {float(some[2].split('=')[1]):.0f}%")
        except (OSError, IndexError, ValueError):
            pass
    return ", ".join(out)


def machine() -> str:
    """One line about the machine: CPU model, cores, RAM, versions."""
    model = platform.processor() or "?"
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False).stdout
        for line in out.splitlines():
            if line.startswith("Model name:"):
                model = line.split(":", 1)[1].strip()
    except OSError:
        pass
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    import numpy
    import zarr

    return (
        f"{model}, {os.cpu_count()} CPUs, {mem:.0f} GiB RAM; "
        f"python {platform.python_version()}, numpy {numpy.__version__}, zarr {zarr.__version__}"
    )


def table(rows: list[list[str]], header: list[str]) -> str:
    """A GitHub-flavoured markdown table."""
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    fmt = lambda r: "| " + " | ".join(str(c).ljust(w) for c, w in zip(r, widths, strict=True)) + " |"  # noqa: E731
    return "\n".join([fmt(header), "|" + "|".join("-" * (w + 2) for w in widths) + "|", *map(fmt, rows)])


@dataclass
class Result:
    """One measured reader or writer path."""

    name: str
    rows: int
    times: list[float]
    note: str = ""
    cpu: list[float] | None = None  # process CPU seconds per run, when measured

    @property
    def best_cpu(self) -> float | None:
        """CPU seconds of the fastest run."""
        return None if not self.cpu else self.cpu[self.times.index(self.best)]

    @property
    def best(self) -> float:
        return min(self.times)

    @property
    def median(self) -> float:
        """Median run time (the middle of the sorted times; the mean of the two middle ones)."""
        t = sorted(self.times)
        return (t[(len(t) - 1) // 2] + t[len(t) // 2]) / 2

    @property
    def median_rows_per_s(self) -> float:
        return self.rows / self.median

    @property
    def spread_rows_per_s(self) -> tuple[float, float]:
        """(slowest, fastest) run in rows/s."""
        return self.rows / max(self.times), self.rows / min(self.times)

    @property
    def rows_per_s(self) -> float:
        return self.rows / self.best

    @property
    def gb_per_s(self) -> float:
        return self.rows * ROW_BYTES / self.best / 1e9
