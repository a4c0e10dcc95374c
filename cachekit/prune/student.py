"""Students: pruned checkpoint directories of their teacher's family, and the record of how they were made.

A student directory is an ordinary teacher checkpoint (``config.json`` + ``model.safetensors`` +
tokenizer files, loaded by :func:`cachekit.teachers.load_teacher`) whose config records narrower
decoder blocks (``llm.layers``, width pruning) or fewer of them (``llm.num_hidden_layers``, depth
pruning), plus ``pruning.json`` (:class:`PruningRecord`): the teacher it came from (weights and
config digests), the calibration rows (cache location, fingerprint, count, seed), the kept heads,
KV heads and channels of every block (or the kept blocks) and the parameter accounting.

Because a student is a model of its teacher's family, it runs through the same adapter: the same
``prepare``/``collate``, the same hidden-state positions and shapes, so knowledge distillation from
the cache needs no projector and ``cachekit build --teacher STUDENT`` works on it.

Physical pruning (:func:`slice_width`, :func:`drop_blocks`) edits a loaded model in place -- sliced
copies of the kept rows and columns replace each projection and the dense weights are freed -- so a
7B prune never holds two models. :func:`save_student` writes the directory through a temporary
sibling and one ``os.replace``: a directory at ``--out`` is always complete.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from torch import nn

from ..errors import ConfigError, TeacherError

if TYPE_CHECKING:
    from ..teachers.prismatic import LlmConfig, PrismaticConfig, PrismaticTeacher

__all__ = ["PRUNING_FILE", "BlockKept", "Calibration", "ParamCounts", "PruningRecord", "TeacherRef", "drop_blocks",
           "read_pruning", "save_student", "slice_width", "student_config", "teacher_digest_of"]

PRUNING_FILE = "pruning.json"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class TeacherRef(_Model):
    """The model a student was pruned from."""

    name: str = Field(description="Teacher name or checkpoint path, as given to prune.")
    family: str = Field(description="Teacher family ('oft', 'cogact').")
    weights_digest: str = Field(
        description="xxh3-128 of the teacher's safetensors bytes (what a cache's provenance records)."
    )
    config_digest: str = Field(description="Digest of the teacher's resolved config JSON.")


class Calibration(_Model):
    """The cache rows importance (or block similarity) was measured on."""

    cache: str = Field(description="Cache location.")
    cache_fingerprint: str = Field(description="The cache's fingerprint (its content identity).")
    rows: int = Field(gt=0, description="Calibration rows (CacheDataset.subset(rows, seed)).")
    seed: int = Field(description="Seed of the row subset (and of CogACT's diffusion draws).")
    batch_size: int = Field(gt=0, description="Rows per backward pass (Taylor scores sum |w * grad| per batch).")
    draws: int = Field(1, gt=0, description="Diffusion (timestep, noise) draws per row (CogACT action-taylor), else 1.")


class BlockKept(_Model):
    """What one decoder block keeps, as indices into the pruned model's block (sorted)."""

    block: int = Field(ge=0, description="Block index in the pruned model.")
    kept_heads: list[int] = Field(description="Query heads kept.")
    kept_kv_heads: list[int] = Field(description="Key/value heads kept (= kept_heads without grouped-query attention).")
    kept_channels: list[int] = Field(description="MLP channels kept.")


class ParamCounts(_Model):
    """Backbone parameters (embeddings, decoder blocks, final norm and LM head)."""

    backbone_before: int = Field(gt=0)
    backbone_after: int = Field(gt=0)


class PruningRecord(_Model):
    """``pruning.json``: how a student was made. Written by prune, read by recovery and closed-loop evaluation."""

    format: Literal[1] = 1
    method: Literal["width", "depth"]
    criterion: str = Field(description="Width: action-taylor, ce-taylor, magnitude, random; depth: cka.")
    nominal_ratio: float | None = Field(description="Width: fraction of heads and channels removed per pruned block.")
    target_reduction: float | None = Field(description="Depth: the effective reduction asked for.")
    teacher: TeacherRef
    calibration: Calibration | None = Field(description="None for criteria that read no data (magnitude, random).")
    blocks: list[BlockKept] | None = Field(
        None, description="Width: every block of the pruned model, first and last unchanged."
    )
    kept_blocks: list[int] | None = Field(None, description="Depth: the pruned model's blocks that remain, in order.")
    block_cka: list[float] | None = Field(None, description="Depth: linear CKA between each block's input and output.")
    params: ParamCounts
    effective_reduction: float = Field(description="1 - backbone_after / backbone_before.")


def read_pruning(directory: str | Path) -> PruningRecord | None:
    """The ``pruning.json`` of a student directory, or None when there is none (a dense model)."""
    p = Path(directory) / PRUNING_FILE
    if not p.is_file():
        return None
    try:
        return PruningRecord.model_validate_json(p.read_text())
    except (OSError, UnicodeDecodeError, ValidationError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise TeacherError(f"student {p.parent}: {PRUNING_FILE} is not a valid pruning record ({first})") from None


def teacher_digest_of(directory: str | Path) -> str:
    """The weights digest of the teacher a student distils from (what a cache's ``provenance.teacher.weights_digest``
    must equal): ``pruning.json``'s ``teacher.weights_digest`` when the directory has one; otherwise the model is
    its own teacher and this is its own weights digest. A built-in preset name (``toy-oft``) is its own teacher too."""
    from ..teachers.checkpoint import WEIGHTS_FILE, checkpoint_digest

    d = Path(directory)
    if not d.is_dir():
        from ..teachers import PrismaticTeacher, load_teacher

        t = load_teacher(str(directory))  # a preset name; anything else is a one-line TeacherError there
        if not isinstance(t, PrismaticTeacher):
            return t.provenance().weights_digest
        return t.weights_digest()
    rec = read_pruning(d)
    if rec is not None:
        return rec.teacher.weights_digest
    if not (d / WEIGHTS_FILE).is_file():
        raise TeacherError(f"student directory {d} has no {WEIGHTS_FILE} and no {PRUNING_FILE}: not a checkpoint")
    return checkpoint_digest(d)  # with an unmerged LoRA adapter beside the weights, it counts too


# -- physical pruning ----------------------------------------------------------------------------------


def _rows(w: torch.Tensor, idx: torch.Tensor) -> nn.Linear:
    lin = nn.Linear(w.shape[1], idx.numel(), bias=False, device="meta")
    lin.weight = nn.Parameter(w.index_select(0, idx.to(w.device)), requires_grad=w.requires_grad)
    return lin


def _cols(w: torch.Tensor, idx: torch.Tensor) -> nn.Linear:
    lin = nn.Linear(idx.numel(), w.shape[0], bias=False, device="meta")
    lin.weight = nn.Parameter(w.index_select(1, idx.to(w.device)), requires_grad=w.requires_grad)
    return lin


def _head_rows(heads: Sequence[int], hd: int) -> torch.Tensor:
    return (torch.as_tensor(list(heads), dtype=torch.long)[:, None] * hd + torch.arange(hd)[None]).reshape(-1)


def slice_width(lm: Any, llm: LlmConfig, blocks: Sequence[BlockKept]) -> None:  # lm: a LlamaForCausalLM
    """Keep, in each decoder block of ``lm`` (a ``LlamaForCausalLM`` of config ``llm``), the heads and channels
    ``blocks`` lists: q/o rows/columns of the kept query heads, k/v rows of the kept KV heads, gate/up rows and
    down columns of the kept channels. In place; the dense weights are freed."""
    hd = llm.head_dim
    for layer, b, w in zip(lm.model.layers, blocks, llm.widths(), strict=True):
        attn, mlp = layer.self_attn, layer.mlp
        if attn.q_proj.bias is not None or mlp.gate_proj.bias is not None:
            raise TeacherError("pruning supports bias-free Llama projections only")
        if len(b.kept_heads) * w.num_key_value_heads != len(b.kept_kv_heads) * w.num_attention_heads:
            raise TeacherError(
                f"block {b.block}: kept heads must be whole KV groups of "
                f"{w.num_attention_heads // w.num_key_value_heads}"
            )
        q, kv, ch = (
            _head_rows(b.kept_heads, hd),
            _head_rows(b.kept_kv_heads, hd),
            torch.as_tensor(b.kept_channels, dtype=torch.long),
        )
        attn.q_proj, attn.k_proj, attn.v_proj = (
            _rows(attn.q_proj.weight, q),
            _rows(attn.k_proj.weight, kv),
            _rows(attn.v_proj.weight, kv),
        )
        attn.o_proj = _cols(attn.o_proj.weight, q)
        attn.num_key_value_groups = len(b.kept_heads) // len(b.kept_kv_heads)
        mlp.gate_proj, mlp.up_proj, mlp.down_proj = (
            _rows(mlp.gate_proj.weight, ch),
            _rows(mlp.up_proj.weight, ch),
            _cols(mlp.down_proj.weight, ch),
        )
        mlp.intermediate_size = len(b.kept_channels)


def drop_blocks(lm: Any, kept: Sequence[int]) -> None:  # lm: a LlamaForCausalLM
    """Keep only decoder blocks ``kept`` (in order) of ``lm``; the others are freed."""
    layers = lm.model.layers
    lm.model.layers = nn.ModuleList([layers[i] for i in kept])
    for j, layer in enumerate(lm.model.layers):
        layer.self_attn.layer_idx = j
    lm.config.num_hidden_layers = len(kept)


def student_config(
    config: PrismaticConfig, *, blocks: Sequence[BlockKept] | None = None, kept_blocks: Sequence[int] | None = None
) -> PrismaticConfig:
    """The teacher's config with the student's widths (``blocks``) or remaining blocks (``kept_blocks``)."""
    from ..teachers.prismatic import LayerWidth

    llm = config.llm
    if blocks is not None:
        layers: tuple[LayerWidth, ...] | None = tuple(
            LayerWidth(num_attention_heads=len(b.kept_heads), num_key_value_heads=len(b.kept_kv_heads),
                       intermediate_size=len(b.kept_channels))
            for b in blocks
        )
        dense = llm.widths()
        llm = llm.model_copy(update={"layers": None if layers == dense and llm.layers is None else layers})
    if kept_blocks is not None:
        widths = llm.widths()
        layers = None if llm.layers is None else tuple(widths[i] for i in kept_blocks)
        llm = llm.model_copy(update={"num_hidden_layers": len(kept_blocks), "layers": layers})
    # re-validate: model_copy does not run validators
    return type(config).model_validate({**config.model_dump(mode="json"), "llm": llm.model_dump(mode="json")})


def save_student(teacher: PrismaticTeacher, model: nn.Module, config: PrismaticConfig, record: PruningRecord,
                 out: str | Path) -> Path:
    """Write the student (``model`` of ``config``, the teacher's tokenizer) and ``record`` as a checkpoint directory.

    Written into a temporary sibling and moved into place with one ``os.replace``; ``out`` must not exist or be empty.
    """
    from ..teachers.checkpoint import save_teacher

    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--out {out} already exists and is not empty: choose a new student directory")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    try:
        student = type(teacher)(config, name=str(out), tokenizer=teacher.tokenizer, device="cpu")
        student._model = model
        (tmp / PRUNING_FILE).write_text(json.dumps(record.model_dump(mode="json"), indent=2))
        save_teacher(student, tmp, overwrite=True)  # config.json last
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
