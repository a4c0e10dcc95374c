"""Training rows/s of ``cachekit recover`` from the cache, against the same loop over in-memory tensors
and against a loop that runs the teacher for H_T at every step -- side by side in one run.

What it measures
    One student (default: the ``toy-oft`` preset saved as a checkpoint, a dense model as its own
    student, LoRA r32 / alpha 16 with the head trained: the recipe's defaults) and one cache built
    from the toy LeRobot dataset by that teacher. Three loops run the recipe's own ``train_step``
    (the ``Recovery`` object of ``cachekit.recover.recipe``; objective sft+kd, batch ``--batch-size``):

      cache      batches from ``CacheLoader`` over the cache (``--num-workers`` workers; every row
                 verified), i.e. ``cachekit recover`` as it runs
      memory     the same batches, read once beforehand and kept as tensors: the data path's
                 ceiling (no reads at all)
      teacher    the memory batches without ``teacher/hidden``; the teacher computes H_T in the loop
                 (``teacher.forward``, no gradients) before each step: what training costs without a cache

    Each loop makes ``--warmup`` untimed steps, then ``--steps`` timed steps; the three loops are
    interleaved in ``--rounds`` rounds (one pass of each per round) so outside load hits them alike.
    Reported: rows/s per round (median, min, max) and the ratios cache/memory (target >= 0.95: the
    data path must never be the bottleneck) and cache/teacher (the cost the cache removes), each
    ratio taken within a round, then the median over rounds.

How to run
    ./dev run python tools/bench/recover.py                         # defaults: ~5 min on 2 busy cores
    ./dev run python tools/bench/recover.py --student DIR --cache CACHE --teacher TEACHER_DIR
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch


def _prepare(work: Path, preset: str, episodes: int) -> tuple[str, str, str]:
    from cachekit.build import BuildOptions, build
    from cachekit.teachers import load_teacher, save_teacher
    from cachekit.toy import make_toy_dataset

    data = make_toy_dataset(work / "toy", episodes=episodes)
    teacher = work / "teacher"
    save_teacher(load_teacher(preset), teacher)
    student = work / "student"
    shutil.copytree(teacher, student)
    cache = str(work / "cache.zarr")
    build(
        BuildOptions(dataset=str(data), teacher=str(teacher), out=cache, num_workers=0, shard_rows=64, progress=False),
        log=lambda s: None,
    )
    return str(teacher), str(student), cache


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="toy-oft", help="teacher preset when no --cache is given (default toy-oft)")
    p.add_argument("--episodes", type=int, default=8, help="toy episodes for the built cache (default 8)")
    p.add_argument("--cache", help="an existing cache (with --student and --teacher)")
    p.add_argument("--student", help="student checkpoint directory")
    p.add_argument("--teacher", help="the cache's teacher checkpoint directory (for the teacher-in-the-loop step)")
    p.add_argument("--batch-size", type=int, default=8, help="rows per step (default 8)")
    p.add_argument("--num-workers", type=int, default=1, help="CacheLoader workers (default 1: reads overlap the step)")
    p.add_argument("--steps", type=int, default=12, help="timed steps per loop per round (default 12)")
    p.add_argument("--warmup", type=int, default=2, help="untimed steps per loop per round (default 2)")
    p.add_argument("--rounds", type=int, default=3, help="rounds (default 3)")
    a = p.parse_args()

    import warnings

    warnings.filterwarnings("ignore", category=FutureWarning)  # peft's notice about transformers 5.5
    from cachekit.recover.config import RecoverConfig
    from cachekit.recover.recipe import Recovery
    from cachekit.teachers import load_teacher

    work = Path(tempfile.mkdtemp(prefix="ck-bench-recover-"))
    try:
        if a.cache:
            teacher_dir, student_dir, cache = a.teacher, a.student, a.cache
        else:
            teacher_dir, student_dir, cache = _prepare(work, a.preset, a.episodes)
        cfg = RecoverConfig(cache=cache, student=student_dir, objective="sft+kd", out=str(work / "run"), steps=10**9,
                            batch_size=a.batch_size, num_workers=a.num_workers, progress=False)
        rec = Recovery(cfg).setup()
        teacher = load_teacher(teacher_dir)
        n = a.warmup + a.steps
        held = [{k: v.clone() for k, v in rec.next_batch().items()} for _ in range(n)]
        bare = [{k: v for k, v in b.items() if k != "teacher/hidden"} for b in held]

        def cache_loop() -> float:
            t0 = 0.0
            for i in range(n):
                if i == a.warmup:
                    t0 = time.perf_counter()
                batch = rec.next_batch()
                rec.train_step(batch)
                del batch
            return a.steps * a.batch_size / (time.perf_counter() - t0)

        def memory_loop() -> float:
            t0 = 0.0
            for i in range(n):
                if i == a.warmup:
                    t0 = time.perf_counter()
                rec.train_step(held[i])
            return a.steps * a.batch_size / (time.perf_counter() - t0)

        def teacher_loop() -> float:
            t0 = 0.0
            for i in range(n):
                if i == a.warmup:
                    t0 = time.perf_counter()
                batch = dict(bare[i])
                batch["teacher/hidden"] = teacher.forward(batch)["teacher/hidden"]
                rec.train_step(batch)
            return a.steps * a.batch_size / (time.perf_counter() - t0)

        loops = {"cache": cache_loop, "memory": memory_loop, "teacher": teacher_loop}
        rounds: list[dict[str, float]] = []
        for r in range(a.rounds):
            got = {name: fn() for name, fn in loops.items()}
            rounds.append(got)
            print(f"round {r}: " + "  ".join(f"{k} {v:.2f} rows/s" for k, v in got.items()), file=sys.stderr)

        def spread(xs: list[float]) -> dict[str, float]:
            return {"median": statistics.median(xs), "min": min(xs), "max": max(xs)}

        summary = {
            "student": student_dir,
            "cache": cache,
            "batch_size": a.batch_size,
            "num_workers": a.num_workers,
            "steps": a.steps,
            "rounds": a.rounds,
            "torch_threads": torch.get_num_threads(),
            "rows_per_s": {k: spread([r[k] for r in rounds]) for k in loops},
            "cache_vs_memory": spread([r["cache"] / r["memory"] for r in rounds]),
            "cache_vs_teacher_in_loop": spread([r["cache"] / r["teacher"] for r in rounds]),
        }
        print(json.dumps(summary, indent=2))
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
