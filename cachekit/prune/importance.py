"""Importance of each prunable group (a KV group of attention heads, an MLP channel) of the backbone.

Groups. A *head group* is one KV head with the query heads that share it (without grouped-query
attention, one head): its rows of q_proj, k_proj and v_proj and its columns of o_proj. A *channel*
is one MLP channel: its rows of gate_proj and up_proj and its column of down_proj. Removing a group
removes exactly those weights (:func:`cachekit.prune.student.slice_width`).

Criteria (``CRITERIA``):

- ``action-taylor`` -- first-order Taylor: ``sum over the group's weights of |w * dL/dw|``, where L is
  the family's own action loss on a batch of calibration rows: OFT's L1 between the head's
  normalized action chunk and ``targets/actions``; CogACT's noise-prediction MSE, each row drawn
  ``draws`` times (timesteps and noise from one generator seeded with ``seed``, the head in eval
  mode, so no condition dropout). Scores sum over the calibration batches (``|w * g_b|`` per batch b,
  with L_b the batch mean): the absolute value is taken per batch because a sum of gradients over the
  whole calibration set would need a second full copy of the weights.
- ``ce-taylor`` -- the same with the language model's cross-entropy on action tokens instead: the LM
  head on the hidden states at the action positions (those the cache holds), against OpenVLA's action
  tokens (:func:`action_token_ids`). OFT family only.
- ``magnitude`` -- the L2 norm of the group's weights; ``random`` -- uniform scores from ``seed``.
  Neither reads data.

Memory. Only the prunable blocks' projection weights require gradients, so nothing before the first
pruned block (vision towers, projector, embeddings, block 0) enters the backward graph. Each weight
carries a post-accumulate-grad hook that folds ``|w * g|`` (in float32) into its block's per-group
float32 sums and frees the gradient at once: at most one weight's gradient (and its float32
product) exists at a time, on top of the model and the batch's activations.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from ..errors import ConfigError, TeacherError

if TYPE_CHECKING:
    from ..dataset import CacheDataset
    from ..teachers.prismatic import PrismaticTeacher

__all__ = [
    "ACTION_BINS",
    "CRITERIA",
    "DATA_CRITERIA",
    "BlockScores",
    "action_token_ids",
    "check_criterion",
    "criterion_arrays",
    "group_scores",
    "select_kept",
]

CRITERIA = ("action-taylor", "ce-taylor", "magnitude", "random")
#: Criteria that read calibration rows from a cache.
DATA_CRITERIA = ("action-taylor", "ce-taylor")
#: OpenVLA's action tokenizer: 256 uniform bins over [-1, 1].
ACTION_BINS = 256
_PROJ = (("self_attn.q_proj", "q"), ("self_attn.k_proj", "kv"), ("self_attn.v_proj", "kv"), ("self_attn.o_proj", "o"),
         ("mlp.gate_proj", "rows"), ("mlp.up_proj", "rows"), ("mlp.down_proj", "cols"))


@dataclass
class BlockScores:
    """Scores of one block's groups (float32, CPU): ``groups[j]`` of KV group j, ``channels[c]`` of MLP channel c."""

    block: int
    groups: torch.Tensor
    channels: torch.Tensor


def criterion_arrays(teacher: PrismaticTeacher, criterion: str) -> list[str]:
    """The cache arrays a criterion reads: the teacher's ``inputs/*`` and ``targets/actions`` (none for magnitude,
    random)."""
    if criterion not in DATA_CRITERIA:
        return []
    return [a.name for a in teacher.spec.arrays if a.name.startswith("inputs/")] + ["targets/actions"]


def action_token_ids(actions: torch.Tensor | np.ndarray, vocab_size: int) -> torch.Tensor:
    """OpenVLA's ``ActionTokenizer``: clip to [-1, 1], ``np.digitize`` against 256 edges ``linspace(-1, 1, 256)``
    (bin 1 .. 256), token id = ``vocab_size - bin`` -- the last 256 ids of the base vocabulary (31744 .. 31999 for
    Llama-2's 32000). ``vocab_size`` is the tokenizer's base vocabulary (``tokenizer.vocab_size``)."""
    a = np.clip(
        np.asarray(actions.detach().cpu().float() if isinstance(actions, torch.Tensor) else actions, np.float32),
        -1.0,
        1.0,
    )
    bins = np.digitize(a, np.linspace(-1.0, 1.0, ACTION_BINS))
    return torch.from_numpy((vocab_size - bins).astype(np.int64))


def _oft_ce_loss(teacher: PrismaticTeacher, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
    full, seq = teacher.hidden_states(batch)
    hidden = full.gather(1, seq.targets[..., None].expand(-1, -1, full.shape[-1]))
    logits = teacher.model.language_model.lm_head(hidden).float()
    labels = action_token_ids(batch["targets/actions"], teacher.tokenizer.vocab_size).reshape(logits.shape[0], -1)
    return torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), labels.reshape(-1).to(logits.device))


def check_criterion(teacher: PrismaticTeacher, criterion: str) -> None:
    """A one-line ConfigError when ``criterion`` is unknown or undefined for this teacher (before any work)."""
    if criterion not in CRITERIA:
        raise ConfigError(f"unknown --criterion {criterion!r} (choose from {', '.join(CRITERIA)})")
    if criterion == "ce-taylor":
        if teacher.family != "oft":
            raise ConfigError(
                f"--criterion ce-taylor is defined for the OFT family (an LM head over OpenVLA's action tokens); "
                f"teacher {teacher.name} is {teacher.family}: use action-taylor"
            )
        V = teacher.tokenizer.vocab_size
        if V < ACTION_BINS or V > teacher.config.llm.vocab_size:
            raise ConfigError(
                f"--criterion ce-taylor needs a tokenizer of at least {ACTION_BINS} base tokens (OpenVLA's action "
                f"tokens are its last {ACTION_BINS} ids); teacher {teacher.name}'s has {V}"
            )


def _loss_fn(
    teacher: PrismaticTeacher, criterion: str, seed: int, draws: int
) -> Callable[[Mapping[str, torch.Tensor]], torch.Tensor]:
    check_criterion(teacher, criterion)
    if criterion == "ce-taylor":
        return functools.partial(_oft_ce_loss, teacher)
    if teacher.family == "cogact":
        gen = torch.Generator().manual_seed(seed)
        return lambda b: teacher.loss(b, generator=gen, repeats=draws)  # type: ignore[attr-defined]  # CogactTeacher's
    return teacher.loss  # type: ignore[attr-defined]  # each family defines its loss: OftTeacher, CogactTeacher


def _accumulate(acc: BlockScores, kind: str, nkv: int, p: torch.Tensor) -> None:
    """Post-accumulate-grad hook: fold ``|w * g|`` of weight ``p`` into its block's group sums, free the gradient."""
    g = p.grad
    if g is None:  # (a post-accumulate-grad hook runs once the gradient is there)
        return
    c = (p.detach().float() * g.float()).abs()
    if kind in ("q", "kv"):  # rows of head group j are contiguous: j * rows_per_group ..
        acc.groups += c.reshape(nkv, -1).sum(1)
    elif kind == "o":
        acc.groups += c.reshape(c.shape[0], nkv, -1).sum((0, 2))
    elif kind == "rows":
        acc.channels += c.sum(1)
    else:
        acc.channels += c.sum(0)
    p.grad = None


def _taylor(teacher: PrismaticTeacher, loss_fn: Callable[..., torch.Tensor], data: CacheDataset, blocks: Sequence[int],
            batch_size: int, progress: bool) -> dict[int, BlockScores]:
    from tqdm import tqdm

    model = teacher.model.eval()
    layers, widths = model.language_model.model.layers, teacher.config.llm.widths()
    dev = next(model.parameters()).device
    before = {p: p.requires_grad for p in model.parameters()}
    hooks, out = [], {}
    for p in model.parameters():
        p.requires_grad_(False)
        p.grad = None
    try:
        for i in blocks:
            w = widths[i]
            out[i] = BlockScores(
                i, torch.zeros(w.num_key_value_heads, device=dev), torch.zeros(w.intermediate_size, device=dev)
            )
            for name, kind in _PROJ:
                p = layers[i].get_submodule(name).weight
                p.requires_grad_(True)
                hooks.append(
                    p.register_post_accumulate_grad_hook(
                        functools.partial(_accumulate, out[i], kind, w.num_key_value_heads)
                    )
                )
        n = len(data)
        with torch.enable_grad():
            for start in tqdm(range(0, n, batch_size), desc="importance", unit="batch", disable=not progress):
                batch = data.fetch(list(range(start, min(n, start + batch_size))))
                loss = loss_fn(batch)
                if not torch.isfinite(loss):
                    raise TeacherError(
                        f"the calibration loss is {loss.item()} on rows {start}..{min(n, start + batch_size) - 1}"
                    )
                loss.backward()
    finally:
        for h in hooks:
            h.remove()
        for p, rg in before.items():
            p.requires_grad_(rg)
            p.grad = None
    return {i: BlockScores(i, s.groups.cpu(), s.channels.cpu()) for i, s in out.items()}


def _magnitude(teacher: PrismaticTeacher, blocks: Sequence[int]) -> dict[int, BlockScores]:
    layers, widths = teacher.model.language_model.model.layers, teacher.config.llm.widths()
    out = {}
    with torch.no_grad():
        for i in blocks:
            nkv, a, m = widths[i].num_key_value_heads, layers[i].self_attn, layers[i].mlp
            sq = lambda t: t.float().pow(2)  # noqa: E731
            g = sum(sq(x.weight).reshape(nkv, -1).sum(1) for x in (a.q_proj, a.k_proj, a.v_proj))
            g = g + sq(a.o_proj.weight).reshape(a.o_proj.weight.shape[0], nkv, -1).sum((0, 2))
            ch = sq(m.gate_proj.weight).sum(1) + sq(m.up_proj.weight).sum(1) + sq(m.down_proj.weight).sum(0)
            out[i] = BlockScores(i, g.sqrt().cpu(), ch.sqrt().cpu())
    return out


def group_scores(teacher: PrismaticTeacher, criterion: str, blocks: Sequence[int], data: CacheDataset | None = None, *,
                 seed: int = 0, batch_size: int = 8, draws: int = 4, progress: bool = False) -> dict[int, BlockScores]:
    """Scores of every group of ``blocks`` under ``criterion`` (see the module docstring); ``data`` holds the
    calibration rows (the arrays of :func:`criterion_arrays`) for the Taylor criteria."""
    check_criterion(teacher, criterion)
    if criterion == "random":
        gen, widths = torch.Generator().manual_seed(seed), teacher.config.llm.widths()
        return {i: BlockScores(i, torch.rand(widths[i].num_key_value_heads, generator=gen),
                               torch.rand(widths[i].intermediate_size, generator=gen)) for i in blocks}
    if criterion == "magnitude":
        return _magnitude(teacher, blocks)
    loss_fn = _loss_fn(teacher, criterion, seed, draws)
    if data is None:
        raise ConfigError(f"--criterion {criterion} needs calibration rows: pass --cache")
    return _taylor(teacher, loss_fn, data, blocks, batch_size, progress)


def _top(scores: torch.Tensor, k: int) -> list[int]:
    s = scores.tolist()
    return sorted(sorted(range(len(s)), key=lambda j: (-s[j], j))[:k])  # ties: the lower index stays


def select_kept(teacher: PrismaticTeacher, scores: Mapping[int, BlockScores], after: Sequence[Any]) -> list[Any]:
    """Per block, the ``after`` widths' numbers of highest-scoring KV groups (with their query heads) and channels;
    blocks without scores keep everything. Returns :class:`~cachekit.prune.student.BlockKept` per block."""
    from .student import BlockKept

    out = []
    for i, (w, a) in enumerate(zip(teacher.config.llm.widths(), after, strict=True)):
        g = w.num_attention_heads // w.num_key_value_heads
        if i in scores:
            kv, ch = _top(scores[i].groups, a.num_key_value_heads), _top(scores[i].channels, a.intermediate_size)
        else:
            kv, ch = list(range(w.num_key_value_heads)), list(range(w.intermediate_size))
        out.append(
            BlockKept(
                block=i,
                kept_heads=[h for j in kv for h in range(j * g, (j + 1) * g)],
                kept_kv_heads=kv,
                kept_channels=ch,
            )
        )
    return out
