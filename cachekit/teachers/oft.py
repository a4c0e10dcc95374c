"""The OpenVLA-OFT teacher: two cameras + proprio, bidirectional Llama, 56 action hidden states, L1 head.

Sequence into the LLM, per row, with ``n`` = the row's real prompt tokens (BOS .. space), ``P`` =
patches per image (256 real), ``T`` = ``max_prompt_tokens``, ``H*A`` = 8 * 7 = 56 placeholders::

    position            0     1 .. 2P      2P+1     2P+2 .. 2P+n   2P+n+1 .. 2P+n+56   2P+n+57   .. end
    token               BOS   patches      proprio  t_1 .. t_{n-1}  56 placeholders     </s>      pads
                              (primary, wrist)      (t_{n-1} = space)  (embeddings zeroed)

``L = 2P + T + 58`` (pads at the end; masked as keys, attention otherwise bidirectional). The cached
``teacher/hidden`` are the last-layer hidden states at positions ``2P+n .. 2P+n+55``: one before
each placeholder (the space token through the 55th placeholder), shape (56, D). The action head
(``L1RegressionActionHead``, an MLP-ResNet) maps them to the (8, 7) ``teacher/actions``.

Upstream details kept: the prompt is ``In: What action should the robot take to {task}?\\nOut:``
plus the space token when the tokenizer did not end with it; placeholder ids are irrelevant (their
embeddings are zeroed; upstream uses id 1, the tiny preset a dedicated ``<act>`` token); proprio is
BOUNDS_Q99-normalized (all 8 dims, clipped); the gripper is ``1 - clip(g, 0, 1)`` as OFT's RLDS
LIBERO pipeline does, and then not normalized. Frames: resize (Lanczos, as OFT's eval resize) to
the image size, centre crop of 0.9 area resized back (bilinear), stored as uint8. OFT's LIBERO eval
also round-trips frames through JPEG first: ``jpeg_quality=95`` (``--jpeg-quality 95``) does, with
PIL's accurate IDCT where TF's ``decode_image`` uses the fast one; TF's corner-aligned
``crop_and_resize`` sampling is not replicated (docs/guide.md measures each difference).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Literal

import numpy as np
import torch
from pydantic import Field
from torch import nn

from ..errors import TeacherError
from ..schemas import ArraySpec
from .base import ActionNormalizer, SourceRow
from .prismatic import (
    LLAMA2_7B,
    TINY_LLM,
    TINY_WORDS,
    TOY_LLM,
    LlmInputs,
    PrismaticConfig,
    PrismaticTeacher,
    PrismaticVLM,
    _bounds,
    dinosiglip_towers,
)

__all__ = [
    "L1RegressionActionHead",
    "MLPResNet",
    "OftConfig",
    "OftPolicy",
    "OftTeacher",
    "ProprioProjector",
    "OFT_7B",
    "TINY_OFT",
    "TOY_OFT",
]


class OftConfig(PrismaticConfig):
    """OpenVLA-OFT: the Prismatic parts plus proprio and the L1 regression head."""

    cachekit_family: Literal["oft"] = "oft"
    action_horizon: int = Field(8, gt=0, description="Chunk length (8 on LIBERO).")
    proprio_dim: int = Field(8, gt=0, description="observation.state dimensions (8 on LIBERO).")
    head_blocks: int = Field(2, ge=0, description="Residual blocks of the MLP-ResNet head.")
    action_placeholder_id: int = Field(
        1, ge=0, description="Id of the placeholder tokens (upstream: 1; zeroed anyway)."
    )

    @property
    def action_tokens(self) -> int:
        """Placeholders (and cached hidden states) per row: horizon x action_dim = 56."""
        return self.action_horizon * self.action_dim

    def sequence_length(self) -> int:
        """BOS + 2 images' patches + proprio + T - 1 prompt tokens + 56 placeholders + </s>."""
        return 2 * self.patches_per_image + self.max_prompt_tokens + self.action_tokens + 2


class ProprioProjector(nn.Module):
    """Linear(8 -> D) -> GELU -> Linear(D -> D): the proprio token."""

    def __init__(self, proprio_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(proprio_dim, llm_dim)
        self.act_fn1 = nn.GELU()
        self.fc2 = nn.Linear(llm_dim, llm_dim)

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act_fn1(self.fc1(proprio)))


class MLPResNetBlock(nn.Module):
    """x + ReLU(Linear(LN(x)))."""

    def __init__(self, dim: int):
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, dim), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class MLPResNet(nn.Module):
    """LN -> Linear(in -> D) -> ReLU -> blocks -> LN -> Linear(D -> out)."""

    def __init__(self, num_blocks: int, input_dim: int, hidden_dim: int, output_dim: int):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(input_dim)
        self.fc1 = nn.Linear(input_dim, hidden_dim)
        self.relu = nn.ReLU()
        self.mlp_resnet_blocks = nn.ModuleList([MLPResNetBlock(hidden_dim) for _ in range(num_blocks)])
        self.layer_norm2 = nn.LayerNorm(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, output_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.relu(self.fc1(self.layer_norm1(x)))
        for block in self.mlp_resnet_blocks:
            x = block(x)
        return self.fc2(self.layer_norm2(x))


class L1RegressionActionHead(nn.Module):
    """(B, H*A, D) action hidden states -> (B, H, A*D) -> MLP-ResNet -> (B, H, A) normalized actions."""

    def __init__(self, llm_dim: int, action_dim: int, horizon: int, num_blocks: int = 2):
        super().__init__()
        self.horizon = horizon
        self.model = MLPResNet(num_blocks, llm_dim * action_dim, llm_dim, action_dim)

    def predict_action(self, hidden: torch.Tensor) -> torch.Tensor:
        return self.model(hidden.reshape(hidden.shape[0], self.horizon, -1))


class OftPolicy(PrismaticVLM):
    """The whole OFT policy: VLM + proprio projector + action head."""

    def __init__(self, cfg: OftConfig):
        super().__init__(cfg)
        self.proprio_projector = ProprioProjector(cfg.proprio_dim, cfg.llm.hidden_size)
        self.action_head = L1RegressionActionHead(
            cfg.llm.hidden_size, cfg.action_dim, cfg.action_horizon, cfg.head_blocks
        )


TINY_OFT = OftConfig(
    image_size=32,
    vision=dinosiglip_towers((32, 2, 2), (48, 2, 2), 8),
    llm=TINY_LLM,
    max_prompt_tokens=40,
    resize="lanczos",
    center_crop_scale=0.9,
    action_placeholder_id=TINY_WORDS.index("<act>") + 5,
)
#: The demo's OFT teacher before training: tiny-oft's towers with a 6-block backbone (prunable; trained on the toy
#: task).
TOY_OFT = TINY_OFT.model_copy(update={"llm": TOY_LLM})
OFT_7B = OftConfig(dtype="bfloat16", image_size=224, vision=dinosiglip_towers((1024, 24, 16), (1152, 27, 16), 14),
                   llm=LLAMA2_7B.model_copy(update={"vocab_size": 32064}), max_prompt_tokens=64, resize="lanczos",
                   center_crop_scale=0.9)


class OftTeacher(PrismaticTeacher):
    """OpenVLA-OFT on LIBERO-style data: ``teacher/hidden`` (56, D) bf16, ``teacher/actions`` (8, 7)."""

    family: ClassVar[str] = "oft"
    config_cls = OftConfig
    cameras = ("primary", "wrist")
    causal = False
    needs_state = True
    suffix_description = (
        "space token (if missing); then, in forward, 56 action placeholders (embeddings zeroed) and </s>"
    )
    presets: ClassVar[dict[str, tuple[PrismaticConfig, bool]]] = {
        "tiny-oft": (TINY_OFT, True),
        "toy-oft": (TOY_OFT, True),
        "oft-7b": (OFT_7B, False),
    }
    config: OftConfig

    def __init__(self, config: OftConfig, **kwargs: Any):
        super().__init__(config, **kwargs)
        self.proprio_normalizer: ActionNormalizer | None = None

    def _arrays(self) -> list[ArraySpec]:
        c = self.config
        out = super()._arrays()
        out.insert(
            len(self.cameras) + 2,
            ArraySpec(
                name="inputs/proprio",
                dtype="float32",
                row_shape=(c.proprio_dim,),
                chunk_rows=16,
                description="observation.state, normalized (bounds_q99, all dims)",
            ),
        )
        return out + [
            ArraySpec(
                name="teacher/hidden",
                dtype="bfloat16",
                row_shape=(c.action_tokens, c.llm.hidden_size),
                chunk_rows=16,
                description="last-layer hidden states one before each of the 56 action placeholders",
            ),
            ArraySpec(
                name="teacher/actions",
                dtype="float32",
                row_shape=(c.action_horizon, c.action_dim),
                chunk_rows=16,
                description="the L1 regression head's normalized action chunk",
            ),
        ]

    def _prompt_suffix(self, ids: list[int]) -> list[int]:
        return ids if ids[-1] == self.space else [*ids, self.space]

    def bind(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Actions and proprio: the checkpoint's statistics when it carries them, else BOUNDS_Q99 from lerobot's
        stats."""
        super().bind(stats)
        if self.statistics is not None:
            from .statistics import checkpoint_normalizers

            _, self.proprio_normalizer = checkpoint_normalizers(self.statistics, action_dim=self.config.action_dim,
                                                                proprio_dim=self.config.proprio_dim, where=self.name)
            return
        lo, hi, kind = _bounds(stats, ("observation.state", "state"), "observation.state", self.config.proprio_dim)
        self.proprio_normalizer = ActionNormalizer(lo, hi, mask=tuple([True] * self.config.proprio_dim), kind=kind)

    def preprocessing_config(self) -> dict[str, Any]:
        out = super().preprocessing_config()
        if self.proprio_normalizer is None:
            raise TeacherError("teacher is not bound to dataset stats yet (call bind)")
        out["proprio"] = self.proprio_normalizer.config()
        return out

    def _prepare_extra(self, row: SourceRow) -> dict[str, np.ndarray]:
        if row.state is None:
            raise TeacherError(f"teacher {self.name} needs observation.state (proprio); the row has none")
        if self.proprio_normalizer is None:
            raise TeacherError("teacher is not bound to dataset stats yet (call bind)")
        state = np.asarray(row.state, np.float32).reshape(-1)
        if state.size != self.config.proprio_dim:
            raise TeacherError(
                f"observation.state has {state.size} dimensions, teacher {self.name} expects {self.config.proprio_dim}"
            )
        return {"inputs/proprio": self.proprio_normalizer(state)}

    def _new_model(self) -> nn.Module:
        return OftPolicy(self.config)

    def llm_inputs(self, batch: Mapping[str, torch.Tensor]) -> LlmInputs:
        """The layout of the module docstring, built with masks so every row keeps its own prompt length."""
        c, m = self.config, self.model
        ids, mask = batch["inputs/token_ids"].long(), batch["inputs/attention_mask"].bool()
        B, T = ids.shape
        K = c.action_tokens
        n = mask.sum(1, keepdim=True)  # (B, 1) real prompt tokens
        pos = torch.arange(T + K + 1, device=ids.device)[None]
        is_act = (pos >= n) & (pos < n + K)
        text = torch.cat([ids, ids.new_full((B, K + 1), self.pad)], 1)
        text = torch.where(pos < n, text, self.pad)
        text = torch.where(is_act, c.action_placeholder_id, torch.where(pos == n + K, self.eos, text))
        text_valid = pos < n + K + 1
        emb = m.embed(text).masked_fill(is_act[..., None], 0.0)  # the placeholders' input embeddings are zeroed
        patches = m.image_tokens([batch[f"inputs/image_{cam}"] for cam in self.cameras])
        proprio = m.proprio_projector(batch["inputs/proprio"])[:, None]
        prefix = patches.shape[1] + 1  # tokens spliced in after BOS
        embeds = torch.cat([emb[:, :1], patches.to(emb.dtype), proprio.to(emb.dtype), emb[:, 1:]], 1)
        valid = torch.cat([text_valid[:, :1], text_valid.new_ones(B, prefix), text_valid[:, 1:]], 1)
        token_ids = torch.cat(
            [text[:, :1], text.new_full((B, prefix - 1), -1), text.new_full((B, 1), -2), text[:, 1:]], 1
        )
        # placeholder j sits at text index n + j, i.e. position n + j + prefix; take the one before it
        targets = n + prefix - 1 + torch.arange(K, device=ids.device)[None]
        return LlmInputs(embeds=embeds, valid=valid, token_ids=token_ids, targets=targets)

    @torch.no_grad()
    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """(56, D) action hidden states (bf16) and the head's (8, 7) actions (float32) per row."""
        full, seq = self.hidden_states(batch)
        hidden = full.gather(1, seq.targets[..., None].expand(-1, -1, full.shape[-1]))
        actions = self.model.action_head.predict_action(hidden)
        return {"teacher/hidden": hidden.to(torch.bfloat16).cpu(), "teacher/actions": actions.float().cpu()}

    def loss(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """OFT's training loss: L1 between the head's actions and ``targets/actions`` (all steps, as upstream)."""
        full, seq = self.hidden_states(batch)
        hidden = full.gather(1, seq.targets[..., None].expand(-1, -1, full.shape[-1]))
        pred = self.model.action_head.predict_action(hidden).float()
        return (pred - batch["targets/actions"].to(pred.device).float()).abs().mean()
