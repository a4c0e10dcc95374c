"""Recovery losses: the task loss of each family, the hidden-state distillation term and the λ schedule.

``L = L_task + λ(step) · MSE(H_S, H_T)`` (:class:`RecoveryLoss`), where

- ``L_task`` is the family's own training loss on the cached ground-truth chunk ``targets/actions``:
  OpenVLA-OFT: L1 between the action head's output and the normalized chunk, averaged over every
  step and dimension -- padded steps (past the episode's end, ``targets/action_is_pad``) are **not**
  masked, as upstream ``vla-scripts/finetune.py`` (``torch.nn.L1Loss()(ground_truth_actions,
  predicted_actions)``; its RLDS loader pads by repeating the last action, as lerobot does).
  CogACT: the DiT's noise-prediction MSE (:func:`diffusion_loss`), with each row's timestep, noise
  and condition-dropout draw taken from its own generator, seeded from the run seed, the step and
  the row's cached inputs -- so a row's draws do not depend on its batch, its rank or a resume.
- ``H_S`` are the student's last-layer hidden states at exactly the positions the cache's
  ``teacher/hidden`` came from: the family adapter's ``hidden_states`` / ``llm_inputs().targets``, the
  code path the build ran. ``H_T`` is the cached bfloat16 array; the MSE is computed in float32.
- ``λ(step)`` ramps linearly from 0 to λ over ``ramp_steps`` steps (:func:`lambda_at`); λ = 0 is SFT.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
import xxhash
from torch import nn

from ..errors import ConfigError

if TYPE_CHECKING:
    from ..teachers.cogact import ActionModel

__all__ = ["OBJECTIVES", "RecoveryLoss", "diffusion_loss", "kd_loss", "lambda_at", "l1_action_loss", "step_row_seeds"]

#: Objectives each family can compute. ``sft``: the task loss alone; ``sft+kd``: plus λ · MSE(H_S, H_T).
OBJECTIVES: dict[str, tuple[str, ...]] = {"oft": ("sft", "sft+kd"), "cogact": ("sft", "sft+kd")}


def lambda_at(step: int, lam: float, ramp_steps: int) -> float:
    """λ at 0-based ``step``: ``lam · min(1, step / ramp_steps)`` (``lam`` throughout when ``ramp_steps`` is 0).

    The first step of a ramped run is pure SFT (λ = 0): the student's action head first sees its own
    pruned features before the distillation term pulls them toward the teacher's.
    """
    if lam < 0 or ramp_steps < 0:
        raise ConfigError(f"lambda ({lam}) and ramp steps ({ramp_steps}) must be >= 0")
    if ramp_steps == 0:
        return float(lam)
    return float(lam) * min(1.0, step / ramp_steps)


def l1_action_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """OFT's task loss: mean |pred - target| over batch, steps and dimensions (padded steps included, as upstream)."""
    return (pred.float() - target.to(pred.device).float()).abs().mean()


def kd_loss(student_hidden: torch.Tensor, teacher_hidden: torch.Tensor) -> torch.Tensor:
    """MSE(H_S, H_T) in float32 (the cached bfloat16 targets are widened exactly)."""
    if student_hidden.shape != teacher_hidden.shape:
        raise ConfigError(
            f"student hidden states {tuple(student_hidden.shape)} do not match the cache's teacher/hidden "
            f"{tuple(teacher_hidden.shape)}"
        )
    return ((student_hidden.float() - teacher_hidden.to(student_hidden.device).float()) ** 2).mean()


def step_row_seeds(batch: Mapping[str, torch.Tensor], seed: int, step: int) -> list[int]:
    """One seed per row: xxh3-64 of (``seed``, ``step``) as the base of CogACT's :func:`row_seeds` over the row's
    inputs."""
    from ..teachers.cogact import row_seeds

    base = xxhash.xxh3_64_intdigest(np.array([seed, step], "<i8").tobytes()) & (2**63 - 1)
    return row_seeds(batch, base)


def diffusion_loss(
    action_model: ActionModel, x0: torch.Tensor, cond: torch.Tensor, seeds: Sequence[int]
) -> torch.Tensor:
    """CogACT's noise-prediction MSE, each row's (timestep, noise, dropout) drawn from ``Generator(seeds[i])``.

    Per row the draws come in :meth:`ActionModel.loss`'s order (timestep, noise, dropout), so a batch of
    one row with ``generator=Generator(seed)`` there gives the same loss. Condition dropout applies in
    training mode only, as upstream.
    """
    cfg = action_model.cfg
    N = x0.shape[0]
    if len(seeds) != N:
        raise ConfigError(f"{len(seeds)} seeds for {N} rows")
    t, noise, drop = [], [], []
    for s in seeds:
        g = torch.Generator().manual_seed(int(s))
        t.append(torch.randint(0, cfg.diffusion_steps, (1,), generator=g))
        noise.append(torch.randn(x0.shape[1:], generator=g, dtype=torch.float32))
        drop.append(torch.rand(1, generator=g) < cfg.cond_dropout)
    t_, noise_, drop_ = torch.cat(t), torch.stack(noise), torch.cat(drop)
    ac = torch.from_numpy(action_model.alphas_cumprod)[t_].float()
    t_, noise_, drop_, ac = (v.to(x0.device) for v in (t_, noise_, drop_, ac))
    x0 = x0.float()
    x_t = ac.sqrt()[:, None, None] * x0 + (1 - ac).sqrt()[:, None, None] * noise_
    use_drop = drop_ if action_model.training and cfg.cond_dropout > 0 else None
    pred = action_model.net(x_t, t_, cond.float()[:, None], use_drop)
    return ((pred - noise_) ** 2).mean()


class RecoveryLoss(nn.Module):
    """The student's forward pass and ``L_task + λ · MSE(H_S, H_T)`` on one batch of cached rows.

    A module (holding the student's policy) so that DistributedDataParallel can wrap it: DDP's
    gradient hooks see every parameter the adapter's forward path uses. ``forward(batch, lam, step)``
    returns ``{"loss", "task", "kd"}`` (``kd`` is None without ``distill``).
    """

    def __init__(self, student: Any, *, distill: bool, seed: int = 0):
        super().__init__()
        self.policy = student.model
        self.family: str = student.family
        self.distill = distill
        self.seed = int(seed)
        self._student: Any
        object.__setattr__(self, "_student", student)  # the adapter, not a submodule

    def student_outputs(self, batch: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """H_S: (B, 56, D) for OFT, (B, D) for CogACT, with gradients."""
        full, seq = self._student.hidden_states(batch)
        h = full.gather(1, seq.targets[..., None].expand(-1, -1, full.shape[-1]))
        return h if self.family == "oft" else h[:, 0]

    def task_loss(self, batch: Mapping[str, torch.Tensor], hidden: torch.Tensor, step: int) -> torch.Tensor:
        """The family's task loss from H_S (see the module docstring)."""
        target = batch["targets/actions"].to(hidden.device)
        if self.family == "oft":
            return l1_action_loss(self.policy.action_head.predict_action(hidden), target)
        return diffusion_loss(self.policy.action_model, target, hidden, step_row_seeds(batch, self.seed, step))

    def forward(self, batch: Mapping[str, torch.Tensor], lam: float, step: int) -> dict[str, torch.Tensor | None]:
        hidden = self.student_outputs(batch)
        task = self.task_loss(batch, hidden, step)
        if not self.distill:
            return {"loss": task, "task": task, "kd": None}
        kd = kd_loss(hidden, batch["teacher/hidden"])
        return {"loss": task + lam * kd, "task": task, "kd": kd}
