"""The ``cachekit`` command: one subcommand per stage, each a thin wrapper over a library function.

Exit codes (``cachekit.errors.EXIT_*``): 0 success; 1 a check ran and found a difference (verify;
diff: contents differ or a side is damaged); 2 unusable input or usage (a clear one-line error;
``--debug`` shows the traceback); 70 an internal error (an uncaught exception: one line and a hint
to rerun with ``--debug``); 74 an I/O failure (disk full, permission denied, network), naming the
path; 130 interrupted; 141 the output pipe was closed by its reader (quiet).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

__all__ = ["main"]


def _emit(obj: Any, as_json: bool, text: str) -> None:
    print(json.dumps(obj, indent=2, default=str) if as_json else text)


def cmd_toy_dataset(a: argparse.Namespace) -> int:
    """Write the embedded toy LeRobot dataset."""
    from .toy import make_toy_dataset

    root = make_toy_dataset(a.out, episodes=a.episodes, seed=a.seed, image_size=a.image_size)
    print(f"wrote toy LeRobot dataset ({a.episodes} episodes, seed {a.seed}) to {root}")
    return 0


def cmd_init_teacher(a: argparse.Namespace) -> int:
    """Save a built-in transformer preset as a checkpoint directory."""
    from .errors import TeacherError
    from .teachers import PrismaticTeacher, load_teacher, save_teacher

    teacher = load_teacher(a.preset)
    if not isinstance(teacher, PrismaticTeacher):
        raise TeacherError(f"{a.preset} is not a transformer preset (tiny-oft, tiny-cogact); synthetic teachers need no checkpoint")
    path = save_teacher(teacher, a.out)
    print(f"saved {a.preset} to {path} (weights {teacher.provenance().weights_digest})")
    return 0


def cmd_build(a: argparse.Namespace) -> int:
    """Run or resume a build."""
    from .build import BuildOptions, build
    from .source import parse_key_overrides

    opts = BuildOptions(
        dataset=a.dataset, root=a.root, teacher=a.teacher, out=a.out, resume=a.resume, batch_size=a.batch_size,
        shard_rows=a.shard_rows, chunk_rows=a.chunk_rows, key_overrides=parse_key_overrides(a.map),
        episodes=_episodes(a.episodes), num_workers=a.num_workers, progress=not a.quiet, video_backend=a.video_backend,
        teacher_options=_teacher_options(a),
    )
    manifest = build(opts, log=lambda s: print(s, file=sys.stderr))
    if manifest is not None:
        _emit({"location": a.out, "rows": manifest.rows, "shards": manifest.num_shards, "fingerprint": manifest.fingerprint},
              a.json, f"cache {a.out}: {manifest.rows} rows, {manifest.num_shards} shards, fingerprint {manifest.fingerprint}")
    return 0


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

    info = cache_info(a.cache)
    _emit(info, a.json, format_info(info))
    return 0


def cmd_verify(a: argparse.Namespace) -> int:
    """Check integrity: every row digest and fingerprint."""
    from .verify import verify

    if a.recompute is not None:
        return _recompute(a)
    rep = verify(a.cache, workers=a.workers)
    lines = [f"{p.array} shard {p.shard}: {p.kind}: {p.detail}" + (f" (rows {p.rows})" if p.rows else "") for p in rep.problems]
    if rep.strays:  # a warning: no reader or server returns them, but they take space and confuse copies
        lines.append(f"warning: {len(rep.strays)} stray object(s) that are no part of the cache: {', '.join(rep.strays[:5])}"
                     + (" ..." if len(rep.strays) > 5 else "") + " (never read or served; `cachekit build ... --resume` removes "
                     "a crashed build's journal and *.partial files)")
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
    if a.recompute == "all":
        count = None
    else:
        try:
            count = int(a.recompute)
        except ValueError:
            raise ConfigError(f"--recompute takes a number of shards or 'all', got {a.recompute!r}") from None
    rep = recompute(a.cache, a.teacher, shards=count, seed=a.seed, tolerance_ulps=a.tolerance, force=a.force,
                    teacher_options=_teacher_options(a))
    lines = [f"{r.array}: {r.differing} of {r.elements} elements differ ({r.fraction_differing:.2%}), "
             f"max {r.max_ulps} ulps, max |diff| {r.max_abs_diff:g}" for r in rep.arrays]
    status = "OK" if rep.ok else "FAILED"
    tol = "bitwise" if rep.tolerance_ulps == 0 else f"within {rep.tolerance_ulps} ulps"
    lines.append(f"recompute {status} ({tol}): {len(rep.shards)} shard(s) {rep.shards[:10]} of {rep.location} with {rep.teacher}"
                 + (" (forced: teacher digests differ)" if rep.forced else ""))
    _emit(rep.to_json(), a.json, "\n".join(lines))
    return 0 if rep.ok else 1


def cmd_diff(a: argparse.Namespace) -> int:
    """Compare two caches by verified content."""
    from .verify import diff

    rep = diff(a.a, a.b, workers=a.workers)
    lines = []
    for which, loc, problems in (("first", rep.a, rep.damaged_a), ("second", rep.b, rep.damaged_b)):
        for p in problems:
            where = f" shard {p.shard}" if p.shard is not None else ""
            lines.append(f"damaged ({which} cache, {loc}): {p.array}{where}: {p.kind}: {p.detail}" + (f" (rows {p.rows})" if p.rows else ""))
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


# -- published checkpoints (issue 9): teacher-loading flags, inspect-teacher, import-teacher -------------


def _teacher_flags(p: argparse.ArgumentParser) -> None:
    """The flags that say how to load a checkpoint teacher (build, plan, verify --recompute, inspect/import)."""
    p.add_argument("--unnorm-key", help="dataset in the checkpoint's dataset_statistics.json to normalize with "
                   "(default: its only one; libero_10 also finds libero_10_no_noops)")
    p.add_argument("--tokenizer", metavar="DIR", help="Llama-2 tokenizer directory for a CogACT checkpoint (none ships with it)")
    p.add_argument("--no-ema", action="store_true", help="CogACT: use the raw action-model weights, not their EMA (default: EMA when present, as evaluated)")
    p.add_argument("--rotate-180", action="store_true", help="rotate frames by 180 degrees before preprocessing (LIBERO renders upside down and "
                   "OFT's eval flips them; LeRobot LIBERO ports store them already flipped, so the default is off)")
    p.add_argument("--jpeg-quality", type=int, metavar="Q", help="JPEG round trip at quality Q before resizing, as OFT's LIBERO eval "
                   "does (95); default none: the ports' frames already went through JPEG once")


def _teacher_options(a: argparse.Namespace) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if getattr(a, "unnorm_key", None):
        out["unnorm_key"] = a.unnorm_key
    if getattr(a, "tokenizer", None):
        out["tokenizer"] = a.tokenizer
    if getattr(a, "no_ema", False):
        out["ema"] = False
    if getattr(a, "rotate_180", False):
        out["rotate_180"] = True
    if getattr(a, "jpeg_quality", None) is not None:
        out["jpeg_quality"] = a.jpeg_quality
    return out


def cmd_inspect_teacher(a: argparse.Namespace) -> int:
    """Describe a teacher checkpoint: family, layout, config, parameters per part, statistics, key mapping."""
    from .teachers.inspect import format_inspection, inspect_teacher

    info = inspect_teacher(a.src, **_teacher_options(a))
    _emit(info, a.json, format_inspection(info))
    return 0


def cmd_import_teacher(a: argparse.Namespace) -> int:
    """Rewrite a checkpoint in cachekit's own layout."""
    from .teachers.inspect import import_teacher

    path, digest = import_teacher(a.src, a.out, **_teacher_options(a))
    print(f"imported {a.src} into {path} (weights {digest})")
    return 0


def _add_checkpoint_commands(sub: Any) -> None:
    it = sub.add_parser("inspect-teacher", help="family, config, parameter counts, statistics keys and key mapping of a teacher checkpoint")
    it.add_argument("src", help="checkpoint directory (upstream OpenVLA-OFT / CogACT as published, or cachekit's layout)")
    _teacher_flags(it)
    it.add_argument("--json", action="store_true", help="print JSON")
    it.set_defaults(func=cmd_inspect_teacher)
    im = sub.add_parser("import-teacher", help="rewrite a teacher checkpoint in cachekit's layout (one safetensors file: fast digest, lazy load)")
    im.add_argument("src", help="checkpoint directory (upstream or cachekit layout)")
    im.add_argument("out", help="directory to create (config.json, model.safetensors, tokenizer, dataset_statistics.json)")
    _teacher_flags(im)
    im.set_defaults(func=cmd_import_teacher)


def cmd_demo(a: argparse.Namespace) -> int:
    """The README's first command: the paper in miniature (train, cache, prune, recover, evaluate, table, plot)."""
    from .demo import run_demo
    from .prune.run import parse_ratios

    return run_demo(a.out, fresh=a.fresh, family=a.family, seed=a.seed, episodes=a.episodes, teacher_steps=a.teacher_steps,
                    ratios=tuple(parse_ratios(a.ratios)), criteria=tuple(c.strip() for c in a.criteria.split(",") if c.strip()),
                    recovery_seeds=tuple(int(k) for k in a.recovery_seeds.split(",")), recovery_steps=a.recovery_steps,
                    rollout_episodes=a.rollout_episodes, variants=a.variants, progress=not a.quiet)


# -- closed loop: rollout, stats, bench-latency (cachekit.loop) ------------------------------------


def cmd_rollout(a: argparse.Namespace) -> int:
    """Closed-loop episodes of one model from a seeded list of initial states; outcomes as CSV and JSON."""
    from .loop.policy import load_policy
    from .loop.rollout import rollout, write_outcomes

    policy = load_policy(a.model, stats=a.stats, execute=a.execute, device=a.device)
    rep = rollout(policy, env=a.env, episodes=a.episodes, variants=a.variants, seed=a.seed, max_steps=a.max_steps,
                  progress=not a.quiet)
    js, cs = write_outcomes(rep, a.out)
    _emit(rep.to_json(), a.json, f"{rep.model} on {rep.env}: {sum(o.success for o in rep.outcomes)}/{len(rep.outcomes)} "
          f"successful ({100 * rep.success_rate:.1f}%) in {rep.wall_s:.1f} s; outcomes in {js} and {cs}")
    return 0


def cmd_stats(a: argparse.Namespace) -> int:
    """Paired comparison of two outcome files: McNemar's exact test, optionally the clustered t-test."""
    from .loop.stats import compare_files, format_stats

    s = compare_files(a.a, a.b, clustered=a.clustered)
    _emit(s.to_json(), a.json, format_stats(s))
    return 0


def cmd_bench_latency(a: argparse.Namespace) -> int:
    """Latency and memory of one full policy query, and the teacher-to-student ratios."""
    from .loop.latency import bench_latency, format_latency

    rep = bench_latency(a.model, teacher=a.teacher, batch=a.batch, device=a.device, passes=a.passes, repeats=a.repeats,
                        warmup=a.warmup, threads=a.threads)
    _emit(rep.to_json(), a.json, format_latency(rep))
    return 0


def _loop_parsers(sub: Any) -> None:
    r = sub.add_parser("rollout", help="closed-loop episodes of a model (or the scripted expert) from seeded initial states")
    r.add_argument("--model", required=True, help="model directory (teacher, pruned or recovered student) or 'expert' (the toy world's scripted expert)")
    r.add_argument("--env", default="toy", help="world: toy (default, embedded), or a LIBERO suite (libero_10, libero_spatial, ...; needs hf-libero and its assets)")
    r.add_argument("--episodes", type=int, default=50, help="initial states (default 50); N x K episodes in all")
    r.add_argument("--variants", type=int, default=1, help="variants per initial state, K (toy: target colours, at most 4; default 1); clusters for stats --clustered")
    r.add_argument("--seed", type=int, default=0, help="seed of the initial states (default 0); the same seed pairs the episodes of two models")
    r.add_argument("--stats", help="cache (or LeRobot dataset) whose action/proprio normalization the model was trained with "
                                   "(default: the model directory's dataset_statistics.json)")
    r.add_argument("--execute", type=int, help="steps of each chunk executed open loop before the next query (default: the whole chunk, as OFT deploys)")
    r.add_argument("--max-steps", type=int, help="episode cap (default: the world's; 60 for toy, the toy dataset's cap)")
    r.add_argument("--device", help="torch device of the model (default: the current GPU, else the CPU)")
    r.add_argument("--out", required=True, help="outcomes: writes OUT.json and OUT.csv (a .json/.csv suffix is replaced)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--json", action="store_true", help="print the outcomes as JSON")
    r.set_defaults(func=cmd_rollout)

    st = sub.add_parser("stats", help="paired comparison of two rollouts: McNemar's exact test (and --clustered t-test)")
    st.add_argument("a", help="outcomes of A (the reference, e.g. the teacher): .json or .csv from cachekit rollout")
    st.add_argument("b", help="outcomes of B, rolled out with the same --episodes/--variants/--seed")
    st.add_argument("--clustered", action="store_true", help="also a one-sample t-test on per-initial-state mean differences (needs --variants > 1 to mean more than McNemar)")
    st.add_argument("--json", action="store_true", help="print JSON")
    st.set_defaults(func=cmd_stats)

    bl = sub.add_parser("bench-latency", help="latency and peak memory of one policy query (inputs -> action chunk), student vs teacher")
    bl.add_argument("--model", required=True, help="model directory to measure")
    bl.add_argument("--teacher", help="teacher directory measured the same way, for the speed ratio and retained parameters")
    bl.add_argument("--batch", type=int, default=1, help="rows per query (default 1: a robot's single observation, as the paper reports)")
    bl.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    bl.add_argument("--passes", type=int, default=100, help="queries per timed batch (default 100, the paper's)")
    bl.add_argument("--repeats", type=int, default=5, help="timed batches; the minimum mean is reported (default 5)")
    bl.add_argument("--warmup", type=int, default=10, help="untimed queries first (default 10: allocator and kernels warm)")
    bl.add_argument("--threads", type=int, help="torch intra-op CPU threads (default: torch's; on a shared machine 1 is far steadier)")
    bl.add_argument("--json", action="store_true", help="print JSON")
    bl.set_defaults(func=cmd_bench_latency)


def cmd_recover(a: argparse.Namespace) -> int:
    """Train a student from a cache alone (SFT or SFT+KD)."""
    from .recover.config import RecoverConfig

    cfg = RecoverConfig(cache=a.cache, student=a.student, objective=a.objective, out=a.out, steps=a.steps, lam=a.lam,
                        ramp_steps=a.ramp_steps, batch_size=a.batch_size, lr=a.lr, lr_decay_step=a.lr_decay_step,
                        lora_rank=a.lora_rank, lora_alpha=a.lora_alpha, full_finetune=a.full_finetune, head=a.head, seed=a.seed,
                        num_workers=a.num_workers, cpu_threads=a.cpu_threads, save_every=a.save_every, merge=a.merge,
                        progress=not a.quiet, resume=a.resume)
    cfg.check()  # before torch loads: bad values fail in a blink
    from .recover import recover

    res = recover(cfg, log=lambda s: print(s, file=sys.stderr))
    if int(os.environ.get("RANK", "0")) == 0:
        last = res["last"]
        _emit(res, a.json, f"run {res['run']}: {res['steps']} steps, final student {res['final']}"
              + (f" (last loss {last['loss']:.5f})" if last else ""))
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    """Offline metrics of a model on a held-out cache."""
    from .recover.evaluate import evaluate, format_eval

    rep = evaluate(a.cache, a.model, batch_size=a.batch_size, seed=a.seed)
    _emit(rep, a.json, format_eval(rep))
    return 0


def cmd_prune(a: argparse.Namespace) -> int:
    """Width-prune (or depth-prune) a teacher into a student directory, scored on calibration rows of its cache."""
    from .prune.run import PruneOptions, format_report, parse_ratios, prune

    opts = PruneOptions(teacher=a.teacher, out=a.out, cache=a.cache, ratios=parse_ratios(a.ratio) if a.ratio else [],
                        criterion=a.criterion, method=a.method, target_reduction=a.target_reduction, calib=a.calib, seed=a.seed,
                        batch_size=a.batch_size, draws=a.draws, dry_run=a.dry_run, force=a.force, device=a.device,
                        progress=not a.quiet)
    rep = prune(opts, log=lambda s: print(s, file=sys.stderr))
    _emit(rep, a.json, format_report(rep))
    return 0


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cachekit", description="Teacher caches for offline VLA recovery: build, verify, read, serve.")
    p.add_argument("--debug", action="store_true", help="show full tracebacks instead of one-line errors")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    t = sub.add_parser("toy-dataset", help="write the embedded toy LeRobot v3 dataset")
    t.add_argument("out", help="output directory (must not exist)")
    t.add_argument("--episodes", type=int, default=8, help="episodes to record (default 8: builds in seconds)")
    t.add_argument("--seed", type=int, default=0, help="seed of scene layouts and expert noise (default 0)")
    t.add_argument("--image-size", type=int, default=64, help="camera resolution in pixels (default 64, square)")
    t.set_defaults(func=cmd_toy_dataset)

    it = sub.add_parser("init-teacher", help="save a seeded transformer preset (tiny-oft, tiny-cogact) as a checkpoint directory")
    it.add_argument("preset", help="tiny-oft or tiny-cogact")
    it.add_argument("out", help="checkpoint directory to create (config.json, model.safetensors, tokenizer)")
    it.set_defaults(func=cmd_init_teacher)

    b = sub.add_parser("build", help="one teacher pass over a LeRobot dataset into a cache")
    b.add_argument("--dataset", required=True, help="LeRobot dataset: a local root, or a repo id (resolved locally, never downloaded)")
    b.add_argument("--root", help="local root of the dataset when --dataset is a repo id")
    b.add_argument("--teacher", required=True, help="teacher: checkpoint directory, preset (tiny-oft, tiny-cogact) or synthetic-oft / synthetic-cogact")
    b.add_argument("--out", required=True, help="cache location: a path or fsspec URL; must not exist unless --resume")
    b.add_argument("--resume", action="store_true", help="continue an interrupted build at --out from its last committed shard")
    b.add_argument("--batch-size", type=int, default=8, help="teacher batch size (default 8, OpenVLA-OFT's per-GPU batch); part of the build's identity")
    b.add_argument("--shard-rows", type=int, default=256, help="rows per shard, the unit of commit/resume/transfer (default 256: ~200 MB of OFT rows)")
    b.add_argument("--chunk-rows", type=int, default=16, help="rows per chunk of large arrays, the unit of random reads (default 16)")
    b.add_argument("--map", action="append", default=[], metavar="ROLE=KEY", help="dataset key for a role (primary, wrist, state, action); repeatable")
    b.add_argument("--episodes", help="episodes to use, e.g. '0-9,12' (default all)")
    b.add_argument("--num-workers", type=int, default=2, help="DataLoader decode workers (default 2, this machine's cores)")
    b.add_argument("--video-backend", help="lerobot video backend (torchcodec or pyav; default: lerobot's choice)")
    _teacher_flags(b)
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.add_argument("--json", action="store_true", help="print the result as JSON")
    b.set_defaults(func=cmd_build)

    pl = sub.add_parser("plan", help="rows, bytes per array, estimated stored size and build time, before building")
    pl.add_argument("--teacher", required=True, help="teacher name or checkpoint directory")
    pl.add_argument("--dataset", help="LeRobot dataset (as for build); measures codecs and speed on a sample")
    pl.add_argument("--root", help="local root of the dataset when --dataset is a repo id")
    pl.add_argument("--rows", type=int, help="plan for this many rows (default: the dataset's)")
    pl.add_argument("--map", action="append", default=[], metavar="ROLE=KEY", help="dataset key for a role, as for build")
    pl.add_argument("--shard-rows", type=int, default=256, help="rows per shard (default 256)")
    pl.add_argument("--chunk-rows", type=int, default=16, help="rows per chunk of large arrays (default 16)")
    pl.add_argument("--batch-size", type=int, default=8, help="teacher batch size for the measured run (default 8)")
    pl.add_argument("--sample-rows", type=int, default=32, help="rows decoded and run for the measurements (default 32)")
    pl.add_argument("--num-workers", type=int, default=2, help="decode workers the estimate assumes (default 2)")
    _teacher_flags(pl)
    pl.add_argument("--json", action="store_true", help="print JSON")
    pl.set_defaults(func=cmd_plan)

    i = sub.add_parser("info", help="rows, arrays, codecs, sizes, provenance and fingerprint of a cache")
    i.add_argument("cache", help="cache path or fsspec URL")
    i.add_argument("--json", action="store_true", help="print JSON")
    i.set_defaults(func=cmd_info)

    v = sub.add_parser("verify", help="recompute every fingerprint and check storage integrity (exit 1 on any difference)")
    v.add_argument("cache", help="cache path or fsspec URL")
    v.add_argument("--workers", type=int, default=os.cpu_count() or 2, help="parallel shard checks (default: CPU count)")
    v.add_argument("--json", action="store_true", help="print JSON")
    v.add_argument("--recompute", nargs="?", const="all", metavar="N|all",
                   help="rerun --teacher on N sampled shards (or all) from the cached inputs and compare its outputs")
    v.add_argument("--teacher", help="with --recompute: the teacher (name or checkpoint directory) the cache was built with")
    v.add_argument("--tolerance", type=int, default=0, metavar="ULPS",
                   help="with --recompute: accept differences up to this many ulps (default 0: bitwise)")
    v.add_argument("--seed", type=int, default=0, help="with --recompute: seed of the shard sample (default 0)")
    v.add_argument("--force", action="store_true", help="with --recompute: compare even if the teacher's digests differ from the manifest")
    _teacher_flags(v)
    v.set_defaults(func=cmd_verify)

    d = sub.add_parser("diff", help="compare two caches by verified content (exit 1 when they differ or either is damaged)")
    d.add_argument("a", help="first cache")
    d.add_argument("b", help="second cache")
    d.add_argument("--workers", type=int, default=os.cpu_count() or 2,
                   help="parallel shard checks per cache, as for verify (default: CPU count)")
    d.add_argument("--json", action="store_true", help="print JSON")
    d.set_defaults(func=cmd_diff)

    s = sub.add_parser("serve", help="serve every complete cache under ROOT over HTTP, read-only; each is a Zarr v3 store")
    s.add_argument("root", help="directory holding caches (at depth 1 or 2); nothing outside it is ever served")
    s.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: loopback only, so exposing caches is a deliberate choice)")
    s.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    s.add_argument("--token-file", help="file holding the bearer token clients must send (default: no authentication)")
    s.add_argument("--workers", type=int, default=1, help="server processes sharing the port (default 1; more serve more concurrent streams, up to the cores)")
    s.add_argument("--max-connections", type=int, default=1024,
                   help="open connections per worker (default 1024); beyond it, connections waiting for a request are closed oldest first")
    s.add_argument("--header-timeout", type=float, default=10.0, metavar="SECONDS",
                   help="time a connection has to send a complete request head (default 10 s); then it is closed")
    s.set_defaults(func=cmd_serve)

    _add_checkpoint_commands(sub)
    # -- recovery (cachekit.recover) --
    r = sub.add_parser("recover", help="train a pruned student from a cache alone: SFT or SFT+KD, LoRA or full fine-tuning")
    r.add_argument("--cache", required=True, help="training cache: a path, fsspec URL or http(s):// URL from cachekit serve")
    r.add_argument("--student", required=True, help="student checkpoint directory (a pruned student, or a dense model as its own student)")
    r.add_argument("--objective", required=True, help="sft (task loss only) or sft+kd (plus lambda * MSE to the cached teacher states)")
    r.add_argument("--lambda", dest="lam", type=float, help="KD weight after the ramp (default: 3 for OFT, 2 for CogACT, the paper's)")
    r.add_argument("--ramp-steps", type=int, default=0, help="steps over which lambda ramps linearly from 0 (default 0: constant)")
    r.add_argument("--steps", type=int, required=True, help="optimizer steps in total (a --resume may raise it)")
    r.add_argument("--batch-size", type=int, default=8, help="rows per step per rank (default 8, OpenVLA-OFT's per-GPU batch)")
    r.add_argument("--lr", type=float, default=5e-4, help="AdamW learning rate (default 5e-4, upstream OFT's LoRA rate)")
    r.add_argument("--lr-decay-step", type=int, help="drop the rate 10x after this step (upstream OFT: 100000; default: constant)")
    r.add_argument("--lora-rank", type=int, default=32, help="LoRA rank (default 32, the paper's)")
    r.add_argument("--lora-alpha", type=int, default=16, help="LoRA alpha (default 16, the paper's)")
    r.add_argument("--full-finetune", action="store_true", help="train every weight instead of LoRA adapters (e.g. a toy teacher from scratch)")
    r.add_argument("--head", choices=["train", "freeze"], help="train or freeze the action head (default: train for OFT, freeze for CogACT)")
    r.add_argument("--seed", type=int, default=0, help="seed of the data order, LoRA init and CogACT's diffusion draws (default 0)")
    r.add_argument("--num-workers", type=int, default=0, help="CacheLoader workers per rank (default 0: reads in the trainer; tiny models)")
    r.add_argument("--cpu-threads", type=int, default=1, help="torch threads when training on the CPU (default 1, as the build: "
                                                               "on shared cores more threads ran 10x slower; resume is bitwise with the same count)")
    r.add_argument("--save-every", type=int, default=0, help="checkpoint every N steps (default 0: only at the end)")
    r.add_argument("--out", required=True, help="run directory: config, log.jsonl, checkpoints, final student")
    r.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint, exactly")
    r.add_argument("--merge", action="store_true", help="merge LoRA into the final student's weights (default: adapter kept beside them)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    r.set_defaults(func=cmd_recover)

    ev = sub.add_parser("eval", help="offline metrics of a model on a held-out cache, teacher and model on the same rows")
    ev.add_argument("--cache", required=True, help="held-out cache (e.g. cachekit build --episodes on episodes not trained on)")
    ev.add_argument("--model", required=True, help="model checkpoint directory (a recovered student's RUN/final, or any teacher checkpoint)")
    ev.add_argument("--batch-size", type=int, default=8, help="rows per forward pass (default 8)")
    ev.add_argument("--seed", type=int, default=0, help="seed of CogACT's per-row diffusion draws for the action loss (default 0)")
    ev.add_argument("--json", action="store_true", help="print JSON")
    ev.set_defaults(func=cmd_eval)
    # -- end of recovery --

    pr = sub.add_parser("prune", help="width-prune a teacher's backbone (or drop blocks) into a student, scored on its cache")
    pr.add_argument("--teacher", required=True, help="teacher checkpoint directory (or preset) to prune; the student is of its family")
    pr.add_argument("--cache", help="cache built by --teacher: calibration rows for the Taylor criteria and --method depth")
    pr.add_argument("--ratio", help="nominal fraction of heads and channels removed per block (first and last kept), e.g. 0.5, 50%% or 50 (a bare number >= 1 is a percentage); "
                                    "a comma-separated list makes a --dry-run table")
    pr.add_argument("--criterion", default="action-taylor",
                    help="action-taylor (default: |w*grad| of the family's action loss, the path the student is judged on), "
                         "ce-taylor (LM cross-entropy on OpenVLA action tokens, OFT only), magnitude, random")
    pr.add_argument("--method", default="width", help="width (default: heads and channels) or depth (whole blocks by linear CKA)")
    pr.add_argument("--target-reduction", type=float, help="with --method depth: the effective backbone reduction wanted (nearest reachable)")
    pr.add_argument("--calib", type=int, help="calibration rows drawn from the cache (default 512, a common one-shot size, "
                                              "or every row of a smaller cache; more than the cache holds is an error)")
    pr.add_argument("--seed", type=int, default=0, help="seed of the calibration subset, CogACT's diffusion draws and --criterion random")
    pr.add_argument("--batch-size", type=int, default=8, help="calibration rows per backward pass (default 8, the build's batch)")
    pr.add_argument("--draws", type=int, default=4, help="CogACT: (timestep, noise) draws per row averaged in the loss (default 4)")
    pr.add_argument("--device", help="device to prune on (default: the current GPU, else the CPU)")
    pr.add_argument("--out", help="student directory to create (must not exist or be empty)")
    pr.add_argument("--dry-run", action="store_true", help="print the plan from the config alone (no weights, no cache): seconds even for 7B")
    pr.add_argument("--force", action="store_true", help="prune even if the cache was built by another teacher (weights digest differs)")
    pr.add_argument("--quiet", action="store_true", help="no progress bar")
    pr.add_argument("--json", action="store_true", help="print the report as JSON")
    pr.set_defaults(func=cmd_prune)

    m = sub.add_parser("demo", help="the paper in miniature: toy teacher -> cache -> prune -> recover (SFT, SFT+KD) -> offline and closed-loop eval -> table + plot")
    m.add_argument("--out", default="demo-out", help="working directory; everything goes under it (default ./demo-out)")
    m.add_argument("--fresh", action="store_true", help="delete --out first and redo every stage (default: reuse finished stages)")
    m.add_argument("--family", default="oft", help="teacher family: oft (default; toy-oft) or cogact (toy-cogact)")
    m.add_argument("--seed", type=int, default=0, help="seed of datasets, training and episodes (default 0); same seed, same results")
    m.add_argument("--episodes", type=int, default=48, help="training episodes of the toy dataset (default 48, ~650 rows)")
    m.add_argument("--teacher-steps", type=int, default=2000, help="SFT steps (batch 8) training the toy teacher from its random init (default 2000)")
    m.add_argument("--ratios", default="0.3,0.6,0.9", help="nominal pruning ratios (default 0.3,0.6,0.9: mild to collapse)")
    m.add_argument("--criteria", default="action-taylor,magnitude", help="pruning criteria (default action-taylor,magnitude, the paper's comparison)")
    m.add_argument("--recovery-seeds", default="0", help="recovery seeds, comma-separated (default 0; the paper tests each seed separately)")
    m.add_argument("--recovery-steps", type=int, default=150, help="recovery steps (batch 8) per student and objective (default 150)")
    m.add_argument("--rollout-episodes", type=int, default=12, help="closed-loop initial states per model (default 12; x variants episodes)")
    m.add_argument("--variants", type=int, default=2, help="target colours per initial state (default 2: clustered pairs)")
    m.add_argument("--quiet", action="store_true", help="no progress bars")
    m.set_defaults(func=cmd_demo)
    _loop_parsers(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; returns the exit code (see the module docstring, and ``cachekit.errors``)."""
    args = _parser().parse_args(argv)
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
        print(f"cachekit {args.command}: error: {type(e).__name__}: {e}", file=sys.stderr)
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
        print(f"cachekit {args.command}: internal error: {type(e).__name__}: {e} "
              f"(a bug in cachekit; rerun with 'cachekit --debug {args.command} ...' for the traceback)", file=sys.stderr)
        return E.EXIT_INTERNAL


def _drop_stdout() -> None:
    """Point stdout at /dev/null, so the interpreter's final flush of a closed pipe stays quiet."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # not a real file (tests capture into StringIO)
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)
