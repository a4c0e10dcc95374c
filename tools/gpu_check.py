"""The GPU check: what only a GPU can show, as one script to run when a GPU machine is lent.

The tests run on the CPU, where a teacher pass is bitwise reproducible. On a GPU, kernels can
differ between runs, and torchrun ranks must each get their own device. This script checks both on
whatever device torch sees (on a CPU it rehearses the same steps, with 2 gloo ranks):

1. a toy LeRobot dataset (lerobot's writer) and the ``tiny-oft`` / ``tiny-cogact`` checkpoints;
2. for each teacher, the same build run twice in separate processes, then once under torchrun
   with every local GPU (2 gloo ranks on a CPU);
3. ``cachekit diff`` of every build against the first: exit 0 means identical content, bit for bit;
4. ``cachekit verify --recompute all`` of the first build: the teacher rerun from the cached inputs;
5. the wall time of each build (rows/s), with ``torch.cuda`` device names;
6. deployment latency of 7B-shaped OFT and CogACT policies, dense and pruned at the paper's ratios
   (``tools/gpu_latency.py``; toy sizes on a CPU), under ``latency`` in the summary.

It prints one JSON summary (also written to ``OUT/summary.json``) and exits 0 when every comparison
is identical and every check passed, 1 otherwise.

    ./dev run python tools/gpu_check.py --out /tmp/gpu-check               # ~4 min install, then minutes
    ./dev run python tools/gpu_check.py --out /tmp/gpu-check --episodes 4 --teachers tiny-oft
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


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="work directory (removed first if it exists)")
    p.add_argument("--episodes", type=int, default=8, help="toy episodes (default 8)")
    p.add_argument("--teachers", default="tiny-oft,tiny-cogact", help="presets to check (default tiny-oft,tiny-cogact)")
    p.add_argument("--batch-size", type=int, default=8, help="teacher batch size (default 8)")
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
            f"torchrun-{ranks}": [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", str(ranks),
                                  "-m", "cachekit", "build", *common, "--out", str(out / f"{name}-torchrun-{ranks}.zarr")],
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
                    entry["identical_to_first"] = run(cachekit("diff", str(out / f"{name}-first.zarr"), str(path)), log)[0] == 0
                    ok &= entry["identical_to_first"]
            ok &= rc == 0
            result["builds"][label] = entry
        rc, _ = run(cachekit("verify", str(out / f"{name}-first.zarr"), "--recompute", "all", "--teacher", str(ckpt)), log)
        result["recompute_bitwise"] = rc == 0
        ok &= rc == 0
        summary["teachers"][name] = result
    rc, _ = run([sys.executable, str(Path(__file__).with_name("gpu_latency.py")), "--out", str(out / "latency")], log)
    summary["latency"] = json.loads((out / "latency" / "summary.json").read_text()) if rc == 0 else {"exit": rc}
    ok &= rc == 0
    summary["ok"] = bool(ok)
    text = json.dumps(summary, indent=2)
    (out / "summary.json").write_text(text + "\n")
    print(text)
    print(f"details: {log}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
