"""The ``cachekit`` command: one subcommand per stage, each a thin wrapper over a library function.

Exit codes (``cachekit.errors.EXIT_*``): 0 success; 1 a check ran and found a difference (verify;
diff: contents differ or a side is damaged); 2 unusable input or usage (a clear one-line error;
``--debug`` shows the traceback); 70 an internal error (an uncaught exception: one line and a hint
to rerun with ``--debug``); 74 an I/O failure (disk full, permission denied, network), naming the
path; 130 interrupted; 141 the output pipe was closed by its reader (quiet). The model-side
subcommands (prune, recover, eval, demo, rollout, stats, bench-latency) live in :mod:`cachekit.cli_models`,
the checkpoint ones (inspect-teacher, import-teacher, the teacher-loading flags) in :mod:`cachekit.cli_teachers`.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from .cli_models import add_model_commands as _add_model_commands
from .cli_models import add_storage_flags as _storage_flags
from .cli_models import emit as _emit
from .cli_models import storage_options as _storage_options
from .cli_teachers import add_checkpoint_commands as _add_checkpoint_commands
from .cli_teachers import teacher_flags as _teacher_flags
from .cli_teachers import teacher_options as _teacher_options

if TYPE_CHECKING:
    from .schemas.manifest import CodecSpec

__all__ = ["main"]


def cmd_toy_dataset(a: argparse.Namespace) -> int:
    """Write the embedded toy LeRobot dataset."""
    from .toy import make_toy_dataset

    root = make_toy_dataset(a.out, episodes=a.episodes, seed=a.seed, image_size=a.image_size, fps=a.fps,
                            max_steps=a.max_steps, goal_camera=a.goal_camera)
    result = {"root": str(root), "episodes": a.episodes, "seed": a.seed, "image_size": a.image_size, "fps": a.fps,
              "max_steps": a.max_steps, "goal_camera": a.goal_camera}
    _emit(result, a.json, f"wrote toy LeRobot dataset ({a.episodes} episodes, seed {a.seed}) to {root}")
    return 0


def cmd_init_teacher(a: argparse.Namespace) -> int:
    """Save a built-in transformer preset as a checkpoint directory."""
    from .errors import TeacherError
    from .teachers import PrismaticTeacher, load_teacher, save_teacher

    teacher = load_teacher(a.preset)
    if not isinstance(teacher, PrismaticTeacher):
        raise TeacherError(
            f"{a.preset} is not a transformer preset (tiny-oft, tiny-cogact); synthetic teachers need no checkpoint"
        )
    path, digest = save_teacher(teacher, a.out), teacher.provenance().weights_digest
    _emit(
        {"preset": a.preset, "path": str(path), "weights_digest": digest},
        a.json,
        f"saved {a.preset} to {path} (weights {digest})",
    )
    return 0


def cmd_build(a: argparse.Namespace) -> int:
    """Run or resume a build."""
    from .build import BuildOptions, build
    from .source import parse_key_overrides

    opts = BuildOptions(
        dataset=a.dataset, root=a.root, teacher=a.teacher, out=a.out, resume=a.resume, batch_size=a.batch_size,
        shard_rows=a.shard_rows, chunk_rows=a.chunk_rows, key_overrides=parse_key_overrides(a.map),
        episodes=_episodes(a.episodes), num_workers=a.num_workers, progress=not a.quiet, video_backend=a.video_backend,
        teacher_options=_teacher_options(a), storage_options=_storage_options(a),
        codecs=_codecs(a.codec),
    )
    manifest = build(opts, log=lambda s: print(s, file=sys.stderr))
    if manifest is not None:
        _emit(
            {
                "location": a.out,
                "rows": manifest.rows,
                "shards": manifest.num_shards,
                "fingerprint": manifest.fingerprint,
                "codec_choices": {name: _codec_text(c.chosen) for name, c in manifest.codec_choices.items()},
            },
            a.json,
            f"cache {a.out}: {manifest.rows} rows, {manifest.num_shards} shards, fingerprint {manifest.fingerprint}"
            + "".join(
                f"\n  codec auto for {name}: {_codec_text(c.chosen)} (ratio {c.ratio:.2f} on {c.sample_rows} rows)"
                for name, c in manifest.codec_choices.items()
            ),
        )
    return 0


def _codec_text(spec: CodecSpec) -> str:
    """``none``, or ``zstd:1`` / ``blosc-lz4:5:byte`` as ``--codec`` spells it."""
    if spec.name == "none":
        return "none"
    return f"{spec.name}:{spec.level}" + (f":{spec.shuffle}" if spec.shuffle != "none" else "")


def _codecs(items: list[str]) -> dict[str, str]:
    """``["inputs/image_primary=none", ...]`` -> ``{"inputs/image_primary": "none"}`` (checked by the build)."""
    from .errors import ConfigError

    out: dict[str, str] = {}
    for item in items:
        name, sep, codec = item.partition("=")
        if not sep or not name or not codec:
            raise ConfigError(f"--codec expects ARRAY=NAME, e.g. inputs/image_primary=zstd:3, got {item!r}")
        out[name] = codec
    return out


def _episodes(text: str | None) -> list[int] | None:
    if not text:
        return None
    from .errors import ConfigError

    out: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.partition("-")
        try:
            first, last = (int(lo), int(hi)) if sep else (int(lo), int(lo))
        except ValueError:
            raise ConfigError(f"--episodes expects e.g. '0-9,12', got {text!r}") from None
        if last < first:
            raise ConfigError(f"--episodes: range {part!r} is reversed (did you mean {last}-{first}?)")
        out += list(range(first, last + 1))
    return out


def cmd_plan(a: argparse.Namespace) -> int:
    """Estimate a build's size and time."""
    from .plan import format_plan, plan
    from .source import parse_key_overrides

    p = plan(a.teacher, dataset=a.dataset, root=a.root, rows=a.rows, key_overrides=parse_key_overrides(a.map),
             shard_rows=a.shard_rows, chunk_rows=a.chunk_rows, batch_size=a.batch_size, sample_rows=a.sample_rows,
             num_workers=a.num_workers, teacher_options=_teacher_options(a))
    _emit(p, a.json, format_plan(p))
    return 0


def cmd_info(a: argparse.Namespace) -> int:
    """Describe a cache."""
    from .info import cache_info, format_info

    info = cache_info(a.cache, storage_options=_storage_options(a))
    _emit(info, a.json, format_info(info))
    return 0


def cmd_verify(a: argparse.Namespace) -> int:
    """Check integrity: every row digest and fingerprint."""
    from .verify import verify

    if a.recompute:
        return _recompute(a)
    given = [flag for flag, dest in _RECOMPUTE_ONLY if getattr(a, dest) is not None and getattr(a, dest) is not False]
    if given:
        from .errors import ConfigError

        verb = "applies" if len(given) == 1 else "apply"
        raise ConfigError(f"{', '.join(given)} {verb} only with --recompute (rerunning the teacher); "
                          "without it verify checks stored digests and needs no teacher")
    rep = verify(a.cache, workers=a.threads, storage_options=_storage_options(a))
    lines = [
        f"{p.array} shard {p.shard}: {p.kind}: {p.detail}" + (f" (rows {p.rows})" if p.rows else "")
        for p in rep.problems
    ]
    if rep.strays:  # a warning: no reader or server returns them, but they take space and confuse copies
        lines.append(
            f"warning: {len(rep.strays)} stray object(s) that are no part of the cache: {', '.join(rep.strays[:5])}"
            + (" ..." if len(rep.strays) > 5 else "")
            + " (never read or served; `cachekit build ... --resume` removes "
            "a crashed build's journal and *.partial files)"
        )
    status = "OK" if rep.ok else "FAILED"
    text = "\n".join([*lines, f"verify {status}: {rep.location}: {rep.shards} shards x {rep.arrays} arrays, "
                      f"fingerprint {rep.recomputed_fingerprint or '(not recomputed)'}"
                      + ("" if rep.ok or not rep.recomputed_fingerprint else f" (manifest says {rep.fingerprint})")])
    _emit(rep.to_json(), a.json, text)
    return 0 if rep.ok else 1


def _recompute(a: argparse.Namespace) -> int:
    from .errors import ConfigError
    from .recompute import recompute

    if not a.teacher:
        raise ConfigError("--recompute needs --teacher (the checkpoint directory or name the cache was built with)")
    if a.shards in (None, "all"):
        count = None
    else:
        try:
            count = int(a.shards)
        except ValueError:
            raise ConfigError(f"--shards takes a number of shards or 'all', got {a.shards!r}") from None
    rep = recompute(a.cache, a.teacher, shards=count, seed=a.seed or 0, tolerance_ulps=a.tolerance or 0, force=a.force,
                    teacher_options=_teacher_options(a), storage_options=_storage_options(a))
    lines = [f"{r.array}: {r.differing} of {r.elements} elements differ ({r.fraction_differing:.2%}), "
             f"max {r.max_ulps} ulps, max |diff| {r.max_abs_diff:g}" for r in rep.arrays]
    status = "OK" if rep.ok else "FAILED"
    tol = "bitwise" if rep.tolerance_ulps == 0 else f"within {rep.tolerance_ulps} ulps"
    lines.append(
        f"recompute {status} ({tol}): {len(rep.shards)} shard(s) {rep.shards[:10]} of {rep.location} with {rep.teacher}"
        + (" (forced: teacher digests differ)" if rep.forced else "")
    )
    _emit(rep.to_json(), a.json, "\n".join(lines))
    return 0 if rep.ok else 1


# verify's flags that mean something only when the teacher is rerun: (flag, argparse dest)
_RECOMPUTE_ONLY = (
    ("--shards", "shards"),
    ("--teacher", "teacher"),
    ("--tolerance", "tolerance"),
    ("--seed", "seed"),
    ("--force", "force"),
    ("--unnorm-key", "unnorm_key"),
    ("--tokenizer", "tokenizer"),
    ("--no-ema", "no_ema"),
    ("--rotate-180", "rotate_180"),
    ("--jpeg-quality", "jpeg_quality"),
)


def cmd_diff(a: argparse.Namespace) -> int:
    """Compare two caches by verified content."""
    from .verify import diff

    rep = diff(a.a, a.b, workers=a.threads, storage_options=_storage_options(a))
    lines = []
    for which, loc, problems in (("first", rep.a, rep.damaged_a), ("second", rep.b, rep.damaged_b)):
        for p in problems:
            where = f" shard {p.shard}" if p.shard is not None else ""
            lines.append(
                f"damaged ({which} cache, {loc}): {p.array}{where}: {p.kind}: {p.detail}"
                + (f" (rows {p.rows})" if p.rows else "")
            )
    for d in rep.arrays:
        if d.identical:
            continue
        mad = "unreadable (damaged)" if d.max_abs_diff is None else d.max_abs_diff
        extra = (f", {d.differing_rows} rows in shards {d.differing_shards[:10]}, first rows {d.first_rows}, "
                 f"max |diff| {mad}") if d.differing_rows else ""
        lines.append(f"{d.array}: {d.detail}{extra}")
    if rep.identical:
        lines.append("identical content")
    elif rep.damaged_a or rep.damaged_b:
        sides = " and ".join(w for w, p in (("first", rep.damaged_a), ("second", rep.damaged_b)) if p)
        lines.append(f"not identical: the {sides} cache {'is' if ' and ' not in sides else 'are'} damaged "
                     "(its stored bytes do not match its manifest; run cachekit verify)")
    else:
        lines.append(f"caches differ ({rep.fingerprint_a} vs {rep.fingerprint_b})")
    _emit(rep.to_json(), a.json, "\n".join(lines))
    return 0 if rep.identical else 1


def cmd_serve(a: argparse.Namespace) -> int:
    """Serve every complete cache under ROOT over HTTP, read-only, until interrupted."""
    from pathlib import Path

    from .server import ServerConfig, serve

    serve(ServerConfig(root=Path(a.root), host=a.host, port=a.port, workers=a.workers,
                       token_file=Path(a.token_file) if a.token_file else None, max_connections=a.max_connections,
                       header_timeout=a.header_timeout))
    return 0


def _parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(
        prog="cachekit", description="Teacher caches for offline VLA recovery: build, verify, read, serve."
    )
    p.add_argument("--version", action="version", version=f"cachekit {__version__}")
    p.add_argument(
        "--debug", action="store_true", help="show full tracebacks instead of one-line errors (before or after COMMAND)"
    )
    # every subcommand accepts --debug too; SUPPRESS keeps a subcommand from resetting one given before it
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--debug",
        action="store_true",
        default=argparse.SUPPRESS,
        help="show full tracebacks instead of one-line errors",
    )
    sub = _Subcommands(p.add_subparsers(dest="command", required=True, metavar="COMMAND"), common)

    t = sub.add_parser("toy-dataset", help="write the embedded toy LeRobot v3 dataset")
    t.add_argument("out", help="output directory (must not exist)")
    t.add_argument("--episodes", type=int, default=8, help="episodes to record (default 8: builds in seconds)")
    t.add_argument("--seed", type=int, default=0, help="seed of scene layouts and expert noise (default 0)")
    t.add_argument("--image-size", type=int, default=64, help="camera resolution in pixels (default 64, square)")
    t.add_argument("--fps", type=int, default=10, help="frames per second recorded (default 10, as the LIBERO ports)")
    t.add_argument("--max-steps", type=int, default=60, help="episode cap in steps (default 60, the toy world's; "
                   "an episode ends 3 frames after the expert first succeeds)")
    t.add_argument("--goal-camera", action="store_true", help="also record observation.images.goal_image, the "
                   "CogACT toy teacher's view (centred on the end effector, only the named target drawn)")
    t.add_argument("--json", action="store_true", help="print the result as JSON")
    t.set_defaults(func=cmd_toy_dataset)

    it = sub.add_parser(
        "init-teacher", help="save a seeded transformer preset (tiny-oft, tiny-cogact) as a checkpoint directory"
    )
    it.add_argument("preset", help="tiny-oft or tiny-cogact")
    it.add_argument("out", help="checkpoint directory to create (config.json, model.safetensors, tokenizer)")
    it.add_argument("--json", action="store_true", help="print the result as JSON")
    it.set_defaults(func=cmd_init_teacher)

    b = sub.add_parser("build", help="one teacher pass over a LeRobot dataset into a cache")
    b.add_argument(
        "--dataset",
        required=True,
        help="LeRobot dataset: a local root, or a repo id (resolved locally, never downloaded)",
    )
    b.add_argument("--root", help="local root of the dataset when --dataset is a repo id")
    b.add_argument(
        "--teacher",
        required=True,
        help="teacher: checkpoint directory, preset (tiny-oft, tiny-cogact) or synthetic-oft / synthetic-cogact",
    )
    b.add_argument("--out", required=True, help="cache location: a path or fsspec URL; must not exist unless --resume")
    b.add_argument(
        "--resume", action="store_true", help="continue an interrupted build at --out from its last committed shard"
    )
    b.add_argument(
        "--batch-size",
        type=int,
        default=8,
        help="teacher batch size (default 8, OpenVLA-OFT's per-GPU batch); part of the build's identity",
    )
    b.add_argument(
        "--shard-rows",
        type=int,
        default=256,
        help="rows per shard, the unit of commit/resume/transfer (default 256: ~200 MB of OFT rows)",
    )
    b.add_argument(
        "--chunk-rows",
        type=int,
        default=16,
        help="rows per chunk of large arrays, the unit of random reads (default 16)",
    )
    b.add_argument(
        "--map",
        action="append",
        default=[],
        metavar="ROLE=KEY",
        help="dataset key for a role (primary, wrist, state, action); repeatable",
    )
    b.add_argument("--episodes", help="episodes to use, e.g. '0-9,12' (default all)")
    b.add_argument(
        "--codec",
        action="append",
        default=[],
        metavar="ARRAY=NAME",
        help="codec of one array, NAME[:LEVEL[:SHUFFLE]]: none, auto, blosc-lz4, blosc-zstd, zstd (e.g. "
        "inputs/image_primary=zstd:3, blosc-lz4:5:byte); repeatable. Default: the teacher's (frames auto: the "
        "build measures the candidates on the first shard and keeps one only if it saves >= 20%% and decodes "
        ">= 1 GB/s, else none); codecs never change the fingerprint",
    )
    b.add_argument(
        "--num-workers",
        type=int,
        default=2,
        help="DataLoader worker processes decoding frames beside the teacher "
        "(default 2; 0 decodes in the build process); not part of the cache's identity",
    )
    b.add_argument(
        "--video-backend",
        help="lerobot video decoder: torchcodec or pyav (default: torchcodec when a system "
        "FFmpeg is found, else pyav, which bundles its own)",
    )
    _teacher_flags(b)
    _storage_flags(b, "--out")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--json", action="store_true", help="print the result as JSON")
    b.set_defaults(func=cmd_build)

    pl = sub.add_parser("plan", help="rows, bytes per array, estimated stored size and build time, before building")
    pl.add_argument("--teacher", required=True, help="teacher name or checkpoint directory")
    pl.add_argument("--dataset", help="LeRobot dataset (as for build); measures codecs and speed on a sample")
    pl.add_argument("--root", help="local root of the dataset when --dataset is a repo id")
    pl.add_argument("--rows", type=int, help="plan for this many rows (default: the dataset's)")
    pl.add_argument(
        "--map", action="append", default=[], metavar="ROLE=KEY", help="dataset key for a role, as for build"
    )
    pl.add_argument("--shard-rows", type=int, default=256, help="rows per shard (default 256)")
    pl.add_argument("--chunk-rows", type=int, default=16, help="rows per chunk of large arrays (default 16)")
    pl.add_argument("--batch-size", type=int, default=8, help="teacher batch size for the measured run (default 8)")
    pl.add_argument(
        "--sample-rows", type=int, default=32, help="rows decoded and run for the measurements (default 32)"
    )
    pl.add_argument(
        "--num-workers",
        type=int,
        default=2,
        help="decode worker processes the estimate assumes, as build's (default 2)",
    )
    _teacher_flags(pl)
    pl.add_argument("--json", action="store_true", help="print JSON")
    pl.set_defaults(func=cmd_plan)

    i = sub.add_parser("info", help="rows, arrays, codecs, sizes, provenance and fingerprint of a cache")
    i.add_argument("cache", help="cache path or fsspec URL")
    _storage_flags(i)
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=cmd_info)

    v = sub.add_parser(
        "verify", help="recompute every fingerprint and check storage integrity (exit 1 on any difference)"
    )
    v.add_argument("cache", help="cache path or fsspec URL")
    v.add_argument("--threads", "--workers", dest="threads", type=int, default=os.cpu_count() or 2, metavar="N",
                   help="threads checking shards in parallel (default: CPU count; --workers is the old spelling)")
    v.add_argument("--json", action="store_true", help="print JSON")
    v.add_argument(
        "--recompute",
        action="store_true",
        help="also rerun --teacher on sampled shards (--shards) from the cached inputs and compare its outputs",
    )
    v.add_argument(
        "--shards", metavar="N|all", help="with --recompute: how many shards, sampled by --seed (default all)"
    )
    v.add_argument(
        "--teacher", help="with --recompute: the teacher (name or checkpoint directory) the cache was built with"
    )
    v.add_argument("--tolerance", type=int, metavar="ULPS",
                   help="with --recompute: accept differences up to this many ulps (default 0: bitwise)")
    v.add_argument("--seed", type=int, help="with --recompute: seed of the shard sample (default 0)")
    v.add_argument(
        "--force",
        action="store_true",
        help="with --recompute: compare even if the teacher's digests differ from the manifest",
    )
    _teacher_flags(v)
    _storage_flags(v)
    v.set_defaults(func=cmd_verify)

    d = sub.add_parser(
        "diff", help="compare two caches by verified content (exit 1 when they differ or either is damaged)"
    )
    d.add_argument("a", help="first cache")
    d.add_argument("b", help="second cache")
    d.add_argument(
        "--threads",
        "--workers",
        dest="threads",
        type=int,
        default=os.cpu_count() or 2,
        metavar="N",
        help="threads checking shards per cache, as for verify (default: CPU count; --workers is the old spelling)",
    )
    _storage_flags(d, "both caches (one set for the two)")
    d.add_argument("--json", action="store_true", help="print JSON")
    d.set_defaults(func=cmd_diff)

    s = sub.add_parser(
        "serve", help="serve every complete cache under ROOT over HTTP, read-only; each is a Zarr v3 store"
    )
    s.add_argument("root", help="directory holding caches (at depth 1 or 2); nothing outside it is ever served")
    s.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1: loopback only, so exposing caches is a deliberate choice)",
    )
    s.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    s.add_argument("--token-file", help="file holding the bearer token clients must send (default: no authentication)")
    s.add_argument(
        "--workers",
        type=int,
        default=1,
        help="server processes (not threads) sharing the port (default 1; more serve "
        "more concurrent streams, up to the cores)",
    )
    s.add_argument(
        "--max-connections",
        type=int,
        default=1024,
        help="open connections per worker (default 1024); beyond it, connections waiting for a request are closed "
        "oldest first",
    )
    s.add_argument("--header-timeout", type=float, default=10.0, metavar="SECONDS",
                   help="time a connection has to send a complete request head (default 10 s); then it is closed")
    s.set_defaults(func=cmd_serve)

    _add_checkpoint_commands(sub)
    _add_model_commands(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring, and ``cachekit.errors``)."""
    parser = _parser()
    args, extra = parser.parse_known_args(argv)
    if extra:
        if getattr(args, "recompute", False):  # verify CACHE --recompute 2: the count is no longer --recompute's
            parser.error(f"unrecognized arguments: {' '.join(extra)} (--recompute takes no value; "
                         "the number of shards is --shards N)")
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    from . import errors as E

    try:
        code = int(args.func(args))
        sys.stdout.flush()  # a closed pipe must fail here, inside the handler, not at interpreter exit
        return code
    except KeyboardInterrupt:
        print("cachekit: interrupted", file=sys.stderr)
        return E.EXIT_INTERRUPTED
    except BrokenPipeError:
        _drop_stdout()
        return E.EXIT_PIPE
    except E.CachekitError as e:
        if args.debug:
            raise
        print(f"cachekit {args.command}: error: {e}", file=sys.stderr)
        return e.exit_code
    except (FileNotFoundError, NotADirectoryError, IsADirectoryError, FileExistsError, ValueError) as e:
        if args.debug:  # a path that is not there, or a value that is wrong: unusable input
            raise
        print(f"cachekit {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return E.EXIT_USAGE
    except OSError as e:  # disk full, permission denied, I/O error, network: not the input's fault
        if args.debug:
            raise
        from .store import describe_os_error

        # the command's output path, when the failing call did not name one (lerobot's writers do not)
        print(f"cachekit {args.command}: error: {describe_os_error(e, getattr(args, 'out', None))}", file=sys.stderr)
        return E.EXIT_IO
    except Exception as e:  # a bug: say so in one line, the traceback is one flag away
        if args.debug:
            raise
        print(
            f"cachekit {args.command}: internal error: {type(e).__name__}: {e} "
            f"(a bug in cachekit; rerun with 'cachekit --debug {args.command} ...' for the traceback)",
            file=sys.stderr,
        )
        return E.EXIT_INTERNAL


def _one_line(e: Exception) -> str:
    """An input error in one line: a pydantic ValidationError (options or a document that failed its
    model) as every bad field at once, anything else as ``Type: message``."""
    from pydantic import ValidationError

    if isinstance(e, ValidationError):
        from .options import validation_problems

        return f"invalid {e.title}: {'; '.join(validation_problems(e))}"
    return f"{type(e).__name__}: {e}"


class _Subcommands:
    """``add_subparsers()``'s action, adding the shared flags (``--debug``) to every subcommand."""

    def __init__(self, action: Any, common: argparse.ArgumentParser):
        self.action, self.common = action, common

    def add_parser(self, name: str, **kw: Any) -> argparse.ArgumentParser:
        return self.action.add_parser(name, parents=[self.common], **kw)


def _drop_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush of a closed pipe stays quiet."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (tests capture into StringIO)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)
