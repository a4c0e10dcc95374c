"""The teacher contract: what a teacher adapter declares, prepares and computes.

A teacher adapter splits its work in two, and the split is the point of the cache:

- ``prepare(row)`` -- deterministic, CPU, per row, run in DataLoader workers: decode -> resize ->
  uint8 frames, tokenized prompt, proprio, normalized action targets. Its output is stored as the
  cache's ``inputs/*`` and ``targets/*`` arrays, exactly as the teacher saw them, so a student later
  sees the same inputs through the same load-time normalization (:meth:`Teacher.collate`).
- ``forward(batch)`` -- the dense teacher, once, on a batch of prepared rows: hidden states at the
  action-token positions and its own predicted actions, stored as ``teacher/*``.

The writer never looks inside: an adapter declares its arrays (:class:`TeacherSpec`) and the cache
takes whatever shapes and dtypes it declares. New model families plug in by implementing
:class:`Teacher` and registering a name in :mod:`cachekit.teachers`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..schemas import ArraySpec, TeacherProvenance

__all__ = ["ActionNormalizer", "SourceRow", "Teacher", "TeacherSpec"]


@dataclass(frozen=True)
class SourceRow:
    """One dataset frame, keyed by role (not by the dataset's own key names).

    ``images`` maps camera roles (``"primary"``, ``"wrist"``) to uint8 (H, W, 3) frames as decoded;
    ``actions`` is the (T, A) chunk starting at this frame, ``action_is_pad`` marks steps past the
    episode's end (lerobot repeats the last action there).
    """

    images: Mapping[str, np.ndarray]
    state: np.ndarray | None
    actions: np.ndarray
    action_is_pad: np.ndarray
    task: str
    episode_index: int
    frame_index: int
    index: int
    task_index: int


@dataclass(frozen=True)
class TeacherSpec:
    """What a teacher needs from a dataset and what it puts in the cache."""

    family: str
    #: Camera roles ``prepare`` needs, in order (``"primary"``, ``"wrist"``).
    cameras: tuple[str, ...]
    #: Whether ``prepare`` needs ``observation.state`` (proprio).
    needs_state: bool
    state_dim: int
    action_horizon: int
    action_dim: int
    #: Arrays produced by ``prepare`` (``inputs/*``, ``targets/*``) and ``forward`` (``teacher/*``).
    arrays: tuple[ArraySpec, ...] = field(default_factory=tuple)

    def array(self, name: str) -> ArraySpec:
        """The declared spec of ``name``."""
        for a in self.arrays:
            if a.name == name:
                return a
        raise KeyError(name)


@dataclass(frozen=True)
class ActionNormalizer:
    """BOUNDS_Q99 normalization: ``2 (a - q01) / (q99 - q01 + eps) - 1``, clipped to [-1, 1].

    ``mask`` selects the dimensions normalized; the others pass through unchanged (the gripper, in
    OpenVLA's recipe). With ``eps == 0`` (statistics from the LeRobot dataset) dimensions where
    q99 == q01 map to 0. With a checkpoint's statistics the rule is upstream's exactly: ``eps = 1e-8``,
    then dimensions flagged in ``zero`` (where the statistics' min == max) set to 0 whatever the mask.
    ``kind`` says which bounds q01/q99 really are (``bounds_q99``, or ``bounds_min_max`` when a dataset
    had no quantiles); ``source`` describes where the statistics came from (recorded in the manifest).
    """

    q01: tuple[float, ...]
    q99: tuple[float, ...]
    mask: tuple[bool, ...]
    eps: float = 0.0
    zero: tuple[bool, ...] | None = None
    kind: str = "bounds_q99"
    source: Any = None

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        """Normalize (..., A) float32 actions."""
        lo, hi = np.asarray(self.q01, np.float32), np.asarray(self.q99, np.float32)
        x = np.asarray(actions, np.float32)
        if self.eps:
            out = np.clip(2.0 * (x - lo) / (hi - lo + np.float32(self.eps)) - 1.0, -1.0, 1.0)
            out = np.where(np.asarray(self.mask), out, x)
            if self.zero is not None:
                out = np.where(np.asarray(self.zero), np.float32(0.0), out)
            return out.astype(np.float32)
        span = hi - lo
        safe = np.where(span > 0, span, 1.0).astype(np.float32)
        out = np.where(span > 0, np.clip(2.0 * (x - lo) / safe - 1.0, -1.0, 1.0), 0.0).astype(np.float32)
        return np.where(np.asarray(self.mask), out, x).astype(np.float32)

    def inverse(self, normalized: np.ndarray) -> np.ndarray:
        """Map normalized actions back to the dataset's action space (for rollouts), as upstream un-normalizes."""
        lo, hi = np.asarray(self.q01, np.float32), np.asarray(self.q99, np.float32)
        out = (normalized + 1.0) / 2.0 * (hi - lo + np.float32(self.eps)) + lo
        return np.where(np.asarray(self.mask), out, normalized).astype(np.float32)

    def config(self) -> dict[str, Any]:
        """JSON-able description, recorded in the manifest's preprocessing config."""
        out: dict[str, Any] = {"kind": self.kind, "q01": list(self.q01), "q99": list(self.q99), "mask": list(self.mask)}
        if self.eps:
            out["eps"] = self.eps
        if self.zero is not None:
            out["zero"] = list(self.zero)
        if self.source is not None:
            out["statistics"] = self.source
        return out


class Teacher(ABC):
    """A teacher adapter. Instances must be picklable (``prepare`` runs in worker processes)."""

    spec: TeacherSpec

    @abstractmethod
    def bind(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Fix the dataset-dependent preprocessing (action normalization) from lerobot's stats.

        The build passes ``Source.role_stats()``: the mapped keys are also present under ``action``
        and ``state`` / ``observation.state``.
        """

    @abstractmethod
    def preprocessing_config(self) -> dict[str, Any]:
        """The resolved ``prepare`` configuration (after :meth:`bind`), recorded in the manifest."""

    @abstractmethod
    def prepare(self, row: SourceRow) -> dict[str, np.ndarray]:
        """Deterministic per-row preprocessing; returns every ``inputs/*`` and ``targets/*`` array."""

    @abstractmethod
    def forward(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The teacher on a batch of prepared rows; returns every ``teacher/*`` array (batch first)."""

    @abstractmethod
    def provenance(self) -> TeacherProvenance:
        """Identity of the teacher: name, family, weights digest, config and its digest."""

    def check_tasks(self, tasks: list[str]) -> None:  # noqa: B027  (optional hook: accepts every task)
        """Raise TeacherError for any task string ``prepare`` would reject (run before any work)."""

    def collate(self, batch: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Load-time normalization shared by teacher and student (default: uint8 frames -> [0, 1] float)."""
        out = dict(batch)
        for k, v in batch.items():
            if k.startswith("inputs/image_") and v.dtype == torch.uint8:
                out[k] = v.permute(0, 3, 1, 2).float().div_(255.0)
        return out
