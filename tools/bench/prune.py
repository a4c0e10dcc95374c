"""Pruning importance: time and peak memory of the Taylor scores vs one forward+backward of the same rows.

    ./dev run python tools/bench/prune.py               # toy-oft, calibration rows from a real cache
    ./dev run python tools/bench/prune.py --teacher toy-cogact --rounds 5
    ./dev run python tools/bench/prune.py --config toy-oft --width 512 --calib 32  # wider backbone: compute-bound
    # the GPU step:
    ./dev run python tools/bench/prune.py --config oft-7b --device cuda --calib 512 --rounds 1 --repeats 1

Two variants, each in a fresh process per round (so peak memory is its own), rounds interleaved:

- ``baseline``: for every calibration batch, the family's action loss and ``loss.backward()``, with
  the same weights requiring gradients as the importance pass (every projection of the prunable
  blocks) and plain ``.grad`` accumulation -- one forward+backward of the same rows;
- ``importance``: :func:`cachekit.prune.importance.group_scores` (``action-taylor``): the same
  passes with the per-weight hooks that fold ``|w * g|`` into per-group sums and free each gradient.

Both compute on the same rows, read into memory before the timed pass (so the shared machine's I/O
noise stays out; the read time is printed on its own): from a cache built by the teacher
(``--teacher``: a preset or checkpoint; the cache is built once in ``--workdir``), or, with ``--config``
(a real-size family
config with seeded random weights made on the device, for GPU timing without a checkpoint), from
rows of the toy dataset prepared by the teacher and held in memory. Each process does one untimed
warm-up batch first, then ``--repeats`` timed passes. Printed: median, best and range of the passes, the
ratios of medians and of best passes (target <= 1.2; on a shared machine the best pass is the steadier one),
and peak memory -- ``torch.cuda.max_memory_allocated`` on a GPU, the process's peak RSS on a CPU --
next to the model's own bytes. One JSON line per process is printed too.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch


class MemoryRows:
    """Prepared rows held in memory, read like a CacheDataset (``fetch`` / ``len``)."""

    def __init__(self, batches: list[dict[str, torch.Tensor]]):
        self.data = {k: torch.cat([b[k] for b in batches]) for k in batches[0]}

    def __len__(self) -> int:
        return next(iter(self.data.values())).shape[0]

    def fetch(self, idx: list[int]) -> dict[str, torch.Tensor]:
        return {k: v[idx] for k, v in self.data.items()}


def random_teacher(config: str, device: str, width: int | None = None):
    """A family preset's config (its backbone widened to ``width``, heads of 32, when given) with seeded
    N(0, 0.02) weights made directly on ``device`` (no CPU copy)."""
    from cachekit.compat import rebuild_rotary
    from cachekit.teachers import load_teacher

    t = load_teacher(config)
    if width:
        cfg = t.config
        llm = cfg.llm.model_copy(
            update={
                "hidden_size": width,
                "intermediate_size": 4 * width,
                "num_attention_heads": width // 32,
                "num_key_value_heads": width // 32,
            }
        )
        t = type(t)(cfg.model_copy(update={"llm": llm}), name=f"{config}-w{width}", tokenizer=t.tokenizer)
    t.device = torch.device(device)
    model = t._cast(t.build_model("meta")).to_empty(device=device)  # cast on meta: no float32 copy of a 7B model
    g = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.ndim == 1 and ("norm" in name or name.endswith("weight")):
                p.fill_(1.0)
            elif p.ndim == 1:
                p.zero_()
            else:
                p.normal_(0.0, 0.02, generator=g)
        for _name, b in model.named_buffers():
            b.zero_()
    rebuild_rotary(model, t.device)
    t._model = model.eval()
    return t


def prepared_rows(teacher, dataset: Path, rows: int, batch_size: int) -> MemoryRows:
    from cachekit.source import PreparedRows, collate_rows, open_source

    source = open_source(str(dataset), teacher)
    teacher.bind(source.role_stats())
    if source.rows < rows:
        raise SystemExit(f"the toy dataset has {source.rows} rows, fewer than --calib {rows}: raise --episodes")
    loader = torch.utils.data.DataLoader(
        PreparedRows(source, teacher),
        batch_sampler=[list(range(i, min(rows, i + batch_size))) for i in range(0, rows, batch_size)],
        collate_fn=collate_rows,
        num_workers=0,
    )
    keep = [a.name for a in teacher.spec.arrays if a.name.startswith("inputs/")] + ["targets/actions"]
    return MemoryRows([{k: torch.from_numpy(b[k]) for k in keep} for b in loader])


def child(a: argparse.Namespace) -> None:
    from cachekit.dataset import CacheDataset
    from cachekit.prune.importance import _PROJ, criterion_arrays, group_scores
    from cachekit.teachers import load_teacher

    torch.manual_seed(0)
    torch.set_num_threads(a.threads)
    read_secs = 0.0
    if a.config:
        teacher = random_teacher(a.config, a.device, a.width)
        data = prepared_rows(teacher, Path(a.workdir) / "toy", a.calib, a.batch_size)
    else:
        teacher = load_teacher(str(Path(a.workdir) / "teacher"))
        teacher.device = torch.device(a.device)
        cached = CacheDataset(str(Path(a.workdir) / "cache"), arrays=criterion_arrays(teacher, "action-taylor")).subset(
            a.calib, 0
        )
        t0 = time.perf_counter()
        data = MemoryRows([cached.fetch(list(range(len(cached))))])  # read once, outside the timed passes
        read_secs = time.perf_counter() - t0
    model = teacher.model
    blocks = list(range(1, teacher.config.llm.num_hidden_layers - 1))
    model_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
    cuda = teacher.device.type == "cuda"
    gen = torch.Generator().manual_seed(0)
    loss_of = (
        (lambda b: teacher.loss(b, generator=gen, repeats=a.draws)) if teacher.family == "cogact" else teacher.loss
    )

    def baseline(rows) -> None:
        for p in model.parameters():
            p.requires_grad_(False)
        for i in blocks:
            for name, _ in _PROJ:
                model.language_model.model.layers[i].get_submodule(name).weight.requires_grad_(True)
        for s in range(0, len(rows), a.batch_size):
            loss_of(rows.fetch(list(range(s, min(len(rows), s + a.batch_size))))).backward()
        for p in model.parameters():
            p.grad = None

    def importance(rows) -> None:
        group_scores(teacher, "action-taylor", blocks, rows, seed=0, batch_size=a.batch_size, draws=a.draws)

    run = baseline if a.child == "baseline" else importance
    warm = MemoryRows([data.fetch(list(range(min(a.batch_size, len(data)))))])
    run(warm)
    if cuda:
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        run(data)
        if cuda:
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated() if cuda else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    print(
        json.dumps(
            {
                "variant": a.child,
                "seconds": times,
                "peak_bytes": peak,
                "peak_kind": "cuda allocated" if cuda else "RSS",
                "model_bytes": model_bytes,
                "rows": len(data),
                "cache_read_seconds": read_secs,
                "device": torch.cuda.get_device_name() if cuda else "cpu",
            }
        )
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument(
        "--teacher", default="toy-oft", help="preset or checkpoint whose cache gives the rows (default toy-oft)"
    )
    ap.add_argument(
        "--config", help="instead: a preset config (oft-7b, cogact-7b) with random weights on --device, rows in memory"
    )
    ap.add_argument("--episodes", type=int, default=4, help="toy episodes (~16 rows each; default 4)")
    ap.add_argument("--calib", type=int, default=48, help="calibration rows (default 48)")
    ap.add_argument("--batch-size", type=int, default=8, help="rows per backward (default 8)")
    ap.add_argument("--draws", type=int, default=4, help="CogACT diffusion draws per row (default 4)")
    ap.add_argument(
        "--rounds", type=int, default=3, help="interleaved rounds of both variants, a process each (default 3)"
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per process after its warm-up (default 3)")
    ap.add_argument(
        "--width", type=int, help="with --config: widen the backbone to this D (heads of 32) so compute dominates"
    )
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument(
        "--threads", type=int, default=1, help="torch intra-op threads per process (default 1: the build's setting)"
    )
    ap.add_argument("--workdir", help="keeps the toy dataset, teacher and cache between runs (default: a new temp dir)")
    ap.add_argument("--child", choices=["baseline", "importance"], help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        return child(a)
    work = Path(a.workdir or tempfile.mkdtemp(prefix="cachekit-bench-prune-"))
    work.mkdir(parents=True, exist_ok=True)
    from cachekit.toy import make_toy_dataset

    if not (work / "toy").exists():
        make_toy_dataset(work / "toy", episodes=a.episodes, seed=1)
    if not a.config and not (work / "cache").exists():
        from cachekit.build import BuildOptions, build
        from cachekit.teachers import load_teacher, save_teacher

        save_teacher(load_teacher(a.teacher), work / "teacher", overwrite=True)
        build(
            BuildOptions(
                dataset=str(work / "toy"),
                teacher=str(work / "teacher"),
                out=str(work / "cache"),
                num_workers=0,
                progress=False,
            ),
            log=lambda s: None,
        )
    print(
        f"load {os.getloadavg()}; {a.config or a.teacher} on {a.device}, {a.calib} rows, batch {a.batch_size}",
        flush=True,
    )
    args = [
        sys.executable,
        __file__,
        "--workdir",
        str(work),
        "--calib",
        str(a.calib),
        "--batch-size",
        str(a.batch_size),
        "--draws",
        str(a.draws),
        "--device",
        a.device,
        "--threads",
        str(a.threads),
        "--repeats",
        str(a.repeats),
    ]
    args += (["--config", a.config] if a.config else []) + (["--width", str(a.width)] if a.width else [])
    res: dict[str, list[dict]] = {"baseline": [], "importance": []}
    for _ in range(a.rounds):
        for v in res:
            out = subprocess.run([*args, "--child", v], capture_output=True, text=True)
            if out.returncode:
                raise SystemExit(f"{v} failed:\n{out.stderr[-3000:]}")
            line = json.loads(out.stdout.strip().splitlines()[-1])
            print(json.dumps(line), flush=True)
            res[v].append(line)
    times = {v: [t for r in rs for t in r["seconds"]] for v, rs in res.items()}
    med = {v: statistics.median(s) for v, s in times.items()}
    for v, rs in res.items():
        s = times[v]
        peak = max(r["peak_bytes"] for r in rs)
        print(f"{v:>10}: median {med[v]:.3f}s, best {min(s):.3f}s (range {min(s):.3f}-{max(s):.3f}, {len(s)} passes), "
              f"peak {rs[0]['peak_kind']} {peak / 2**30:.3f} GiB, model {rs[0]['model_bytes'] / 2**30:.3f} GiB")
    print(f"importance / forward+backward: {med['importance'] / med['baseline']:.3f} (medians), "
          f"{min(times['importance']) / min(times['baseline']):.3f} (best passes); target <= 1.2")
    print(f"load {os.getloadavg()}")


if __name__ == "__main__":
    main()
