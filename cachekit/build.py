"""``cachekit build``: one teacher pass over a LeRobot dataset into a cache.

The pipeline overlaps three stages: DataLoader workers decode rows and run the teacher's
``prepare``; the main thread runs ``teacher.forward`` batch by batch; the writer's threads hash,
encode and store whole shards. Batches never span shards and are cut from each shard's start, so a
resumed or multi-rank build feeds the teacher exactly the same batches as a one-shot build: the
cache fingerprint does not depend on how the build was run.

Run under ``torchrun --nproc-per-node N -m cachekit build ...`` to split the shards across ranks
(shard ``s`` goes to rank ``s % N``); rank 0 creates the store and seals the manifest.
"""

from __future__ import annotations

import contextlib
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import numpy as np
import torch
import xxhash
from tqdm import tqdm

from . import __version__
from .determinism import deterministic
from .dtypes import to_numpy
from .errors import CachekitError, ConfigError, DatasetError, ResumeMismatchError, StorageError
from .fingerprint import digest_json
from .manifest import read_manifest
from .schemas import ArraySpec, BuildConfig, DatasetProvenance, Manifest, Provenance
from .source import PreparedRows, Source, collate_rows, open_source
from .store import ObjectStore, format_bytes, free_bytes, is_url, open_store, storage_error
from .teachers import load_teacher
from .teachers.base import Teacher
from .workers import WorkerInit
from .writer import CacheWriter, remove_leftovers, row_bytes

__all__ = ["BuildOptions", "INDEX_ARRAYS", "build", "resolve_arrays"]

INDEX_ARRAYS = (
    ("index/episode_index", "episode of the row"),
    ("index/frame_index", "frame within its episode"),
    ("index/source_row", "global row index in the LeRobot dataset"),
    ("index/task_index", "task (instruction) index in the dataset"),
)
#: Arrays whose rows are smaller than this get one chunk per shard: tiny chunks cost more in index
#: entries and decode calls than random access saves.
SMALL_ROW_BYTES = 16 * 1024


@dataclass
class BuildOptions:
    """Everything ``cachekit build`` takes; the CLI flags map one to one."""

    dataset: str
    teacher: str
    out: str
    root: str | None = None
    resume: bool = False
    batch_size: int = 8
    shard_rows: int = 256
    chunk_rows: int = 16
    key_overrides: dict[str, str] = field(default_factory=dict)
    episodes: list[int] | None = None
    num_workers: int = 2
    progress: bool = True
    video_backend: str | None = None
    #: Teacher loading options (``unnorm_key``, ``tokenizer``, ``ema``), passed to :func:`load_teacher`.
    teacher_options: dict[str, Any] = field(default_factory=dict)


def resolve_arrays(teacher: Teacher, shard_rows: int, chunk_rows: int) -> list[ArraySpec]:
    """The cache's arrays: the teacher's declarations plus the index arrays, with chunking applied."""
    problems = []
    if shard_rows <= 0 or chunk_rows <= 0:
        problems.append(f"--shard-rows ({shard_rows}) and --chunk-rows ({chunk_rows}) must be positive")
    elif shard_rows % chunk_rows:
        problems.append(f"--shard-rows {shard_rows} must be a multiple of --chunk-rows {chunk_rows}")
    if problems:
        raise ConfigError(problems)
    from .dtypes import numpy_dtype

    specs = list(teacher.spec.arrays) + [ArraySpec(name=n, dtype="int64", row_shape=(), chunk_rows=1, description=d) for n, d in INDEX_ARRAYS]
    out = []
    for s in specs:
        row_bytes = int(np.prod(s.row_shape, dtype=np.int64)) * numpy_dtype(s.dtype).itemsize
        out.append(s.model_copy(update={"chunk_rows": chunk_rows if row_bytes >= SMALL_ROW_BYTES else shard_rows}))
    return out


def _software() -> dict[str, str]:
    import importlib.metadata as md

    out = {"python": platform.python_version(), "cachekit": __version__}
    for pkg in ("torch", "numpy", "zarr", "numcodecs", "lerobot", "transformers", "xxhash"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            pass
    if torch.version.cuda:
        out["cuda"] = str(torch.version.cuda)
    return out


def _identity(m: Manifest) -> dict[str, Any]:
    """What must match for ``--resume`` to continue a build (everything that decides content)."""
    p = m.provenance
    return {
        "rows": m.rows, "shard_rows": m.shard_rows, "arrays": [a.model_dump(mode="json") for a in m.arrays],
        "dataset": p.dataset.model_dump(mode="json", exclude={"source_digest"}),
        "teacher": p.teacher.model_dump(mode="json"), "preprocessing": p.preprocessing, "batch_size": p.build.batch_size,
    }


def _diff_keys(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    return [k for k in a if digest_json(a[k]) != digest_json(b.get(k))]


def _batches(shards: Sequence[int], shard_rows: int, rows: int, batch_size: int) -> list[tuple[int, list[int]]]:
    out = []
    for s in shards:
        start, stop = s * shard_rows, min((s + 1) * shard_rows, rows)
        out += [(s, list(range(b, min(b + batch_size, stop)))) for b in range(start, stop, batch_size)]
    return out


def _dist() -> tuple[int, int, Callable[[], None]]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1, lambda: None
    import torch.distributed as dist

    if torch.cuda.is_available():
        # One GPU per rank: without this every rank's teacher lands on cuda:0 (the teacher's "cuda"
        # is the current device) and NCCL refuses ranks that share a GPU.
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    if not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world, dist.barrier


def build(opts: BuildOptions, *, log: Callable[[str], None] = print) -> Manifest | None:
    """Run (or resume) a build. Returns the sealed manifest on the rank that sealed it, else None.

    Every option and the dataset are checked before the output is created. An I/O failure (disk
    full, permission denied) becomes a :class:`StorageError` naming the path (exit 74); a row the
    dataset cannot deliver, a :class:`DatasetError` naming its episode, frame and file. Either way
    what was committed stays, and ``--resume`` continues once the cause is fixed.
    """
    try:
        with contextlib.ExitStack() as scope:  # the determinism settings end with the build
            return _build(opts, log, scope)
    except CachekitError:
        raise
    except OSError as e:
        if not e.errno or isinstance(e, FileNotFoundError | NotADirectoryError | IsADirectoryError | FileExistsError):
            raise  # a path that is not there or not what it should be: the input's problem (exit 2)
        raise storage_error(e, opts.out) from e


def _build(opts: BuildOptions, log: Callable[[str], None], scope: contextlib.ExitStack) -> Manifest | None:
    rank, world, barrier = _dist()
    if opts.batch_size <= 0:
        raise ConfigError(f"--batch-size must be positive, got {opts.batch_size}")
    if opts.num_workers < 0:
        raise ConfigError(f"--num-workers must be >= 0, got {opts.num_workers}")
    teacher = load_teacher(opts.teacher, **opts.teacher_options)
    source = open_source(opts.dataset, teacher, root=opts.root, key_overrides=opts.key_overrides, episodes=opts.episodes,
                         video_backend=opts.video_backend)
    teacher.bind(source.role_stats())
    teacher.check_tasks(source.tasks)
    arrays = resolve_arrays(teacher, opts.shard_rows, opts.chunk_rows)
    determinism = scope.enter_context(deterministic())  # from here to the end of the build (see cachekit.determinism)
    provenance = Provenance(
        dataset=DatasetProvenance(repo_id=source.repo_id, root=source.root, revision=source.revision,
                                  codebase_version=str(source.info.get("codebase_version")), fps=source.fps, episodes=source.episodes,
                                  total_frames=source.rows, key_map=source.key_map, action_horizon=source.action_horizon),
        teacher=teacher.provenance(), preprocessing=teacher.preprocessing_config(),
        build=BuildConfig(shard_rows=opts.shard_rows, batch_size=opts.batch_size, num_workers=opts.num_workers,
                          world_size=world, deterministic=determinism),
        software=_software(), created_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )
    done = _create_or_check(opts, arrays, source, provenance, log) if rank == 0 else None
    if world > 1:
        import torch.distributed as dist

        flag = [done is not None]
        dist.broadcast_object_list(flag, src=0)
        if flag[0]:
            return done
    elif done is not None:
        return done
    writer = CacheWriter.open(opts.out)
    pending = [s for s in writer.pending_shards() if s % world == rank]
    try:
        _run(writer, source, teacher, pending, opts, rank)
    finally:
        writer.close()
    barrier()
    if rank != 0:
        return None
    manifest = writer.finish()
    return manifest


def _create_or_check(opts: BuildOptions, arrays: list[ArraySpec], source: Source, provenance: Provenance,
                     log: Callable[[str], None]) -> Manifest | None:
    """Create the store, or check that ``--resume`` may continue it. Returns its manifest if already complete."""
    store = ObjectStore(open_store(opts.out, read_only=True)) if os.path.exists(opts.out) or "://" in opts.out else None
    exists = store is not None and not store.is_empty()
    if exists and opts.resume:
        old = read_manifest(store, opts.out)
        new = Manifest(format=old.format, format_version=old.format_version, status="building", rows=source.rows,
                       shard_rows=opts.shard_rows, arrays=arrays, provenance=provenance)
        differ = _diff_keys(_identity(new), _identity(old))
        if differ:
            raise ResumeMismatchError(f"cannot resume {opts.out}: it was built with other {', '.join(differ)} "
                                      "(rerun with the original settings, or build into a new path)")
        if old.status == "complete":
            # killed after sealing but before the journal was removed, or with a torn write left: tidy up
            removed = remove_leftovers(ObjectStore(open_store(opts.out, read_only=False)), journal=True)
            tidy = f"; removed {len(removed)} leftover object(s) of the build ({', '.join(removed[:3])})" if removed else ""
            log(f"{opts.out} is already complete (fingerprint {old.fingerprint}); nothing to do{tidy}")
            return old
        writer = CacheWriter.open(opts.out, repair=True)
        try:
            pending = writer.pending_shards()
            _check_space(opts.out, writer.pending_bytes())
        finally:
            writer.close()
        log(f"resuming {opts.out}: {old.num_shards - len(pending)} of {old.num_shards} shards already committed")
        return None
    _check_space(opts.out, source.rows * row_bytes(arrays))
    CacheWriter.create(opts.out, arrays=arrays, rows=source.rows, shard_rows=opts.shard_rows, provenance=provenance).close()
    return None


def _check_space(out: str, needed: int) -> None:
    """StorageError when a local output's file system has less free space than ``needed`` bytes.

    ``needed`` is the logical size of what is left to write (the row digests included): an upper
    bound, since the codecs only shrink. Compressible arrays (camera frames) may need less, so a
    build this refuses might have fitted; one it lets through can still fail if others fill the disk.
    """
    if is_url(out):
        return
    free = free_bytes(out)
    if free is not None and free < needed:
        raise StorageError(f"not enough space for {out}: {format_bytes(free)} free there, the build needs up to "
                           f"{format_bytes(needed)} (its logical size; compression only lowers it)")


def _one_line(e: DatasetError) -> str:
    """A DatasetError raised in a DataLoader worker arrives wrapped with the worker's traceback: its
    own message is the last line."""
    text = str(e).strip()
    if "Original Traceback" not in text:
        return text
    last = text.splitlines()[-1]
    prefix = f"{type(e).__module__}.{type(e).__name__}: "
    return last[len(prefix):] if last.startswith(prefix) else last


def _run(writer: CacheWriter, source: Source, teacher: Teacher, shards: list[int], opts: BuildOptions, rank: int) -> None:
    if not shards:
        return
    plan = _batches(shards, writer.manifest.shard_rows, writer.manifest.rows, opts.batch_size)
    loader = torch.utils.data.DataLoader(
        PreparedRows(source, teacher), batch_sampler=[idx for _, idx in plan], num_workers=opts.num_workers,
        collate_fn=collate_rows, prefetch_factor=4 if opts.num_workers else None, multiprocessing_context="spawn" if opts.num_workers else None,
        worker_init_fn=WorkerInit() if opts.num_workers else None,  # workers die with the build, even by SIGKILL
    )
    total = sum(len(idx) for _, idx in plan)
    bar = tqdm(total=total, unit="row", disable=not opts.progress or rank != 0, desc="build", smoothing=0.1)
    parts: dict[str, list[np.ndarray]] = {}
    teacher_names = [a.name for a in writer.manifest.arrays]
    t0 = time.perf_counter()

    def flush(shard: int) -> None:
        data = {k: np.concatenate(v) for k, v in parts.items()}
        digests = data.pop("_source_digest")
        src = xxhash.xxh3_128_hexdigest(np.ascontiguousarray(digests, dtype="<u8").tobytes())
        writer.submit_shard(shard, {k: data[k] for k in teacher_names}, source_digest=src)
        parts.clear()

    batches = iter(loader)
    try:
        _feed(writer, plan, batches, teacher, parts, bar, flush)
    except DatasetError as e:
        raise DatasetError(f"{_one_line(e)} (the shards committed so far stay in {writer.location}: "
                           "rerun with --resume once the dataset is fixed)") from None
    finally:  # stop the workers now, on errors too (torch's private API; absent without workers)
        getattr(batches, "_shutdown_workers", lambda: None)()
    bar.close()
    if opts.progress and rank == 0:
        dt = time.perf_counter() - t0
        tqdm.write(f"built {total} rows in {dt:.1f}s ({total / max(dt, 1e-9):.0f} rows/s)")


def _feed(writer: CacheWriter, plan: list[tuple[int, list[int]]], batches: Any, teacher: Teacher,
          parts: dict[str, list[np.ndarray]], bar: Any, flush: Callable[[int], None]) -> None:
    current = None
    for (shard, idx), batch in zip(plan, batches, strict=True):
        if current is not None and shard != current:
            flush(current)
        current = shard
        tensors = {k: torch.from_numpy(v) for k, v in batch.items() if k.startswith("inputs/")}
        out = teacher.forward(tensors)
        for k, v in out.items():
            batch[k] = to_numpy(v)
        for k, v in batch.items():
            parts.setdefault(k, []).append(v)
        bar.update(len(idx))
    if current is not None:
        flush(current)
    writer.flush()
