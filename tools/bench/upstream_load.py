"""Peak RSS of loading an upstream OpenVLA-OFT directory (meta model, then tensors assigned one at a time).

    python tools/bench/upstream_load.py DIR   # first run writes a 1.5 GB bf16 OFT directory (3 shards) into DIR
    python tools/bench/upstream_load.py DIR   # then: RSS before, after the load, after reading every weight once
"""
import resource
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from cachekit.teachers import OftTeacher, load_teacher
from cachekit.teachers.prismatic import LlmConfig
from tests._upstream import UP_OFT, tokenizer, write_oft

cfg = UP_OFT.model_copy(
    update={
        "llm": LlmConfig(
            vocab_size=32064,
            hidden_size=2048,
            intermediate_size=5504,
            num_hidden_layers=12,
            num_attention_heads=16,
            num_key_value_heads=16,
            max_position_embeddings=2048,
        )
    }
)
d = Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/cachekit-upstream-rss")
if not d.exists():
    t = OftTeacher(cfg, name="x", tokenizer=tokenizer())
    sd = {k: v.to(torch.bfloat16) if v.is_floating_point() else v for k, v in t.build_model("cpu").state_dict().items()}
    write_oft(sd, d, cfg, shards=3)
    del t, sd
    print("written")
    sys.exit(0)
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
u = load_teacher(str(d))
t0 = time.time()
m = u.model
dt = time.time() - t0
size = sum(p.numel() * p.element_size() for p in m.state_dict().values())
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(
    f"weights {size / 2**20:.0f} MiB, RSS before load {base / 1024:.0f} MiB, peak {peak / 1024:.0f} MiB, peak-before "
    f"{(peak - base) / 1024:.0f} MiB, load {dt:.1f}s"
)
s = sum(float(p.detach().float().sum()) for p in m.parameters())
peak2 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(
    f"after reading every weight once: peak {peak2 / 1024:.0f} MiB, peak-before {(peak2 - base) / 1024:.0f} MiB "
    f"({(peak2 - base) / 1024 / (size / 2**20):.2f}x the weights)"
)
