"""CogACT checkpoints as published (microsoft/CogACT's training run directory).

Files read::

    config.json                 the training config: a ``vla`` section (``base_vlm`` names the Prismatic VLM),
                                ``action_model_type`` (DiT-S/B/L), ``future_action_window_size`` (15),
                                ``past_action_window_size`` (0), ``action_dim`` (7)
    dataset_statistics.json     normalization statistics by unnorm_key
    checkpoints/*.pt            exactly one: {"model": {"projector", "llm_backbone", "action_model",
                                ["vision_backbone"], ["ema_diffusion"]}} of Prismatic's state dicts

No tokenizer ships with it: the Llama-2 tokenizer comes from ``--tokenizer DIR`` (``<PAD>`` added as
Prismatic adds it when the tokenizer has no pad token). Key names and where they go in
:class:`~cachekit.teachers.cogact.CogactPolicy`::

    vision_backbone: dino_featurizer.*    -> vision_backbone.featurizers.dino.*   (timm names, LayerScale gamma)
                     siglip_featurizer.*  -> vision_backbone.featurizers.siglip.*
    projector:       projector.{0,2,4}.*  -> projector.fc1/fc2/fc3.*               (Prismatic's fused GELU MLP)
    llm_backbone:    llm.model.*, llm.lm_head.*  -> language_model.model.*, language_model.lm_head.*
    action_model / ema_diffusion: net.*   -> action_model.net.*
                     net.history_embedder.*  ignored (CogACT builds it but never uses it: no action history)

The EMA weights (``ema_diffusion``) are used when present, as CogACT evaluates, unless ``ema=False``;
the other set is listed as ignored. The DiT's size follows ``action_model_type``; the Llama's from its
tensors (heads of 128, Llama-2's, RMSNorm eps 1e-5, RoPE base 10000, 2048 positions as Prismatic's
``llm_max_length``). The VLM runs with bf16 weights (CogACT runs it under bf16 autocast from fp32 weights:
the matmuls see the same bf16 operands, norms and softmax may round differently), the DiT in float32.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from ..errors import TeacherError
from .cogact import DIT_SIZES, CogactConfig, CogactTeacher, dit_config
from .prismatic import LlmConfig
from .upstream import KeyMapping, Source, UpstreamWeights, load_pt, read_config
from .upstream_oft import _towers

__all__ = ["UpstreamCogactTeacher", "load_cogact"]

LLAMA_HEAD_DIM = 128
_PARTS = ("vision_backbone", "projector", "llm_backbone", "action_model", "ema_diffusion")


def _target(part: str, key: str) -> str | None:
    """The CogactPolicy name of ``key`` in ``part``, or None to report it as ignored."""
    if part == "vision_backbone":
        for up, ours in (
            ("dino_featurizer.", "vision_backbone.featurizers.dino."),
            ("siglip_featurizer.", "vision_backbone.featurizers.siglip."),
        ):
            if key.startswith(up):
                return ours + key[len(up):]
    elif part == "projector":
        for i, fc in (("0", "fc1"), ("2", "fc2"), ("4", "fc3")):
            if key.startswith(f"projector.{i}."):
                return f"projector.{fc}." + key[len(f"projector.{i}."):]
    elif part == "llm_backbone":
        if key.startswith("llm."):
            return "language_model." + key[len("llm."):]
    elif part in ("action_model", "ema_diffusion"):
        if key.startswith("net.history_embedder."):
            return None
        if key.startswith("net."):
            return "action_model." + key
    return f"{part}/{key}"  # not a known name: reported as unexpected


class UpstreamCogactTeacher(UpstreamWeights, CogactTeacher):
    """A CogACT teacher read from an upstream run directory (see the module docstring)."""

    layout = "cogact"

    def _readers(self) -> dict[str, Any]:
        (f,) = self.weight_files
        parts = load_pt(self.checkpoint / f)["model"]  # type: ignore[operator]

        def read(key: str) -> torch.Tensor:
            part, _, k = key.partition("/")
            return parts[part][k]

        return {f: read}


def _llm(shapes: dict[str, tuple[int, ...]], where: str) -> LlmConfig:
    try:
        vocab, hidden = shapes["language_model.model.embed_tokens.weight"]
        inter = shapes["language_model.model.layers.0.mlp.gate_proj.weight"][0]
        kv = shapes["language_model.model.layers.0.self_attn.k_proj.weight"][0]
    except KeyError as e:
        raise TeacherError(
            f"CogACT checkpoint {where}: no llm_backbone {e.args[0].replace('language_model.', 'llm.')}"
        ) from None
    layers = len({k.split(".")[3] for k in shapes if k.startswith("language_model.model.layers.")})
    if hidden % LLAMA_HEAD_DIM or kv % LLAMA_HEAD_DIM:
        raise TeacherError(
            f"CogACT checkpoint {where}: Llama width {hidden} is not a multiple of Llama-2's head width "
            f"{LLAMA_HEAD_DIM}"
        )
    return LlmConfig(
        vocab_size=vocab,
        hidden_size=hidden,
        intermediate_size=inter,
        num_hidden_layers=layers,
        num_attention_heads=hidden // LLAMA_HEAD_DIM,
        num_key_value_heads=kv // LLAMA_HEAD_DIM,
        max_position_embeddings=2048,
    )


def _tokenizer(tokenizer: str | None, where: str) -> Any:
    from transformers import PreTrainedTokenizerFast

    if tokenizer is None:
        raise TeacherError(
            f"CogACT checkpoint {where} ships no tokenizer: pass --tokenizer DIR, a Llama-2 tokenizer directory "
            "with tokenizer.json (e.g. a local copy of meta-llama/Llama-2-7b-hf's tokenizer files)"
        )
    if not (Path(tokenizer) / "tokenizer.json").is_file():
        raise TeacherError(
            f"--tokenizer {tokenizer}: no tokenizer.json there (a fast Llama-2 tokenizer directory is needed)"
        )
    try:
        tok = PreTrainedTokenizerFast.from_pretrained(str(tokenizer))
    except (OSError, ValueError, TypeError) as e:
        raise TeacherError(f"--tokenizer {tokenizer}: cannot load it ({e})") from None
    if tok.pad_token is None:  # Prismatic's Llama-2 backbone adds <PAD> (id 32000)
        tok.add_special_tokens({"pad_token": "<PAD>"})
    return tok


def load_cogact(d: Path, *, unnorm_key: str | None = None, tokenizer: str | None = None, ema: bool = True,
                device: str | torch.device | None = None, max_prompt_tokens: int = 64) -> UpstreamCogactTeacher:
    """The teacher in an upstream CogACT directory; every defect is a one-line TeacherError."""
    from .statistics import read_statistics, select_statistics

    raw = read_config(d)
    where = str(d)
    base = str(raw["vla"].get("base_vlm", ""))
    if "dinosiglip-224px" not in base:
        raise TeacherError(
            f"CogACT checkpoint {d}: vla.base_vlm {base!r} is not a DINOv2+SigLIP 224px Prismatic VLM "
            "(prism-dinosiglip-224px+7b)"
        )
    kind = str(raw.get("action_model_type", "DiT-B"))
    size = kind.removeprefix("DiT-")
    if size not in DIT_SIZES:
        raise TeacherError(
            f"CogACT checkpoint {d}: action_model_type {kind!r} is not one of "
            f"{', '.join('DiT-' + s for s in DIT_SIZES)}"
        )
    if int(raw.get("past_action_window_size", 0)) != 0:
        raise TeacherError(
            f"CogACT checkpoint {d}: past_action_window_size {raw['past_action_window_size']} (action history) is not "
            "supported"
        )
    found = sorted((d / "checkpoints").glob("*.pt")) if (d / "checkpoints").is_dir() else []
    if len(found) != 1:
        raise TeacherError(f"CogACT checkpoint {d}: expected one checkpoints/*.pt, found "
                           + (", ".join(p.name for p in found) if found else "none"))
    rel = str(found[0].relative_to(d))
    obj = load_pt(found[0])
    parts = obj.get("model")
    if not isinstance(parts, dict):
        raise TeacherError(f"CogACT checkpoint {d}: {rel} has no 'model' dict (keys: {', '.join(map(str, obj))})")
    unknown = sorted(set(parts) - set(_PARTS))
    missing = [p for p in ("projector", "llm_backbone", "action_model", "vision_backbone") if p not in parts]
    if missing:
        hint = (
            " (CogACT then takes the towers from the base VLM download, which cachekit cannot fetch)"
            if "vision_backbone" in missing
            else ""
        )
        raise TeacherError(f"CogACT checkpoint {d}: {rel} has no {', '.join(missing)} weights{hint}")
    use = "ema_diffusion" if ema and "ema_diffusion" in parts else "action_model"
    mapping = KeyMapping()
    for part in sorted(parts):
        if part in unknown:
            mapping.ignored[f"{rel}:{part}"] = "not a CogACT part"
            continue
        for key, t in parts[part].items():
            if not isinstance(t, torch.Tensor):
                raise TeacherError(
                    f"CogACT checkpoint {d}: {rel} entry {part}/{key} is a {type(t).__name__}, not a tensor"
                )
            name = f"{part}/{key}"
            if part in ("action_model", "ema_diffusion") and part != use:
                mapping.ignored[name] = (
                    "EMA weights used instead (--no-ema for these)"
                    if use == "ema_diffusion"
                    else "--no-ema: the raw weights are used"
                )
                continue
            target = _target(part, key)
            if target is None:
                mapping.ignored[name] = "unused by CogACT (no action history)"
                continue
            mapping.add(target, Source(rel, name, tuple(t.shape)))
    del obj, parts
    shapes = {k: s.shape for k, s in mapping.mapped.items()}
    pos = shapes.get("vision_backbone.featurizers.dino.pos_embed", (1, 256, 0))
    patch = shapes.get("vision_backbone.featurizers.dino.patch_embed.proj.weight", (0, 0, 14, 14))[2]
    # 16 x 14 = 224 (base_vlm's 224px); tiny test checkpoints are smaller
    image_size = int(round(pos[1] ** 0.5)) * patch
    try:
        config = CogactConfig(dtype="bfloat16", image_size=image_size, vision=_towers(shapes, where),
                              llm=_llm(shapes, where), max_prompt_tokens=max_prompt_tokens,
                              action_horizon=int(raw.get("future_action_window_size", 15)) + 1,
                              action_dim=int(raw.get("action_dim", 7)), dit=dit_config(size))
    except ValueError as e:
        raise TeacherError(f"CogACT checkpoint {d}: cannot describe the model: {str(e).splitlines()[0]}") from None
    teacher = UpstreamCogactTeacher(
        config, name=where, tokenizer=_tokenizer(tokenizer, where), checkpoint=d, device=device
    )
    teacher.mapping = mapping
    teacher.weight_files = [rel]
    mapping.check({k: tuple(v.shape) for k, v in teacher.build_model("meta").state_dict().items()}, where)
    stats = read_statistics(d)
    if stats is not None:
        teacher.statistics = select_statistics(stats[0], unnorm_key, where=where, origin=stats[1])
    elif unnorm_key is not None:
        raise TeacherError(
            f"CogACT checkpoint {d}: --unnorm-key {unnorm_key!r} given but it has no dataset_statistics.json"
        )
    return teacher
