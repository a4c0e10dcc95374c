"""Depth pruning baseline: drop whole decoder blocks whose output is most like their input (linear CKA).

Representation. For block i, X_i is its input and Y_i its output -- the residual stream -- at the
*action positions* of each calibration row: the positions whose last-layer states the cache holds
and the action head reads (OFT: the 56 positions before the action placeholders; CogACT: the
cognition token). Each (row, position) is one sample; so X_i, Y_i are (rows x positions, D). These
are the positions distillation and the action head care about; prompt and image positions would
dominate the sample count (512 of OFT's ~630 are patches) without bearing on the action path.

Similarity. Linear CKA (Kornblith et al., 2019): ``||Yc^T Xc||_F^2 / (||Xc^T Xc||_F ||Yc^T Yc||_F)``
with Xc, Yc centred over samples. It is invariant to orthogonal transforms and isotropic scaling of
either side, so a block that mostly rescales or rotates the stream (which the following blocks'
RMSNorm would absorb) still scores as redundant. The statistics stream: per representation its sum
and Gram matrix ``X^T X`` (D x D, float32), per block the cross term ``Y^T X``, accumulated over
batches (one forward pass, no gradients); CKA is then formed in float64.

Greedy rule. Rank blocks 1 .. L-2 (never the first or the last) by CKA(X_i, Y_i), most similar
first (ties: the lower index), remove the first k, k the count whose effective backbone reduction
is nearest to the target (ties: fewer blocks; k = 0 is an error). One-shot, as ShortGPT's block influence
(``1 - cos(X_i, Y_i)`` averaged over tokens) ranks blocks once; CKA differs in comparing the two
representations as a whole (sample geometry) rather than token by token. Gromov et al.'s angular
distance instead scores contiguous spans ``[i, i+n)`` for a given n; with a target reduction
rather than a span length, per-block ranking is the simpler match. Re-estimating after every removal
would need k calibration passes; it is left out on purpose (one shot, as width pruning).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, cast

import torch

from ..errors import ConfigError
from .plan import check_ratio, depth_reductions, prunable_blocks

if TYPE_CHECKING:
    from ..dataset import CacheDataset
    from ..teachers.prismatic import LlmConfig, PrismaticTeacher

__all__ = ["block_cka", "choose_blocks", "linear_cka"]


def linear_cka(x: torch.Tensor, y: torch.Tensor) -> float:
    """Linear CKA of two (samples, features) matrices (the direct formula, for tests and small inputs)."""
    x, y = x.detach().double(), y.detach().double()
    x, y = x - x.mean(0), y - y.mean(0)
    return float((y.T @ x).pow(2).sum() / ((x.T @ x).norm() * (y.T @ y).norm()))


def _cka_from_stats(
    n: int, sx: torch.Tensor, sy: torch.Tensor, gxx: torch.Tensor, gyy: torch.Tensor, gyx: torch.Tensor
) -> float:
    mx, my = sx.double().cpu() / n, sy.double().cpu() / n
    cxx = gxx.double().cpu() - n * torch.outer(mx, mx)
    cyy = gyy.double().cpu() - n * torch.outer(my, my)
    cyx = gyx.double().cpu() - n * torch.outer(my, mx)
    return float(cyx.pow(2).sum() / (cxx.norm() * cyy.norm()))


def block_cka(
    teacher: PrismaticTeacher, data: CacheDataset, *, batch_size: int = 8, progress: bool = False
) -> list[float]:
    """CKA(input, output) of every decoder block over the calibration rows (see the module docstring)."""
    from tqdm import tqdm

    model = teacher.model.eval()
    layers = model.language_model.model.layers
    L, D = len(layers), teacher.config.llm.hidden_size
    dev = next(model.parameters()).device
    # full (B, L, D) streams of this batch: input of 0, outputs of 0..L-1 (every hook has run after a forward)
    reps: list[torch.Tensor | None] = [None] * (L + 1)

    def keep(k: int):
        def hook(_m, args, output=None):  # pre-hook (args) for the input of block 0, forward hook (output) otherwise
            reps[k] = (args[0] if output is None else output).detach()
        return hook

    handles = [layers[0].register_forward_pre_hook(keep(0))] + [
        layer.register_forward_hook(keep(i + 1)) for i, layer in enumerate(layers)
    ]
    sums = torch.zeros(L + 1, D, device=dev)
    grams = [torch.zeros(D, D, device=dev) for _ in range(L + 1)]
    cross = [torch.zeros(D, D, device=dev) for _ in range(L)]
    n = 0
    try:
        with torch.no_grad():
            for start in tqdm(range(0, len(data), batch_size), desc="block CKA", unit="batch", disable=not progress):
                _, seq = teacher.hidden_states(data.fetch(list(range(start, min(len(data), start + batch_size)))))
                idx = seq.targets[..., None].expand(-1, -1, D)
                xs = [cast(torch.Tensor, r).gather(1, idx).reshape(-1, D).float() for r in reps]
                n += xs[0].shape[0]
                for k, x in enumerate(xs):
                    sums[k] += x.sum(0)
                    grams[k] += x.T @ x
                    if k < L:
                        cross[k] += xs[k + 1].T @ x
    finally:
        for h in handles:
            h.remove()
    return [_cka_from_stats(n, sums[i], sums[i + 1], grams[i], grams[i + 1], cross[i]) for i in range(L)]


def choose_blocks(llm: LlmConfig, similarity: Sequence[float], target: float) -> tuple[list[int], list[int], float]:
    """The greedy rule: (removed blocks in removal order, kept blocks, effective reduction) for ``target``."""
    check_ratio(target, "--target-reduction")
    cand = prunable_blocks(llm.num_hidden_layers)
    order = sorted(cand, key=lambda i: (-similarity[i], i))
    red = depth_reductions(llm, order)
    k = min(range(len(red)), key=lambda j: (abs(red[j] - target), j))
    if k == 0:
        raise ConfigError(
            f"--target-reduction {target}: removing one block already reduces the backbone by {red[1]:.1%}, "
            "farther from the target than removing none"
        )
    removed = order[:k]
    return removed, [i for i in range(llm.num_hidden_layers) if i not in removed], red[k]
