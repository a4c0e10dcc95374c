"""The GPU check: what only a GPU can show, as one script to run when a GPU machine is lent.

The tests run on the CPU, where a teacher pass is bitwise reproducible. On a GPU, kernels can
differ between runs, and torchrun ranks must each get their own device. This script checks both on
whatever device torch sees (on a CPU it rehearses the same steps, with 2 gloo ranks):

1. a toy LeRobot dataset (lerobot's writer) and the ``tiny-oft`` / ``tiny-cogact`` checkpoints;
2. for each teacher, the same build run twice in separate processes, then once under torchrun
   with every local GPU (2 gloo ranks on a CPU);
3. ``cachekit diff`` of every build against the first: exit 0 means identical content, bit for bit;
4. ``cachekit verify --recompute`` (every shard) of the first build: the teacher rerun from the cached inputs;
5. the wall time of each build (rows/s), with ``torch.cuda`` device names;
6. a 7B-shaped OpenVLA-OFT teacher on random bf16 weights, written in the upstream layout (4 safetensors
   shards + index, ``module.``-prefixed action head and proprio projector ``.pt`` files, OpenVLA's
   config.json): built twice in separate processes (bitwise identical?), then a forward-only pass over
   the same cached inputs in the same batches, in a third process: rows/s, peak GPU memory, load time
   and peak RSS, and the ratio build wall / forward-only (target <= 1.05 on the teacher loop). On a CPU
   it rehearses the same steps at a tiny size (``--oft-random tiny``).
7. with ``--prune CONFIG`` (e.g. ``oft-7b``): ``tools/bench/prune.py`` on that config with seeded random
   weights -- time and peak GPU memory of the action-taylor importance pass against one
   forward+backward of the same ``--prune-calib`` rows (rehearse on a CPU with ``--prune toy-oft``).
8. deployment latency of 7B-shaped OFT and CogACT policies, dense and pruned at the paper's ratios
   (``tools/gpu_latency.py``; toy sizes on a CPU), under ``latency`` in the summary.

It prints one JSON summary (also written to ``OUT/summary.json``) and exits 0 when every comparison
is identical and every check passed, 1 otherwise.

    ./dev run python tools/gpu_check.py --out /tmp/gpu-check               # ~4 min install, then minutes
    ./dev run python tools/gpu_check.py --out /tmp/gpu-check --episodes 4 --teachers tiny-oft
    ./dev run python tools/gpu_check.py --out /tmp/gpu-check --teachers "" --oft-random tiny  # step 6: CPU rehearsal
    ./dev run python tools/gpu_check.py --out /tmp/gpu-check --teachers "" --episodes 48 --oft-episodes 0-47  # 7B
    # + the 7B prune timing:
    ./dev run python tools/gpu_check.py --out /tmp/gpu-check --episodes 2 --teachers tiny-oft --prune oft-7b

Step 6's build loop includes the DataLoader workers' start (spawned: each imports torch and lerobot and
opens the dataset, seconds), a fixed cost the forward-only pass does not pay: give it enough rows (the
second command, ~750 rows) for the ratio to speak of the steady state.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import torch


def run(args: list[str], log: Path) -> tuple[int, float]:
    """Run a command (output appended to ``log``); (exit code, wall seconds)."""
    t0 = time.perf_counter()
    with open(log, "a") as f:
        f.write(f"$ {' '.join(args)}\n")
        f.flush()
        rc = subprocess.run(args, stdout=f, stderr=subprocess.STDOUT).returncode
    return rc, time.perf_counter() - t0


def cachekit(*args: str) -> list[str]:
    """The ``cachekit`` command line of this interpreter."""
    return [sys.executable, "-m", "cachekit", *args]


def write_random_oft(d: Path, size: str, seed: int = 0) -> dict[str, Any]:
    """An upstream-layout OFT directory with seeded random bf16 weights (``size``: ``7b`` or ``tiny``)."""
    repo = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(repo))
    from cachekit.teachers import OftTeacher
    from cachekit.teachers.oft import OFT_7B
    from tests._upstream import UP_OFT, tokenizer, write_oft

    cfg = OFT_7B if size == "7b" else UP_OFT
    teacher = OftTeacher(cfg, name="random", tokenizer=tokenizer())
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = teacher.build_model("meta").to_empty(device=device)
    g = torch.Generator(device=device).manual_seed(seed)
    state = {}
    with torch.no_grad():
        for k, v in model.state_dict().items():
            if k.endswith(
                (
                    "norm.weight",
                    "layernorm.weight",
                    "norm1.weight",
                    "norm2.weight",
                    "layer_norm1.weight",
                    "layer_norm2.weight",
                    "ffn.0.weight",
                    "norm_final.weight",
                )
            ):
                t = torch.ones(v.shape, device=device)
            elif k.endswith("gamma"):
                t = torch.full(v.shape, 1e-5, device=device)
            else:
                t = torch.randn(v.shape, generator=g, device=device) * 0.02
            state[k] = t.to(torch.bfloat16).cpu()
    del model
    t0 = time.perf_counter()
    write_oft(state, d, cfg, shards=4 if size == "7b" else 2)
    return {
        "size": size,
        "parameters": sum(v.numel() for v in state.values()),
        "write_seconds": round(time.perf_counter() - t0, 1),
    }


def forward_only(cache: str, teacher_dir: str, out: str) -> int:
    """Internal step 6c: load the teacher, rerun it on the cache's inputs in the build's batches; timings to ``out``."""
    import resource

    from cachekit.determinism import deterministic
    from cachekit.reader import CacheReader
    from cachekit.teachers import load_teacher

    with deterministic():  # the build's settings, as recompute runs under them
        reader = CacheReader(cache)
        bs = reader.manifest.provenance.build.batch_size
        t0 = time.perf_counter()
        teacher = load_teacher(teacher_dir)
        _ = teacher.model
        load = time.perf_counter() - t0
        rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        names = [n for n in reader.array_names if n.startswith("inputs/")]
        sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
        fwd, rows, first = 0.0, 0, None
        for s in range(reader.num_shards):
            lo, hi = s * reader.manifest.shard_rows, min((s + 1) * reader.manifest.shard_rows, reader.rows)
            data = reader.read_rows(lo, hi, names)
            for b in range(0, hi - lo, bs):
                batch = {k: torch.from_numpy(v[b:b + bs]) for k, v in data.items()}
                sync()
                t = time.perf_counter()
                teacher.forward(batch)
                sync()
                dt = time.perf_counter() - t
                first = dt if first is None else first
                fwd += dt
                rows += len(next(iter(batch.values())))
    peak = torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else None
    Path(out).write_text(
        json.dumps(
            {
                "load_seconds": round(load, 2),
                "load_peak_rss_mib": round(rss),
                "forward_seconds": round(fwd, 3),
                "first_batch_seconds": round(first or 0, 3),
                "rows": rows,
                "forward_rows_per_s": round(rows / max(fwd, 1e-9), 2),
                "peak_gpu_gib": None if peak is None else round(peak, 2),
            }
        )
    )
    return 0


def oft_random_step(out: Path, size: str, episodes: str, batch_size: int, log: Path) -> tuple[bool, dict[str, Any]]:
    """Step 6: the random-weights OFT teacher, built twice and rerun forward-only."""
    import re

    d = out / f"oft-{size}-upstream"
    result: dict[str, Any] = {"checkpoint": write_random_oft(d, size)}
    common = [
        "--dataset",
        str(out / "toy"),
        "--teacher",
        str(d),
        "--batch-size",
        str(batch_size),
        "--episodes",
        episodes,
    ]
    ok = True
    for label in ("first", "second"):
        path = out / f"oft-{size}-{label}.zarr"
        t0 = time.perf_counter()
        proc = subprocess.run(cachekit("build", *common, "--out", str(path)), capture_output=True, text=True)
        wall = time.perf_counter() - t0
        with open(log, "a") as f:
            f.write(proc.stdout + proc.stderr)
        entry: dict[str, Any] = {"exit": proc.returncode, "wall_seconds": round(wall, 1)}
        m = re.search(r"built (\d+) rows in ([\d.]+)s", proc.stdout + proc.stderr)
        if m:
            entry.update(
                rows=int(m.group(1)),
                loop_seconds=float(m.group(2)),
                rows_per_s=round(int(m.group(1)) / float(m.group(2)), 2),
            )
        ok &= proc.returncode == 0
        result[label] = entry
    if ok:
        result["bitwise_across_processes"] = (
            run(cachekit("diff", str(out / f"oft-{size}-first.zarr"), str(out / f"oft-{size}-second.zarr")), log)[0]
            == 0
        )
        ok &= result["bitwise_across_processes"]
        timing = out / f"oft-{size}-forward.json"
        rc, _ = run(
            [sys.executable, __file__, "--forward-only", str(out / f"oft-{size}-first.zarr"), str(d), str(timing)], log
        )
        ok &= rc == 0
        if rc == 0:
            fo = json.loads(timing.read_text())
            result["forward_only"] = fo
            loop = result["first"].get("loop_seconds")
            if loop:
                result["build_loop_over_forward"] = round(loop / fo["forward_seconds"], 3)
            result["build_wall_over_load_plus_forward"] = round(
                result["first"]["wall_seconds"] / (fo["load_seconds"] + fo["forward_seconds"]), 3
            )
    return ok, result


def main() -> int:
    if len(sys.argv) == 5 and sys.argv[1] == "--forward-only":
        return forward_only(*sys.argv[2:])
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="work directory (removed first if it exists)")
    p.add_argument("--episodes", type=int, default=8, help="toy episodes (default 8)")
    p.add_argument("--teachers", default="tiny-oft,tiny-cogact", help="presets to check (default tiny-oft,tiny-cogact)")
    p.add_argument("--batch-size", type=int, default=8, help="teacher batch size (default 8)")
    p.add_argument("--oft-random", choices=["auto", "7b", "tiny", "none"], default="auto",
                   help="step 6: random-weights OFT at 7B shape (auto: 7b on a GPU, tiny on a CPU; none: skip)")
    p.add_argument(
        "--oft-episodes",
        default="0-1",
        help="toy episodes step 6 builds (default 0-1: enough batches to time, minutes at 7B)",
    )
    p.add_argument(
        "--prune", help="also time the pruning importance pass on this config (oft-7b, cogact-7b; toy-oft on a CPU)"
    )
    p.add_argument(
        "--prune-calib",
        type=int,
        default=512,
        help="calibration rows of the prune timing (default 512, the prune default)",
    )
    a = p.parse_args()

    out = Path(a.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    log = out / "log.txt"
    gpus = torch.cuda.device_count()
    ranks = gpus if gpus else 2
    summary: dict[str, Any] = {
        "device": [torch.cuda.get_device_name(i) for i in range(gpus)] or ["cpu"],
        "torch": torch.__version__, "cuda": torch.version.cuda, "ranks": ranks, "teachers": {},
    }
    ok = run(cachekit("toy-dataset", str(out / "toy"), "--episodes", str(a.episodes)), log)[0] == 0
    for name in [t for t in a.teachers.split(",") if t]:
        ckpt = out / name
        result: dict[str, Any] = {"builds": {}}
        ok &= run(cachekit("init-teacher", name, str(ckpt)), log)[0] == 0
        common = ["--dataset", str(out / "toy"), "--teacher", str(ckpt), "--batch-size", str(a.batch_size), "--quiet"]
        builds = {
            "first": cachekit("build", *common, "--out", str(out / f"{name}-first.zarr")),
            "second": cachekit("build", *common, "--out", str(out / f"{name}-second.zarr")),
            f"torchrun-{ranks}": [
                sys.executable,
                "-m",
                "torch.distributed.run",
                "--nproc-per-node",
                str(ranks),
                "-m",
                "cachekit",
                "build",
                *common,
                "--out",
                str(out / f"{name}-torchrun-{ranks}.zarr"),
            ],
        }
        for label, cmd in builds.items():
            rc, secs = run(cmd, log)
            path = Path(cmd[cmd.index("--out") + 1])
            entry: dict[str, Any] = {"exit": rc, "seconds": round(secs, 1)}
            if rc == 0:
                info = json.loads(subprocess.run(cachekit("info", str(path), "--json"), capture_output=True,
                                                 text=True, check=True).stdout)
                entry.update(fingerprint=info.get("fingerprint"), rows=info.get("rows"))
                if entry["rows"]:
                    entry["rows_per_s"] = round(entry["rows"] / secs, 1)
                if label != "first":
                    entry["identical_to_first"] = (
                        run(cachekit("diff", str(out / f"{name}-first.zarr"), str(path)), log)[0] == 0
                    )
                    ok &= entry["identical_to_first"]
            ok &= rc == 0
            result["builds"][label] = entry
        rc, _ = run(cachekit("verify", str(out / f"{name}-first.zarr"), "--recompute", "--teacher", str(ckpt)), log)
        result["recompute_bitwise"] = rc == 0
        ok &= rc == 0
        summary["teachers"][name] = result
    size = {"auto": "7b" if gpus else "tiny"}.get(a.oft_random, a.oft_random)
    if size != "none":
        step_ok, summary["oft_random"] = oft_random_step(out, size, a.oft_episodes, a.batch_size, log)
        ok &= step_ok
    if a.prune:
        ok &= prune_timing(a, out, summary, log)
    rc, _ = run([sys.executable, str(Path(__file__).with_name("gpu_latency.py")), "--out", str(out / "latency")], log)
    summary["latency"] = json.loads((out / "latency" / "summary.json").read_text()) if rc == 0 else {"exit": rc}
    ok &= rc == 0
    summary["ok"] = bool(ok)
    text = json.dumps(summary, indent=2)
    (out / "summary.json").write_text(text + "\n")
    print(text)
    print(f"details: {log}")
    return 0 if ok else 1


def prune_timing(a: argparse.Namespace, out: Path, summary: dict[str, Any], log: Path) -> bool:
    """Step 7: tools/bench/prune.py on ``--prune`` (random weights on the device), one round; its JSON lines into the
    summary."""
    bench = Path(__file__).resolve().parent / "bench" / "prune.py"
    episodes = str(max(2, -(-a.prune_calib // 12)))  # ~16 rows per toy episode; a margin for short ones
    device = "cuda" if torch.cuda.is_available() else "cpu"
    cmd = [
        sys.executable,
        str(bench),
        "--config",
        a.prune,
        "--device",
        device,
        "--calib",
        str(a.prune_calib),
        "--rounds",
        "1",
        "--repeats",
        "1",
        "--episodes",
        episodes,
        "--batch-size",
        str(a.batch_size),
        "--workdir",
        str(out / "prune-bench"),
    ]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    with open(log, "a") as f:
        f.write(f"$ {' '.join(cmd)}\n{proc.stdout}{proc.stderr}")
    lines = [json.loads(x) for x in proc.stdout.splitlines() if x.startswith("{")]
    summary["prune"] = {
        "config": a.prune,
        "exit": proc.returncode,
        "seconds": round(time.perf_counter() - t0, 1),
        "runs": lines,
        "ratio": next((x.split(": ", 1)[1] for x in proc.stdout.splitlines() if x.startswith("importance /")), None),
    }
    return proc.returncode == 0


if __name__ == "__main__":
    sys.exit(main())
