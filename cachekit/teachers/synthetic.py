"""Synthetic teachers: deterministic stand-ins at the real OFT and CogACT shapes.

``synthetic-oft``: two cameras + proprio in, (56, 4096) bf16 hidden states and an (8, 7) action chunk
out. ``synthetic-cogact``: one camera in, a (4096,) cognition vector and a (16, 7) chunk out. Both
are fixed functions of the row's prepared inputs (seeded random projections computed in float64,
so a row's output never depends on which batch it was in), fast enough that a build measures the
data path rather than a model. They exist to exercise the whole cache machinery before -- and
beside -- the real transformer teachers.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import xxhash
from PIL import Image

from ..errors import TeacherError
from ..fingerprint import digest_json
from ..schemas import ArraySpec, CodecSpec, TeacherProvenance
from .base import ActionNormalizer, SourceRow, Teacher, TeacherSpec

__all__ = ["SyntheticTeacher", "prompt_for"]

#: Camera frames: the build measures the codec on the first shard (cachekit.codecs.choose_codec).
_FRAME_CODEC = CodecSpec(name="auto")


def prompt_for(instruction: str) -> str:
    """OpenVLA's prompt for an instruction (lower-cased, as upstream)."""
    return f"In: What action should the robot take to {instruction.strip().lower()}?\nOut:"


def _word_tokens(text: str, vocab: int) -> list[int]:
    """A deterministic word-level tokenizer for the synthetic teachers: BOS=1, ids >= 3."""
    return [1] + [3 + xxhash.xxh32_intdigest(w.encode()) % (vocab - 3) for w in re.findall(r"\w+|[^\w\s]", text)]


class SyntheticTeacher(Teacher):
    """A seeded, row-wise deterministic teacher at real shapes. ``family``: 'oft' or 'cogact'."""

    def __init__(
        self,
        family: str,
        *,
        seed: int = 0,
        hidden_dim: int = 4096,
        image_size: int = 224,
        max_tokens: int = 64,
        vocab: int = 32000,
    ):
        if family not in ("oft", "cogact"):
            raise TeacherError(f"synthetic teacher family must be 'oft' or 'cogact', not {family!r}")
        if image_size % 4:
            raise TeacherError(
                f"synthetic teacher image_size must be a multiple of 4 (4x4 pooled features), got {image_size}"
            )
        self.family, self.seed, self.hidden_dim = family, seed, hidden_dim
        self.image_size, self.max_tokens, self.vocab = image_size, max_tokens, vocab
        oft = family == "oft"
        horizon = 8 if oft else 16
        self.cameras = ("primary", "wrist") if oft else ("primary",)
        self.positions = 56 if oft else 1  # hidden-state rows per sample
        S = image_size
        arrays = [
            ArraySpec(
                name=f"inputs/image_{c}",
                dtype="uint8",
                row_shape=(S, S, 3),
                chunk_rows=16,
                codec=_FRAME_CODEC,
                description=f"{c} camera, resized to {S}x{S}, uint8 as the teacher saw it",
            )
            for c in self.cameras
        ]
        arrays += [
            ArraySpec(
                name="inputs/token_ids",
                dtype="int32",
                row_shape=(max_tokens,),
                chunk_rows=16,
                description="prompt token ids, right-padded with 0",
            ),
            ArraySpec(
                name="inputs/attention_mask",
                dtype="bool",
                row_shape=(max_tokens,),
                chunk_rows=16,
                description="True for real prompt tokens",
            ),
        ]
        if oft:
            arrays.append(
                ArraySpec(
                    name="inputs/proprio",
                    dtype="float32",
                    row_shape=(8,),
                    chunk_rows=16,
                    description="observation.state",
                )
            )
        hidden_shape = (56, hidden_dim) if oft else (hidden_dim,)
        arrays += [
            ArraySpec(
                name="targets/actions",
                dtype="float32",
                row_shape=(horizon, 7),
                chunk_rows=16,
                description="ground-truth action chunk, normalized (bounds_q99)",
            ),
            ArraySpec(
                name="targets/action_is_pad",
                dtype="bool",
                row_shape=(horizon,),
                chunk_rows=16,
                description="True past the episode's end",
            ),
            ArraySpec(
                name="teacher/hidden",
                dtype="bfloat16",
                row_shape=hidden_shape,
                chunk_rows=16,
                description="last-layer hidden states at the action positions" if oft else "cognition feature",
            ),
            ArraySpec(
                name="teacher/actions",
                dtype="float32",
                row_shape=(horizon, 7),
                chunk_rows=16,
                description="the teacher's predicted (normalized) actions",
            ),
        ]
        self.spec = TeacherSpec(family=f"synthetic-{family}", cameras=self.cameras, needs_state=oft, state_dim=8,
                                action_horizon=horizon, action_dim=7, arrays=tuple(arrays))
        self.normalizer: ActionNormalizer | None = None
        self._weights: dict[str, torch.Tensor] | None = None

    # -- config -----------------------------------------------------------------------------------

    def config(self) -> dict[str, Any]:
        """The teacher's configuration (what its outputs depend on besides the inputs)."""
        return {"family": self.family, "seed": self.seed, "hidden_dim": self.hidden_dim, "image_size": self.image_size,
                "max_tokens": self.max_tokens, "vocab": self.vocab}

    def provenance(self) -> TeacherProvenance:
        """Name, family and digests; the 'weights' of a synthetic teacher are its seed and config."""
        cfg = self.config()
        return TeacherProvenance(
            name=self.spec.family,
            family=self.spec.family,
            weights_digest=digest_json({"seed": self.seed, **cfg}),
            config=cfg,
            config_digest=digest_json(cfg),
        )

    def bind(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Take q01/q99 of ``action`` from lerobot's stats (min/max when quantiles are absent)."""
        s = stats.get("action") or {}
        lo, hi = s.get("q01", s.get("min")), s.get("q99", s.get("max"))
        if lo is None or hi is None:
            raise TeacherError("dataset stats have no q01/q99 (or min/max) for 'action': cannot normalize actions")
        lo, hi = np.asarray(lo, np.float32).reshape(-1), np.asarray(hi, np.float32).reshape(-1)
        if lo.size != self.spec.action_dim:
            raise TeacherError(
                f"dataset actions have {lo.size} dimensions, teacher {self.spec.family} expects {self.spec.action_dim}"
            )
        kind = "bounds_q99" if "q01" in s and "q99" in s else "bounds_min_max"  # say which bounds these really are
        self.normalizer = ActionNormalizer(
            tuple(map(float, lo)), tuple(map(float, hi)), mask=tuple([True] * 6 + [False]), kind=kind
        )

    def preprocessing_config(self) -> dict[str, Any]:
        """Resize, prompt and tokenization settings plus the action normalization."""
        if self.normalizer is None:
            raise TeacherError("teacher is not bound to dataset stats yet (call bind)")
        return {"image_size": self.image_size, "resize": "PIL bilinear", "prompt": prompt_for("{instruction}"),
                "tokenizer": "synthetic word hash", "max_tokens": self.max_tokens, "actions": self.normalizer.config()}

    # -- prepare ------------------------------------------------------------------------------------

    def prepare(self, row: SourceRow) -> dict[str, np.ndarray]:
        """Resize frames, tokenize the prompt, normalize the action chunk."""
        if self.normalizer is None:
            raise TeacherError("teacher is not bound to dataset stats yet (call bind)")
        out: dict[str, np.ndarray] = {}
        S = self.image_size
        for cam in self.cameras:
            img = row.images[cam]
            if img.shape[:2] != (S, S):
                img = np.asarray(Image.fromarray(img).resize((S, S), Image.Resampling.BILINEAR))
            out[f"inputs/image_{cam}"] = np.ascontiguousarray(img, dtype=np.uint8)
        ids = _word_tokens(prompt_for(row.task), self.vocab)
        if len(ids) > self.max_tokens:
            raise TeacherError(
                f"prompt of episode {row.episode_index} has {len(ids)} tokens, more than max_tokens={self.max_tokens}: "
                f"{row.task!r}"
            )
        tok = np.zeros(self.max_tokens, np.int32)
        tok[: len(ids)] = ids
        out["inputs/token_ids"] = tok
        out["inputs/attention_mask"] = tok != 0
        if self.family == "oft":
            out["inputs/proprio"] = np.asarray(row.state, np.float32).reshape(8)
        out["targets/actions"] = self.normalizer(np.asarray(row.actions, np.float32))
        out["targets/action_is_pad"] = np.asarray(row.action_is_pad, bool)
        return out

    def check_tasks(self, tasks: list[str]) -> None:
        """Every prompt must fit ``max_tokens``."""
        long = [(t, n) for t in tasks if (n := len(_word_tokens(prompt_for(t), self.vocab))) > self.max_tokens]
        if long:
            t, n = long[0]
            raise TeacherError(f"{len(long)} task prompt(s) exceed the teacher's context of {self.max_tokens} tokens, "
                               f"e.g. {n} tokens: {t[:60]!r}")

    # -- forward ------------------------------------------------------------------------------------

    def _w(self) -> dict[str, torch.Tensor]:
        if self._weights is None:
            g = torch.Generator().manual_seed(self.seed)
            k = 48 * len(self.cameras) + 32 + (8 if self.family == "oft" else 0)
            r = 16
            T = self.spec.action_horizon
            self._weights = {
                "embed": torch.randn(self.vocab, 32, generator=g, dtype=torch.float64) / 32**0.5,
                "U": torch.randn(k, self.positions * r, generator=g, dtype=torch.float64) / k**0.5,
                "V": torch.randn(r, self.hidden_dim, generator=g, dtype=torch.float64) / r**0.5,
                "A": torch.randn(k, T * 7, generator=g, dtype=torch.float64) / k**0.5,
            }
        return self._weights

    @torch.no_grad()
    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Hidden states and predicted actions as fixed functions of each row's inputs."""
        w = self._w()
        feats = []
        for cam in self.cameras:
            img = batch[f"inputs/image_{cam}"]  # (B, S, S, 3) uint8
            B, S = img.shape[0], img.shape[1]
            # 4x4 average pooling as exact integer sums: cheap, and independent of batch composition
            sums = img.reshape(B, 4, S // 4, 4, S // 4, 3).to(torch.int32).sum(dim=(2, 4), dtype=torch.int64)
            feats.append(sums.to(torch.float64).flatten(1) / (255.0 * (S // 4) ** 2))  # (B, 48)
        mask = batch["inputs/attention_mask"].to(torch.float64)
        emb = w["embed"][batch["inputs/token_ids"].long()] * mask[..., None]
        feats.append(emb.sum(1) / mask.sum(1, keepdim=True).clamp(min=1))
        if self.family == "oft":
            feats.append(batch["inputs/proprio"].to(torch.float64))
        f = torch.cat(feats, 1) - 0.5
        B = f.shape[0]
        z = (f @ w["U"]).reshape(B, self.positions, -1)
        hidden = torch.tanh(z @ w["V"]).to(torch.bfloat16)
        if self.family == "cogact":
            hidden = hidden[:, 0]
        actions = torch.tanh(f @ w["A"]).reshape(B, self.spec.action_horizon, 7).to(torch.float32)
        return {"teacher/hidden": hidden, "teacher/actions": actions}
