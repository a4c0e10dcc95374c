"""What a prune keeps, and what it saves: kept counts for a nominal ratio and the parameter accounting.

Width pruning removes the same fraction ``R`` (the *nominal* ratio) of the attention heads and of
the MLP channels in every decoder block except the first and the last. Kept counts are rounded to
the nearest whole number (halves round up) with at least one kept: ``max(1, floor((1 - R) n + 1/2))``.
With grouped-query attention the unit is a KV group (one KV head and the query heads that share
it), so the kept query heads are the kept groups times the group size.

The accounting covers the whole language backbone (embeddings, decoder blocks, final norm and LM
head), which is what the *effective* reduction ``1 - after / before`` is of: embeddings and LM head
are never pruned, and neither are the first and last blocks, so the effective reduction is below the
nominal ratio (Llama-2-7B at its 32000-token vocabulary: 50% nominal -> 6.74 B -> 3.70 B, 45.1%).
Counts are computed from the config alone (:func:`backbone_params`), so ``--dry-run`` needs no
weights; a test checks them against a meta-device model's ``numel``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from ..errors import ConfigError

if TYPE_CHECKING:
    from ..teachers.prismatic import LayerWidth, LlmConfig

__all__ = ["backbone_params", "block_params", "check_ratio", "depth_reductions", "format_width_table", "kept_count",
           "plan_width", "prunable_blocks", "width_plan_report"]


def check_ratio(ratio: float, what: str = "--ratio") -> float:
    """``ratio`` if it lies strictly between 0 and 1, else a one-line ConfigError."""
    if not (isinstance(ratio, int | float) and math.isfinite(ratio) and 0 < ratio < 1):
        raise ConfigError(f"{what} must lie strictly between 0 and 1 (a fraction removed), got {ratio}")
    return float(ratio)


def kept_count(n: int, ratio: float) -> int:
    """Units kept of ``n`` when removing the fraction ``ratio``: nearest whole number (halves up), at least 1."""
    return max(1, math.floor((1.0 - ratio) * n + 0.5))


def prunable_blocks(num_blocks: int) -> list[int]:
    """The blocks pruning may touch: all but the first and the last (an error when there are none)."""
    if num_blocks < 3:
        raise ConfigError(
            f"the backbone has {num_blocks} decoder blocks: pruning never touches the first and the last, "
            "so there is nothing to prune (use a preset with more blocks, e.g. toy-oft)"
        )
    return list(range(1, num_blocks - 1))


def block_params(llm: LlmConfig, w: LayerWidth) -> int:
    """Parameters of one decoder block of width ``w``: q/k/v/o, gate/up/down, two RMSNorms (no biases)."""
    D, hd = llm.hidden_size, llm.head_dim
    return D * hd * (2 * w.num_attention_heads + 2 * w.num_key_value_heads) + 3 * D * w.intermediate_size + 2 * D


def backbone_params(llm: LlmConfig, widths: Sequence[LayerWidth] | None = None) -> int:
    """Parameters of the language backbone: embeddings + blocks (``widths``, default the config's) + final norm + LM
    head."""
    ws = llm.widths() if widths is None else widths
    return 2 * llm.vocab_size * llm.hidden_size + llm.hidden_size + sum(block_params(llm, w) for w in ws)


def plan_width(llm: LlmConfig, ratio: float) -> tuple[LayerWidth, ...]:
    """The widths after removing ``ratio`` of each prunable block's KV groups (with their query heads) and channels."""
    from ..teachers.prismatic import LayerWidth

    check_ratio(ratio)
    ws = list(llm.widths())
    for i in prunable_blocks(len(ws)):
        w = ws[i]
        g = w.num_attention_heads // w.num_key_value_heads
        kv = kept_count(w.num_key_value_heads, ratio)
        ws[i] = LayerWidth(
            num_attention_heads=kv * g, num_key_value_heads=kv, intermediate_size=kept_count(w.intermediate_size, ratio)
        )
    return tuple(ws)


def width_plan_report(llm: LlmConfig, ratio: float) -> dict[str, Any]:
    """The plan of one nominal ratio: kept counts per block, parameters before and after, effective reduction."""
    ws = plan_width(llm, ratio)
    before, after = backbone_params(llm), backbone_params(llm, ws)
    return {
        "nominal_ratio": ratio,
        "vocab_size": llm.vocab_size,
        "kept": [
            {
                "block": i,
                "heads": w.num_attention_heads,
                "kv_heads": w.num_key_value_heads,
                "channels": w.intermediate_size,
            }
            for i, w in enumerate(ws)
        ],
        "params": {"backbone_before": before, "backbone_after": after},
        "effective_reduction": 1.0 - after / before,
    }


def format_width_table(plans: Sequence[dict[str, Any]]) -> str:
    """One line per ratio: nominal, kept heads/channels of a pruned block, backbone before -> after, effective."""
    lines = [f"{'nominal':>8} {'heads':>6} {'kv':>4} {'channels':>9} {'before':>9} {'after':>9} {'effective':>9}"]
    for p in plans:
        mid = p["kept"][1] if len(p["kept"]) > 2 else p["kept"][0]
        before, after = p["params"]["backbone_before"], p["params"]["backbone_after"]
        lines.append(f"{p['nominal_ratio']:>8.0%} {mid['heads']:>6} {mid['kv_heads']:>4} {mid['channels']:>9} "
                     f"{before / 1e9:>8.2f}B {after / 1e9:>8.2f}B {p['effective_reduction']:>9.1%}")
    return "\n".join(lines)


def depth_reductions(llm: LlmConfig, order: Sequence[int]) -> list[float]:
    """Effective reduction after removing the first ``k`` blocks of ``order``, for k = 0 .. len(order)."""
    ws = llm.widths()
    before = backbone_params(llm)
    out, removed = [0.0], 0
    for i in order:
        removed += block_params(llm, ws[i])
        out.append(removed / before)
    return out
