"""Build overhead: `cachekit build` wall time vs its two stages measured alone, in one run.

    ./dev bench build [--episodes 40] [--teacher synthetic-oft] [--workers 2]

1. decode alone: the build's own DataLoader (``cachekit.build._start_loader``: PreparedRows, lerobot
   decode + teacher.prepare, the build's worker start method) with the same workers and batches,
   results kept in memory; its time to the first batch is the workers' start-up;
2. forward alone: teacher.forward over the same prepared batches, held in memory beforehand;
3. the full build (fresh output), same batches.

The three run side by side in each of ``--rounds`` rounds (default 3), so outside load on a shared
machine hits them alike; prints each round's wall times and build / max(decode, forward), and the
median and range of that ratio, and build - max(...) in seconds (the fixed costs a short build
shows: dataset open and checks, codec auto, store creation); the target is <= 1.05: the build's
overlap of decode, teacher and writing hides everything but the slower stage. Times exclude
interpreter start-up and imports (all run in this process, whose fork server is started before
round 1 and warmed by one untimed pass over the first shard, as the first build of a process
starts it). ``--phases``: one more build under cProfile, the time of each phase (teacher
load, dataset open and checks, codec auto, store creation, the loop, sealing).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch

from cachekit.build import BuildOptions, _start_loader, build
from cachekit.source import open_source
from cachekit.teachers import load_teacher
from cachekit.toy import make_toy_dataset
from cachekit.workers import decode_context


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--teacher", default="synthetic-oft")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--shard-rows", type=int, default=64)
    ap.add_argument("--workdir", default=None)
    ap.add_argument("--phases", action="store_true", help="then one more build under cProfile: time per phase")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of (decode alone, forward alone, build); default 3")
    a = ap.parse_args()
    work = Path(a.workdir or tempfile.mkdtemp(prefix="cachekit-bench-build-"))
    ds = work / "toy"
    if not ds.exists():
        make_toy_dataset(ds, episodes=a.episodes, seed=1)
    teacher = load_teacher(a.teacher)
    source = open_source(str(ds), teacher)
    teacher.bind(source.role_stats())
    out = work / "cache.zarr"
    opts = BuildOptions(dataset=str(ds), teacher=a.teacher, out=str(out), batch_size=a.batch_size,
                        shard_rows=a.shard_rows, num_workers=a.workers, progress=False)
    shards = list(range(-(-source.rows // a.shard_rows)))
    if a.workers:  # the process's fork server, started once (by the first build of a process), untimed
        decode_context()
        for _ in _start_loader(source, teacher, shards[:1], 0, opts) or ():
            pass

    rounds: list[tuple[float, float, float, float]] = []
    for _ in range(a.rounds):  # each round measures all three side by side: outside load hits them alike
        t0 = time.perf_counter()
        stream = _start_loader(source, teacher, shards, 0, opts)  # the build's own decode workers and batches
        batches = []
        t_first = 0.0
        for b in stream or ():
            batches.append({k: torch.from_numpy(v) for k, v in b.items() if k.startswith("inputs/")})
            t_first = t_first or time.perf_counter() - t0
        t_decode = time.perf_counter() - t0
        teacher.forward(batches[0])
        t0 = time.perf_counter()
        for b in batches:
            teacher.forward(b)
        t_forward = time.perf_counter() - t0
        del batches
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        build(opts, log=lambda s: None)
        rounds.append((t_first, t_decode, t_forward, time.perf_counter() - t0))
    print(
        f"rows {source.rows}, teacher {a.teacher}, workers {a.workers}, batch {a.batch_size}, shard rows {a.shard_rows}"
    )
    print(f"{'round':6} {'decode: first batch s':>22} {'decode+prepare alone s':>23} {'forward alone s':>16} "
          f"{'build s':>8} {'build / max':>12} {'build - max s':>14}")
    ratios, extra = [], []
    for i, (t_first, t_decode, t_forward, t_build) in enumerate(rounds, 1):
        ratios.append(t_build / max(t_decode, t_forward))
        extra.append(t_build - max(t_decode, t_forward))
        print(f"{i:<6} {t_first:22.2f} {t_decode:23.2f} {t_forward:16.2f} {t_build:8.2f} {ratios[-1]:12.3f} "
              f"{extra[-1]:14.2f}")
    print(f"build / max(decode, forward): median {_median(ratios):.3f}, range {min(ratios):.3f}-{max(ratios):.3f} "
          f"(target <= 1.05); build - max: median {_median(extra):.2f} s")
    if a.phases:  # where a build's fixed costs go: one more build under cProfile (main thread)
        import cProfile
        import pstats

        shutil.rmtree(out, ignore_errors=True)
        prof = cProfile.Profile()
        t0 = time.perf_counter()
        prof.runcall(build, opts, log=lambda s: None)
        total = time.perf_counter() - t0
        stats = pstats.Stats(prof).stats  # type: ignore[attr-defined]
        phases = {"load_teacher": "teacher load", "open_source": "dataset open + checks",
                  "choose_codecs": "codec auto (sample rows)", "create": "store creation",
                  "_run": "decode + forward + write loop", "finish": "finish (seal)"}
        print(f"\nphases of one more build under cProfile ({total:.2f} s, main thread; cumulative s):")
        for (file, _line, fn), row in stats.items():
            if fn in phases and "cachekit" in file:
                print(f"  {phases[fn]:32} {row[3]:7.2f}  ({fn}, {Path(file).name})")


def _median(v: list[float]) -> float:
    v = sorted(v)
    return (v[(len(v) - 1) // 2] + v[len(v) // 2]) / 2


if __name__ == "__main__":
    main()
