"""The build's input side: a LeRobot v3 dataset, mapped to the teacher's roles and prepared per row.

``open_source`` validates the dataset before any work is done (LeRobot v3 layout, the keys the
teacher needs, shapes, finite actions and state, no empty episodes) and resolves the key mapping:
role -> dataset key, with defaults that cover the common LIBERO ports (:data:`DEFAULT_KEYS`) and
``--map role=key`` overrides. ``PreparedRows`` is the torch Dataset the build's DataLoader workers
run: it opens the LeRobotDataset lazily in each worker, decodes one row and calls the teacher's
``prepare`` on it.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import xxhash

from .compat import dataset_video_backend
from .errors import DatasetError
from .teachers.base import SourceRow, Teacher

__all__ = [
    "DEFAULT_KEYS",
    "VIDEO_BACKENDS",
    "PreparedRows",
    "Source",
    "check_video_backend",
    "hub_offline",
    "open_source",
    "parse_key_overrides",
]

#: The video backends lerobot 0.6 decodes with (its "video_reader" is a deprecated alias of pyav).
VIDEO_BACKENDS = ("torchcodec", "pyav")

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


@contextlib.contextmanager
def hub_offline() -> Iterator[None]:
    """Make every Hugging Face Hub request fail inside the block (``HF_HUB_OFFLINE`` semantics).

    lerobot falls back to the Hub whenever a local file is missing or unreadable (``list_repo_refs``,
    ``snapshot_download``); builds promise never to download. huggingface_hub and datasets read
    their offline flags at request time from module constants (set from ``HF_HUB_OFFLINE`` at
    import), so this sets those constants for the block and restores them, leaving the process's
    environment alone. Not thread-safe against another thread that wants the Hub meanwhile.
    """
    import datasets.config
    import huggingface_hub.constants as hub

    saved = hub.HF_HUB_OFFLINE, datasets.config.HF_HUB_OFFLINE
    hub.HF_HUB_OFFLINE = datasets.config.HF_HUB_OFFLINE = True
    try:
        yield
    finally:
        hub.HF_HUB_OFFLINE, datasets.config.HF_HUB_OFFLINE = saved


def check_video_backend(name: str | None) -> None:
    """DatasetError unless ``name`` (None: cachekit's default) is a backend lerobot can decode with here."""
    if name is None:
        return
    import importlib.util

    if name not in VIDEO_BACKENDS:
        raise DatasetError(f"--video-backend {name!r}: unknown; lerobot decodes with {' or '.join(VIDEO_BACKENDS)}")
    missing = [m for m in (("torchcodec",) if name == "torchcodec" else ("av",)) if importlib.util.find_spec(m) is None]
    if missing:
        raise DatasetError(f"--video-backend {name}: the {missing[0]} package is not installed")
    if name == "torchcodec":
        import ctypes.util

        if not ctypes.util.find_library("avutil"):
            raise DatasetError("--video-backend torchcodec needs a system FFmpeg (libavutil not found); use pyav")


def _open_lerobot(repo_id: str, root: str | None, revision: str | None, episodes: list[int] | None, action_key: str,
                  horizon: int, fps: float, video_backend: str | None) -> Any:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = {action_key: [k / fps for k in range(horizon)]}
    try:
        with hub_offline():
            return LeRobotDataset(repo_id, root=root, revision=revision, episodes=episodes, delta_timestamps=delta,
                                  return_uint8=True, video_backend=video_backend)
    except Exception as e:  # noqa: BLE001  (a damaged parquet: DatasetGenerationError, ArrowInvalid, ...)
        raise _unreadable(Path(root or "."), "data", e) from None


def _unreadable(root: Path, sub: str, e: BaseException) -> DatasetError:
    """The DatasetError for lerobot failing to load ``root/sub``: names the first parquet file there
    that pyarrow cannot read (and the episodes it holds), or says lerobot wanted the Hub."""
    import pyarrow.parquet as pq

    if _is_offline_refusal(e):
        return DatasetError(
            f"{root} is not a complete LeRobot v3 dataset: lerobot asked the Hugging Face Hub for missing "
            f"files under {sub}/ (builds never download): {_first_line(e)}"
        )
    for path in sorted((root / sub).glob("**/*.parquet")):
        try:
            pq.read_table(path)  # reads and decompresses every page: damage anywhere in the file shows here
        except Exception as bad:  # noqa: BLE001  (any failure to read it: this file is the damage)
            rel = path.relative_to(root)
            held = _episodes_in(root, rel) if sub == "data" else None
            eps = f" (episodes {held[0]}-{held[-1]}, all frames)" if held else ""
            return DatasetError(f"dataset {root}: {rel}{eps} is unreadable ({type(bad).__name__}: {_first_line(bad)})")
    return DatasetError(f"dataset {root}: lerobot cannot load {sub}/ ({type(e).__name__}: {_first_line(e)})")


def _episodes_in(root: Path, rel: Path) -> list[int] | None:
    """Episodes whose frames the data file ``rel`` holds, from meta/episodes (None if unknown)."""
    import pyarrow.parquet as pq

    try:
        chunk, file = (int(p.split("-")[1].split(".")[0]) for p in rel.parts[-2:])
        out = []
        for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
            t = pq.read_table(path, columns=["episode_index", "data/chunk_index", "data/file_index"]).to_pydict()
            out += [e for e, c, f in zip(t["episode_index"], t["data/chunk_index"], t["data/file_index"], strict=True)
                    if c == chunk and f == file]
        return sorted(out) or None
    except Exception:  # noqa: BLE001  (only a hint for the message: unknown is fine)
        return None


def _is_offline_refusal(e: BaseException) -> bool:
    seen: BaseException | None = e
    while seen is not None:
        if type(seen).__name__ in ("OfflineModeIsEnabled", "LocalEntryNotFoundError", "HfHubHTTPError", "ConnectError"):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _check_layout(root: Path, info: dict[str, Any]) -> None:
    """The files lerobot loads metadata from must be here: it would fetch a missing one from the Hub."""
    from lerobot.datasets.utils import DEFAULT_TASKS_PATH, EPISODES_DIR

    missing = []
    if int(info.get("total_tasks", 1) or 0) > 0 and not (root / DEFAULT_TASKS_PATH).is_file():
        missing.append(DEFAULT_TASKS_PATH)
    if int(info.get("total_episodes", 1) or 0) > 0 and not any((root / EPISODES_DIR).glob("*/*.parquet")):
        missing.append(f"{EPISODES_DIR}/chunk-*/file-*.parquet (episode metadata)")
    if missing:
        raise DatasetError(f"{root} is not a complete LeRobot v3 dataset: missing {', '.join(missing)}")


def _check_files(root: Path, meta: Any, chosen: Sequence[int], info: dict[str, Any]) -> None:
    """Every data and video file of the chosen episodes must be here (lerobot would download it)."""
    want = int(info.get("total_episodes", len(meta.episodes)) or 0)
    if len(meta.episodes) < want:
        raise DatasetError(
            f"{root} is not a complete LeRobot v3 dataset: meta/episodes/ describes {len(meta.episodes)} "
            f"of the {want} episodes meta/info.json counts (a missing meta/episodes/*.parquet file?)"
        )
    for ep in chosen:
        paths = [meta.get_data_file_path(ep)] + [meta.get_video_file_path(ep, k) for k in meta.video_keys]
        for rel in paths:
            if not (root / rel).is_file():
                raise DatasetError(f"{root} is not a complete LeRobot v3 dataset: missing {rel} (episode {ep})")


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


def open_source(
    dataset: str,
    teacher: Teacher,
    *,
    root: str | None = None,
    key_overrides: Mapping[str, str] | None = None,
    episodes: list[int] | None = None,
    revision: str | None = None,
    video_backend: str | None = None,
) -> Source:
    """Validate ``dataset`` for ``teacher`` and return the :class:`Source` a build reads.

    Every problem found in the metadata is reported at once; the value checks (finite actions and
    state) read only the parquet columns, never the videos.
    """
    repo_id, root_path = _find_root(dataset, root)
    info = json.loads((root_path / "meta" / "info.json").read_text())
    version = str(info.get("codebase_version", "?"))
    if not version.startswith("v3"):
        raise DatasetError(
            f"{root_path} is LeRobot {version}, cachekit reads v3.x datasets (convert it with lerobot's v2.1->v3.0 "
            "script)"
        )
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
            problems.append(
                f"{key_map[role]} ({role}) is {f.get('dtype')} {f.get('shape')}, expected an RGB image or video"
            )
    for role, dim in (("state", spec.state_dim), ("action", spec.action_dim)):
        if role in key_map:
            shape = tuple(features[key_map[role]].get("shape", ()))
            if shape != (dim,):
                problems.append(f"{key_map[role]} ({role}) has shape {shape}, teacher {spec.family} expects ({dim},)")
    if problems:
        raise DatasetError(f"dataset {root_path}: " + "; ".join(problems))

    check_video_backend(video_backend)
    _check_layout(root_path, info)
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    try:
        with hub_offline():
            meta = LeRobotDatasetMetadata(repo_id, root=root_path, revision=revision)
    except Exception as e:  # noqa: BLE001  (a damaged meta/*.parquet or info.json lerobot refuses)
        raise _unreadable(root_path, "meta", e) from None
    lengths = {int(e): int(n) for e, n in zip(meta.episodes["episode_index"], meta.episodes["length"], strict=True)}
    chosen = episodes if episodes is not None else sorted(lengths)
    unknown = [e for e in chosen if e not in lengths]
    if unknown:
        raise DatasetError(f"dataset {root_path} has no episodes {unknown[:5]} (it has {len(lengths)})")
    _check_files(root_path, meta, chosen, info)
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
        try:
            item = self.source.dataset()[i]
        except DatasetError:
            raise
        except Exception as e:  # noqa: BLE001  (a truncated video, a damaged parquet page: name episode, frame, file)
            raise self._row_error(i, e) from None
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
        out: dict[str, Any] = self.teacher.prepare(row)  # plus numpy scalars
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


    def _row_error(self, i: int, e: Exception) -> DatasetError:
        """One line for row ``i`` failing to load: its episode, frame and the file that fails alone."""
        ds = self.source.dataset()
        root = Path(self.source.root or ".")
        where, culprit = f"row {i}", None
        try:
            row = ds.hf_dataset[i]
            ep, frame, ts = int(row["episode_index"]), int(row["frame_index"]), float(row["timestamp"])
            where = f"episode {ep}, frame {frame}"
            culprit = _failing_video(ds, ep, ts) or str(ds.meta.get_data_file_path(ep))
        except Exception:  # noqa: BLE001  (the parquet row itself is unreadable: name the data files)
            culprit = culprit or "data/ (parquet)"
        return DatasetError(f"dataset {root}: cannot read {where} from {culprit}: {type(e).__name__}: {_first_line(e)}")


def _failing_video(ds: Any, ep: int, ts: float) -> str | None:
    """The first of episode ``ep``'s video files that fails to decode the frame at ``ts`` on its own."""
    from lerobot.datasets.video_utils import decode_video_frames

    for key in ds.meta.video_keys:
        rel = ds.meta.get_video_file_path(ep, key)
        start = float(ds.meta.episodes[ep][f"videos/{key}/from_timestamp"])
        try:
            decode_video_frames(Path(ds.root) / rel, [start + ts], ds.tolerance_s, dataset_video_backend(ds),
                                return_uint8=True)
        except Exception:  # noqa: BLE001  (the frame does not decode: this file is the damage)
            return str(rel)
    return None


def collate_rows(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Stack prepared rows into batch arrays (numpy; the build turns them into tensors)."""
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
