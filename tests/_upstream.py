"""Writers of upstream checkpoint layouts (OpenVLA-OFT, CogACT) for tests, from a cachekit teacher's weights.

The files follow the published layouts exactly: OFT's HF-style directory (sharded safetensors with an
index, DDP ``module.``-prefixed ``.pt`` components, OpenVLA's config.json, tokenizer files,
dataset_statistics.json) and CogACT's (config.json with a ``vla`` section, dataset_statistics.json, one
``checkpoints/*.pt`` of Prismatic's nested state dicts). Key names are written by rules independent of
the loader's mapping (the loader maps the other way).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from cachekit.teachers.cogact import CogactConfig, DitConfig
from cachekit.teachers.oft import OftConfig
from cachekit.teachers.prismatic import TINY_WORDS, LlmConfig, build_word_tokenizer, dinosiglip_towers

#: Tiny towers and Llama with the upstream head widths (DINOv2 64, SigLIP 72, Llama-2 128): the loaders derive heads
#: from widths.
UP_TOWERS = dinosiglip_towers((64, 2, 1), (72, 2, 1), 14)
UP_LLM = LlmConfig(vocab_size=128, hidden_size=128, intermediate_size=172, num_hidden_layers=2, num_attention_heads=1,
                   num_key_value_heads=1, max_position_embeddings=2048)
UP_OFT = OftConfig(
    dtype="bfloat16",
    image_size=28,
    vision=UP_TOWERS,
    llm=UP_LLM,
    max_prompt_tokens=64,
    resize="lanczos",
    center_crop_scale=0.9,
)
UP_COGACT = CogactConfig(dtype="bfloat16", image_size=28, vision=UP_TOWERS, llm=UP_LLM, max_prompt_tokens=64,
                         dit=DitConfig(depth=6, hidden_size=384, num_heads=4))
STATISTICS = {"libero_10_no_noops": {
    "action": {"mean": [0.0] * 7, "std": [1.0] * 7, "min": [-0.9, -0.8, -1.0, -0.3, 0.0, -0.4, 0.0],
               "max": [0.9, 0.8, 1.0, 0.3, 0.0, 0.4, 1.0], "q01": [-0.5, -0.4, -0.9, -0.2, 0.0, -0.3, 0.0],
               "q99": [0.5, 0.4, 0.9, 0.2, 0.0, 0.3, 1.0], "mask": [True] * 6 + [False]},
    "proprio": {"mean": [0.0] * 8, "std": [1.0] * 8, "min": [-2.0] * 7 + [0.5], "max": [2.0] * 7 + [0.5],
                "q01": [-1.0] * 7 + [0.5], "q99": [1.0] * 7 + [0.5]},
    "num_transitions": 100, "num_trajectories": 4}}


def tokenizer():
    return build_word_tokenizer(TINY_WORDS)


def _vlm_upstream(key: str) -> str:
    for ours, up in (("vision_backbone.featurizers.dino.", "vision_backbone.featurizer."),
                     ("vision_backbone.featurizers.siglip.", "vision_backbone.fused_featurizer."),):
        if key.startswith(ours):
            rest = key[len(ours):]
            for ls in ("ls1", "ls2"):
                if rest.endswith(f".{ls}.gamma"):
                    rest = rest[: -len("gamma")] + "scale_factor"
            return up + rest
    return key


def write_oft(
    state: dict[str, torch.Tensor],
    d: Path,
    config: OftConfig = UP_OFT,
    *,
    shards: int = 2,
    step: int = 150000,
    statistics: dict | None = STATISTICS,
) -> Path:
    """``state``: an OftPolicy state dict. Writes the upstream OFT directory ``d``."""
    from safetensors.torch import save_file

    d.mkdir(parents=True)
    vlm = {
        _vlm_upstream(k): v.contiguous()
        for k, v in state.items()
        if not k.startswith(("action_head.", "proprio_projector."))
    }
    keys = sorted(vlm)
    per = -(-len(keys) // shards)
    weight_map = {}
    for i in range(shards):
        name = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        part = {k: vlm[k] for k in keys[i * per:(i + 1) * per]}
        save_file(part, str(d / name), metadata={"format": "pt"})
        weight_map.update(dict.fromkeys(part, name))
    (d / "model.safetensors.index.json").write_text(
        json.dumps({"metadata": {"total_size": 0}, "weight_map": weight_map})
    )
    for comp in ("action_head", "proprio_projector"):
        torch.save({"module." + k[len(comp) + 1:]: v.clone() for k, v in state.items() if k.startswith(comp + ".")},
                   d / f"{comp}--{step}_checkpoint.pt")
    llm = config.llm
    text = {"model_type": "llama", "vocab_size": llm.vocab_size, "hidden_size": llm.hidden_size,
            "intermediate_size": llm.intermediate_size, "num_hidden_layers": llm.num_hidden_layers,
            "num_attention_heads": llm.num_attention_heads, "num_key_value_heads": llm.num_key_value_heads,
            "max_position_embeddings": llm.max_position_embeddings, "rms_norm_eps": llm.rms_norm_eps, "pad_token_id": 3,
            "torch_dtype": "bfloat16"}
    cfg = {
        "architectures": ["OpenVLAForActionPrediction"],
        "auto_map": {"AutoConfig": "configuration_prismatic.OpenVLAConfig"},
        "model_type": "openvla",
        "vision_backbone_id": "dinosiglip-vit-so-224px",
        "llm_backbone_id": "llama2-7b-pure",
        "arch_specifier": "no-align+fused-gelu-mlp",
        "use_fused_vision_backbone": True,
        "image_resize_strategy": "resize-naive",
        "image_sizes": [config.image_size, config.image_size],
        "timm_model_ids": ["vit_large_patch14_reg4_dinov2.lvd142m", "vit_so400m_patch14_siglip_224"],
        "timm_override_act_layers": [None, None],
        "text_config": text,
        "llm_max_length": 2048,
        "pad_token_id": 3,
        "pad_to_multiple_of": 64,
        "n_action_bins": 256,
        "norm_stats": None,
        "torch_dtype": "bfloat16",
    }
    (d / "config.json").write_text(json.dumps(cfg))
    tokenizer().save_pretrained(str(d))
    if statistics is not None:
        (d / "dataset_statistics.json").write_text(json.dumps(statistics))
    return d


def _cogact_part(key: str) -> tuple[str, str]:
    if key.startswith("vision_backbone.featurizers.dino."):
        return "vision_backbone", "dino_featurizer." + key[len("vision_backbone.featurizers.dino."):]
    if key.startswith("vision_backbone.featurizers.siglip."):
        return "vision_backbone", "siglip_featurizer." + key[len("vision_backbone.featurizers.siglip."):]
    if key.startswith("projector."):
        fc, rest = key[len("projector."):].split(".", 1)
        return "projector", f"projector.{ {'fc1': 0, 'fc2': 2, 'fc3': 4}[fc] }.{rest}"
    if key.startswith("language_model."):
        return "llm_backbone", "llm." + key[len("language_model."):]
    if key.startswith("action_model."):
        return "action_model", key[len("action_model."):]
    raise KeyError(key)


def write_cogact(
    state: dict[str, torch.Tensor],
    d: Path,
    *,
    ema: dict[str, torch.Tensor] | None = None,
    kind: str = "DiT-S",
    statistics: dict | None = STATISTICS,
    vision: bool = True,
) -> Path:
    """``state``: a CogactPolicy state dict; ``ema``: another one whose action model is saved as ``ema_diffusion``."""
    d.mkdir(parents=True)
    (d / "checkpoints").mkdir()
    model: dict[str, dict[str, torch.Tensor]] = {}
    for k, v in state.items():
        part, key = _cogact_part(k)
        model.setdefault(part, {})[key] = v.float().clone()  # CogACT trains and saves in float32
    H = state["action_model.net.x_embedder.linear.weight"].shape[0]
    model["action_model"]["net.history_embedder.linear.weight"] = torch.zeros(H, 7)
    model["action_model"]["net.history_embedder.linear.bias"] = torch.zeros(H)
    if ema is not None:
        model["ema_diffusion"] = {
            k[len("action_model.") :]: v.float().clone() for k, v in ema.items() if k.startswith("action_model.")
        }
        model["ema_diffusion"]["net.history_embedder.linear.weight"] = torch.zeros(H, 7)
        model["ema_diffusion"]["net.history_embedder.linear.bias"] = torch.zeros(H)
    if not vision:
        del model["vision_backbone"]
    torch.save({"model": model}, d / "checkpoints" / "step-010000-epoch-01-loss=0.1000.pt")
    cfg = {
        "vla": {
            "type": "prism-dinosiglip-224px+oxe+diffusion",
            "vla_id": "prism-dinosiglip-224px+oxe+diffusion",
            "base_vlm": "prism-dinosiglip-224px+7b",
            "freeze_vision_backbone": False,
            "data_mix": "libero_10_no_noops",
        },
        "action_model_type": kind,
        "future_action_window_size": 15,
        "past_action_window_size": 0,
        "action_dim": 7,
        "use_ema": ema is not None,
        "repeated_diffusion_steps": 8,
        "seed": 42,
    }
    (d / "config.json").write_text(json.dumps(cfg))
    if statistics is not None:
        (d / "dataset_statistics.json").write_text(json.dumps(statistics))
    return d
