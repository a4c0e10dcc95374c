"""Per-block widths of a width-pruned student, and the shrunk decoder blocks they describe.

A student is a model of its teacher's family whose Llama decoder blocks are narrower: some attention
heads (with grouped-query attention, whole groups: one KV head and its query heads) and some MLP
channels are gone. transformers' ``LlamaConfig`` has one width for every block, so the widths live in
the family config (``LlmConfig.layers``, one :class:`LayerWidth` per block) and
:func:`shrink_blocks` rebuilds each block's projections at those sizes right after
``LlamaForCausalLM`` is built -- on the meta device too, before a checkpoint's weights are assigned.

Why replacing the ``nn.Linear`` modules is enough in transformers 5.5: ``LlamaAttention.forward``
reshapes q/k/v with ``view(*input_shape, -1, head_dim)`` (the head count is inferred), reshapes the
attention output with ``reshape(*input_shape, -1)``, and repeats KV heads by the module's own
``num_key_value_groups`` (both the eager path and SDPA's ``repeat_kv``); ``head_dim`` comes from the
shared config (``hidden_size // num_attention_heads``) and pruning never changes it. ``LlamaMLP``
only calls its three projections.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from pydantic import BaseModel, ConfigDict, Field
from torch import nn

__all__ = ["LayerWidth", "check_widths", "shrink_blocks"]


class LayerWidth(BaseModel):
    """The width of one decoder block of a width-pruned student (a dense block has its config's counts)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    num_attention_heads: int = Field(gt=0, description="Query heads kept in this block.")
    num_key_value_heads: int = Field(gt=0, description="KV heads kept in this block (divides num_attention_heads).")
    intermediate_size: int = Field(gt=0, description="MLP channels kept in this block.")


def check_widths(layers: Sequence[LayerWidth] | None, blocks: int) -> None:
    """Raise ``ValueError`` (a config validation error) unless ``layers`` is None or one width per block with
    KV heads dividing query heads."""
    if layers is None:
        return
    if len(layers) != blocks:
        raise ValueError(f"llm.layers has {len(layers)} entries for {blocks} blocks (num_hidden_layers)")
    bad = [i for i, w in enumerate(layers) if w.num_attention_heads % w.num_key_value_heads]
    if bad:
        raise ValueError(f"llm.layers: num_key_value_heads must divide num_attention_heads (blocks {bad})")


def shrink_blocks(lm: Any, llm: Any) -> None:  # lm: a transformers LlamaForCausalLM
    """Give each decoder block of ``lm`` (a ``LlamaForCausalLM``) the width ``llm.widths()`` records.

    ``llm`` is the family's ``LlmConfig``. The seven projections are replaced by bias-free
    ``nn.Linear`` modules of the kept sizes, on the device and in the dtype of the ones they replace
    (so a meta-device build stays on meta), and ``num_key_value_groups`` is set per block. Fresh
    modules get ``nn.Linear``'s default init under the caller's RNG: a checkpoint load overwrites them.
    """
    hd, D = llm.head_dim, llm.hidden_size
    for layer, w in zip(lm.model.layers, llm.widths(), strict=True):
        attn, mlp = layer.self_attn, layer.mlp
        like = {"device": attn.q_proj.weight.device, "dtype": attn.q_proj.weight.dtype, "bias": False}
        q, kv, inter = w.num_attention_heads * hd, w.num_key_value_heads * hd, w.intermediate_size
        attn.q_proj, attn.k_proj, attn.v_proj = (
            nn.Linear(D, q, **like),
            nn.Linear(D, kv, **like),
            nn.Linear(D, kv, **like),
        )
        attn.o_proj = nn.Linear(q, D, **like)
        attn.num_key_value_groups = w.num_attention_heads // w.num_key_value_heads
        mlp.gate_proj, mlp.up_proj = nn.Linear(D, inter, **like), nn.Linear(D, inter, **like)
        mlp.down_proj = nn.Linear(inter, D, **like)
        mlp.intermediate_size = inter
