"""The build's input side: a LeRobot v3 dataset, mapped to the teacher's roles and prepared per row.

``open_source`` validates the dataset before any work is done (LeRobot v3 layout, the keys the
teacher needs, shapes, finite actions and state, no empty episodes) and resolves the key mapping:
role -> dataset key, with defaults that cover the common LIBERO ports (see REFERENCE.md) and
``--map role=key`` overrides. ``PreparedRows`` is the torch Dataset the build's DataLoader workers
run: it opens the LeRobotDataset lazily in each worker, decodes one row and calls the teacher's
``prepare`` on it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import xxhash

from .errors import DatasetError
from .teachers.base import SourceRow, Teacher

__all__ = ["DEFAULT_KEYS", "PreparedRows", "Source", "open_source", "parse_key_overrides"]

#: Candidate dataset keys per role, tried in order (HuggingFaceVLA/libero, IPEC-COMMUNITY ports,
#: physical-intelligence/libero, and generic lerobot names).
DEFAULT_KEYS: dict[str, tuple[str, ...]] = {
    "primary": ("observation.images.image", "observation.images.agentview", "image", "observation.images.front",
                "observation.images.top", "observation.image"),
    "wrist": ("observation.images.wrist_image", "observation.images.image2", "wrist_image", "observation.images.wrist"),
    "state": ("observation.state", "state"),
    "action": ("action", "actions"),
}


def parse_key_overrides(items: Sequence[str]) -> dict[str, str]:
    """``["wrist=observation.images.cam2", ...]`` -> ``{"wrist": "observation.images.cam2"}``."""
    out: dict[str, str] = {}
    for item in items:
        role, sep, key = item.partition("=")
        if not sep or not role or not key:
            raise DatasetError(f"--map expects role=key, got {item!r}")
        if role not in DEFAULT_KEYS:
            raise DatasetError(f"--map: unknown role {role!r}; roles are {sorted(DEFAULT_KEYS)}")
        out[role] = key
    return out


@dataclass
class Source:
    """A validated dataset and everything the build records about it."""

    repo_id: str
    root: str | None
    revision: str | None
    info: dict[str, Any]
    key_map: dict[str, str]
    episodes: list[int] | None
    rows: int
    fps: float
    stats: dict[str, Any]
    action_horizon: int
    tasks: list[str] = field(default_factory=list)
    video_backend: str | None = None
    _dataset: Any = field(default=None, repr=False)

    def role_stats(self) -> dict[str, Any]:
        """lerobot's stats with the mapped keys also under their role names (``action``, ``state``,
        and ``observation.state``), so a teacher's ``bind`` finds them whatever the dataset calls them."""
        out = dict(self.stats)
        if self.key_map.get("action") in self.stats:
            out["action"] = self.stats[self.key_map["action"]]
        if self.key_map.get("state") in self.stats:
            out["state"] = out["observation.state"] = self.stats[self.key_map["state"]]
        return out

    def dataset(self) -> Any:
        """The LeRobotDataset (opened on first use, once per process)."""
        if self._dataset is None:
            self._dataset = _open_lerobot(self.repo_id, self.root, self.revision, self.episodes, self.key_map["action"],
                                          self.action_horizon, self.fps, self.video_backend)
        return self._dataset

    def __getstate__(self) -> dict[str, Any]:  # workers reopen the dataset themselves
        state = dict(self.__dict__)
        state["_dataset"] = None
        return state


def _open_lerobot(repo_id: str, root: str | None, revision: str | None, episodes: list[int] | None, action_key: str,
                  horizon: int, fps: float, video_backend: str | None) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = {action_key: [k / fps for k in range(horizon)]}
    return LeRobotDataset(repo_id, root=root, revision=revision, episodes=episodes, delta_timestamps=delta,
                          return_uint8=True, video_backend=video_backend)


def _find_root(dataset: str, root: str | None) -> tuple[str, Path]:
    """(repo id or '', local root) for a local path, a repo id with --root, or a repo id in lerobot's cache."""
    if root is not None:
        repo_id, root_path = dataset, Path(root)
    elif Path(dataset).is_dir():
        repo_id, root_path = "", Path(dataset)
    else:
        from lerobot.utils.constants import HF_LEROBOT_HOME

        repo_id, root_path = dataset, Path(HF_LEROBOT_HOME) / dataset
    if not root_path.exists():
        raise DatasetError(f"dataset {dataset!r} not found at {root_path} (give a local root with --root, or fetch the "
                           "dataset into the lerobot cache first; builds never download)")
    if not (root_path / "meta" / "info.json").is_file():
        raise DatasetError(f"{root_path} is not a LeRobot dataset: no meta/info.json")
    return repo_id, root_path


def open_source(dataset: str, teacher: Teacher, *, root: str | None = None, key_overrides: Mapping[str, str] | None = None,
                episodes: list[int] | None = None, revision: str | None = None, video_backend: str | None = None) -> Source:
    """Validate ``dataset`` for ``teacher`` and return the :class:`Source` a build reads.

    Every problem found in the metadata is reported at once; the value checks (finite actions and
    state) read only the parquet columns, never the videos.
    """
    repo_id, root_path = _find_root(dataset, root)
    info = json.loads((root_path / "meta" / "info.json").read_text())
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise DatasetError(f"{root_path} is LeRobot {version}, cachekit reads v3.x datasets (convert it with lerobot's v2.1->v3.0 script)")
    repo_id = repo_id or f"local/{root_path.name}"
    features: dict[str, Any] = info.get("features", {})
    spec = teacher.spec
    overrides = dict(key_overrides or {})
    roles = [*spec.cameras, *(["state"] if spec.needs_state else []), "action"]
    key_map: dict[str, str] = {}
    problems: list[str] = []
    for role in roles:
        if role in overrides:
            if overrides[role] not in features:
                problems.append(f"--map {role}={overrides[role]}: no such key")
            else:
                key_map[role] = overrides[role]
            continue
        found = next((k for k in DEFAULT_KEYS[role] if k in features), None)
        if found is None:
            problems.append(f"no key for role {role!r} (tried {', '.join(DEFAULT_KEYS[role])}; pass --map {role}=KEY)")
        else:
            key_map[role] = found
    for role in spec.cameras:
        f = features.get(key_map.get(role, ""), {})
        if f and (f.get("dtype") not in ("video", "image") or len(f.get("shape", ())) != 3):
            problems.append(f"{key_map[role]} ({role}) is {f.get('dtype')} {f.get('shape')}, expected an RGB image or video")
    for role, dim in (("state", spec.state_dim), ("action", spec.action_dim)):
        if role in key_map:
            shape = tuple(features[key_map[role]].get("shape", ()))
            if shape != (dim,):
                problems.append(f"{key_map[role]} ({role}) has shape {shape}, teacher {spec.family} expects ({dim},)")
    if problems:
        raise DatasetError(f"dataset {root_path}: " + "; ".join(problems))

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata(repo_id, root=root_path, revision=revision)
    lengths = {int(e): int(n) for e, n in zip(meta.episodes["episode_index"], meta.episodes["length"], strict=True)}
    chosen = episodes if episodes is not None else sorted(lengths)
    unknown = [e for e in chosen if e not in lengths]
    if unknown:
        raise DatasetError(f"dataset {root_path} has no episodes {unknown[:5]} (it has {len(lengths)})")
    empty = [e for e in chosen if lengths[e] == 0]
    if empty:
        raise DatasetError(f"dataset {root_path}: episodes {empty[:5]} are empty (0 frames)")
    src = Source(repo_id=repo_id, root=str(root_path), revision=revision, info=info, key_map=key_map, episodes=episodes,
                 rows=sum(lengths[e] for e in chosen), fps=float(info["fps"]), stats=meta.stats or {},
                 action_horizon=spec.action_horizon, tasks=[str(t) for t in meta.tasks.index],
                 video_backend=video_backend or default_video_backend())
    if src.rows == 0:
        raise DatasetError(f"dataset {root_path} has no frames")
    _check_values(src)
    return src


def _check_values(src: Source) -> None:
    """NaN/inf in actions or state: name the first bad row by episode and frame."""
    cols = [src.key_map[r] for r in ("action", "state") if r in src.key_map]
    table = src.dataset().hf_dataset.data  # pyarrow: read the parquet columns, never the videos
    ep = table.column("episode_index").to_numpy()
    fr = table.column("frame_index").to_numpy()
    for col in cols:
        arr = table.column(col).combine_chunks()
        values = np.asarray(arr.flatten() if hasattr(arr, "flatten") else arr, dtype=np.float64).reshape(len(ep), -1)
        bad = ~np.isfinite(values).all(axis=1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DatasetError(f"dataset {src.root}: {col} has NaN or inf at episode {int(ep[i])}, frame {int(fr[i])} "
                               f"({int(bad.sum())} bad rows)")


def default_video_backend() -> str:
    """torchcodec when a system FFmpeg is present (it links against one), else PyAV (bundles its own)."""
    import ctypes.util

    return "torchcodec" if ctypes.util.find_library("avutil") else "pyav"


class PreparedRows(torch.utils.data.Dataset):
    """Row ``i`` of the source, decoded and passed through ``teacher.prepare``; plus index and digest."""

    def __init__(self, source: Source, teacher: Teacher):
        self.source, self.teacher = source, teacher

    def __len__(self) -> int:
        return self.source.rows

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        item = self.source.dataset()[i]
        km = self.source.key_map
        images = {}
        for cam in self.teacher.spec.cameras:
            img = item[km[cam]]
            img = img.numpy() if isinstance(img, torch.Tensor) else np.asarray(img)
            if img.dtype != np.uint8:  # image (not video) features come as float in [0, 1]
                img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
            images[cam] = np.ascontiguousarray(img.transpose(1, 2, 0) if img.shape[0] == 3 else img)
        actions = np.asarray(item[km["action"]], np.float32)
        pad = np.asarray(item[f"{km['action']}_is_pad"], bool)
        state = np.asarray(item[km["state"]], np.float32) if "state" in km else None
        row = SourceRow(images=images, state=state, actions=actions, action_is_pad=pad, task=str(item["task"]),
                        episode_index=int(item["episode_index"]), frame_index=int(item["frame_index"]),
                        index=int(item["index"]), task_index=int(item["task_index"]))
        out = self.teacher.prepare(row)
        out["index/episode_index"] = np.int64(row.episode_index)
        out["index/frame_index"] = np.int64(row.frame_index)
        out["index/source_row"] = np.int64(row.index)
        out["index/task_index"] = np.int64(row.task_index)
        h = xxhash.xxh3_64()
        for cam in self.teacher.spec.cameras:
            h.update(images[cam])
        for part in (state, actions, pad):
            if part is not None:
                h.update(np.ascontiguousarray(part))
        h.update(row.task.encode())
        out["_source_digest"] = np.uint64(h.intdigest())
        return out


def collate_rows(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack prepared rows into batch arrays (numpy; the build turns them into tensors)."""
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
