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
import itertools
import os
import platform
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import Any, ClassVar

import numpy as np
import torch
import xxhash
from pydantic import Field, field_validator, model_validator
from tqdm import tqdm

from . import __version__
from .codecs import choose_codec, parse_codec
from .compat import shutdown_workers, zarr_drain
from .determinism import deterministic
from .dtypes import to_numpy
from .errors import CachekitError, ConfigError, DatasetError, ResumeMismatchError, StorageError
from .fingerprint import digest_json
from .manifest import read_manifest
from .options import Options
from .schemas import ArraySpec, BuildConfig, CodecChoice, DatasetProvenance, Manifest, Provenance
from .source import PreparedRows, Source, collate_rows, open_source
from .store import ObjectStore, format_bytes, free_bytes, is_url, open_store, storage_error
from .teachers import load_teacher
from .teachers.base import Teacher
from .workers import WorkerInit, decode_context
from .writer import CacheWriter, remove_leftovers, row_bytes

__all__ = ["AUTO_SAMPLE_ROWS", "BuildOptions", "INDEX_ARRAYS", "build", "choose_codecs", "resolve_arrays"]

INDEX_ARRAYS = (
    ("index/episode_index", "episode of the row"),
    ("index/frame_index", "frame within its episode"),
    ("index/source_row", "global row index in the LeRobot dataset"),
    ("index/task_index", "task (instruction) index in the dataset"),
)
#: Arrays whose rows are smaller than this get one chunk per shard: tiny chunks cost more in index
#: entries and decode calls than random access saves.
SMALL_ROW_BYTES = 16 * 1024
#: Rows ``auto`` measures its candidates on: the first rows of the first shard (whole chunks).
AUTO_SAMPLE_ROWS = 32


class BuildOptions(Options):
    """Everything ``cachekit build`` takes; errors name each field by its CLI flag.

    Construction checks every field at once (:class:`~cachekit.errors.ConfigError` naming each bad
    flag); the dataset, teacher and output are checked by :func:`build` before anything is written."""

    _flag_names = True
    _flags: ClassVar[dict[str, str]] = {
        "key_overrides": "--map",
        "codecs": "--codec",
        "progress": "--quiet",
        "teacher_options": "--unnorm-key/--tokenizer/--no-ema/--rotate-180/--jpeg-quality",
        "storage_options": "--storage-option",
    }

    dataset: str
    """LeRobot dataset: a local root, or a repo id resolved under ``root``."""
    teacher: str
    """Checkpoint directory, preset or synthetic teacher name."""
    out: str
    """Cache location: a path or fsspec URL."""
    root: str | None = None
    """Local root of the dataset when ``dataset`` is a repo id."""
    resume: bool = False
    """Continue an interrupted build at ``out``."""
    batch_size: int = Field(8, gt=0)
    """Teacher batch size; part of the build's identity."""
    shard_rows: int = Field(256, gt=0)
    """Rows per shard, the unit of commit, resume and transfer."""
    chunk_rows: int = Field(16, gt=0)
    """Rows per chunk of large arrays; ``shard_rows`` must be a multiple of it."""
    key_overrides: dict[str, str] = Field(default_factory=dict)
    """Dataset key per role (``primary``, ``wrist``, ``state``, ``action``)."""
    episodes: list[int] | None = None
    """Episodes to use (None: all)."""
    num_workers: int = Field(2, ge=0)
    """DataLoader worker processes decoding frames (0: in the build process)."""
    progress: bool = True
    """Show a progress bar (rank 0)."""
    video_backend: str | None = None
    """lerobot's video decoder (None: torchcodec when a system FFmpeg is found, else pyav)."""
    teacher_options: dict[str, Any] = Field(default_factory=dict)
    """Teacher loading options (``unnorm_key``, ``tokenizer``, ``ema``), passed to :func:`load_teacher`."""
    storage_options: dict[str, Any] = Field(default_factory=dict)
    """Options of the output's store: fsspec's for ``s3://`` and other URLs (``endpoint_url``, ``key``, ...)."""
    codecs: dict[str, str] = Field(default_factory=dict)
    """Array name -> codec (``NAME[:LEVEL[:SHUFFLE]]``, e.g. ``none``, ``auto``, ``zstd:3``), overriding the
    teacher's declaration (``--codec ARRAY=NAME``)."""

    @field_validator("codecs")
    @classmethod
    def _codec_names(cls, codecs: dict[str, str]) -> dict[str, str]:
        # the spelling is checked with the other fields; which arrays exist is the teacher's (resolve_arrays)
        bad = []
        for array, text in codecs.items():
            try:
                parse_codec(text)
            except ConfigError as e:
                bad.append(f"--codec {array}={text}: {e}")
        if bad:
            raise ValueError("; ".join(bad))
        return codecs

    @model_validator(mode="after")
    def _whole_chunks(self) -> BuildOptions:
        if self.shard_rows % self.chunk_rows:
            raise ValueError(f"--shard-rows {self.shard_rows} must be a multiple of --chunk-rows {self.chunk_rows}")
        return self


def resolve_arrays(
    teacher: Teacher, shard_rows: int, chunk_rows: int, codecs: dict[str, str] | None = None
) -> list[ArraySpec]:
    """The cache's arrays: the teacher's declarations plus the index arrays, with chunking applied
    and the ``codecs`` overrides (array name -> ``NAME[:LEVEL[:SHUFFLE]]``); ``auto`` stays unresolved."""
    problems = []
    if shard_rows <= 0 or chunk_rows <= 0:
        problems.append(f"--shard-rows ({shard_rows}) and --chunk-rows ({chunk_rows}) must be positive")
    elif shard_rows % chunk_rows:
        problems.append(f"--shard-rows {shard_rows} must be a multiple of --chunk-rows {chunk_rows}")
    if problems:
        raise ConfigError(problems)
    from .dtypes import numpy_dtype

    specs = list(teacher.spec.arrays) + [
        ArraySpec(name=n, dtype="int64", row_shape=(), chunk_rows=1, description=d) for n, d in INDEX_ARRAYS
    ]
    unknown = sorted(set(codecs or {}) - {s.name for s in specs})
    if unknown:
        raise ConfigError(f"--codec names {unknown}, not arrays of this cache ({', '.join(s.name for s in specs)})")
    wanted = {name: parse_codec(text) for name, text in (codecs or {}).items()}
    out = []
    for s in specs:
        row_bytes = int(np.prod(s.row_shape, dtype=np.int64)) * numpy_dtype(s.dtype).itemsize
        out.append(
            s.model_copy(
                update={
                    "chunk_rows": chunk_rows if row_bytes >= SMALL_ROW_BYTES else shard_rows,
                    "codec": wanted.get(s.name, s.codec),
                }
            )
        )
    return out


def choose_codecs(
    arrays: list[ArraySpec],
    source: Source,
    teacher: Teacher,
    shard_rows: int,
    batch_size: int,
    sample: dict[str, np.ndarray] | None = None,
) -> tuple[list[ArraySpec], dict[str, CodecChoice]]:
    """Resolve every ``auto`` codec (:func:`cachekit.codecs.choose_codec`) on the first
    :data:`AUTO_SAMPLE_ROWS` rows of the first shard (whole chunks), prepared as the build prepares
    them; the teacher runs on them only when an ``auto`` array is one of its outputs. Returns the
    arrays with the chosen codecs and the choices, for the manifest; the prepared rows (collated,
    rows ``0..n-1``) are left in ``sample`` when given, so the build need not decode them again."""
    auto = [a for a in arrays if a.codec.name == "auto"]
    if not auto:
        return arrays, {}
    n = _sample_rows(arrays, source.rows, shard_rows)
    prepared = PreparedRows(source, teacher)
    batch = collate_rows([prepared[i] for i in range(n)])
    if any(a.name not in batch for a in auto):  # an output of the teacher: run it on the sample
        tensors = {k: torch.from_numpy(v) for k, v in batch.items() if k.startswith("inputs/")}
        outs = [
            teacher.forward({k: t[b : b + batch_size] for k, t in tensors.items()}) for b in range(0, n, batch_size)
        ]
        batch.update({k: np.concatenate([to_numpy(o[k]) for o in outs]) for k in outs[0]})
    choices = {a.name: choose_codec(batch[a.name], a.chunk_rows) for a in auto}
    if sample is not None:
        sample.update(batch)
    return [a.model_copy(update={"codec": choices[a.name].chosen}) if a.name in choices else a for a in arrays], choices


def _sample_rows(arrays: Sequence[ArraySpec], rows: int, shard_rows: int) -> int:
    """How many leading rows :func:`choose_codecs` prepares (0: no ``auto`` codec)."""
    auto = [a for a in arrays if a.codec.name == "auto"]
    return min(rows, shard_rows, max(AUTO_SAMPLE_ROWS, *(a.chunk_rows for a in auto))) if auto else 0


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
        "rows": m.rows,
        "shard_rows": m.shard_rows,
        "arrays": [a.model_dump(mode="json") for a in m.arrays],
        "dataset": p.dataset.model_dump(mode="json", exclude={"source_digest"}),
        "teacher": p.teacher.model_dump(mode="json"),
        "preprocessing": p.preprocessing,
        "batch_size": p.build.batch_size,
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
    except StorageError:
        _tidy(opts)
        raise
    except CachekitError:
        raise
    except OSError as e:
        if not e.errno or isinstance(e, FileNotFoundError | NotADirectoryError | IsADirectoryError | FileExistsError):
            raise  # a path that is not there or not what it should be: the input's problem (exit 2)
        _tidy(opts)
        raise storage_error(e, opts.out) from e


def _tidy(opts: BuildOptions) -> None:
    """After a storage failure (disk full): let zarr's writes still in flight end, then delete the
    torn temporary files (``*.partial``) they and the failed write left. Committed shards and the
    journal stay for ``--resume``; a failure here leaves the tidying to that resume. One process only:
    under torchrun another rank's temporary file may be a write still in flight."""
    if int(os.environ.get("WORLD_SIZE", "1")) != 1:
        return
    with contextlib.suppress(Exception):
        zarr_drain()
        if not is_url(opts.out) and os.path.isdir(opts.out):
            remove_leftovers(ObjectStore(open_store(opts.out, read_only=False)), journal=False)


def _build(opts: BuildOptions, log: Callable[[str], None], scope: contextlib.ExitStack) -> Manifest | None:
    rank, world, barrier = _dist()
    if opts.num_workers:
        decode_context()  # the fork server imports what the workers need while the teacher loads
    teacher = load_teacher(opts.teacher, **opts.teacher_options)
    source = open_source(
        opts.dataset,
        teacher,
        root=opts.root,
        key_overrides=opts.key_overrides,
        episodes=opts.episodes,
        video_backend=opts.video_backend,
    )
    teacher.bind(source.role_stats())
    teacher.check_tasks(source.tasks)
    arrays = resolve_arrays(teacher, opts.shard_rows, opts.chunk_rows, opts.codecs)
    determinism = scope.enter_context(deterministic())  # from here to the end of the build (see cachekit.determinism)
    provenance = Provenance(
        dataset=DatasetProvenance(
            repo_id=source.repo_id,
            root=source.root,
            revision=source.revision,
            codebase_version=str(source.info.get("codebase_version")),
            fps=source.fps,
            episodes=source.episodes,
            total_frames=source.rows,
            key_map=source.key_map,
            action_horizon=source.action_horizon,
        ),
        teacher=teacher.provenance(),
        preprocessing=teacher.preprocessing_config(),
        build=BuildConfig(
            shard_rows=opts.shard_rows,
            batch_size=opts.batch_size,
            num_workers=opts.num_workers,
            world_size=world,
            deterministic=determinism,
        ),
        software=_software(),
        created_at=datetime.now(UTC).isoformat(timespec="seconds"),
    )
    sample: dict[str, np.ndarray] = {}  # rows auto measured on (rank 0, fresh builds): fed to the teacher as decoded
    early = None
    if world == 1 and not opts.resume and not is_url(opts.out) and not _has_entries(opts.out):
        # A fresh build: every shard is pending, so the decode workers start now and spend their
        # start-up (spawn, imports, opening the dataset: seconds) while this process chooses codecs
        # and creates the store.
        shards = list(range(-(-source.rows // opts.shard_rows)))
        ready = _ready(_batches(shards, opts.shard_rows, source.rows, opts.batch_size),
                       _sample_rows(arrays, source.rows, opts.shard_rows))
        early = (shards, ready, _start_loader(source, teacher, shards, ready, opts))
        scope.callback(_stop, early[2])  # on every exit, errors before the loop included
    done = _create_or_check(opts, arrays, source, teacher, provenance, log, sample) if rank == 0 else None
    if world > 1:
        import torch.distributed as dist

        flag = [done is not None]
        dist.broadcast_object_list(flag, src=0)
        if flag[0]:
            return done
    elif done is not None:
        return done
    writer = CacheWriter.open(opts.out, storage_options=opts.storage_options)
    pending = [s for s in writer.pending_shards() if s % world == rank]
    try:
        _run(writer, source, teacher, pending, opts, rank, sample, early)
    finally:
        writer.close()
    barrier()
    if rank != 0:
        return None
    manifest = writer.finish()
    return manifest


def _create_or_check(
    opts: BuildOptions,
    arrays: list[ArraySpec],
    source: Source,
    teacher: Teacher,
    provenance: Provenance,
    log: Callable[[str], None],
    sample: dict[str, np.ndarray],
) -> Manifest | None:
    """Create the store, or check that ``--resume`` may continue it. Returns its manifest if already
    complete. A fresh build's ``auto`` codecs are chosen here; the rows prepared for it go to ``sample``."""
    store = (
        ObjectStore(open_store(opts.out, read_only=True, storage_options=opts.storage_options))
        if os.path.exists(opts.out) or "://" in opts.out
        else None
    )
    exists = store is not None and not store.is_empty()
    if store is not None and exists and opts.resume:
        old = read_manifest(store, opts.out)
        arrays = _resumed_codecs(arrays, old, opts.out)
        new = Manifest(
            format=old.format,
            format_version=old.format_version,
            status="building",
            rows=source.rows,
            shard_rows=opts.shard_rows,
            arrays=arrays,
            provenance=provenance,
        )
        differ = _diff_keys(_identity(new), _identity(old))
        if differ:
            raise ResumeMismatchError(
                f"cannot resume {opts.out}: it was built with other {', '.join(differ)} "
                "(rerun with the original settings, or build into a new path)"
            )
        if old.status == "complete":
            # killed after sealing but before the journal was removed, or with a torn write left: tidy up
            removed = remove_leftovers(
                ObjectStore(open_store(opts.out, read_only=False, storage_options=opts.storage_options)), journal=True
            )
            tidy = (
                f"; removed {len(removed)} leftover object(s) of the build ({', '.join(removed[:3])})"
                if removed
                else ""
            )
            log(f"{opts.out} is already complete (fingerprint {old.fingerprint}); nothing to do{tidy}")
            return old
        writer = CacheWriter.open(opts.out, repair=True, storage_options=opts.storage_options)
        try:
            pending = writer.pending_shards()
            _check_space(opts.out, writer.pending_bytes())
        finally:
            writer.close()
        log(f"resuming {opts.out}: {old.num_shards - len(pending)} of {old.num_shards} shards already committed")
        return None
    _check_space(opts.out, source.rows * row_bytes(arrays))
    arrays, choices = choose_codecs(arrays, source, teacher, opts.shard_rows, opts.batch_size, sample)
    # what auto chose is recorded in the manifest (codec_choices) and printed by the CLI's summary
    CacheWriter.create(
        opts.out,
        arrays=arrays,
        rows=source.rows,
        shard_rows=opts.shard_rows,
        provenance=provenance,
        storage_options=opts.storage_options,
        codec_choices=choices,
    ).close()
    return None


def _resumed_codecs(arrays: list[ArraySpec], old: Manifest, out: str) -> list[ArraySpec]:
    """The arrays a resumed build continues with: an ``auto`` codec is the one the interrupted build
    chose (its manifest records the choice before any shard is written), never decided again."""
    resolved = []
    for a in arrays:
        if a.codec.name == "auto":
            choice = old.codec_choices.get(a.name)
            if choice is None:
                stored = next((o.codec.name for o in old.arrays if o.name == a.name), "none")
                raise ResumeMismatchError(
                    f"cannot resume {out}: it stores {a.name} with codec {stored}, chosen by hand, "
                    f"not by auto (rerun with --codec {a.name}={stored})"
                )
            a = a.model_copy(update={"codec": choice.chosen})
        resolved.append(a)
    return resolved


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
        raise StorageError(
            f"not enough space for {out}: {format_bytes(free)} free there, the build needs up to "
            f"{format_bytes(needed)} (its logical size; compression only lowers it)"
        )


def _one_line(e: DatasetError) -> str:
    """A DatasetError raised in a DataLoader worker arrives wrapped with the worker's traceback: its
    own message is the last line."""
    text = str(e).strip()
    if "Original Traceback" not in text:
        return text
    last = text.splitlines()[-1]
    prefix = f"{type(e).__module__}.{type(e).__name__}: "
    return last[len(prefix) :] if last.startswith(prefix) else last


def _has_entries(path: str) -> bool:
    """True when ``path`` exists and is not an empty directory."""
    return os.path.exists(path) and (not os.path.isdir(path) or bool(os.listdir(path)))


def _ready(plan: list[tuple[int, list[int]]], n: int) -> int:
    """How many leading batches of ``plan`` lie inside rows ``0..n-1`` (those choose_codecs prepared), contiguously."""
    ready = 0
    while (
        ready < len(plan)
        and plan[ready][1][-1] < n
        and plan[ready][1][0] == (plan[ready - 1][1][-1] + 1 if ready else 0)
    ):
        ready += 1
    return ready


def _start_loader(source: Source, teacher: Teacher, shards: list[int], ready: int, opts: BuildOptions) -> Any:
    """The decode workers' iterator over the batches of ``shards`` after the first ``ready`` (None: no batch left)."""
    plan = _batches(shards, opts.shard_rows, source.rows, opts.batch_size)
    if ready >= len(plan):
        return None  # no workers for a build the sample covers
    loader = torch.utils.data.DataLoader(
        PreparedRows(source, teacher),
        batch_sampler=[idx for _, idx in plan[ready:]],
        num_workers=opts.num_workers,
        collate_fn=collate_rows,
        prefetch_factor=4 if opts.num_workers else None,
        multiprocessing_context=decode_context() if opts.num_workers else None,
        worker_init_fn=WorkerInit() if opts.num_workers else None,  # workers die with the build, even by SIGKILL
    )
    return iter(loader)


def _stop(stream: Any) -> None:
    if stream is not None:
        shutdown_workers(stream)


def _run(
    writer: CacheWriter,
    source: Source,
    teacher: Teacher,
    shards: list[int],
    opts: BuildOptions,
    rank: int,
    sample: dict[str, np.ndarray] | None = None,
    early: tuple[list[int], int, Any] | None = None,
) -> None:
    if not shards:
        return
    plan = _batches(shards, writer.manifest.shard_rows, writer.manifest.rows, opts.batch_size)
    # The leading batches that lie inside ``sample`` (rows 0..n-1, prepared already to choose codecs)
    # are cut from it: the same arrays collate_rows would build, without decoding the rows twice.
    n = len(next(iter(sample.values()))) if sample else 0
    ready = _ready(plan, n)
    cut = [{k: v[idx[0] : idx[-1] + 1] for k, v in (sample or {}).items()} for _, idx in plan[:ready]]
    if early is not None and early[:2] == (shards, ready):  # started before the store was created, for these batches
        stream = early[2]
    else:
        _stop(early[2] if early else None)
        stream = _start_loader(source, teacher, shards, ready, opts)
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

    batches = itertools.chain(cut, stream or ())
    try:
        _feed(writer, plan, batches, teacher, parts, bar, flush)
    except DatasetError as e:
        raise DatasetError(f"{_one_line(e)} (the shards committed so far stay in {writer.location}: "
                           "rerun with --resume once the dataset is fixed)") from None
    finally:  # stop the workers now, on errors too
        _stop(stream)
    bar.close()
    if opts.progress and rank == 0:
        dt = time.perf_counter() - t0
        tqdm.write(f"built {total} rows in {dt:.1f}s ({total / max(dt, 1e-9):.0f} rows/s)")


def _feed(
    writer: CacheWriter,
    plan: list[tuple[int, list[int]]],
    batches: Any,
    teacher: Teacher,
    parts: dict[str, list[np.ndarray]],
    bar: Any,
    flush: Callable[[int], None],
) -> None:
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
