"""Shared parts of the Prismatic-VLM teachers (OpenVLA-OFT and CogACT).

A Prismatic VLM is a fused vision backbone (DINOv2 + SigLIP ViTs from timm; features of each
tower's second-to-last block, concatenated per patch) -> a fused GELU-MLP projector (fc1/fc2/fc3)
-> patch tokens spliced into a Llama-2 backbone (transformers' ``LlamaForCausalLM``) after BOS.
This module holds those parts and everything the two families share around them:

- configs: pydantic models in :mod:`cachekit.teachers.configs` (re-exported here);
- tokenizer handling (any ``tokenizer.json`` tokenizer; the tiny presets build a word-level one
  offline with :func:`build_word_tokenizer`), prompt checks (:meth:`PrismaticTeacher.check_tasks`);
- ``prepare``: resize / centre crop to uint8 frames, tokenize and pad, BOUNDS_Q99 action targets;
- ``collate``: each camera -> ``(B, 3 * towers, S, S)`` float, normalized with each tower's mean/std
  (the 6-channel ``pixel_values`` layout of OpenVLA's HF port);
- weights: seeded random init for presets, lazy load on first use; checkpoints are HF-style
  directories (``config.json`` + ``model.safetensors`` + tokenizer files) written by
  :mod:`cachekit.teachers.checkpoint` and read by :mod:`cachekit.teachers.families`; the weights
  digest is xxh3-128 over the safetensors bytes.

Attention goes through an explicit 4-D additive mask (:func:`attention_bias`), which transformers
takes as it is (:func:`cachekit.compat.llama_hidden_states` checks that), so one code path gives
OFT's bidirectional attention and CogACT's causal attention, both with pad keys masked.

transformers and timm are imported lazily (importing them costs seconds; listing teachers should not).
"""

from __future__ import annotations

import math
from abc import abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import xxhash
from PIL import Image
from torch import nn

from ..compat import llama_hidden_states, rebuild_rotary
from ..errors import TeacherError
from ..fingerprint import digest_json
from ..schemas import ArraySpec, CodecSpec, TeacherProvenance
from ..tasks import TASKS
from .base import ActionNormalizer, SourceRow, Teacher, TeacherSpec
from .checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    apply_adapter,
    checkpoint_digest,
    file_digest,
    save_teacher,
    state_dict_bytes,
)
from .configs import (
    DINO_MEAN,
    DINO_STD,
    LLAMA2_7B,
    SIGLIP_MEAN,
    SIGLIP_STD,
    TINY_LLM,
    TOY_LLM,
    LlmConfig,
    PrismaticConfig,
    VisionTowerConfig,
    dinosiglip_towers,
)
from .statistics import CheckpointStatistics
from .synthetic import prompt_for
from .widths import LayerWidth, shrink_blocks

__all__ = ["CONFIG_FILE", "DINO_MEAN", "DINO_STD", "FusedMLPProjector", "FusedVisionBackbone", "LLAMA2_7B",
           "LayerWidth", "LlmConfig", "LlmInputs", "PrismaticConfig", "PrismaticTeacher", "PrismaticVLM", "SIGLIP_MEAN",
           "SIGLIP_STD", "SPACE_TOKEN", "TINY_LLM", "TOY_LLM", "TINY_WORDS", "VisionTowerConfig", "WEIGHTS_FILE",
           "attention_bias", "build_word_tokenizer", "dinosiglip_towers", "file_digest", "save_teacher",
           "state_dict_bytes"]

#: SentencePiece's lone-space piece (id 29871 in Llama-2): OpenVLA appends it after "Out:".
SPACE_TOKEN = "\u2581"
#: Camera frames: the build measures the codec on the first shard (cachekit.codecs.choose_codec).
_FRAME_CODEC = CodecSpec(name="auto")
#: Words of the presets' offline tokenizer: the prompt template, the toy tasks, common LIBERO words.
TINY_WORDS = tuple(dict.fromkeys(
    "In : What action should the robot take to ? Out <act>".split() + " ".join(TASKS).split()
    + ("pick up put place it on in into the a and of top bottom left right front back open close turn push drawer "
       "cabinet bowl plate mug basket stove microwave black white red wooden ketchup butter cream cheese soup sauce "
       "bottle book caddy box tray rack middle both . ,").split()))


def _vit(t: VisionTowerConfig, image_size: int) -> nn.Module:
    from timm.models.vision_transformer import VisionTransformer

    return VisionTransformer(img_size=image_size, patch_size=t.patch_size, embed_dim=t.embed_dim, depth=t.depth,
                             num_heads=t.num_heads, mlp_ratio=t.mlp_ratio, class_token=t.class_token,
                             no_embed_class=t.no_embed_class, reg_tokens=t.reg_tokens, init_values=t.init_values,
                             global_pool=t.global_pool, num_classes=0)


class FusedVisionBackbone(nn.Module):
    """DINOv2 + SigLIP: each tower's second-to-last block output (prefix tokens dropped), concatenated per patch."""

    def __init__(self, cfg: PrismaticConfig):
        super().__init__()
        self.featurizers = nn.ModuleDict({t.name: _vit(t, cfg.image_size) for t in cfg.vision})

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        """(B, 3 * towers, S, S) normalized -> (B, patches, vision_dim)."""
        feats = []
        vit: Any  # a timm VisionTransformer (a ModuleDict gives it back as nn.Module)
        for vit, x in zip(self.featurizers.values(), pixels.split(3, dim=1), strict=True):
            (f,) = vit.forward_intermediates(x, indices=[len(vit.blocks) - 2], norm=False, output_fmt="NLC",
                                             intermediates_only=True, stop_early=True)
            feats.append(f)
        return torch.cat(feats, dim=-1)


class FusedMLPProjector(nn.Module):
    """Prismatic's ``fused-gelu-mlp``: vision_dim -> 4 vision_dim -> D -> D (2176 -> 8704 -> 4096 -> 4096)."""

    def __init__(self, vision_dim: int, llm_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(vision_dim, 4 * vision_dim)
        self.fc2 = nn.Linear(4 * vision_dim, llm_dim)
        self.fc3 = nn.Linear(llm_dim, llm_dim)
        self.act = nn.GELU()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc3(self.act(self.fc2(self.act(self.fc1(x)))))


class PrismaticVLM(nn.Module):
    """Vision backbone, projector and Llama backbone; the families add their heads."""

    def __init__(self, cfg: PrismaticConfig):
        super().__init__()
        from transformers import LlamaForCausalLM

        self.vision_backbone = FusedVisionBackbone(cfg)
        self.projector = FusedMLPProjector(cfg.vision_dim, cfg.llm.hidden_size)
        self.language_model = LlamaForCausalLM(cfg.llm.llama())
        if cfg.llm.layers is not None:
            shrink_blocks(self.language_model, cfg.llm)

    def image_tokens(self, images: Sequence[torch.Tensor]) -> torch.Tensor:
        """Projected patch tokens of each image, image after image: (B, len(images) * patches, D)."""
        return torch.cat([self.projector(self.vision_backbone(x)) for x in images], dim=1)

    def embed(self, ids: torch.Tensor) -> torch.Tensor:
        """Token embeddings (B, L) -> (B, L, D)."""
        return self.language_model.get_input_embeddings()(ids)

    def last_hidden(self, embeds: torch.Tensor, valid: torch.Tensor, *, causal: bool) -> torch.Tensor:
        """Last-layer hidden states (after the final RMSNorm, as ``hidden_states[-1]``) of the whole sequence."""
        bias = attention_bias(valid, causal=causal, dtype=embeds.dtype)
        return llama_hidden_states(self.language_model.model, embeds, bias)


def attention_bias(valid: torch.Tensor, *, causal: bool, dtype: torch.dtype) -> torch.Tensor:
    """(B, L) key validity -> (B, 1, L, L) additive mask: pad keys masked, and future keys too when ``causal``.

    Every query keeps at least position 0 (BOS), so no softmax row is empty.
    """
    L = valid.shape[1]
    allowed = valid[:, None, None, :].expand(-1, 1, L, -1)
    if causal:
        allowed = allowed & torch.ones(L, L, dtype=torch.bool, device=valid.device).tril()
    return torch.zeros(allowed.shape, dtype=dtype, device=valid.device).masked_fill(~allowed, torch.finfo(dtype).min)


@dataclass
class LlmInputs:
    """The sequence a family feeds the LLM, and where its cached hidden states are taken."""

    #: (B, L, D) input embeddings (patches and proprio spliced in, placeholders zeroed).
    embeds: torch.Tensor
    #: (B, L) True for real tokens (pad keys are masked).
    valid: torch.Tensor
    #: (B, L) token id per position; -1 at image patches, -2 at the proprio token.
    token_ids: torch.Tensor
    #: (B, K) positions whose last-layer hidden states are cached.
    targets: torch.Tensor


# -- tokenizer -----------------------------------------------------------------------------------


def build_word_tokenizer(words: Sequence[str]) -> Any:
    """An offline word-level tokenizer: ``<unk>`` 0, ``<s>`` 1, ``</s>`` 2, ``<pad>`` 3, ``▁`` 4, then ``words``.

    Splits on whitespace and punctuation (``\\w+|[^\\w\\s]+``), case-sensitive, unknown words -> ``<unk>``;
    adds ``<s>`` in front like Llama's tokenizer.
    """
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab: dict[str, int] = {}
    for w in ("<unk>", "<s>", "</s>", "<pad>", SPACE_TOKEN, *words):
        vocab.setdefault(w, len(vocab))
    tok = Tokenizer(models.WordLevel(vocab=vocab, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<s> $A", special_tokens=[("<s>", 1)])
    return PreTrainedTokenizerFast(
        tokenizer_object=tok, bos_token="<s>", eos_token="</s>", unk_token="<unk>", pad_token="<pad>"
    )


# -- the teacher ---------------------------------------------------------------------------------


def _bounds(
    stats: Mapping[str, Mapping[str, Any]], keys: Sequence[str], what: str, dim: int
) -> tuple[tuple[float, ...], tuple[float, ...], str]:
    """q01/q99 (min/max when quantiles are absent) of the first of ``keys`` present in lerobot's stats, and
    which they are (``bounds_q99`` or ``bounds_min_max``)."""
    s = next((stats[k] for k in keys if k in stats), {})
    kind = "bounds_q99" if "q01" in s and "q99" in s else "bounds_min_max"
    lo, hi = s.get("q01", s.get("min")), s.get("q99", s.get("max"))
    if lo is None or hi is None:
        raise TeacherError(
            f"dataset stats have no q01/q99 (or min/max) for {what} (looked for {', '.join(keys)}): cannot normalize it"
        )
    lo, hi = np.asarray(lo, np.float64).reshape(-1), np.asarray(hi, np.float64).reshape(-1)
    if lo.size != dim or hi.size != dim:
        raise TeacherError(f"dataset {what} has {lo.size} dimensions, the teacher expects {dim}")
    return tuple(map(float, lo)), tuple(map(float, hi)), kind


class PrismaticTeacher(Teacher):
    """Shared adapter logic; :class:`~cachekit.teachers.oft.OftTeacher` and ``CogactTeacher`` add their layouts.

    Picklable and small: the tokenizer and config travel to DataLoader workers, the model never does
    (it is built or loaded on first use, in the process that calls ``forward``).
    """

    family: ClassVar[str]
    config_cls: ClassVar[type[PrismaticConfig]]
    cameras: ClassVar[tuple[str, ...]]
    needs_state: ClassVar[bool] = False
    #: Bidirectional (OFT) or causal (CogACT) attention over the non-pad tokens.
    causal: ClassVar[bool]
    #: What the family appends to the tokenized prompt (recorded in the preprocessing config).
    suffix_description: ClassVar[str]
    #: Named presets of the family -> (config, may be materialized with random weights).
    presets: ClassVar[dict[str, tuple[PrismaticConfig, bool]]] = {}

    def __init__(self, config: PrismaticConfig, *, name: str, tokenizer: Any, checkpoint: str | Path | None = None,
                 device: str | torch.device | None = None, materialize: bool = True):
        if not isinstance(config, self.config_cls):
            raise TeacherError(f"{type(self).__name__} needs a {self.config_cls.__name__}, got {type(config).__name__}")
        self.config, self.name, self.tokenizer = config, name, tokenizer
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        if device is None:  # the current GPU (a torchrun rank's own, see cachekit.build), else the CPU
            device = torch.device("cuda", torch.cuda.current_device()) if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.materialize = materialize
        self.normalizer: ActionNormalizer | None = None
        #: The checkpoint's own normalization statistics (``dataset_statistics.json``), chosen by ``unnorm_key``.
        self.statistics: CheckpointStatistics | None = None
        self._model: nn.Module | None = None
        self._weights_digest: str | None = None
        self.bos, self.eos, self.pad = tokenizer.bos_token_id, tokenizer.eos_token_id, tokenizer.pad_token_id
        self.space = tokenizer.convert_tokens_to_ids(SPACE_TOKEN)
        problems = [f"no {t} token" for t, i in (("bos", self.bos), ("eos", self.eos), ("pad", self.pad)) if i is None]
        if self.space is None or self.space == tokenizer.unk_token_id:
            problems.append(f"no {SPACE_TOKEN!r} (space) token")
        if len(tokenizer) > config.llm.vocab_size:
            problems.append(f"{len(tokenizer)} tokens but llm.vocab_size is {config.llm.vocab_size}")
        if problems:
            raise TeacherError(f"teacher {name}: unusable tokenizer: {'; '.join(problems)}")
        self.spec = TeacherSpec(family=self.family, cameras=self.cameras, needs_state=self.needs_state, state_dim=8,
                                action_horizon=config.action_horizon, action_dim=config.action_dim,
                                arrays=tuple(self._arrays()))

    @classmethod
    def preset(cls, name: str, *, device: str | torch.device | None = None) -> PrismaticTeacher:
        """A named preset with seeded random weights (``tiny-*``) or a planning-only real-size config (``*-7b``)."""
        if name not in cls.presets:
            raise TeacherError(f"unknown {cls.family} preset {name!r} (presets: {', '.join(cls.presets)})")
        cfg, materialize = cls.presets[name]
        return cls(cfg, name=name, tokenizer=cls.preset_tokenizer(cfg), device=device, materialize=materialize)

    @classmethod
    def preset_tokenizer(cls, config: PrismaticConfig) -> Any:
        """No Llama tokenizer exists offline: presets (the 7B planning ones too) use the word-level one."""
        return build_word_tokenizer(TINY_WORDS)

    def __getstate__(self) -> dict[str, Any]:  # workers get config and tokenizer, never the weights
        state = dict(self.__dict__)
        state["_model"] = None
        return state

    # -- family hooks ------------------------------------------------------------------------------

    def _arrays(self) -> list[ArraySpec]:
        S, T, c = self.config.image_size, self.config.max_prompt_tokens, self.config
        out = [
            ArraySpec(
                name=f"inputs/image_{cam}",
                dtype="uint8",
                row_shape=(S, S, 3),
                chunk_rows=16,
                codec=_FRAME_CODEC,
                description=f"{cam} camera as the teacher saw it: resized to {S}x{S}"
                + (f", centre crop {c.center_crop_scale} area resized back" if c.center_crop_scale < 1 else ""),
            )
            for cam in self.cameras
        ]
        return out + [
            ArraySpec(
                name="inputs/token_ids",
                dtype="int32",
                row_shape=(T,),
                chunk_rows=16,
                description="prompt token ids, right-padded with pad",
            ),
            ArraySpec(
                name="inputs/attention_mask",
                dtype="bool",
                row_shape=(T,),
                chunk_rows=16,
                description="True for real prompt tokens",
            ),
            ArraySpec(
                name="targets/actions",
                dtype="float32",
                row_shape=(c.action_horizon, c.action_dim),
                chunk_rows=16,
                description="ground-truth action chunk, normalized (bounds_q99; gripper " + c.gripper + ")",
            ),
            ArraySpec(
                name="targets/action_is_pad",
                dtype="bool",
                row_shape=(c.action_horizon,),
                chunk_rows=16,
                description="True past the episode's end",
            ),
        ]

    @abstractmethod
    def _prompt_suffix(self, ids: list[int]) -> list[int]:
        """``ids`` with the family's tokens appended (OFT: the space; CogACT: space and </s>)."""

    @abstractmethod
    def _new_model(self) -> nn.Module:
        """The family's policy module (random init under the caller's RNG / device)."""

    @abstractmethod
    def llm_inputs(self, batch: Mapping[str, torch.Tensor]) -> LlmInputs:
        """The LLM input sequence of a collated batch (on the model's device)."""

    # -- prompts -----------------------------------------------------------------------------------

    def tokenize(self, instruction: str) -> list[int]:
        """Token ids of the prompt for ``instruction``: BOS, the prompt, the family's suffix."""
        ids = list(self.tokenizer(prompt_for(instruction)).input_ids)
        if not ids or ids[0] != self.bos:
            ids = [self.bos, *ids]
        return self._prompt_suffix(ids)

    def check_tasks(self, tasks: Sequence[str]) -> None:
        """Raise one TeacherError naming every task whose prompt exceeds ``max_prompt_tokens`` (call before a build)."""
        T = self.config.max_prompt_tokens
        long = [(t, n) for t in dict.fromkeys(tasks) if (n := len(self.tokenize(t))) > T]
        if long:
            shown = "; ".join(f"{t!r} ({n} tokens)" for t, n in long[:5])
            raise TeacherError(f"teacher {self.name}: {len(long)} task prompt(s) exceed max_prompt_tokens={T}: {shown}")

    # -- Teacher API -------------------------------------------------------------------------------

    def bind(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Action normalization: from the checkpoint's own statistics when it carries them (upstream's rule,
        see :mod:`cachekit.teachers.statistics`), else BOUNDS_Q99 from lerobot's stats (gripper not normalized)."""
        A = self.config.action_dim
        if self.statistics is not None:
            from .statistics import checkpoint_normalizers

            self.normalizer, _ = checkpoint_normalizers(
                self.statistics, action_dim=A, proprio_dim=None, where=self.name
            )
            return
        lo, hi, kind = _bounds(stats, ("action", "actions"), "action", A)
        self.normalizer = ActionNormalizer(lo, hi, mask=tuple([True] * (A - 1) + [False]), kind=kind)

    def _bound(self) -> ActionNormalizer:
        if self.normalizer is None:
            raise TeacherError("teacher is not bound to dataset stats yet (call bind)")
        return self.normalizer

    def preprocessing_config(self) -> dict[str, Any]:
        """Frames, prompt, tokenizer and target settings, resolved (after :meth:`bind`)."""
        c = self.config
        return {"image_size": c.image_size, "resize": f"PIL {c.resize}", "center_crop_scale": c.center_crop_scale,
                "crop_resize": "PIL bilinear, box = centred sqrt(scale) of each side",
                "image_normalization": {t.name: {"mean": list(t.mean), "std": list(t.std)} for t in c.vision},
                "prompt": prompt_for("{instruction}"), "prompt_suffix": self.suffix_description,
                "tokenizer_digest": xxhash.xxh3_128_hexdigest(self.tokenizer.backend_tokenizer.to_str().encode()),
                "max_prompt_tokens": c.max_prompt_tokens, "pad_token_id": self.pad, "gripper": c.gripper,
                "actions": self._bound().config(),
                **({"rotate_180": True} if c.rotate_180 else {}),
                **({"jpeg_round_trip": f"PIL JPEG quality {c.jpeg_quality}"} if c.jpeg_quality else {})}

    def prepare_image(self, img: np.ndarray) -> np.ndarray:
        """uint8 (H, W, 3) -> resized (and centre-cropped, resized back) uint8 (S, S, 3)."""
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise TeacherError(f"frames must be uint8 (H, W, 3), got {img.dtype} {img.shape}")
        S, c = self.config.image_size, self.config
        R = Image.Resampling
        filt = {"lanczos": R.LANCZOS, "bilinear": R.BILINEAR, "bicubic": R.BICUBIC}[c.resize]
        if c.rotate_180:
            img = np.ascontiguousarray(img[::-1, ::-1])
        pil = Image.fromarray(img)
        if c.jpeg_quality:
            import io

            buf = io.BytesIO()
            pil.save(buf, format="JPEG", quality=c.jpeg_quality)
            pil = Image.open(io.BytesIO(buf.getvalue())).convert("RGB")
        pil = pil.resize((S, S), filt)
        if c.center_crop_scale < 1:
            side = math.sqrt(c.center_crop_scale) * S
            lo = (S - side) / 2
            pil = pil.resize((S, S), Image.Resampling.BILINEAR, box=(lo, lo, lo + side, lo + side))
        return np.ascontiguousarray(np.asarray(pil), dtype=np.uint8)

    def gripper_transform(self, actions: np.ndarray) -> np.ndarray:
        """OFT/OpenVLA's RLDS LIBERO transform: raw -1 open / +1 close -> 1 - clip(g, 0, 1) (1 open, 0 closed)."""
        out = np.asarray(actions, np.float32).copy()
        if self.config.gripper == "clip_invert":
            out[..., -1] = 1.0 - np.clip(out[..., -1], 0.0, 1.0)
        return out

    def prepare(self, row: SourceRow) -> dict[str, np.ndarray]:
        """Frames, padded prompt tokens and normalized targets of one row (deterministic, CPU)."""
        norm = self._bound()
        ids = self.tokenize(row.task)
        T = self.config.max_prompt_tokens
        if len(ids) > T:
            raise TeacherError(
                f"prompt of episode {row.episode_index} has {len(ids)} tokens, more than max_prompt_tokens={T}: "
                f"{row.task!r}"
            )
        out: dict[str, np.ndarray] = {}
        for cam in self.cameras:
            if cam not in row.images:
                raise TeacherError(f"teacher {self.name} needs the {cam!r} camera; the row has {sorted(row.images)}")
            out[f"inputs/image_{cam}"] = self.prepare_image(row.images[cam])
        tok = np.full(T, self.pad, np.int32)
        tok[: len(ids)] = ids
        out["inputs/token_ids"] = tok
        out["inputs/attention_mask"] = np.arange(T) < len(ids)
        out.update(self._prepare_extra(row))
        out["targets/actions"] = norm(self.gripper_transform(row.actions))
        out["targets/action_is_pad"] = np.asarray(row.action_is_pad, bool).reshape(self.config.action_horizon)
        return out

    def _prepare_extra(self, row: SourceRow) -> dict[str, np.ndarray]:
        return {}

    def collate(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """uint8 (B, S, S, 3) frames -> (B, 3 * towers, S, S) float32, each tower's channels with its own mean/std."""
        out = dict(batch)
        for cam in self.cameras:
            k = f"inputs/image_{cam}"
            v = batch.get(k)
            if v is not None and v.dtype == torch.uint8:
                x = v.permute(0, 3, 1, 2).float().div_(255.0)
                out[k] = torch.cat(
                    [
                        (x - torch.tensor(t.mean, device=x.device).view(1, 3, 1, 1))
                        / torch.tensor(t.std, device=x.device).view(1, 3, 1, 1)
                        for t in self.config.vision
                    ],
                    dim=1,
                )
        return out

    def _device_batch(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Collated inputs on the model's device, floats in the model's dtype."""
        dtype = getattr(torch, self.config.dtype)
        out = {}
        for k, v in self.collate(batch).items():
            if k.startswith("inputs/"):
                v = v.to(self.device)
                out[k] = v.to(dtype) if v.is_floating_point() else v
        return out

    def hidden_states(self, batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, LlmInputs]:
        """All last-layer hidden states (B, L, D) of prepared (or collated) rows, with the sequence they came from."""
        seq = self.llm_inputs(self._device_batch(batch))
        return self.model.last_hidden(seq.embeds, seq.valid, causal=self.causal), seq

    # -- weights -----------------------------------------------------------------------------------

    @property
    def model(self) -> Any:  # the family's policy: its parts are reached as attributes, which nn.Module types loosely
        """The model, built (presets) or loaded (checkpoints) on first use, in eval mode on ``device``."""
        if self._model is None:
            with torch.inference_mode(False):  # first use is often inside forward: weights must stay normal tensors
                self._model = self._load_model()
        return self._model

    def build_model(self, device: str | torch.device = "cpu") -> nn.Module:
        """A fresh model: seeded random init (same seed -> same weights), or bare shapes on ``"meta"``."""
        device = torch.device(device)
        if device.type == "meta":
            with device:
                return self._new_model()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.config.seed)
            model = self._new_model()
        return self._cast(model).to(device)

    def _cast(self, model: nn.Module) -> nn.Module:
        return model.to(getattr(torch, self.config.dtype))

    def _load_model(self) -> nn.Module:
        if self.checkpoint is None:
            if not self.materialize:
                raise TeacherError(
                    f"{self.name} is a planning preset (build_model(device='meta') for shapes and counts); "
                    "load a checkpoint directory to run a real-size teacher"
                )
            model = self.build_model(self.device)
        else:
            from safetensors.torch import load_file

            with torch.device("meta"):
                model = self._new_model()
            state = load_file(self.checkpoint / WEIGHTS_FILE, device=str(self.device))
            try:
                model.load_state_dict(state, strict=True, assign=True)
            except RuntimeError as e:
                raise TeacherError(
                    f"teacher checkpoint {self.checkpoint}: weights do not fit its config.json "
                    f"({str(e).splitlines()[0]})"
                ) from None
            rebuild_rotary(model, self.device)  # non-persistent RoPE buffers: not in the checkpoint
            apply_adapter(model, self.checkpoint)
        return model.eval()

    def weights_digest(self) -> str:
        """xxh3-128 of the safetensors bytes: streamed from the checkpoint file, or of the preset's init."""
        if self._weights_digest is None:
            if self.checkpoint is not None:
                self._weights_digest = checkpoint_digest(self.checkpoint)
            else:
                if not self.materialize:
                    raise TeacherError(f"{self.name} is a planning preset: it has no weights to digest")
                self._weights_digest = xxhash.xxh3_128_hexdigest(state_dict_bytes(self.model))
        return self._weights_digest

    def provenance(self) -> TeacherProvenance:
        """Name (preset or checkpoint path), family, weights digest and the resolved config."""
        cfg = self.config.model_dump(mode="json")
        return TeacherProvenance(name=self.name, family=self.family, weights_digest=self.weights_digest(), config=cfg,
                                 config_digest=digest_json(cfg))
