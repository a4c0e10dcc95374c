"""The CogACT teacher: one camera, causal Llama, a cognition feature, a DiT diffusion action head.

Sequence into the LLM, per row, with ``n`` = the row's real prompt tokens and ``P`` = patches (256)::

    position   0     1 .. P     P+1 .. P+n-3     P+n-2   P+n-1   .. end (= P + T - 1)
    token      BOS   patches    prompt tokens    space   </s>    pads

Causal attention with pad keys masked. ``teacher/hidden`` is the last-layer hidden state at
``P + n - 1``, the appended ``</s>`` (the last non-pad position): the (D,) cognition feature.
``inputs/token_ids`` holds the text exactly as the LLM sees it: BOS, the tokenized
``In: What action should the robot take to {task}?\\nOut:``, then the space token and ``</s>``
(CogACT appends both unconditionally, ids 29871 and 2 with Llama-2's tokenizer).

The action head is CogACT's DiT (``action_model.net``): the condition token ``Linear(D -> hidden)``
(cognition feature, or the learned ``uncondition`` vector for classifier-free guidance; condition
dropout 0.1 in training) plus the timestep embedding, followed by the 16 noisy action tokens, learned
positional embeddings, pre-LN transformer blocks, and a final LN + Linear back to 7 dims (noise
prediction). Diffusion: 100 steps, ``squaredcos_cap_v2`` (cosine) betas, loss = MSE to the noise
(:meth:`CogactTeacher.loss`). ``teacher/actions``: DDIM, 10 steps (timesteps 90, 80, .., 0), eta = 0,
guidance 1.5, ``clip_denoised=False``, then clipped to [-1, 1] as CogACT's ``predict_action`` (its
final gripper binarization at 0.5 is a rollout step and is not applied).

Determinism: the initial noise of each row comes from its own ``torch.Generator`` seeded with
xxh3-64 of the teacher seed and the row's prepared ``inputs/*`` bytes (:func:`row_seeds`), so a
row's actions do not depend on which batch it is in, and ``cachekit recompute`` -- which feeds the
cached inputs back -- reproduces them. The DiT always runs in float32 (as upstream, which keeps the
action model out of the VLM's bf16 autocast). The tiny preset's final layer is initialized
N(0, 0.02) rather than upstream's zeros, so its random actions depend on the cognition feature.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar, Literal, cast

import numpy as np
import torch
import xxhash
from pydantic import Field, model_validator
from torch import nn

from ..schemas import ArraySpec
from .configs import _Config
from .prismatic import (
    LLAMA2_7B,
    TINY_LLM,
    TOY_LLM,
    LlmInputs,
    PrismaticConfig,
    PrismaticTeacher,
    PrismaticVLM,
    dinosiglip_towers,
)

__all__ = ["ActionModel", "COGACT_7B", "CogactConfig", "CogactPolicy", "CogactTeacher", "DIT_SIZES", "DiT", "DitConfig",
           "TINY_COGACT", "TOY_COGACT", "cosine_betas", "ddim_timesteps", "row_seeds"]

#: CogACT's DiT sizes: name -> (depth, hidden, heads).
DIT_SIZES: dict[str, tuple[int, int, int]] = {"S": (6, 384, 4), "B": (12, 768, 12), "L": (24, 1024, 16)}


class DitConfig(_Config):
    """The diffusion action head."""

    depth: int = Field(gt=0, description="Transformer blocks (S/B/L: 6/12/24).")
    hidden_size: int = Field(gt=0, description="Width (S/B/L: 384/768/1024).")
    num_heads: int = Field(gt=0, description="Attention heads (S/B/L: 4/12/16).")
    mlp_ratio: float = Field(4.0, gt=0, description="MLP width / hidden_size.")
    cond_dropout: float = Field(
        0.1, ge=0, lt=1, description="Training probability of replacing the condition by 'uncondition'."
    )
    diffusion_steps: int = Field(100, gt=1, description="Training timesteps.")
    noise_schedule: Literal["squaredcos_cap_v2"] = Field("squaredcos_cap_v2", description="Beta schedule (cosine).")
    ddim_steps: int = Field(10, gt=0, description="DDIM sampling steps.")
    # pydantic accepts a float Literal (and checks eta == 0.0); the typing spec allows none
    eta: Literal[0.0] = Field(  # type: ignore[valid-type]
        0.0, description="DDIM eta; only the deterministic 0 is implemented."
    )
    cfg_scale: float = Field(1.5, ge=1, description="Classifier-free guidance scale (1: no guidance).")

    @model_validator(mode="after")
    def _valid(self) -> DitConfig:
        if self.hidden_size % self.num_heads:
            raise ValueError("dit.hidden_size must be a multiple of dit.num_heads")
        ddim_timesteps(self.diffusion_steps, self.ddim_steps)
        return self


def dit_config(size: str, **overrides: Any) -> DitConfig:
    """CogACT's DiT-S/B/L."""
    depth, hidden, heads = DIT_SIZES[size]
    return DitConfig(depth=depth, hidden_size=hidden, num_heads=heads, **overrides)


class CogactConfig(PrismaticConfig):
    """CogACT: the Prismatic parts (one camera, no proprio) plus the DiT head."""

    cachekit_family: Literal["cogact"] = "cogact"
    action_horizon: int = Field(16, gt=0, description="Chunk length: the current step + 15 future steps.")
    resize: Literal["lanczos", "bilinear", "bicubic"] = Field(
        "bicubic", description="Prismatic's resize-naive (bicubic)."
    )
    dit: DitConfig

    def sequence_length(self) -> int:
        """BOS + patches + T - 1 prompt tokens."""
        return self.patches_per_image + self.max_prompt_tokens


# -- diffusion -----------------------------------------------------------------------------------


def cosine_betas(steps: int, max_beta: float = 0.999) -> np.ndarray:
    """``squaredcos_cap_v2`` (improved DDPM): beta_t = 1 - abar(t+1)/abar(t), abar(t) = cos((t/T + 0.008)/1.008
    pi/2)^2."""

    def abar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2

    return np.array([min(1 - abar((i + 1) / steps) / abar(i / steps), max_beta) for i in range(steps)], np.float64)


def ddim_timesteps(steps: int, ddim_steps: int) -> list[int]:
    """guided-diffusion's ``space_timesteps(steps, f"ddim{n}")``: the first stride giving n evenly spaced steps from
    0."""
    for stride in range(1, steps):
        if len(range(0, steps, stride)) == ddim_steps:
            return list(range(0, steps, stride))
    raise ValueError(f"cannot take {ddim_steps} evenly strided DDIM steps out of {steps}")


class TimestepEmbedder(nn.Module):
    """Sinusoidal timestep features (256) -> Linear -> SiLU -> Linear."""

    def __init__(self, hidden: int, freq_dim: int = 256):
        super().__init__()
        self.freq_dim = freq_dim
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        half = self.freq_dim // 2
        freqs = torch.exp(-math.log(10000) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
        args = t[:, None].float() * freqs[None]
        return self.mlp(torch.cat([torch.cos(args), torch.sin(args)], dim=-1).to(next(self.mlp.parameters()).dtype))


class LabelEmbedder(nn.Module):
    """The condition: ``Linear(D -> hidden)`` of the cognition feature, or of the learned ``uncondition``."""

    def __init__(self, in_size: int, hidden: int):
        super().__init__()
        self.linear = nn.Linear(in_size, hidden)
        self.uncondition = nn.Parameter(torch.empty(1, in_size))

    def forward(self, z: torch.Tensor, drop: torch.Tensor | None = None) -> torch.Tensor:
        """z: (N, 1, D); ``drop`` (N,) bool replaces the condition by ``uncondition``."""
        if drop is not None:
            z = torch.where(drop[:, None, None], self.uncondition.expand_as(z), z)
        return self.linear(z)


class ActionEmbedder(nn.Module):
    """Linear(7 -> hidden) per action step."""

    def __init__(self, action_dim: int, hidden: int):
        super().__init__()
        self.linear = nn.Linear(action_dim, hidden)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(x)


class DiTBlock(nn.Module):
    """Pre-LN transformer block (no adaLN: the condition is a token)."""

    def __init__(self, hidden: int, heads: int, mlp_ratio: float):
        super().__init__()
        from timm.layers import Mlp
        from timm.models.vision_transformer import Attention

        self.norm1 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(hidden, num_heads=heads, qkv_bias=True)
        self.norm2 = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.mlp = Mlp(
            in_features=hidden,
            hidden_features=int(hidden * mlp_ratio),
            act_layer=lambda: nn.GELU(approximate="tanh"),  # type: ignore[arg-type]  # timm only calls it
            drop=0,
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x))
        return x + self.mlp(self.norm2(x))


class FinalLayer(nn.Module):
    """LN (no affine) -> Linear(hidden -> 7)."""

    def __init__(self, hidden: int, out: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(hidden, out)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear(self.norm_final(x))


class DiT(nn.Module):
    """CogACT's DiT: predicts the noise of (N, T, 7) noisy actions at timesteps t given conditions z (N, 1, D)."""

    def __init__(self, cfg: DitConfig, token_size: int, action_dim: int, horizon: int):
        super().__init__()
        H = cfg.hidden_size
        self.x_embedder = ActionEmbedder(action_dim, H)
        self.t_embedder = TimestepEmbedder(H)
        self.z_embedder = LabelEmbedder(token_size, H)
        self.positional_embedding = nn.Parameter(H**-0.5 * torch.randn(horizon + 1, H))  # condition token + steps
        self.blocks = nn.ModuleList([DiTBlock(H, cfg.num_heads, cfg.mlp_ratio) for _ in range(cfg.depth)])
        self.final_layer = FinalLayer(H, action_dim)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        for lin in (
            self.x_embedder.linear,
            self.z_embedder.linear,
            self.t_embedder.mlp[0],
            self.t_embedder.mlp[2],
            self.final_layer.linear,
        ):
            nn.init.normal_(cast(torch.Tensor, lin.weight), std=0.02)
        nn.init.zeros_(self.x_embedder.linear.bias)
        nn.init.zeros_(self.z_embedder.linear.bias)
        nn.init.normal_(self.z_embedder.uncondition, std=0.02)

    def forward(
        self, x: torch.Tensor, t: torch.Tensor, z: torch.Tensor, drop: torch.Tensor | None = None
    ) -> torch.Tensor:
        c = self.t_embedder(t)[:, None] + self.z_embedder(z, drop)
        h = torch.cat([c, self.x_embedder(x)], dim=1) + self.positional_embedding
        for block in self.blocks:
            h = block(h)
        return self.final_layer(h)[:, 1:]


class ActionModel(nn.Module):
    """The DiT and its diffusion: noise-prediction loss and guided DDIM sampling."""

    def __init__(self, cfg: DitConfig, token_size: int, action_dim: int, horizon: int):
        super().__init__()
        self.cfg = cfg
        self.net = DiT(cfg, token_size, action_dim, horizon)
        self.alphas_cumprod = np.cumprod(1.0 - cosine_betas(cfg.diffusion_steps))  # float64, as guided-diffusion
        self.ddim = ddim_timesteps(cfg.diffusion_steps, cfg.ddim_steps)

    def loss(self, x0: torch.Tensor, cond: torch.Tensor, *, generator: torch.Generator | None = None) -> torch.Tensor:
        """MSE between predicted and true noise at a random timestep (condition dropout only in training mode).

        Timesteps, noise and dropout are drawn on the CPU from ``generator`` (seed it for reproducible draws).
        """
        N = x0.shape[0]
        t = torch.randint(0, self.cfg.diffusion_steps, (N,), generator=generator)
        noise = torch.randn(x0.shape, generator=generator, dtype=torch.float32)
        drop = torch.rand(N, generator=generator) < self.cfg.cond_dropout
        ac = torch.from_numpy(self.alphas_cumprod)[t].float()
        t, noise, drop, ac = (v.to(x0.device) for v in (t, noise, drop, ac))
        x_t = ac.sqrt()[:, None, None] * x0 + (1 - ac).sqrt()[:, None, None] * noise
        pred = self.net(x_t, t, cond[:, None], drop if self.training and self.cfg.cond_dropout > 0 else None)
        return ((pred - noise) ** 2).mean()

    @torch.no_grad()
    def sample(self, cond: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """DDIM (eta 0, no clipping of x0) from ``noise`` (N, T, 7), guided by ``cfg_scale`` against ``uncondition``."""
        N, s = cond.shape[0], self.cfg.cfg_scale
        z = cond[:, None]
        if s > 1:
            z = torch.cat([z, self.net.z_embedder.uncondition.expand(N, 1, -1)])
        x = noise
        ac = self.alphas_cumprod[self.ddim]
        for i in reversed(range(len(self.ddim))):
            t = torch.full((z.shape[0],), self.ddim[i], device=x.device, dtype=torch.long)
            if s > 1:
                cond_eps, uncond_eps = self.net(torch.cat([x, x]), t, z).chunk(2)
                eps = uncond_eps + s * (cond_eps - uncond_eps)
            else:
                eps = self.net(x, t, z)
            a, a_prev = float(ac[i]), float(ac[i - 1]) if i > 0 else 1.0
            x0 = math.sqrt(1 / a) * x - math.sqrt(1 / a - 1) * eps
            eps = (math.sqrt(1 / a) * x - x0) / math.sqrt(1 / a - 1)
            x = x0 * math.sqrt(a_prev) + math.sqrt(1 - a_prev) * eps
        return x


class CogactPolicy(PrismaticVLM):
    """The whole CogACT policy: VLM + ``action_model``."""

    def __init__(self, cfg: CogactConfig):
        super().__init__(cfg)
        self.action_model = ActionModel(cfg.dit, cfg.llm.hidden_size, cfg.action_dim, cfg.action_horizon)


def row_seeds(batch: Mapping[str, torch.Tensor], seed: int) -> list[int]:
    """Per-row sampling seeds: xxh3-64 of ``seed`` and each ``inputs/*`` array's row bytes (sorted by name)."""
    keys = sorted(k for k in batch if k.startswith("inputs/"))
    arrays = [np.ascontiguousarray(batch[k].detach().cpu().numpy()) for k in keys]
    out = []
    for i in range(arrays[0].shape[0]):
        h = xxhash.xxh3_64(int(seed).to_bytes(8, "little", signed=True))
        for k, a in zip(keys, arrays, strict=True):
            h.update(k.encode())
            h.update(np.ascontiguousarray(a[i]).view(np.uint8))
        out.append(h.intdigest() & (2**63 - 1))
    return out


TINY_COGACT = CogactConfig(
    seed=1,
    image_size=32,
    vision=dinosiglip_towers((32, 2, 2), (48, 2, 2), 8),
    llm=TINY_LLM,
    max_prompt_tokens=40,
    dit=DitConfig(depth=2, hidden_size=32, num_heads=2),
)
#: The demo's CogACT teacher before training: tiny-cogact with a 6-block backbone (prunable; trained on the toy task).
TOY_COGACT = TINY_COGACT.model_copy(update={"llm": TOY_LLM})
COGACT_7B = CogactConfig(
    dtype="bfloat16",
    image_size=224,
    vision=dinosiglip_towers((1024, 24, 16), (1152, 27, 16), 14),
    llm=LLAMA2_7B.model_copy(update={"vocab_size": 32064}),
    max_prompt_tokens=64,
    dit=dit_config("B"),
)


class CogactTeacher(PrismaticTeacher):
    """CogACT: ``teacher/hidden`` (D,) bf16 cognition feature, ``teacher/actions`` (16, 7) sampled by the DiT."""

    family: ClassVar[str] = "cogact"
    config_cls = CogactConfig
    cameras = ("primary",)
    causal = True
    suffix_description = "space token and </s> (the cognition token), always appended"
    presets: ClassVar[dict[str, tuple[PrismaticConfig, bool]]] = {
        "tiny-cogact": (TINY_COGACT, True),
        "toy-cogact": (TOY_COGACT, True),
        "cogact-7b": (COGACT_7B, False),
    }
    config: CogactConfig

    def _arrays(self) -> list[ArraySpec]:
        c = self.config
        return super()._arrays() + [
            ArraySpec(
                name="teacher/hidden",
                dtype="bfloat16",
                row_shape=(c.llm.hidden_size,),
                chunk_rows=16,
                description="cognition feature: last-layer hidden state at the appended </s>",
            ),
            ArraySpec(
                name="teacher/actions",
                dtype="float32",
                row_shape=(c.action_horizon, c.action_dim),
                chunk_rows=16,
                description="DDIM-sampled normalized action chunk (seeded per row), clipped to [-1, 1]",
            ),
        ]

    def _prompt_suffix(self, ids: list[int]) -> list[int]:
        return [*ids, self.space, self.eos]

    def _new_model(self) -> nn.Module:
        return CogactPolicy(self.config)

    def _cast(self, model: nn.Module) -> nn.Module:
        model.to(getattr(torch, self.config.dtype))
        model.action_model.float()
        return model

    def llm_inputs(self, batch: Mapping[str, torch.Tensor]) -> LlmInputs:
        """BOS, patches, the rest of the prompt (ending space, </s>), pads; target = the last real position."""
        m = self.model
        ids, mask = batch["inputs/token_ids"].long(), batch["inputs/attention_mask"].bool()
        B = ids.shape[0]
        emb = m.embed(ids)
        patches = m.image_tokens([batch["inputs/image_primary"]]).to(emb.dtype)
        P = patches.shape[1]
        embeds = torch.cat([emb[:, :1], patches, emb[:, 1:]], 1)
        valid = torch.cat([mask[:, :1], mask.new_ones(B, P), mask[:, 1:]], 1)
        token_ids = torch.cat([ids[:, :1], ids.new_full((B, P), -1), ids[:, 1:]], 1)
        targets = mask.sum(1, keepdim=True) - 1 + P  # text index n - 1 sits at position n - 1 + P
        return LlmInputs(embeds=embeds, valid=valid, token_ids=token_ids, targets=targets)

    def cognition(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, D) cognition features (with gradients when called outside inference mode)."""
        full, seq = self.hidden_states(batch)
        return full.gather(1, seq.targets[..., None].expand(-1, -1, full.shape[-1]))[:, 0]

    def initial_noise(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """(B, 16, 7) float32 DDIM start noise, one seeded generator per row (see :func:`row_seeds`)."""
        shape = (self.config.action_horizon, self.config.action_dim)
        return torch.stack([torch.randn(shape, generator=torch.Generator().manual_seed(s), dtype=torch.float32)
                            for s in row_seeds(batch, self.config.seed)])

    @torch.no_grad()
    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Cognition feature (bf16) and guided DDIM actions (float32, clipped to [-1, 1]) per row."""
        noise = self.initial_noise(batch)
        cog = self.cognition(batch)
        actions = self.sample_actions(cog, noise)
        return {"teacher/hidden": cog.to(torch.bfloat16).cpu(), "teacher/actions": actions.float().cpu()}

    def loss(
        self, batch: Mapping[str, torch.Tensor], *, generator: torch.Generator | None = None, repeats: int = 1
    ) -> torch.Tensor:
        """CogACT's training loss on ``targets/actions``; ``repeats`` draws per row (upstream's
        repeated_diffusion_steps)."""
        cog = self.cognition(batch).float()
        x0 = batch["targets/actions"].to(cog.device).float()
        return self.model.action_model.loss(x0.repeat(repeats, 1, 1), cog.repeat(repeats, 1), generator=generator)

    def sample_actions(self, cognition: torch.Tensor, noise: torch.Tensor, *, clip: bool = True) -> torch.Tensor:
        """The DiT's guided DDIM samples from given (B, D) cognition features and (B, 16, 7) noise."""
        x = self.model.action_model.sample(cognition.float().to(self.device), noise.to(self.device))
        return x.clamp(-1.0, 1.0) if clip else x

