"""The model-side subcommands of ``cachekit``: prune, recover, eval, demo, rollout, stats, bench-latency.

Each is a thin wrapper over a library function (``cachekit.prune``, ``cachekit.recover``,
``cachekit.loop``, ``cachekit.demo``); :mod:`cachekit.cli` adds them to the one ``cachekit``
command and owns the exit codes and error handling.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

__all__ = ["add_model_commands", "add_storage_flags", "emit", "storage_options"]


def emit(obj: Any, as_json: bool, text: str) -> None:
    """Print ``obj`` as JSON when ``as_json``, else ``text`` (every subcommand's result); a pydantic
    result prints as its ``model_dump_json``."""
    if as_json and hasattr(obj, "model_dump_json"):
        print(obj.model_dump_json(indent=2))
        return
    print(json.dumps(obj, indent=2, default=str) if as_json else text)


def add_storage_flags(p: argparse.ArgumentParser, what: str = "the cache") -> None:
    """``--storage-option KEY=VALUE`` (repeatable) and ``--storage-options FILE.json``: how to open ``what``."""
    p.add_argument("--storage-option", action="append", default=[], metavar="KEY=VALUE", dest="storage_option",
                   help=f"option of the store holding {what}, repeatable: fsspec's for s3:// and other URLs "
                        "(endpoint_url, key, secret, client_kwargs, ...), cachekit's for http(s):// (token_file, "
                        "retries, cache_dir, ...); "
                        "VALUE is read as JSON when it parses, else as a string; ignored for local paths")
    p.add_argument("--storage-options", metavar="FILE.json", dest="storage_options_file",
                   help="a JSON object of storage options, read before --storage-option (which overrides its keys): "
                        "keeps credentials out of the command line and the shell history")


def storage_options(a: argparse.Namespace) -> dict[str, Any]:
    """The storage options :func:`add_storage_flags` collected (empty when none were given)."""
    from .store import parse_storage_options

    return parse_storage_options(getattr(a, "storage_option", None) or (), getattr(a, "storage_options_file", None))


def cmd_demo(a: argparse.Namespace) -> int:
    """The README's first command: the paper in miniature (train, cache, prune, recover, evaluate, table, plot)."""
    from .demo import run_demo
    from .prune.run import parse_ratios

    return run_demo(
        a.out,
        fresh=a.fresh,
        family=a.family,
        seed=a.seed,
        episodes=a.episodes,
        teacher_steps=a.teacher_steps,
        vlm_steps=a.vlm_steps,
        dit_steps=a.dit_steps,
        ratios=tuple(parse_ratios(a.ratios)),
        criteria=tuple(c.strip() for c in a.criteria.split(",") if c.strip()),
        recovery_seeds=tuple(int(k) for k in a.recovery_seeds.split(",")),
        recovery_steps=a.recovery_steps,
        rollout_episodes=a.rollout_episodes,
        variants=a.variants,
        workers=a.workers,
        progress=not a.quiet,
    )


# -- closed loop: rollout, stats, bench-latency (cachekit.loop) ------------------------------------


def cmd_rollout(a: argparse.Namespace) -> int:
    """Closed-loop episodes of one model from a seeded list of initial states; outcomes as CSV and JSON."""
    from .loop.policy import EXPERT, load_policy, parse_cameras
    from .loop.rollout import build_cameras, rollout, write_outcomes

    cameras = parse_cameras(a.map)  # checked first: a bad --map is refused before anything is opened
    if a.model != EXPERT:
        cameras = {**build_cameras(a.env, a.stats, storage_options(a)), **cameras}
    policy = load_policy(a.model, stats=a.stats, execute=a.execute, device=a.device, storage_options=storage_options(a),
                         cameras=cameras)
    rep = rollout(policy, env=a.env, episodes=a.episodes, variants=a.variants, seed=a.seed, max_steps=a.max_steps,
                  progress=not a.quiet)
    js, cs = write_outcomes(rep, a.out)
    emit(rep.to_json(), a.json, f"{rep.model} on {rep.env}: {sum(o.success for o in rep.outcomes)}/{len(rep.outcomes)} "
          f"successful ({100 * rep.success_rate:.1f}%) in {rep.wall_s:.1f} s; outcomes in {js} and {cs}")
    return 0


def cmd_stats(a: argparse.Namespace) -> int:
    """Paired comparison of two outcome files: McNemar's exact test, optionally the clustered t-test."""
    from .loop.stats import compare_files, format_stats

    s = compare_files(a.a, a.b, clustered=a.clustered)
    emit(s.to_json(), a.json, format_stats(s))
    return 0


def cmd_bench_latency(a: argparse.Namespace) -> int:
    """Latency and memory of one full policy query, and the teacher-to-student ratios."""
    from .loop.latency import bench_latency, format_latency

    rep = bench_latency(a.model, teacher=a.teacher, batch=a.batch, device=a.device, passes=a.passes, repeats=a.repeats,
                        warmup=a.warmup, threads=a.threads)
    emit(rep.to_json(), a.json, format_latency(rep))
    return 0


def cmd_recover(a: argparse.Namespace) -> int:
    """Train a student from a cache alone (SFT or SFT+KD)."""
    from .recover.config import RecoverConfig

    cfg = RecoverConfig(
        cache=a.cache,
        student=a.student,
        objective=a.objective,
        out=a.out,
        steps=a.steps,
        lam=a.lam,
        ramp_steps=a.ramp_steps,
        batch_size=a.batch_size,
        lr=a.lr,
        lr_decay_step=a.lr_decay_step,
        lora_rank=a.lora_rank,
        lora_alpha=a.lora_alpha,
        full_finetune=a.full_finetune,
        head=a.head,
        seed=a.seed,
        num_workers=a.num_workers,
        cpu_threads=a.cpu_threads,
        save_every=a.save_every,
        merge=a.merge,
        progress=not a.quiet,
        resume=a.resume,
    )
    cfg.check()  # before torch loads: bad values fail in a blink
    from .recover import recover

    res = recover(cfg, log=lambda s: print(s, file=sys.stderr), storage_options=storage_options(a))
    if int(os.environ.get("RANK", "0")) == 0:
        last = res["last"]
        emit(res, a.json, f"run {res['run']}: {res['steps']} steps, final student {res['final']}"
              + (f" (last loss {last['loss']:.5f})" if last else ""))
    return 0


def cmd_eval(a: argparse.Namespace) -> int:
    """Offline metrics of a model on a held-out cache."""
    from .recover.evaluate import evaluate, format_eval

    rep = evaluate(a.cache, a.model, batch_size=a.batch_size, seed=a.seed, storage_options=storage_options(a))
    emit(rep, a.json, format_eval(rep))
    return 0


def cmd_prune(a: argparse.Namespace) -> int:
    """Width-prune (or depth-prune) a teacher into a student directory, scored on calibration rows of its cache."""
    from .prune.run import PruneOptions, format_report, parse_ratios, prune

    opts = PruneOptions(
        teacher=a.teacher,
        out=a.out,
        cache=a.cache,
        ratios=parse_ratios(a.ratio) if a.ratio else [],
        criterion=a.criterion,
        method=a.method,
        target_reduction=a.target_reduction,
        calib=a.calib,
        seed=a.seed,
        batch_size=a.batch_size,
        draws=a.draws,
        dry_run=a.dry_run,
        force=a.force,
        device=a.device,
        progress=not a.quiet,
        storage_options=storage_options(a),
    )
    rep = prune(opts, log=lambda s: print(s, file=sys.stderr))
    emit(rep, a.json, format_report(rep))
    return 0


def _loop_parsers(sub: Any) -> None:
    r = sub.add_parser(
        "rollout", help="closed-loop episodes of a model (or the scripted expert) from seeded initial states"
    )
    r.add_argument(
        "--model",
        required=True,
        help="model directory (teacher, pruned or recovered student) or 'expert' (the toy world's scripted expert)",
    )
    r.add_argument(
        "--env",
        default="toy",
        help="world: toy (default, embedded), or a LIBERO suite (libero_10, libero_spatial, ...; needs hf-libero "
        "and its assets)",
    )
    r.add_argument("--episodes", type=int, default=50, help="initial states (default 50); N x K episodes in all")
    r.add_argument(
        "--variants",
        type=int,
        default=1,
        help="variants per initial state, K (toy: target colours, at most 4; default 1); "
        "clusters for stats --clustered",
    )
    r.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the initial states (default 0); the same seed pairs the episodes of two models",
    )
    r.add_argument(
        "--stats",
        help="cache (or LeRobot dataset) whose action/proprio normalization the model was trained with "
        "(default: the model directory's dataset_statistics.json)",
    )
    r.add_argument(
        "--execute",
        type=int,
        help="steps of each chunk executed open loop before the next query (default: the whole chunk, as OFT deploys)",
    )
    r.add_argument(
        "--max-steps", type=int, help="episode cap (default: the world's; 60 for toy, the toy dataset's cap)"
    )
    r.add_argument("--device", help="torch device of the model (default: the current GPU, else the CPU)")
    r.add_argument(
        "--map", action="append", default=[], metavar="ROLE=KEY",
        help="feed camera ROLE (primary, wrist) from observation KEY (default primary=image, wrist=wrist_image; in "
        "the toy world, the cameras the --stats cache's build mapped, e.g. primary=goal_image for the toy CogACT "
        "teacher); repeatable",
    )
    add_storage_flags(r, "a --stats cache")
    r.add_argument(
        "--out", required=True, help="outcomes: writes OUT.json and OUT.csv (a .json/.csv suffix is replaced)"
    )
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--json", action="store_true", help="print the outcomes as JSON")
    r.set_defaults(func=cmd_rollout)

    st = sub.add_parser(
        "stats", help="paired comparison of two rollouts: McNemar's exact test (and --clustered t-test)"
    )
    st.add_argument("a", help="outcomes of A (the reference, e.g. the teacher): .json or .csv from cachekit rollout")
    st.add_argument("b", help="outcomes of B, rolled out with the same --episodes/--variants/--seed")
    st.add_argument(
        "--clustered",
        action="store_true",
        help="also a one-sample t-test on per-initial-state mean differences "
        "(needs --variants > 1 to mean more than McNemar)",
    )
    st.add_argument("--json", action="store_true", help="print JSON")
    st.set_defaults(func=cmd_stats)

    bl = sub.add_parser(
        "bench-latency", help="latency and peak memory of one policy query (inputs -> action chunk), student vs teacher"
    )
    bl.add_argument("--model", required=True, help="model directory to measure")
    bl.add_argument(
        "--teacher", help="teacher directory measured the same way, for the speed ratio and retained parameters"
    )
    bl.add_argument(
        "--batch",
        type=int,
        default=1,
        help="rows per query (default 1: a robot's single observation, as the paper reports)",
    )
    bl.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    bl.add_argument("--passes", type=int, default=100, help="queries per timed batch (default 100, the paper's)")
    bl.add_argument("--repeats", type=int, default=5, help="timed batches; the minimum mean is reported (default 5)")
    bl.add_argument(
        "--warmup", type=int, default=10, help="untimed queries first (default 10: allocator and kernels warm)"
    )
    bl.add_argument(
        "--threads",
        type=int,
        help="torch intra-op CPU threads (default: torch's; on a shared machine 1 is far steadier)",
    )
    bl.add_argument("--json", action="store_true", help="print JSON")
    bl.set_defaults(func=cmd_bench_latency)


def add_model_commands(sub: Any) -> None:
    """Add the model-side subcommands to ``sub`` (the ``add_subparsers()`` of the ``cachekit`` parser)."""
    # -- recovery (cachekit.recover) --
    r = sub.add_parser(
        "recover", help="train a pruned student from a cache alone: SFT or SFT+KD, LoRA or full fine-tuning"
    )
    r.add_argument(
        "--cache", required=True, help="training cache: a path, fsspec URL or http(s):// URL from cachekit serve"
    )
    r.add_argument(
        "--student",
        required=True,
        help="student checkpoint directory (a pruned student, or a dense model as its own student)",
    )
    r.add_argument(
        "--objective",
        required=True,
        help="sft (task loss only) or sft+kd (plus lambda * MSE to the cached teacher states)",
    )
    r.add_argument(
        "--lambda",
        dest="lam",
        type=float,
        help="KD weight after the ramp (default: 3 for OFT, 2 for CogACT, the paper's)",
    )
    r.add_argument(
        "--ramp-steps", type=int, default=0, help="steps over which lambda ramps linearly from 0 (default 0: constant)"
    )
    r.add_argument("--steps", type=int, required=True, help="optimizer steps in total (a --resume may raise it)")
    r.add_argument(
        "--batch-size", type=int, default=8, help="rows per step per rank (default 8, OpenVLA-OFT's per-GPU batch)"
    )
    r.add_argument(
        "--lr", type=float, default=5e-4, help="AdamW learning rate (default 5e-4, upstream OFT's LoRA rate)"
    )
    r.add_argument(
        "--lr-decay-step", type=int, help="drop the rate 10x after this step (upstream OFT: 100000; default: constant)"
    )
    r.add_argument("--lora-rank", type=int, default=32, help="LoRA rank (default 32, the paper's)")
    r.add_argument("--lora-alpha", type=int, default=16, help="LoRA alpha (default 16, the paper's)")
    r.add_argument(
        "--full-finetune",
        action="store_true",
        help="train every weight instead of LoRA adapters (e.g. a toy teacher from scratch)",
    )
    r.add_argument(
        "--head",
        choices=["train", "freeze"],
        help="train or freeze the action head (default: train for OFT, freeze for CogACT)",
    )
    r.add_argument(
        "--seed", type=int, default=0, help="seed of the data order, LoRA init and CogACT's diffusion draws (default 0)"
    )
    r.add_argument(
        "--num-workers",
        type=int,
        default=0,
        help="CacheLoader workers per rank (default 0: reads in the trainer; tiny models)",
    )
    r.add_argument(
        "--cpu-threads",
        type=int,
        default=1,
        help="torch threads when training on the CPU (default 1, as the build: "
        "more threads can be slower on shared cores, see docs/performance.md; resume is bitwise with the same count)",
    )
    r.add_argument("--save-every", type=int, default=0, help="checkpoint every N steps (default 0: only at the end)")
    r.add_argument("--out", required=True, help="run directory: config, log.jsonl, checkpoints, final student")
    r.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint, exactly")
    r.add_argument(
        "--merge",
        action="store_true",
        help="merge LoRA into the final student's weights (default: adapter kept beside them)",
    )
    add_storage_flags(r, "--cache (not written to the run directory: they may hold credentials)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")
    r.add_argument("--json", action="store_true", help="print the result as JSON")
    r.set_defaults(func=cmd_recover)

    ev = sub.add_parser(
        "eval", help="offline metrics of a model on a held-out cache, teacher and model on the same rows"
    )
    ev.add_argument(
        "--cache", required=True, help="held-out cache (e.g. cachekit build --episodes on episodes not trained on)"
    )
    ev.add_argument(
        "--model",
        required=True,
        help="model checkpoint directory (a recovered student's RUN/final, or any teacher checkpoint)",
    )
    ev.add_argument("--batch-size", type=int, default=8, help="rows per forward pass (default 8)")
    ev.add_argument(
        "--seed", type=int, default=0, help="seed of CogACT's per-row diffusion draws for the action loss (default 0)"
    )
    add_storage_flags(ev, "--cache")
    ev.add_argument("--json", action="store_true", help="print JSON")
    ev.set_defaults(func=cmd_eval)
    # -- end of recovery --

    pr = sub.add_parser(
        "prune", help="width-prune a teacher's backbone (or drop blocks) into a student, scored on its cache"
    )
    pr.add_argument(
        "--teacher",
        required=True,
        help="teacher checkpoint directory (or preset) to prune; the student is of its family",
    )
    pr.add_argument(
        "--cache", help="cache built by --teacher: calibration rows for the Taylor criteria and --method depth"
    )
    pr.add_argument(
        "--ratio",
        help="nominal fraction of heads and channels removed per block (first and last kept), e.g. 0.5, 50%% or 50 "
        "(a bare number >= 1 is a percentage); "
        "a comma-separated list makes a --dry-run table",
    )
    pr.add_argument(
        "--criterion",
        default="action-taylor",
        help="action-taylor (default: |w*grad| of the family's action loss, the path the student is judged on), "
        "ce-taylor (LM cross-entropy on OpenVLA action tokens, OFT only), magnitude, random",
    )
    pr.add_argument(
        "--method", default="width", help="width (default: heads and channels) or depth (whole blocks by linear CKA)"
    )
    pr.add_argument(
        "--target-reduction",
        type=float,
        help="with --method depth: the effective backbone reduction wanted (nearest reachable)",
    )
    pr.add_argument(
        "--calib",
        type=int,
        help="calibration rows drawn from the cache (default 512, a common one-shot size, "
        "or every row of a smaller cache; more than the cache holds is an error)",
    )
    pr.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the calibration subset, CogACT's diffusion draws and --criterion random",
    )
    pr.add_argument(
        "--batch-size", type=int, default=8, help="calibration rows per backward pass (default 8, the build's batch)"
    )
    pr.add_argument(
        "--draws", type=int, default=4, help="CogACT: (timestep, noise) draws per row averaged in the loss (default 4)"
    )
    pr.add_argument("--device", help="device to prune on (default: the current GPU, else the CPU)")
    pr.add_argument("--out", help="student directory to create (must not exist or be empty)")
    pr.add_argument(
        "--dry-run",
        action="store_true",
        help="print the plan from the config alone (no weights, no cache): seconds even for 7B",
    )
    pr.add_argument(
        "--force",
        action="store_true",
        help="prune even if the cache was built by another teacher (weights digest differs)",
    )
    add_storage_flags(pr, "--cache")
    pr.add_argument("--quiet", action="store_true", help="no progress bar")
    pr.add_argument("--json", action="store_true", help="print the report as JSON")
    pr.set_defaults(func=cmd_prune)

    m = sub.add_parser(
        "demo",
        help="the paper in miniature: toy teacher -> cache -> prune -> recover (SFT, SFT+KD) -> "
        "offline and closed-loop eval -> table + plot",
    )
    m.add_argument("--out", default="demo-out", help="working directory; everything goes under it (default ./demo-out)")
    m.add_argument(
        "--fresh", action="store_true", help="delete --out first and redo every stage (default: reuse finished stages)"
    )
    m.add_argument("--family", default="oft", help="teacher family: oft (default; toy-oft) or cogact (toy-cogact)")
    m.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of datasets, training and episodes (default 0); same seed, same results",
    )
    m.add_argument(
        "--episodes", type=int, default=48, help="training episodes of the toy dataset (default 48, ~650 rows)"
    )
    m.add_argument(
        "--teacher-steps",
        type=int,
        help="SFT steps (batch 8, full fine-tuning) of the toy teacher (default: OFT 2000, from its random init; "
        "CogACT 500, the joint stage at a low rate after --vlm-steps and --dit-steps)",
    )
    m.add_argument(
        "--vlm-steps",
        type=int,
        default=6000,
        help="CogACT only: steps (batch 16) pre-training the toy VLM on rendered scenes before its DiT is trained "
        "(default 6000; cachekit.toy_cogact)",
    )
    m.add_argument(
        "--dit-steps",
        type=int,
        default=2000,
        help="CogACT only: steps (batch 8, 8 diffusion draws per row) training the DiT on the pre-trained VLM's "
        "cached cognition features (default 2000)",
    )
    m.add_argument(
        "--ratios", default="0.3,0.6,0.9", help="nominal pruning ratios (default 0.3,0.6,0.9: mild to collapse)"
    )
    m.add_argument(
        "--criteria",
        default="action-taylor,magnitude",
        help="pruning criteria (default action-taylor,magnitude, the paper's comparison)",
    )
    m.add_argument(
        "--recovery-seeds",
        default="0",
        help="recovery seeds, comma-separated (default 0; the paper tests each seed separately)",
    )
    m.add_argument(
        "--recovery-steps",
        type=int,
        default=150,
        help="recovery steps (batch 8) per student and objective (default 150)",
    )
    m.add_argument(
        "--rollout-episodes",
        type=int,
        default=12,
        help="closed-loop initial states per model (default 12; x variants episodes)",
    )
    m.add_argument(
        "--variants", type=int, default=2, help="target colours per initial state (default 2: clustered pairs)"
    )
    m.add_argument(
        "--workers",
        type=int,
        default=2,
        help="processes for the recovery runs, evaluations and rollouts (default 2, this machine's cores; "
        "1: in this process); the results do not depend on it",
    )
    m.add_argument("--quiet", action="store_true", help="no progress bars")
    m.set_defaults(func=cmd_demo)
    _loop_parsers(sub)
