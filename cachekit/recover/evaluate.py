"""``cachekit eval``: offline metrics of a model on a held-out cache, teacher and model on the same rows.

For every row of the cache (in order), the model runs on the cached inputs -- the same ``prepare``
output the teacher saw -- and is compared with the cache's ground truth and with the cache's own
teacher (``teacher/actions``, ``teacher/hidden``):

- ``action_loss``: the family's training loss (:mod:`cachekit.recover.losses`: OFT's L1 on the
  normalized chunk; CogACT's noise-prediction MSE with per-row draws seeded from ``seed``), in eval
  mode (no condition dropout);
- action errors of the model's and the teacher's predicted chunks against ``targets/actions``: L1 and
  MSE in the normalized space and in the dataset's units (un-normalized with the BOUNDS_Q99
  statistics recorded in the cache manifest's preprocessing config; the gripper stays in the
  cache's target space, OFT's 1 = open / 0 = closed), overall and per action dimension. These skip
  padded steps (past an episode's end, ``targets/action_is_pad``): they repeat the last action;
- ``hidden_mse``: MSE(H_model, H_teacher) in float32 at the cached positions (the paper's measure:
  0.61 after SFT vs 0.14 after SFT+KD on CogACT's cognition vector).

CogACT's predicted chunks are DDIM samples from each row's own seeded noise (the noise the build
used), so model and teacher differ only by their networks.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ..errors import ConfigError

__all__ = ["evaluate", "format_eval"]


class _Errors:
    """Sums of |e| and e^2 per action dimension over unpadded steps, normalized and in dataset units."""

    def __init__(self, dim: int):
        self.n = 0
        self.abs = np.zeros(dim)
        self.sq = np.zeros(dim)
        self.abs_units = np.zeros(dim)
        self.sq_units = np.zeros(dim)

    def add(self, pred: np.ndarray, target: np.ndarray, keep: np.ndarray, inverse: Any) -> None:
        e, eu = (pred - target)[keep], (inverse(pred) - inverse(target))[keep]
        self.n += e.shape[0]
        self.abs += np.abs(e).sum(0)
        self.sq += (e.astype(np.float64) ** 2).sum(0)
        self.abs_units += np.abs(eu).sum(0)
        self.sq_units += (eu.astype(np.float64) ** 2).sum(0)

    def report(self) -> dict[str, Any]:
        n = max(self.n, 1)
        return {
            "action_l1": float(self.abs_units.sum() / (n * self.abs.size)),
            "action_mse": float(self.sq_units.sum() / (n * self.abs.size)),
            "action_l1_normalized": float(self.abs.sum() / (n * self.abs.size)),
            "action_mse_normalized": float(self.sq.sum() / (n * self.abs.size)),
            "per_dim_l1": (self.abs_units / n).tolist(),
            "per_dim_mse": (self.sq_units / n).tolist(),
            "steps": self.n,
        }


def evaluate(cache: str, model: str, *, batch_size: int = 8, seed: int = 0,
             storage_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Metrics of ``model`` (a checkpoint directory) on every row of ``cache``; see the module docstring.

    ``storage_options`` open the cache (fsspec's for ``s3://``, cachekit's for ``http(s)://``)."""
    from ..dataset import CacheDataset
    from ..loader import CacheLoader
    from ..teachers import ActionNormalizer
    from .losses import RecoveryLoss
    from .student import check_fit, load_student

    if batch_size <= 0:
        raise ConfigError(f"--batch-size must be > 0, got {batch_size}")
    student = load_student(model, "sft")
    probe = CacheDataset(cache, arrays=["targets/"], storage_options=storage_options)
    manifest = probe.reader.manifest
    check_fit(student, manifest, objective="sft+kd", student_dir=model, location=cache, same_teacher=False)
    names = {a.name for a in manifest.arrays}
    if "teacher/actions" not in names:
        raise ConfigError(f"the cache {cache} has no teacher/actions to compare the model with")
    acts = manifest.provenance.preprocessing.get("actions") or {}
    if acts.get("kind") != "bounds_q99":
        raise ConfigError(f"the cache {cache} records no bounds_q99 action statistics: cannot report dataset units")
    norm = ActionNormalizer(tuple(acts["q01"]), tuple(acts["q99"]), tuple(acts["mask"]))
    ds = CacheDataset(
        cache, arrays=["inputs/", "targets/", "teacher/hidden", "teacher/actions"], storage_options=storage_options
    )
    loader = CacheLoader(ds, batch_size, shuffle=False)
    objective = RecoveryLoss(student, distill=False, seed=seed)
    student.model.eval()
    A = student.config.action_dim
    mine, theirs, between = _Errors(A), _Errors(A), _Errors(A)
    loss_sum = hidden_sum = 0.0
    rows = 0
    with torch.no_grad():
        for batch in loader:
            n = batch["targets/actions"].shape[0]
            hidden = objective.student_outputs(batch)
            loss_sum += float(objective.task_loss(batch, hidden, 0)) * n
            hidden_sum += float(((hidden.float() - batch["teacher/hidden"].to(hidden.device).float()) ** 2).mean()) * n
            if student.family == "oft":
                pred = student.model.action_head.predict_action(hidden).float()
            else:
                pred = student.sample_actions(hidden, student.initial_noise(batch))
            pred = pred.cpu().numpy()
            target = batch["targets/actions"].numpy()
            teacher = batch["teacher/actions"].numpy()
            keep = ~batch["targets/action_is_pad"].numpy()
            mine.add(pred, target, keep, norm.inverse)
            theirs.add(teacher, target, keep, norm.inverse)
            between.add(pred, teacher, keep, norm.inverse)
            rows += n
            del batch
    return {
        "cache": cache,
        "cache_fingerprint": manifest.fingerprint,
        "model": model,
        "family": student.family,
        "rows": rows,
        "teacher": manifest.provenance.teacher.name,
        "action_loss": loss_sum / max(rows, 1),
        "hidden_mse": hidden_sum / max(rows, 1),
        "model_vs_targets": mine.report(),
        "teacher_vs_targets": theirs.report(),
        "model_vs_teacher": between.report(),
    }


def format_eval(rep: dict[str, Any]) -> str:
    """The report as a few readable lines."""
    lines = [
        f"eval of {rep['model']} on {rep['cache']} ({rep['rows']} rows, {rep['family']}; teacher {rep['teacher']})",
        f"  action loss {rep['action_loss']:.6f}   hidden-state MSE to the teacher {rep['hidden_mse']:.6f}",
    ]
    for key, what in (
        ("model_vs_targets", "model  "),
        ("teacher_vs_targets", "teacher"),
        ("model_vs_teacher", "model vs teacher"),
    ):
        r = rep[key]
        dims = " ".join(f"{v:.4g}" for v in r["per_dim_l1"])
        lines.append(f"  {what}: L1 {r['action_l1']:.6g} MSE {r['action_mse']:.6g} (dataset units; normalized L1 "
                     f"{r['action_l1_normalized']:.6g}); per-dim L1 [{dims}]")
    return "\n".join(lines)
