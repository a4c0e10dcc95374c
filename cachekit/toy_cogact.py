"""The CogACT toy teacher: a tiny VLM pre-trained on rendered scenes, then its DiT trained from the cache.

Upstream CogACT starts from a pre-trained VLM whose cognition feature (the last-layer hidden state at
``</s>``) already depends on the image; its DiT then learns actions conditioned on it. A randomly
initialised toy backbone has no such feature, and the DiT's noise-prediction loss does not create
one: trained jointly from scratch on the toy dataset the cognition feature's dependence on the frame
*collapses* (to ~0.1 % of its norm) and the policy succeeds in 0 of 24 episodes (docs/performance.md,
"The CogACT toy teacher"). The demo's CogACT teacher is therefore made in upstream's order, at toy
scale (these two stages, then a joint fine-tuning at a low rate in ``cachekit.paper``):

1. :func:`pretrain_vlm` -- *VLM pre-training* on freshly rendered toy scenes (an unlimited stream, no
   dataset): from the goal view (:class:`cachekit.toy.ToyEnv`, ``goal_image``: centred on the end
   effector, only the named target drawn) and the instruction, regress where the named target is in
   that view (its pixel offset, through the lens's inverse) from the cognition feature with a linear
   read-out, L1. The read-out is discarded; what stays is a backbone that points at the target. The
   goal view is the CogACT counterpart of the proprio offset the OFT toy teacher reads: a stand-in for
   perception a model this small does not learn from the top-down frames in minutes. The linear layers
   of the towers, projector and backbone are first re-initialised at fan-in scale (std ``1/sqrt(fan_in)``):
   the presets' std 0.02 (upstream's, calibrated for widths of 1,000-4,000) shrinks the signal ~8x per
   layer at the toy's width of 32-64, and the pre-training then does not start within its budget.
2. :func:`train_action_head` -- the DiT trained on a cache built with that backbone: the cached
   cognition features ``teacher/hidden`` and the ground-truth chunks ``targets/actions``, with the
   backbone frozen and 8 diffusion draws per row (upstream's ``repeated_diffusion_steps``); the
   condition's projection into the DiT (``z_embedder``) is first re-drawn at upstream's per-dimension
   magnitude: upstream's std 0.02 over a 4,096-wide cognition feature gives each embedded dimension a
   std of ~1.3, which over the toy's 64 dimensions takes std 0.02·sqrt(4096/64) = 0.16. Training
   from the cached features is what cachekit is for, and it needs no backbone forward pass (about
   25 s per 1,000 steps here, the tiny DiT run 8 times per row). (Training the backbone jointly at
   the demo's rate undoes stage 1 within a few hundred steps; upstream trains VLM and DiT jointly at
   2e-5.) The demo then fine-tunes both jointly at such a low rate (3e-5, recovery's SFT with full
   fine-tuning: ``cachekit.paper``).

Both are deterministic for a seed on the CPU.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from .toy import COLOR_NAMES, GOAL_LENS, TASKS, ToyEnv

__all__ = ["goal_pixel_offset", "pretrain_vlm", "scene_batch", "train_action_head"]

#: Share of pre-training scenes with the end effector placed near the named target (where precision matters).
NEAR_SHARE = 0.3


def goal_pixel_offset(offset: np.ndarray, limit: float = 1.5) -> np.ndarray:
    """Where a world offset appears in the goal view: the inverse of :func:`cachekit.toy.goal_lens`
    (pixel offsets in [-1, 1] from the centre), by Newton's method, clipped to ``±limit`` (out of view)."""
    a, b = GOAL_LENS
    offset = np.asarray(offset, np.float64)
    u = np.clip(offset / (a + b), -limit, limit)
    for _ in range(40):  # a u + b u^3 is monotone: Newton converges from any start
        u = u - (a * u + b * u**3 - offset) / (a + 3 * b * u**2)
    return np.clip(u, -limit, limit)


def scene_batch(
    teacher: Any, env: ToyEnv, rng: np.random.Generator, n: int
) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    """``n`` fresh scenes as the teacher's ``inputs/*`` (goal view as the primary camera) and their
    (n, 2) pointing targets (the named target's pixel offset in the goal view)."""
    images: list[np.ndarray] = []
    ids: list[np.ndarray] = []
    targets: list[np.ndarray] = []
    T = teacher.config.max_prompt_tokens
    for _ in range(n):
        task = int(rng.integers(len(TASKS)))
        env.reset(int(rng.integers(2**31)), task)
        if rng.random() < NEAR_SHARE:
            env.position = np.clip(env.target + rng.normal(0.0, 0.1, 2), -1.0, 1.0).reshape(2)
        env.gripper = 1.0 if rng.random() < 0.5 else -1.0
        images.append(teacher.prepare_image(env.observation()["goal_image"]))
        tok = teacher.tokenize(TASKS[task])
        ids.append(np.pad(np.asarray(tok, np.int32), (0, T - len(tok)), constant_values=teacher.pad))
        targets.append(goal_pixel_offset(env.target - env.position))
    ids_ = np.stack(ids)
    batch = {
        "inputs/image_primary": torch.from_numpy(np.stack(images)),
        "inputs/token_ids": torch.from_numpy(ids_),
        "inputs/attention_mask": torch.from_numpy(ids_ != teacher.pad),
    }
    return batch, torch.from_numpy(np.stack(targets)).float()


def pretrain_vlm(
    teacher: Any,
    *,
    steps: int = 6000,
    batch_size: int = 16,
    lr: float = 3e-4,
    seed: int = 0,
    image_size: int = 64,
    reinit: bool = True,
    log: Callable[[int, float], None] | None = None,
) -> list[float]:
    """Stage 1 (module docstring): train ``teacher``'s vision towers, projector and backbone in place to
    point at the named target from the cognition feature; returns the loss of every step.

    ``teacher`` is a CogACT-family teacher in float32 (the ``toy-cogact`` preset); its DiT is untouched.
    ``reinit``: first re-initialise every linear layer outside the DiT at fan-in scale (module docstring).
    Scenes come from ``numpy.random.default_rng(seed)``; the re-initialisation and the read-out's init
    from torch generators seeded with ``seed``.
    """
    if teacher.family != "cogact":
        raise ValueError(f"pretrain_vlm trains a CogACT-family teacher, got {teacher.family!r}")
    if len(COLOR_NAMES) != len(TASKS):
        raise RuntimeError("the toy tasks and target colours disagree")
    model = teacher.model
    if reinit:
        g = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            for name, m in model.named_modules():
                if isinstance(m, torch.nn.Linear) and not name.startswith("action_model"):
                    m.weight.normal_(0.0, m.in_features**-0.5, generator=g)
    torch.manual_seed(seed)
    model.train()
    readout = torch.nn.Linear(teacher.config.llm.hidden_size, 2)
    params = [p for n, p in model.named_parameters() if not n.startswith("action_model.")]
    opt = torch.optim.AdamW([*params, *readout.parameters()], lr=lr, weight_decay=0.0)
    env, rng = ToyEnv(image_size), np.random.default_rng(seed)
    losses = []
    for step in range(int(steps)):
        batch, target = scene_batch(teacher, env, rng, batch_size)
        loss = (readout(teacher.cognition(batch).float()) - target).abs().mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.detach().item())
        if log is not None:
            log(step, losses[-1])
    model.eval()
    return losses


def train_action_head(
    teacher: Any,
    cache: str,
    *,
    steps: int = 4000,
    batch_size: int = 8,
    lr: float = 1e-3,
    repeats: int = 8,
    seed: int = 0,
    condition_std: float | None = -1.0,
    storage_options: dict[str, Any] | None = None,
) -> list[float]:
    """Stage 2 (module docstring): train ``teacher``'s DiT in place on ``cache``'s ``teacher/hidden`` and
    ``targets/actions`` (the cache must come from this teacher's backbone); returns the loss of every step.

    Rows are drawn uniformly with a generator seeded with ``seed``, which also draws the timesteps,
    noise and condition dropout; ``repeats`` diffusion draws per row, as upstream. ``condition_std``:
    re-draw the DiT's condition projection at this std first (its bias zeroed), from the same generator;
    -1 (default): upstream's magnitude per dimension, ``0.02 * sqrt(4096 / D)``; None: keep it.
    """
    from .reader import CacheReader

    reader = CacheReader(cache, storage_options=storage_options)
    rows = reader.read_rows(0, reader.rows, ["teacher/hidden", "targets/actions"], torch=True)  # bf16 as torch's
    cond, x0 = rows["teacher/hidden"].float(), rows["targets/actions"].float()
    head = teacher.model.action_model
    head.float().train()
    g = torch.Generator().manual_seed(int(seed))
    if condition_std is not None:
        z = head.net.z_embedder.linear
        std = 0.02 * math.sqrt(4096 / z.in_features) if condition_std == -1.0 else float(condition_std)
        with torch.no_grad():
            z.weight.normal_(0.0, std, generator=g)
            z.bias.zero_()
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=0.0)
    losses = []
    for _ in range(int(steps)):
        idx = torch.randint(0, len(x0), (batch_size,), generator=g)
        loss = head.loss(x0[idx].repeat(repeats, 1, 1), cond[idx].repeat(repeats, 1), generator=g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        losses.append(loss.detach().item())
    head.eval()
    return losses
