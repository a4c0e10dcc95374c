"""Deployment latency at the paper's sizes: 7B-shaped OFT and CogACT policies, dense and width-pruned.

The paper's table (H100, batch 1, minimum over batches of 100 queries after warm-up): OpenVLA-OFT
59.3 ms for the teacher against 50-52 ms for its students; CogACT 129 ms -> 85 ms, with a floor
set by the DiT's 10 DDIM steps. This script builds each policy with random weights (latency does
not depend on their values) directly on the device -- the OFT-7B / CogACT-7B configs in bfloat16,
and students with the widths ``cachekit prune`` gives at nominal 50/70/80/90% (``plan_width``) --
and measures each with ``cachekit.loop.latency.measure``, the code behind ``cachekit bench-latency``.

On a machine without CUDA it rehearses the same steps with the toy presets on the CPU (seconds).

    ./dev run python tools/gpu_latency.py --out /tmp/gpu-latency            # GPU: ~1 min per model
    ./dev run python tools/gpu_latency.py --out /tmp/gpu-latency --families oft --ratios 0.5
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch


def random_policy(config: Any, family: str, device: str) -> Any:
    """A teacher adapter of ``config`` with N(0, 0.02) weights made on ``device`` (no CPU copy of 7B weights)."""
    from cachekit.compat import rebuild_rotary
    from cachekit.teachers import CogactTeacher, OftTeacher

    cls = OftTeacher if family == "oft" else CogactTeacher
    teacher = cls(
        config,
        name=f"{family}-{'student' if config.llm.layers else 'dense'}",
        tokenizer=cls.preset_tokenizer(config),
        device=device,
        materialize=True,
    )
    model = teacher.build_model("meta").to_empty(device=device)
    g = torch.Generator(device=device).manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.02, generator=g)
        for _name, b in model.named_buffers():
            if b.is_floating_point():
                b.zero_()
    rebuild_rotary(model, torch.device(device))
    teacher._model = teacher._cast(model).eval()
    return teacher


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="directory for summary.json")
    p.add_argument("--families", default="oft,cogact", help="families to measure (default oft,cogact)")
    p.add_argument("--ratios", default="0.5,0.7,0.8,0.9", help="nominal ratios of the students (default: the paper's)")
    p.add_argument("--passes", type=int, default=100, help="queries per timed batch (default 100)")
    p.add_argument("--repeats", type=int, default=5, help="timed batches (default 5)")
    a = p.parse_args()

    from cachekit.loop.latency import measure
    from cachekit.prune.plan import backbone_params, plan_width
    from cachekit.teachers.cogact import COGACT_7B, TOY_COGACT
    from cachekit.teachers.oft import OFT_7B, TOY_OFT

    cuda = torch.cuda.is_available()
    device = "cuda" if cuda else "cpu"
    configs = {"oft": OFT_7B if cuda else TOY_OFT, "cogact": COGACT_7B if cuda else TOY_COGACT}
    passes, repeats = (a.passes, a.repeats) if cuda else (3, 2)
    if not cuda:
        torch.set_num_threads(1)  # a rehearsal: steadier on a shared CPU
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, Any] = {"device": torch.cuda.get_device_name(0) if cuda else "cpu (rehearsal at toy size)",
                               "torch": torch.__version__, "families": {}}
    for family in [f for f in a.families.split(",") if f]:
        base = configs[family]
        rows: list[dict[str, Any]] = []
        for ratio in [None, *(float(r) for r in a.ratios.split(",") if r)]:
            llm = base.llm if ratio is None else base.llm.model_copy(update={"layers": plan_width(base.llm, ratio)})
            cfg = type(base).model_validate({**base.model_dump(mode="json"), "llm": llm.model_dump(mode="json")})
            t0 = time.perf_counter()
            teacher = random_policy(cfg, family, device)
            m = measure(teacher, device=device, passes=passes, repeats=repeats, warmup=10 if cuda else 1)
            rows.append(
                {
                    "nominal": ratio,
                    "backbone_params": backbone_params(cfg.llm),
                    "latency_ms": round(m.latency_ms, 3),
                    "median_ms": round(m.median_ms, 3),
                    "peak_memory_gib": round(m.peak_memory_mb / 1024, 3),
                    "seconds": round(time.perf_counter() - t0, 1),
                }
            )
            del teacher
            if cuda:
                torch.cuda.empty_cache()
            print(json.dumps({family: rows[-1]}), flush=True)
        dense = rows[0]
        for r in rows:
            r["speedup"] = round(dense["latency_ms"] / r["latency_ms"], 3)
            r["retained_params"] = round(r["backbone_params"] / dense["backbone_params"], 4)
        summary["families"][family] = rows
    text = json.dumps(summary, indent=2)
    (out / "summary.json").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
