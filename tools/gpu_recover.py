"""The recovery GPU check: one training step of a 7B-shaped OpenVLA-OFT student, pruned at 70% nominal
(``cachekit.prune.plan.plan_width``: 70% of the KV groups and MLP channels of every block but the first
and the last), with LoRA r32 / alpha 16 and the action head trained, at batch 8: step time and peak
GPU memory. The paper fits every recovery run in one 48 GiB GPU; this measures ours.

The step is the recipe's own (``cachekit.recover``: ``apply_lora``, ``set_trainable``,
``RecoveryLoss`` with the KD term, AdamW), on a synthetic batch of the cache's shapes (two 224 px
frames, 64 prompt tokens, proprio, an (8, 7) chunk, (56, 4096) bf16 teacher states): building a real
7B cache needs the 7B teacher's pass, which is not what this measures. Weights are random (seeded),
initialized on the device in float32 and cast to bfloat16 (the OFT 7B preset's dtype).

    ./dev run python tools/gpu_recover.py --out /tmp/gpu-recover                 # on the GPU: ~2-4 min
    ./dev run python tools/gpu_recover.py --out /tmp/gpu-recover --size toy      # CPU rehearsal (toy-oft, float32)

Prints one JSON summary (also ``OUT/summary.json``): parameters (total, trainable), per-step seconds
(the first, with allocation, reported apart), median step seconds, peak memory (GPU: max allocated and
reserved; CPU: max RSS), device name; exit 0 when every loss is finite.
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import torch


def student(size: str, ratio: float, device: torch.device):
    from cachekit.prune.plan import plan_width
    from cachekit.teachers import OftTeacher
    from cachekit.teachers.oft import OFT_7B, TOY_OFT

    base = OFT_7B if size == "7b" else TOY_OFT
    if device.type == "cpu":
        base = base.model_copy(update={"dtype": "float32"})
    cfg = base.model_copy(update={"llm": base.llm.model_copy(update={"layers": plan_width(base.llm, ratio)})})
    cfg = type(cfg).model_validate(cfg.model_dump())  # validated again with the widths
    s = OftTeacher(cfg, name=f"oft-{size}-pruned-{ratio:g}", tokenizer=OftTeacher.preset_tokenizer(cfg), device=device)
    with torch.random.fork_rng(devices=[]), device:
        torch.manual_seed(0)
        model = s._new_model()
    s._model = s._cast(model).to(device)
    return s


def batch(s, n: int) -> dict[str, torch.Tensor]:
    c = s.config
    g = torch.Generator().manual_seed(0)
    S, T = c.image_size, c.max_prompt_tokens
    ids = torch.randint(5, min(c.llm.vocab_size, 100), (n, T), generator=g, dtype=torch.int32)
    lengths = torch.randint(T // 2, T, (n, 1), generator=g)
    mask = torch.arange(T)[None] < lengths
    ids[:, 0] = s.bos
    return {"inputs/image_primary": torch.randint(0, 256, (n, S, S, 3), generator=g, dtype=torch.uint8),
            "inputs/image_wrist": torch.randint(0, 256, (n, S, S, 3), generator=g, dtype=torch.uint8),
            "inputs/token_ids": torch.where(mask, ids, s.pad), "inputs/attention_mask": mask,
            "inputs/proprio": torch.rand(n, c.proprio_dim, generator=g) * 2 - 1,
            "targets/actions": torch.rand(n, c.action_horizon, c.action_dim, generator=g) * 2 - 1,
            "teacher/hidden": torch.randn(n, c.action_tokens, c.llm.hidden_size, generator=g).to(torch.bfloat16)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="directory for summary.json")
    p.add_argument(
        "--size", choices=["7b", "toy"], default="7b", help="7b (the check) or toy (a CPU rehearsal, seconds)"
    )
    p.add_argument("--ratio", type=float, default=0.7, help="nominal pruning ratio (default 0.7)")
    p.add_argument("--batch-size", type=int, default=8, help="rows per step (default 8)")
    p.add_argument("--steps", type=int, default=6, help="steps timed after the first (default 6)")
    p.add_argument("--lora-rank", type=int, default=32, help="LoRA rank (default 32)")
    a = p.parse_args()

    import warnings

    warnings.filterwarnings("ignore", category=FutureWarning)  # peft's notice about transformers 5.5
    from cachekit.recover.lora import apply_lora, set_trainable
    from cachekit.recover.losses import RecoveryLoss

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else torch.device("cpu")
    if device.type == "cpu":
        torch.set_num_threads(1)  # as cachekit recover's default on the CPU
    t0 = time.perf_counter()
    s = student(a.size, a.ratio, device)
    policy = s.model
    total = sum(p.numel() for p in policy.parameters())
    apply_lora(policy, "oft", rank=a.lora_rank, alpha=16, seed=0)
    names = set_trainable(policy, "oft", lora=True, head="train")
    trainable = sum(p.numel() for n, p in policy.named_parameters() if p.requires_grad)
    policy.train()
    loss_fn = RecoveryLoss(s, distill=True, seed=0)
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=5e-4)
    b = batch(s, a.batch_size)
    setup_s = time.perf_counter() - t0
    times, losses = [], []
    for step in range(a.steps + 1):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t = time.perf_counter()
        res = loss_fn(b, 3.0, step)
        opt.zero_grad(set_to_none=True)
        res["loss"].backward()
        opt.step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        losses.append(float(res["loss"].detach()))
    summary = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "size": a.size,
        "ratio": a.ratio,
        "batch_size": a.batch_size,
        "lora_rank": a.lora_rank,
        "dtype": s.config.dtype,
        "params_total": total,
        "params_trainable": trainable,
        "trainable_tensors": len(names),
        "setup_s": setup_s,
        "first_step_s": times[0],
        "step_s": times[1:],
        "median_step_s": statistics.median(times[1:]) if a.steps else None,
        "losses": losses,
        "max_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
    if device.type == "cuda":
        summary["gpu_peak_allocated_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
        summary["gpu_peak_reserved_gib"] = torch.cuda.max_memory_reserved(device) / 2**30
    ok = all(torch.isfinite(torch.tensor(losses)))
    summary["ok"] = bool(ok)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
