"""What a recovery run trains: LoRA adapters through peft, or every weight; the action head either way.

Targets (regular expressions over the policy's module names, peft's ``target_modules``):

- the language backbone: every projection of every decoder block (``q/k/v/o_proj``,
  ``gate/up/down_proj``) -- pruned blocks keep their names, so a width-pruned student takes the same
  targets;
- OpenVLA-OFT also the vision path: each ViT block's ``attn.qkv``/``attn.proj``/``mlp.fc1``/``mlp.fc2``
  and the projector's ``fc1..fc3`` (upstream OFT puts LoRA on all linear layers of the VLM).

The head -- OFT's action head and proprio projector, CogACT's DiT (``action_model``) -- is trained in
full (``head="train"``, OFT's default: upstream trains it from scratch) or frozen (``"freeze"``,
CogACT's default: its pretrained DiT is kept and the backbone recovers around it). The LM head
(``lm_head``) is never trained: no loss reads it. LoRA dropout is 0, as upstream OFT.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["HEAD_MODULES", "LORA_TARGETS", "apply_lora", "set_trainable", "trainable_state"]

#: peft ``target_modules`` regular expressions per family (see the module docstring).
_LLM = r"language_model\.model\.layers\.\d+\.(self_attn\.(q|k|v|o)_proj|mlp\.(gate|up|down)_proj)"
_VISION = r"vision_backbone\.featurizers\.\w+\.blocks\.\d+\.(attn\.(qkv|proj)|mlp\.(fc1|fc2))|projector\.fc[123]"
LORA_TARGETS: dict[str, str] = {"oft": f"({_LLM}|{_VISION})", "cogact": _LLM}
#: Top-level modules that make up each family's head.
HEAD_MODULES: dict[str, tuple[str, ...]] = {"oft": ("action_head", "proprio_projector"), "cogact": ("action_model",)}


def apply_lora(policy: nn.Module, family: str, *, rank: int, alpha: int, seed: int) -> Any:
    """Inject LoRA adapters into ``policy`` in place (peft ``get_peft_model``); returns the ``PeftModel``.

    The adapters' random init (lora_A; lora_B starts at zero) is drawn under ``seed``, so a resumed run
    rebuilds the same model before loading its trained weights. Module names and the adapter's own
    attribute access (``policy.action_head`` ...) are unchanged.
    """
    from peft import LoraConfig, get_peft_model

    cfg = LoraConfig(r=rank, lora_alpha=alpha, lora_dropout=0.0, target_modules=LORA_TARGETS[family], bias="none")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return get_peft_model(policy, cfg)


def set_trainable(policy: nn.Module, family: str, *, lora: bool, head: str) -> list[str]:
    """Set ``requires_grad``: LoRA weights only (``lora``) or every weight, the head per ``head``,
    never ``lm_head``. Returns the trainable parameter names (of ``policy``)."""
    heads = HEAD_MODULES[family]
    names = []
    for name, p in policy.named_parameters():
        top = name.split(".", 1)[0]
        if top in heads:
            p.requires_grad_(head == "train")
        elif ".lm_head." in f".{name}" or name.startswith("language_model.lm_head"):
            p.requires_grad_(False)
        else:
            p.requires_grad_("lora_" in name if lora else True)
        if p.requires_grad:
            names.append(name)
    return names


def trainable_state(policy: nn.Module) -> dict[str, torch.Tensor]:
    """The trainable parameters by name, detached on the CPU (what a run checkpoint stores)."""
    return {n: p.detach().to("cpu").contiguous() for n, p in policy.named_parameters() if p.requires_grad}
