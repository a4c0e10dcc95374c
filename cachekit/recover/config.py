"""A recovery run's configuration: the CLI's flags resolved (family defaults filled in) and checked.

``RecoverConfig.resolve(student_family)`` fills what depends on the family (λ: 3 for OFT, 2 for
CogACT, the paper's values; the head: trained for OFT, frozen for CogACT). The resolved config is
written to the run directory as ``config.json``; ``--resume`` compares it field by field with the
new one (:func:`config_differences`) -- only ``steps`` (the run may be extended), ``save_every``,
``merge``, ``progress``, ``resume`` itself, ``out`` (a moved run directory) and ``cache`` (the same
cache at another location: the loader's saved position checks its fingerprint) may change.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from ..errors import ConfigError

__all__ = ["DEFAULT_LAMBDA", "DEFAULT_HEAD", "MAY_CHANGE_ON_RESUME", "RecoverConfig", "config_differences"]

#: λ per family: the paper's recovery settings (OFT 3, CogACT 2).
DEFAULT_LAMBDA = {"oft": 3.0, "cogact": 2.0}
#: Head training per family: OFT's head is trained (upstream trains it), CogACT's pretrained DiT is frozen.
DEFAULT_HEAD = {"oft": "train", "cogact": "freeze"}
#: Fields a resumed run may set differently from the run it continues.
MAY_CHANGE_ON_RESUME = frozenset({"steps", "save_every", "merge", "progress", "resume", "out", "cache"})


class RecoverConfig(BaseModel):
    """Everything that defines a recovery run (the run directory's ``config.json``)."""

    model_config = ConfigDict(extra="forbid")

    cache: str = Field(description="Cache location: a path, fsspec URL or http(s):// URL from cachekit serve.")
    student: str = Field(description="Student checkpoint directory (pruned, or a dense model as its own student).")
    objective: str = Field(description="'sft' (task loss) or 'sft+kd' (plus lambda * MSE(H_S, H_T)).")
    out: str = Field(description="Run directory.")
    steps: int = Field(description="Optimizer steps in total (a resumed run may extend it).")
    lam: float | None = Field(None, description="KD weight after the ramp; None: the family default.")
    ramp_steps: int = Field(0, description="Steps of the linear ramp of lambda from 0.")
    batch_size: int = Field(8, description="Rows per step per rank (OpenVLA-OFT's per-GPU batch is 8).")
    lr: float = Field(5e-4, description="AdamW learning rate (upstream OFT's LoRA rate).")
    lr_decay_step: int | None = Field(
        None, description="Step after which the rate drops 10x (upstream OFT: 100k); None: constant."
    )
    weight_decay: float = Field(0.01, description="AdamW weight decay (torch's default, as upstream OFT).")
    lora_rank: int = Field(32, description="LoRA rank (paper: 32).")
    lora_alpha: int = Field(16, description="LoRA alpha (paper: 16).")
    full_finetune: bool = Field(False, description="Train every weight instead of LoRA adapters.")
    head: Literal["train", "freeze"] | None = Field(
        None, description="Train or freeze the action head; None: the family default."
    )
    seed: int = Field(0, description="Seed of the data order, the LoRA init and CogACT's per-row diffusion draws.")
    num_workers: int = Field(0, description="CacheLoader worker processes per rank.")
    cpu_threads: int = Field(
        1,
        description="torch intra-op threads when training on the CPU (1: as the build; on shared cores "
        "more threads can be slower (docs/performance.md), and a resume is bitwise only with the same count).",
    )
    save_every: int = Field(0, description="Checkpoint every N steps (0: only at the end).")
    merge: bool = Field(False, description="Merge LoRA into the final student's weights.")
    progress: bool = Field(True, description="Show a progress bar (rank 0).")
    resume: bool = Field(False, description="Continue the run in out from its last checkpoint.")
    world_size: int = Field(1, description="Ranks (set from torch.distributed).")
    family: str | None = Field(None, description="The student's family (resolved).")

    def problems(self) -> list[str]:
        """Every invalid value, in the user's words."""
        out = []
        if self.steps <= 0:
            out.append(f"--steps must be > 0, got {self.steps}")
        if self.lam is not None and not self.lam >= 0:
            out.append(f"--lambda must be >= 0, got {self.lam}")
        if self.ramp_steps < 0:
            out.append(f"--ramp-steps must be >= 0, got {self.ramp_steps}")
        if self.batch_size <= 0:
            out.append(f"--batch-size must be > 0, got {self.batch_size}")
        if not self.lr > 0:
            out.append(f"--lr must be > 0, got {self.lr}")
        if self.lora_rank <= 0 or self.lora_alpha <= 0:
            out.append(f"--lora-rank and --lora-alpha must be > 0, got {self.lora_rank} and {self.lora_alpha}")
        if self.cpu_threads <= 0:
            out.append(f"--cpu-threads must be > 0, got {self.cpu_threads}")
        if self.num_workers < 0 or self.save_every < 0:
            out.append("--num-workers and --save-every must be >= 0")
        if self.lr_decay_step is not None and self.lr_decay_step <= 0:
            out.append(f"--lr-decay-step must be > 0, got {self.lr_decay_step}")
        if self.objective == "sft" and self.lam not in (None, 0):
            out.append(f"--lambda {self.lam} with --objective sft: the KD term needs --objective sft+kd")
        return out

    def check(self) -> None:
        """Raise one ConfigError listing every problem."""
        if p := self.problems():
            raise ConfigError(p)

    def resolve(self, family: str) -> RecoverConfig:
        """The config with the family's defaults filled in (λ, head)."""
        lam = 0.0 if self.objective == "sft" else (DEFAULT_LAMBDA.get(family, 0.0) if self.lam is None else self.lam)
        head = self.head or DEFAULT_HEAD.get(family, "train")
        return self.model_copy(update={"lam": lam, "head": head, "family": family})


def config_differences(saved: dict[str, Any], new: RecoverConfig) -> list[str]:
    """Fields (other than :data:`MAY_CHANGE_ON_RESUME`) whose values differ, as ``name: saved -> new``."""
    cur = new.model_dump(mode="json")
    return [f"{k}: {saved.get(k)!r} -> {cur.get(k)!r}" for k in sorted(set(saved) | set(cur))
            if k not in MAY_CHANGE_ON_RESUME and saved.get(k) != cur.get(k)]
