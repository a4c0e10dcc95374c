"""The Prismatic teachers' configuration models (``config.json``): vision towers, the Llama backbone
(per-block widths of pruned students included), and what both families share.

pydantic models with ``extra="forbid"``; the family configs (``OftConfig``, ``CogactConfig``)
extend :class:`PrismaticConfig`.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, SerializerFunctionWrapHandler, model_serializer, model_validator

from ..errors import TeacherError
from .widths import LayerWidth, check_widths

__all__ = [
    "DINO_MEAN",
    "DINO_STD",
    "LLAMA2_7B",
    "LlmConfig",
    "PrismaticConfig",
    "SIGLIP_MEAN",
    "SIGLIP_STD",
    "TINY_LLM",
    "TOY_LLM",
    "VisionTowerConfig",
    "dinosiglip_towers",
]

DINO_MEAN, DINO_STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
SIGLIP_MEAN, SIGLIP_STD = (0.5, 0.5, 0.5), (0.5, 0.5, 0.5)


# -- configuration -------------------------------------------------------------------------------


class _Config(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class VisionTowerConfig(_Config):
    """One ViT of the fused vision backbone (arguments of timm's ``VisionTransformer``)."""

    name: str = Field(description="Tower key in the state dict ('dino', 'siglip').")
    embed_dim: int = Field(gt=0, description="Width of the ViT (1024 DINOv2 ViT-L, 1152 SigLIP So400m).")
    depth: int = Field(ge=2, description="Blocks; features come from the second-to-last one.")
    num_heads: int = Field(gt=0, description="Attention heads.")
    mlp_ratio: float = Field(4.0, gt=0, description="MLP width / embed_dim.")
    patch_size: int = Field(gt=0, description="Patch side in pixels (14 for both real towers).")
    reg_tokens: int = Field(0, ge=0, description="Register tokens (4 for DINOv2-reg).")
    class_token: bool = Field(True, description="Whether the ViT has a CLS token (SigLIP has none).")
    no_embed_class: bool = Field(False, description="Prefix tokens get no position embedding (DINOv2).")
    init_values: float | None = Field(None, description="LayerScale init (1e-5 for DINOv2), None: no LayerScale.")
    global_pool: Literal["token", "map", "avg", ""] = Field(
        "token", description="Pooling head kept for weight compatibility (unused)."
    )
    mean: tuple[float, float, float] = Field(description="Per-channel mean of the tower's input normalization.")
    std: tuple[float, float, float] = Field(description="Per-channel std of the tower's input normalization.")


class LlmConfig(_Config):
    """The Llama backbone (the fields of ``transformers.LlamaConfig`` that define Llama-2).

    ``layers`` gives per-block widths (a pruned student); the head size stays ``hidden_size //
    num_attention_heads`` of the dense config. It is left out of the JSON when ``None``, so a dense
    config serializes (and digests) as before the field existed.
    """

    vocab_size: int = Field(gt=0, description="Embedding rows (OpenVLA pads Llama-2's 32000 + <PAD> to 32064).")
    hidden_size: int = Field(gt=0, description="Model width D.")
    intermediate_size: int = Field(gt=0, description="MLP width.")
    num_hidden_layers: int = Field(gt=0, description="Decoder blocks.")
    num_attention_heads: int = Field(gt=0, description="Query heads.")
    num_key_value_heads: int = Field(gt=0, description="KV heads (= query heads in Llama-2-7B).")
    max_position_embeddings: int = Field(2048, gt=0, description="Context length.")
    rms_norm_eps: float = Field(1e-5, gt=0, description="RMSNorm epsilon (Llama-2: 1e-5).")
    rope_theta: float = Field(10000.0, gt=0, description="RoPE base.")
    layers: tuple[LayerWidth, ...] | None = Field(
        None, description="Per-block widths of a pruned student; None: every block dense."
    )

    @model_serializer(mode="wrap")
    def _omit_dense(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        out = handler(self)
        if self.layers is None:
            out.pop("layers", None)
        return out

    @model_validator(mode="after")
    def _widths_fit(self) -> LlmConfig:
        check_widths(self.layers, self.num_hidden_layers)
        return self

    @property
    def head_dim(self) -> int:
        """Width of one attention head (128 in Llama-2-7B); pruning never changes it."""
        return self.hidden_size // self.num_attention_heads

    def widths(self) -> tuple[LayerWidth, ...]:
        """Every block's width: ``layers``, or the dense counts repeated."""
        return (
            self.layers
            if self.layers is not None
            else (
                LayerWidth(
                    num_attention_heads=self.num_attention_heads,
                    num_key_value_heads=self.num_key_value_heads,
                    intermediate_size=self.intermediate_size,
                ),
            )
            * self.num_hidden_layers
        )

    def llama(self) -> Any:
        """The ``LlamaConfig`` (SDPA attention; the mask passed in decides causal or not)."""
        from transformers import LlamaConfig

        # transformers 5.5 declares LlamaConfig fields through a decorator mypy does not read
        return LlamaConfig(  # type: ignore[call-arg]
            vocab_size=self.vocab_size,
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_hidden_layers,
            num_attention_heads=self.num_attention_heads,
            num_key_value_heads=self.num_key_value_heads,
            max_position_embeddings=self.max_position_embeddings,
            rms_norm_eps=self.rms_norm_eps,
            rope_parameters={"rope_type": "default", "rope_theta": self.rope_theta},
            tie_word_embeddings=False,
            use_cache=False,
            attn_implementation="sdpa",
        )


#: Llama-2-7B at its own vocabulary: 6,738,415,616 parameters with embeddings and LM head.
LLAMA2_7B = LlmConfig(vocab_size=32000, hidden_size=4096, intermediate_size=11008, num_hidden_layers=32,
                      num_attention_heads=32, num_key_value_heads=32)


def dinosiglip_towers(
    dino: tuple[int, int, int], siglip: tuple[int, int, int], patch: int
) -> tuple[VisionTowerConfig, VisionTowerConfig]:
    """DINOv2-reg and SigLIP towers, each ``(embed_dim, depth, heads)``, with their upstream structure (timm's
    ``vit_large_patch14_reg4_dinov2`` and ``vit_so400m_patch14_siglip_224`` at (1024, 24, 16) and (1152, 27, 16))."""
    return (
        VisionTowerConfig(
            name="dino",
            embed_dim=dino[0],
            depth=dino[1],
            num_heads=dino[2],
            patch_size=patch,
            reg_tokens=4,
            no_embed_class=True,
            init_values=1e-5,
            mean=DINO_MEAN,
            std=DINO_STD,
        ),
        VisionTowerConfig(
            name="siglip",
            embed_dim=siglip[0],
            depth=siglip[1],
            num_heads=siglip[2],
            mlp_ratio=3.7362,
            patch_size=patch,
            class_token=False,
            global_pool="map",
            mean=SIGLIP_MEAN,
            std=SIGLIP_STD,
        ),
    )


#: The tiny presets' Llama: D = 64, 2 blocks of 4 heads.
TINY_LLM = LlmConfig(vocab_size=128, hidden_size=64, intermediate_size=172, num_hidden_layers=2, num_attention_heads=4,
                     num_key_value_heads=4, max_position_embeddings=512)

#: The toy presets' Llama (the demo's trainable teachers, deep enough to prune): D = 64, 6 blocks of 8 heads.
TOY_LLM = LlmConfig(vocab_size=128, hidden_size=64, intermediate_size=256, num_hidden_layers=6, num_attention_heads=8,
                    num_key_value_heads=8, max_position_embeddings=512)


class PrismaticConfig(_Config):
    """What both families share; a checkpoint's ``config.json`` is this model's JSON."""

    cachekit_family: str = Field(description="Teacher family ('oft', 'cogact'): picks the adapter on load.")
    seed: int = Field(0, description="Seed of the random init (presets) -- part of the weights' identity.")
    dtype: Literal["float32", "bfloat16", "float16"] = Field(
        "float32", description="Compute and storage dtype of the weights."
    )
    image_size: int = Field(gt=0, description="Side of the square frames the towers see (224 real).")
    vision: tuple[VisionTowerConfig, ...] = Field(
        min_length=1, description="Vision towers, fused per patch in this order."
    )
    llm: LlmConfig
    max_prompt_tokens: int = Field(gt=2, description="Fixed length of inputs/token_ids; longer prompts are an error.")
    action_horizon: int = Field(gt=0, description="Future steps per chunk.")
    action_dim: int = Field(7, gt=0, description="Action dimensions; the last is the gripper.")
    resize: Literal["lanczos", "bilinear", "bicubic"] = Field(description="PIL filter resizing frames to image_size.")
    center_crop_scale: float = Field(
        1.0, gt=0, le=1, description="Area fraction of the centre crop (resized back); 1: none."
    )
    gripper: Literal["clip_invert", "raw"] = Field(
        "clip_invert", description="clip_invert: 1 - clip(g, 0, 1) as the RLDS LIBERO pipeline."
    )
    rotate_180: bool = Field(
        False, description="Rotate frames by 180 degrees first (LIBERO renders upside down; OFT's eval flips them)."
    )
    jpeg_quality: int | None = Field(
        None, ge=1, le=100, description="JPEG round trip at this quality before resizing (OFT's eval: 95); None: none."
    )

    @property
    def patches_per_image(self) -> int:
        """Patch tokens one image contributes (256 at 224 px / 14)."""
        return (self.image_size // self.vision[0].patch_size) ** 2

    @property
    def vision_dim(self) -> int:
        """Fused feature width (1024 + 1152 = 2176 real)."""
        return sum(t.embed_dim for t in self.vision)

    def sequence_length(self) -> int:
        """Length of the LLM input sequence (padded). Each family defines its layout (OftConfig,
        CogactConfig); a config of no family has none."""
        raise TeacherError(f"{type(self).__name__} has no sequence layout: use OftConfig or CogactConfig")

    @model_validator(mode="after")
    def _consistent(self) -> PrismaticConfig:
        problems = []
        grids = {self.image_size // t.patch_size for t in self.vision}
        if any(self.image_size % t.patch_size for t in self.vision) or len(grids) != 1:
            problems.append(
                f"image_size {self.image_size} must be a multiple of every tower's patch size, with equal grids"
            )
        if len({t.name for t in self.vision}) != len(self.vision):
            problems.append("vision tower names must be unique")
        if self.llm.hidden_size % self.llm.num_attention_heads:
            problems.append("llm.hidden_size must be a multiple of llm.num_attention_heads")
        if not problems and self.sequence_length() > self.llm.max_position_embeddings:
            problems.append(f"the sequence ({self.sequence_length()} tokens) exceeds llm.max_position_embeddings "
                            f"({self.llm.max_position_embeddings}): lower max_prompt_tokens")
        if problems:
            raise ValueError("; ".join(problems))
        return self


# -- modules -------------------------------------------------------------------------------------
