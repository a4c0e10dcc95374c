"""Normalization statistics that ship with a checkpoint (``dataset_statistics.json``), and upstream's formula.

OpenVLA-OFT and CogACT save the statistics they trained with next to their weights, keyed by dataset
name (the ``unnorm_key``)::

    {"libero_10_no_noops": {"action":  {"mean", "std", "max", "min", "q01", "q99", "mask"},
                            "proprio": {...same fields...},
                            "num_transitions": N, "num_trajectories": M}, ...}

A teacher that carries such statistics normalizes with them, never with the LeRobot dataset's own
(the dense teacher was trained on the former; the port's quantiles differ). Upstream's BOUNDS_Q99 rule,
applied to actions and proprio alike (the RLDS ``normalize_action_and_proprio``)::

    y = where(mask, clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1), x)
    y = where(min == max, 0, y)

in float32. :func:`checkpoint_normalizers` builds the two :class:`~cachekit.teachers.base.ActionNormalizer`
objects from a checkpoint's statistics; :func:`select_statistics` resolves ``--unnorm-key``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import xxhash

from ..errors import TeacherError
from ..fingerprint import canonical_json
from .base import ActionNormalizer

__all__ = [
    "STATISTICS_FILE",
    "UPSTREAM_EPS",
    "CheckpointStatistics",
    "checkpoint_normalizers",
    "read_statistics",
    "select_statistics",
]

STATISTICS_FILE = "dataset_statistics.json"
#: The epsilon in upstream's denominator: a dimension with q01 == q99 (but min != max) maps to -1 or +1, not 0.
UPSTREAM_EPS = 1e-8


class CheckpointStatistics:
    """One dataset's entry of a checkpoint's statistics: the chosen ``unnorm_key`` and its fields."""

    def __init__(self, key: str, entry: Mapping[str, Any], *, origin: str, digest: str):
        self.key, self.entry, self.origin, self.digest = key, entry, origin, digest

    def describe(self) -> dict[str, Any]:
        """What the manifest records: where the statistics came from, which key, and their digest."""
        return {"source": self.origin, "unnorm_key": self.key, "digest": self.digest}


def read_statistics(directory: Path, inline: Mapping[str, Any] | None = None) -> tuple[dict[str, Any], str] | None:
    """The statistics of a checkpoint directory: ``dataset_statistics.json``, else ``inline`` (a config's
    ``norm_stats``), else None. Returns (statistics, origin)."""
    path = Path(directory) / STATISTICS_FILE
    if path.is_file():
        try:
            stats = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise TeacherError(
                f"teacher checkpoint {directory}: {STATISTICS_FILE} is not readable JSON ({e})"
            ) from None
        origin = STATISTICS_FILE
    elif inline:
        stats, origin = dict(inline), "config.json norm_stats"
    else:
        return None
    if not isinstance(stats, dict) or not stats or not all(isinstance(v, dict) for v in stats.values()):
        raise TeacherError(f"teacher checkpoint {directory}: {origin} must map dataset names to statistics")
    return stats, origin


def select_statistics(
    stats: Mapping[str, Any], unnorm_key: str | None, *, where: str, origin: str
) -> CheckpointStatistics:
    """The entry for ``unnorm_key``: the only key when None; ``libero_10`` also finds ``libero_10_no_noops``."""
    keys = sorted(stats)
    if unnorm_key is None:
        if len(keys) != 1:
            raise TeacherError(f"teacher {where}: {origin} holds statistics for {len(keys)} datasets; "
                               f"choose one with --unnorm-key ({', '.join(keys)})")
        key = keys[0]
    elif unnorm_key in stats:
        key = unnorm_key
    elif f"{unnorm_key}_no_noops" in stats:  # OFT's LIBERO suites are saved as libero_*_no_noops
        key = f"{unnorm_key}_no_noops"
    else:
        raise TeacherError(f"teacher {where}: --unnorm-key {unnorm_key!r} is not in {origin} (keys: {', '.join(keys)})")
    digest = xxhash.xxh3_128_hexdigest(canonical_json(stats[key]))
    return CheckpointStatistics(key, stats[key], origin=origin, digest=digest)


def _field(entry: Mapping[str, Any], part: str, name: str, dim: int, where: str) -> np.ndarray:
    block = entry.get(part)
    if not isinstance(block, Mapping) or name not in block:
        raise TeacherError(f"teacher {where}: statistics have no {part}.{name}")
    v = np.asarray(block[name], np.float64).reshape(-1)
    if v.size != dim:
        raise TeacherError(
            f"teacher {where}: statistics {part}.{name} has {v.size} dimensions, the teacher expects {dim}"
        )
    return v


def _normalizer(
    stats: CheckpointStatistics, part: str, dim: int, where: str, default_mask: list[bool]
) -> ActionNormalizer:
    e = stats.entry
    q01, q99 = _field(e, part, "q01", dim, where), _field(e, part, "q99", dim, where)
    lo, hi = _field(e, part, "min", dim, where), _field(e, part, "max", dim, where)
    block = e[part]
    mask = [bool(m) for m in block["mask"]] if "mask" in block else default_mask
    if len(mask) != dim:
        raise TeacherError(
            f"teacher {where}: statistics {part}.mask has {len(mask)} dimensions, the teacher expects {dim}"
        )
    return ActionNormalizer(tuple(map(float, q01)), tuple(map(float, q99)), tuple(mask), eps=UPSTREAM_EPS,
                            zero=tuple(bool(a == b) for a, b in zip(lo, hi, strict=True)), kind="bounds_q99",
                            source=stats.describe())


def checkpoint_normalizers(stats: CheckpointStatistics, *, action_dim: int, proprio_dim: int | None,
                           where: str) -> tuple[ActionNormalizer, ActionNormalizer | None]:
    """Action (and proprio, when ``proprio_dim``) normalizers from a checkpoint's statistics, upstream's rule.

    A missing ``mask`` normalizes every dimension, as upstream's default (OFT's saved action statistics
    carry one that leaves the gripper out).
    """
    action = _normalizer(stats, "action", action_dim, where, [True] * action_dim)
    proprio = _normalizer(stats, "proprio", proprio_dim, where, [True] * proprio_dim) if proprio_dim else None
    return action, proprio
