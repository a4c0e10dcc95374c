"""OpenVLA-OFT checkpoints as published (HF-style directories written by OFT's fine-tuning script).

Files read::

    config.json                               OpenVLA's config class (model_type "openvla"): vision_backbone_id,
                                              llm_backbone_id, image_sizes, text_config (a LlamaConfig's
                                              non-default fields), torch_dtype, optionally norm_stats
    model-0000k-of-0000n.safetensors          the merged VLM, with model.safetensors.index.json
      (or model.safetensors)
    action_head--{step}_checkpoint.pt         L1RegressionActionHead state dict (keys may start with DDP's module.)
    proprio_projector--{step}_checkpoint.pt   ProprioProjector state dict (idem)
    tokenizer.json, tokenizer_config.json...  Llama-2's tokenizer plus <PAD> = 32000
    dataset_statistics.json                   normalization statistics by unnorm_key
    lora_adapter/                             ignored (the merged weights are used); alone, it is an error

Key names (the HF port of Prismatic) and where they go in :class:`~cachekit.teachers.oft.OftPolicy`::

    vision_backbone.featurizer.*        -> vision_backbone.featurizers.dino.*    (DINOv2 ViT-L/14, 4 registers)
    vision_backbone.fused_featurizer.*  -> vision_backbone.featurizers.siglip.*  (SigLIP So400m/14 at 224)
        ...ls1.scale_factor / ls2.scale_factor -> ls1.gamma / ls2.gamma (the port renamed timm's LayerScale)
    projector.fc1/fc2/fc3, language_model.model.*, language_model.lm_head  -> same names
    action_head file: [module.]model.*   -> action_head.model.*
    proprio file:     [module.]fc1/fc2   -> proprio_projector.fc1/fc2

The config is resolved from config.json and the weights' shapes: the Llama from ``text_config`` over
transformers' ``LlamaConfig`` defaults (as upstream does); each tower's width, depth, MLP width and
patch size from its tensors, heads from the upstream head width (64 for DINOv2, 72 for SigLIP);
action dimensions, head blocks and proprio size from the component files. Not in any file and set to
OFT's LIBERO values: 8 steps per chunk, 64 prompt tokens at most, Lanczos resize and the 0.9-area crop.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import torch

from ..errors import TeacherError
from .oft import OftConfig, OftTeacher
from .prismatic import LlmConfig, dinosiglip_towers
from .upstream import KeyMapping, Source, UpstreamWeights, load_pt, read_config, safetensors_keys

__all__ = ["UpstreamOftTeacher", "load_openvla_oft"]

INDEX_FILE = "model.safetensors.index.json"
SUPPORTED_VISION = ("dinosiglip-vit-so-224px",)
#: Head width of each upstream tower (timm's vit_large_patch14_reg4_dinov2: 1024 / 16; vit_so400m_patch14_siglip_224:
#: 1152 / 16).
HEAD_DIM = {"dino": 64, "siglip": 72}
_DTYPES = {"bfloat16": "bfloat16", "float32": "float32", "float16": "float16"}


def _strip_module(key: str) -> str:
    return key[len("module."):] if key.startswith("module.") else key


def _map_vlm_key(key: str) -> str | None:
    """The OftPolicy name of a merged-model key, or None when it is not a VLM key."""
    for up, ours in (("vision_backbone.featurizer.", "vision_backbone.featurizers.dino."),
                     ("vision_backbone.fused_featurizer.", "vision_backbone.featurizers.siglip.")):
        if key.startswith(up):
            return ours + re.sub(r"\.(ls[12])\.scale_factor$", r".\1.gamma", key[len(up):])
    if key.startswith(("projector.", "language_model.")):
        return key
    return None


def _component(d: Path, prefix: str) -> Path:
    found = sorted(d.glob(f"{prefix}--*checkpoint.pt"))
    if not found:
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: no {prefix}--*_checkpoint.pt (OFT saves the {prefix.replace('_', ' ')} "
            "separately)"
        )
    if len(found) > 1:
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: several {prefix} files ({', '.join(p.name for p in found)}): keep the one "
            "of the step you evaluate"
        )
    return found[0]


def _shards(d: Path) -> dict[str, str]:
    """Merged-model key -> safetensors file, from the index (sharded) or the single file."""
    if (d / INDEX_FILE).is_file():
        try:
            weight_map = json.loads((d / INDEX_FILE).read_text())["weight_map"]
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
            raise TeacherError(
                f"OpenVLA-OFT checkpoint {d}: {INDEX_FILE} is not a safetensors index ({type(e).__name__}: {e})"
            ) from None
        missing = sorted({f for f in weight_map.values() if not (d / f).is_file()})
        if missing:
            raise TeacherError(
                f"OpenVLA-OFT checkpoint {d}: {INDEX_FILE} names missing shard(s) {', '.join(missing[:3])}"
            )
        return dict(weight_map)
    if (d / "model.safetensors").is_file():
        return dict.fromkeys(safetensors_keys(d / "model.safetensors"), "model.safetensors")
    if (d / "lora_adapter").is_dir():
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: no merged weights (model*.safetensors), only lora_adapter/: merge the "
            "adapter into the base model first (OFT's merge_lora_weights_and_save.py); cachekit does not apply LoRA "
            "adapters"
        )
    raise TeacherError(f"OpenVLA-OFT checkpoint {d}: no weights (neither {INDEX_FILE} nor model.safetensors)")


def _towers(shapes: dict[str, tuple[int, ...]], where: str) -> tuple[Any, Any]:
    dims = []
    for tower in ("dino", "siglip"):
        p = f"vision_backbone.featurizers.{tower}."
        try:
            D, _, patch, _ = shapes[p + "patch_embed.proj.weight"]
            hidden = shapes[p + "blocks.0.mlp.fc1.weight"][0]
        except (KeyError, ValueError):
            raise TeacherError(
                f"OpenVLA-OFT checkpoint {where}: no {tower} tower weights "
                f"({'vision_backbone.featurizer' if tower == 'dino' else 'vision_backbone.fused_featurizer'}"
                ".patch_embed / blocks.0)"
            ) from None
        depth = len({k.split(".")[4] for k in shapes if k.startswith(p + "blocks.")})
        if D % HEAD_DIM[tower]:
            raise TeacherError(
                f"OpenVLA-OFT checkpoint {where}: {tower} width {D} is not a multiple of the upstream head width "
                f"{HEAD_DIM[tower]}"
            )
        dims.append((D, depth, D // HEAD_DIM[tower], hidden, patch))
    (dd, ddep, dh, dhid, dp), (sd, sdep, sh, shid, sp) = dims
    if dp != sp:
        raise TeacherError(f"OpenVLA-OFT checkpoint {where}: the towers' patch sizes differ ({dp} and {sp})")
    dino, siglip = dinosiglip_towers((dd, ddep, dh), (sd, sdep, sh), dp)

    def ratio(t: Any, hidden: int) -> Any:
        if int(t.embed_dim * t.mlp_ratio) == hidden:
            return t
        r = hidden / t.embed_dim
        return t.model_copy(update={"mlp_ratio": r if int(t.embed_dim * r) == hidden else (hidden + 0.5) / t.embed_dim})

    return ratio(dino, dhid), ratio(siglip, shid)


def _llm(text_config: dict[str, Any], where: str) -> LlmConfig:
    from transformers import LlamaConfig

    if text_config.get("model_type", "llama") != "llama":
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {where}: text_config is a {text_config.get('model_type')!r} model; only Llama "
            "backbones are supported"
        )
    c = LlamaConfig(**{k: v for k, v in text_config.items() if k not in ("architectures", "auto_map")})
    rope = getattr(c, "rope_parameters", None) or {}
    theta = rope.get("rope_theta", getattr(c, "rope_theta", 10000.0)) if isinstance(rope, dict) else 10000.0
    return LlmConfig(
        vocab_size=c.vocab_size,
        hidden_size=c.hidden_size,
        intermediate_size=c.intermediate_size,
        num_hidden_layers=c.num_hidden_layers,
        num_attention_heads=c.num_attention_heads,
        num_key_value_heads=c.num_key_value_heads or c.num_attention_heads,
        max_position_embeddings=c.max_position_embeddings,
        rms_norm_eps=c.rms_norm_eps,
        rope_theta=float(theta),
    )


class UpstreamOftTeacher(UpstreamWeights, OftTeacher):
    """An OpenVLA-OFT teacher read from an upstream directory (see the module docstring)."""

    layout = "openvla-oft"

    def _readers(self) -> dict[str, Any]:
        out = {}
        for f in self.weight_files:
            if f.endswith(".pt"):
                out[f] = self._pt_reader(f)
        return out

    def _pt_reader(self, f: str) -> Any:
        state = load_pt(self.checkpoint / f)  # type: ignore[operator]
        return lambda key: state[key]


def load_openvla_oft(d: Path, *, unnorm_key: str | None = None, device: str | torch.device | None = None,
                     action_horizon: int = 8, max_prompt_tokens: int = 64) -> UpstreamOftTeacher:
    """The teacher in an upstream OpenVLA-OFT directory; every defect is a one-line TeacherError."""
    from transformers import PreTrainedTokenizerFast

    from .statistics import read_statistics, select_statistics

    raw = read_config(d)
    vision = raw.get("vision_backbone_id")
    if vision not in SUPPORTED_VISION:
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: vision_backbone_id {vision!r} is not supported "
            f"({', '.join(SUPPORTED_VISION)})"
        )
    if not str(raw.get("llm_backbone_id", "")).startswith("llama2"):
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: llm_backbone_id {raw.get('llm_backbone_id')!r} is not a Llama-2 backbone"
        )
    mapping = KeyMapping()
    shapes: dict[str, tuple[int, ...]] = {}
    weight_map = _shards(d)
    headers = {f: safetensors_keys(d / f) for f in sorted(set(weight_map.values()))}
    for key, f in sorted(weight_map.items()):
        if key not in headers[f]:
            raise TeacherError(f"OpenVLA-OFT checkpoint {d}: {INDEX_FILE} puts {key} in {f}, which does not hold it")
        if key.endswith("rotary_emb.inv_freq"):
            mapping.ignored[f"{f}:{key}"] = "RoPE buffer, recomputed from the config"
            continue
        target = _map_vlm_key(key) or key  # an unknown key stays as it is and is reported as unexpected
        mapping.add(target, Source(f, key, headers[f][key]))
    for prefix, into in (("action_head", "action_head."), ("proprio_projector", "proprio_projector.")):
        path = _component(d, prefix)
        for key, t in load_pt(path).items():
            if not isinstance(t, torch.Tensor):
                raise TeacherError(
                    f"OpenVLA-OFT checkpoint {d}: {path.name} entry {key!r} is a {type(t).__name__}, not a tensor"
                )
            mapping.add(into + _strip_module(key), Source(path.name, key, tuple(t.shape)))
    if (d / "lora_adapter").is_dir():
        for p in sorted((d / "lora_adapter").rglob("*")):
            if p.is_file():
                mapping.ignored[str(p.relative_to(d))] = "LoRA adapter: the merged weights are used"
    shapes = {k: s.shape for k, s in mapping.mapped.items()}
    where = str(d)
    try:
        head_blocks = len({k.split(".")[3] for k in shapes if k.startswith("action_head.model.mlp_resnet_blocks.")})
        dtype = _DTYPES.get(
            str(raw.get("torch_dtype") or raw.get("text_config", {}).get("torch_dtype") or "bfloat16"), "bfloat16"
        )
        config = OftConfig(
            dtype=dtype,
            image_size=int((raw.get("image_sizes") or [224])[0]),
            vision=_towers(shapes, where),
            llm=_llm(dict(raw.get("text_config") or {}), where),
            max_prompt_tokens=max_prompt_tokens,
            action_horizon=action_horizon,
            action_dim=shapes["action_head.model.fc2.weight"][0],
            proprio_dim=shapes["proprio_projector.fc1.weight"][1],
            head_blocks=head_blocks,
            resize="lanczos",
            center_crop_scale=0.9,
        )
    except KeyError as e:
        raise TeacherError(f"OpenVLA-OFT checkpoint {d}: no {e.args[0]} in its component files") from None
    except ValueError as e:
        raise TeacherError(f"OpenVLA-OFT checkpoint {d}: cannot describe the model: {str(e).splitlines()[0]}") from None
    if not (d / "tokenizer.json").is_file():
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: no tokenizer.json (the fine-tuning script saves the processor's tokenizer "
            "next to the weights)"
        )
    try:
        tokenizer = PreTrainedTokenizerFast.from_pretrained(str(d))
    except (OSError, ValueError, TypeError) as e:
        raise TeacherError(f"OpenVLA-OFT checkpoint {d}: cannot load the tokenizer ({e})") from None
    teacher = UpstreamOftTeacher(config, name=str(d), tokenizer=tokenizer, checkpoint=d, device=device)
    teacher.mapping = mapping
    teacher.weight_files = sorted({s.file for s in mapping.mapped.values()})
    mapping.check({k: tuple(v.shape) for k, v in teacher.build_model("meta").state_dict().items()}, where)
    found = read_statistics(d, raw.get("norm_stats"))
    if found is not None:
        teacher.statistics = select_statistics(found[0], unnorm_key, where=where, origin=found[1])
    elif unnorm_key is not None:
        raise TeacherError(
            f"OpenVLA-OFT checkpoint {d}: --unnorm-key {unnorm_key!r} given but it has no dataset_statistics.json nor "
            "norm_stats"
        )
    return teacher
