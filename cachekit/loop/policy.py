"""A model as deployed: a live observation in, the next action out, through the teacher adapter's own path.

A closed-loop policy query is exactly what a build computes for one row, so rollouts, latency and
the cache share one code path:

1. the live observation becomes a :class:`~cachekit.teachers.SourceRow` (camera roles ``primary`` /
   ``wrist``, ``observation.state``, the task string), as ``cachekit.source.PreparedRows`` builds one
   from a dataset frame;
2. ``teacher.prepare(row)`` (resize / crop, tokenize, normalize proprio) and a batch of one;
3. ``teacher.forward(batch)``: the family's action head -- OFT's L1 regression head on the 56 action
   hidden states, CogACT's DiT with DDIM 10 steps and guidance 1.5 (noise seeded per row, so a
   query is deterministic) -- giving the normalized chunk ``teacher/actions``;
4. un-normalized with the model's statistics (:meth:`ActionNormalizer.inverse`) and the gripper
   transform inverted and binarized as upstream OFT's LIBERO eval does (``clip_invert``: predicted
   ``g < 0.5`` -> close, +1; else open, -1); a ``raw`` gripper passes through;
5. the chunk is executed open loop for ``execute`` steps (default: the whole chunk, OFT's
   deployment), then the policy queries again.

Statistics: a checkpoint directory holds weights, not the dataset's q01/q99. They come from the
cache the model was built or trained on (its manifest records the resolved ``actions`` and
``proprio`` normalization), from a LeRobot dataset (bound as a build binds them), or from an
upstream ``dataset_statistics.json`` inside the model directory. ``--model expert`` is the toy
world's scripted expert and needs none.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from ..errors import ConfigError, TeacherError

__all__ = [
    "DEFAULT_CAMERAS",
    "EXPERT",
    "ExpertPolicy",
    "ModelPolicy",
    "Policy",
    "load_policy",
    "load_statistics",
    "observation_row",
    "parse_cameras",
    "query_batch",
    "unnormalize",
]

#: ``--model`` value naming the toy world's scripted expert.
EXPERT = "expert"


class Policy(Protocol):
    """What a rollout needs from a policy."""

    name: str

    def reset(self) -> None:
        """Forget any queued actions (called at the start of every episode)."""

    def act(self, env: Any, observation: dict[str, np.ndarray], step: int) -> np.ndarray:
        """The (7,) float32 action for ``observation`` at ``step`` of the episode."""


@dataclass
class ExpertPolicy:
    """The toy world's scripted expert (:func:`cachekit.toy.expert_action`): the ceiling of the toy task."""

    name: str = EXPERT

    def reset(self) -> None:
        """Nothing to forget: the expert is stateless."""

    def act(self, env: Any, observation: dict[str, np.ndarray], step: int) -> np.ndarray:
        """The expert's action (it reads the world state, not the observation)."""
        from ..toy import expert_action

        return expert_action(env)


#: Camera role -> observation key a policy reads by default (the toy world's and the LIBERO wrapper's names).
DEFAULT_CAMERAS = {"primary": "image", "wrist": "wrist_image"}


def parse_cameras(items: list[str]) -> dict[str, str]:
    """``rollout --map`` values (``["primary=goal_image"]``) as ``{role: observation key}``; ConfigError names a
    bad one."""
    out: dict[str, str] = {}
    for item in items:
        role, sep, key = item.partition("=")
        if not sep or not key or role not in DEFAULT_CAMERAS:
            raise ConfigError(f"--map expects ROLE=KEY with ROLE one of {sorted(DEFAULT_CAMERAS)}, got {item!r}")
        out[role] = key
    return out


def observation_row(observation: dict[str, np.ndarray], task: str, task_index: int, horizon: int, step: int,
                    cameras: dict[str, str] | None = None):
    """A live observation as the :class:`SourceRow` a dataset frame would give (zero action targets).

    ``cameras`` maps roles to observation keys (default :data:`DEFAULT_CAMERAS`; a role whose key the
    observation lacks is left out, and ``prepare`` names it if the model needs it).
    """
    from ..teachers import SourceRow

    images = {role: observation[key] for role, key in (cameras or DEFAULT_CAMERAS).items() if key in observation}
    return SourceRow(images=images, state=np.asarray(observation["state"], np.float32),
                     actions=np.zeros((horizon, 7), np.float32), action_is_pad=np.zeros(horizon, bool), task=task,
                     episode_index=0, frame_index=int(step), index=0, task_index=int(task_index))


def query_batch(teacher: Any, rows: list[Any]) -> dict[str, Any]:
    """Prepared rows as a torch batch of the ``inputs/*`` arrays (what ``forward`` reads)."""
    import torch

    prepared = [teacher.prepare(r) for r in rows]
    return {k: torch.from_numpy(np.stack([p[k] for p in prepared])) for k in prepared[0] if k.startswith("inputs/")}


def unnormalize(teacher: Any, normalized: np.ndarray) -> np.ndarray:
    """A normalized (..., 7) chunk back in the dataset's action space, the gripper binarized.

    ``ActionNormalizer.inverse`` on the arm dimensions; with the ``clip_invert`` gripper (the model
    predicts ``1 - clip(g, 0, 1)``: ~1 open, ~0 closed) upstream OFT's ``normalize_gripper_action``
    (binarize at 0.5) and ``invert_gripper_action``: +1 (close) below 0.5, else -1 (open).
    """
    normalized = np.asarray(normalized, np.float32)
    actions = teacher.normalizer.inverse(normalized)
    if teacher.config.gripper == "clip_invert":
        actions[..., -1] = np.where(normalized[..., -1] < 0.5, 1.0, -1.0)
    return actions.astype(np.float32)


@dataclass
class ModelPolicy:
    """A teacher-family model directory (teacher, pruned student, recovered student) run as deployed."""

    teacher: Any
    name: str
    execute: int
    #: camera role -> observation key (``rollout --map``); default :data:`DEFAULT_CAMERAS`
    cameras: dict[str, str] = field(default_factory=lambda: dict(DEFAULT_CAMERAS))
    _queue: deque = field(default_factory=deque, repr=False)

    def reset(self) -> None:
        """Drop the rest of the current chunk."""
        self._queue.clear()

    def chunk(self, observation: dict[str, np.ndarray], task: str, task_index: int, step: int) -> np.ndarray:
        """One policy query: the (H, 7) action chunk in the dataset's action space."""
        t = self.teacher
        H = t.config.action_horizon
        batch = query_batch(t, [observation_row(observation, task, task_index, H, step, self.cameras)])
        return unnormalize(t, t.forward(batch)["teacher/actions"][0].numpy())

    def act(self, env: Any, observation: dict[str, np.ndarray], step: int) -> np.ndarray:
        """The next queued action; a new query when the executed part of the chunk is used up."""
        if not self._queue:
            self._queue.extend(self.chunk(observation, env.task, env.task_index, step)[: self.execute])
        return self._queue.popleft()


def load_statistics(teacher: Any, stats: str | None, storage_options: dict[str, Any] | None = None) -> str:
    """Bind ``teacher``'s action (and proprio) normalization; returns where the statistics came from.

    ``stats``: a cache location (its manifest's resolved normalization: exactly what the model was
    built or trained with; ``storage_options`` open it), a LeRobot dataset root (lerobot's stats,
    bound as a build binds them), or None: the model directory's ``dataset_statistics.json``
    (upstream layout, one key).
    """
    from ..teachers import ActionNormalizer

    if stats is None:
        ckpt = getattr(teacher, "checkpoint", None)
        path = Path(ckpt) / "dataset_statistics.json" if ckpt is not None else None
        if path is None or not path.is_file():
            raise ConfigError(
                f"model {teacher.name} has no dataset_statistics.json: pass --stats CACHE (the cache it was "
                "built or trained on) or --stats DATASET (a LeRobot root) for its action normalization"
            )
        return _upstream_statistics(teacher, path)
    if (Path(stats) / "meta" / "info.json").is_file():
        from ..source import open_source

        teacher.bind(open_source(stats, teacher).role_stats())
        return f"dataset {stats}"
    from ..reader import CacheReader

    pre = CacheReader(stats, storage_options=storage_options).manifest.provenance.preprocessing
    for key in ("actions", *(["proprio"] if hasattr(teacher, "proprio_normalizer") else [])):
        spec = pre.get(key)
        if not isinstance(spec, dict) or spec.get("kind") != "bounds_q99":
            raise ConfigError(f"--stats {stats}: the cache's preprocessing has no bounds_q99 {key!r} normalization")
        norm = ActionNormalizer(tuple(spec["q01"]), tuple(spec["q99"]), tuple(spec["mask"]))
        setattr(teacher, "normalizer" if key == "actions" else "proprio_normalizer", norm)
    if pre.get("gripper", teacher.config.gripper) != teacher.config.gripper:
        raise ConfigError(f"--stats {stats}: the cache's gripper transform is {pre['gripper']!r}, model {teacher.name} "
                          f"uses {teacher.config.gripper!r}")
    return f"cache {stats}"


def _upstream_statistics(teacher: Any, path: Path) -> str:
    """``{unnorm_key: {"action": {q01, q99, mask}, "proprio": {q01, q99}}}`` as OpenVLA checkpoints ship it."""
    from ..teachers import ActionNormalizer

    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(raw, dict) or len(raw) != 1:
        raise ConfigError(
            f"{path}: expected one dataset key, found {sorted(raw) if isinstance(raw, dict) else type(raw).__name__}; "
            "pass --stats instead"
        )
    ((key, entry),) = raw.items()
    try:
        act = entry["action"]
        A = len(act["q01"])
        teacher.normalizer = ActionNormalizer(
            tuple(act["q01"]), tuple(act["q99"]), tuple(act.get("mask", [True] * (A - 1) + [False]))
        )
        if hasattr(teacher, "proprio_normalizer"):
            pro = entry["proprio"]
            teacher.proprio_normalizer = ActionNormalizer(
                tuple(pro["q01"]), tuple(pro["q99"]), tuple([True] * len(pro["q01"]))
            )
    except (KeyError, TypeError) as e:
        raise ConfigError(
            f"{path}: entry {key!r} lacks {e} (needs action q01/q99 and, for OFT, proprio q01/q99)"
        ) from None
    return f"{path} [{key}]"


def load_policy(
    model: str,
    *,
    stats: str | None = None,
    execute: int | None = None,
    device: str | None = None,
    storage_options: dict[str, Any] | None = None,
    cameras: dict[str, str] | None = None,
) -> Policy:
    """``expert`` or a model directory (any checkpoint ``load_teacher`` accepts) as a deployable :class:`Policy`.

    ``execute``: steps of each chunk run open loop before the next query (default: the whole chunk);
    ``storage_options`` open a ``stats`` cache given by URL (see :func:`load_statistics`); ``cameras``
    overrides :data:`DEFAULT_CAMERAS` per role (``{"primary": "goal_image"}``: the toy CogACT teacher's view).
    """
    if model == EXPERT:
        return ExpertPolicy()
    from ..teachers import PrismaticTeacher
    from ..teachers.families import load_checkpoint

    if not Path(model).is_dir():
        raise TeacherError(f"--model {model!r}: not a model directory (or 'expert' for the scripted expert)")
    teacher = load_checkpoint(model, device=device)
    if not isinstance(teacher, PrismaticTeacher):
        raise TeacherError(f"--model {model}: not a transformer policy")
    load_statistics(teacher, stats, storage_options)
    H = teacher.config.action_horizon
    steps = H if execute is None else int(execute)
    if not 1 <= steps <= H:
        raise ConfigError(f"--execute must be in [1, {H}] (the model's chunk length), got {execute}")
    return ModelPolicy(teacher=teacher, name=str(model), execute=steps, cameras={**DEFAULT_CAMERAS, **(cameras or {})})
