"""Closed-loop rollouts: a policy in a world, from a fixed seeded list of initial states, paired across models.

``cachekit rollout --model DIR --env toy --episodes N --variants K --seed S --out OUTCOMES`` runs N
initial states x K variants. For the toy world (:class:`cachekit.toy.ToyEnv`) initial state ``i``
is a scene layout (four targets, the start position) reset with ``initial_state_seed(S, i)``, and
variant ``v`` names the target colour ``(i + v) mod 4`` in that same layout: the K episodes of one
initial state form a cluster (``cachekit stats --clustered``). The seeds are derived from S alone
and never equal the toy dataset's episode seeds, so the episodes are held out from training, and
two models rolled out with the same S see the same episodes one-to-one.

An episode ends at the first successful step or after ``max_steps`` steps (default 60, the toy
dataset's episode cap). Outcomes: one row per episode -- ``episode, initial_state, variant, task,
seed, success, steps, wall_s`` -- written as CSV and as JSON (rows plus the run's description) side
by side; everything but ``wall_s`` is deterministic for a seed.
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..files import atomic_write
from .policy import Policy

__all__ = [
    "ENVS",
    "Outcome",
    "RolloutReport",
    "build_cameras",
    "initial_state_seed",
    "make_env",
    "read_outcomes",
    "rollout",
    "write_outcomes",
]

#: Worlds ``--env`` accepts: the embedded toy world, and LIBERO suites through lerobot's env (see :mod:`.libero`).
ENVS = ("toy", "libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
#: Fields of an outcome row, in file order.
FIELDS = ("episode", "initial_state", "variant", "task", "seed", "success", "steps", "wall_s")


def initial_state_seed(seed: int, initial_state: int) -> int:
    """The environment seed of initial state ``i`` of a rollout with seed ``seed``.

    ``numpy.random.default_rng([seed, i, 0x5EED]).integers(2**31)``: the third word keeps these
    disjoint from the toy dataset's ``episode_seed(seed, k)`` streams, so rollouts are held out.
    """
    return int(np.random.default_rng([int(seed), int(initial_state), 0x5EED]).integers(2**31))


@dataclass(frozen=True)
class Outcome:
    """One episode of a rollout."""

    episode: int
    initial_state: int
    variant: int
    task: str
    seed: int
    success: bool
    steps: int
    wall_s: float

    def key(self) -> tuple[int, int, int, str]:
        """What must agree for two episodes to pair: initial state, variant, environment seed, task."""
        return (self.initial_state, self.variant, self.seed, self.task)


@dataclass
class RolloutReport:
    """A whole rollout: its description and its outcomes."""

    model: str
    env: str
    seed: int
    episodes: int
    variants: int
    max_steps: int
    outcomes: list[Outcome] = field(default_factory=list)
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        """Share of successful episodes."""
        return sum(o.success for o in self.outcomes) / len(self.outcomes) if self.outcomes else 0.0

    def to_json(self) -> dict[str, Any]:
        """JSON-able form (what ``--json`` prints and the ``.json`` outcome file holds)."""
        d = asdict(self)
        d["success_rate"] = self.success_rate
        d["format"] = 1
        return d


class ToyWorld:
    """The toy world behind the rollout interface: layouts from seeds, variants as target colours."""

    name = "toy"
    variants_max = 4

    def __init__(self, image_size: int = 64):
        from ..toy import ToyEnv

        self.env = ToyEnv(image_size)

    def reset(self, seed: int, initial_state: int, variant: int) -> dict[str, np.ndarray]:
        """Layout of ``seed`` with target ``(initial_state + variant) % 4``."""
        from ..toy import TASKS

        return self.env.reset(seed, (initial_state + variant) % len(TASKS))

    @property
    def task(self) -> str:
        """The current instruction."""
        return self.env.task

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        """One step: (observation, success)."""
        return self.env.step(action)


def build_cameras(env: str, stats: str | None, storage_options: dict[str, Any] | None = None) -> dict[str, str]:
    """Camera role -> observation key that a model built from the cache ``stats`` reads in ``env``.

    For the toy world, the roles its build mapped to a toy camera (``observation.images.goal_image`` ->
    ``goal_image``: a CogACT toy teacher sees its goal view without ``--map``); {} for other worlds
    (LIBERO ports name their cameras differently from the live observation), for a dataset root or
    without ``stats``. ``rollout --map`` overrides it role by role.
    """
    if env != "toy" or stats is None or (Path(stats) / "meta" / "info.json").is_file():
        return {}
    from ..reader import CacheReader
    from ..toy import GOAL_IMAGE_KEY, IMAGE_KEY, WRIST_IMAGE_KEY

    key_map = CacheReader(stats, storage_options=storage_options).manifest.provenance.dataset.key_map
    toy_keys = (IMAGE_KEY, WRIST_IMAGE_KEY, GOAL_IMAGE_KEY)
    return {role: key.removeprefix("observation.images.") for role, key in key_map.items()
            if role in ("primary", "wrist") and key in toy_keys}


def make_env(name: str, *, image_size: int = 64) -> Any:
    """The world ``name`` (one of :data:`ENVS`)."""
    if name == "toy":
        return ToyWorld(image_size)
    if name.startswith("libero"):
        from .libero import LiberoWorld

        return LiberoWorld(name)
    raise ConfigError(f"--env {name!r}: unknown world (worlds: {', '.join(ENVS)})")


def rollout(policy: Policy, *, env: str = "toy", episodes: int = 50, variants: int = 1, seed: int = 0,
            max_steps: int | None = None, progress: bool = True, image_size: int = 64) -> RolloutReport:
    """Run ``episodes`` initial states x ``variants`` variants of ``policy`` in ``env``; see the module docstring.

    ``max_steps`` defaults to the world's episode cap (60 for the toy world, lerobot's per-suite
    limits for LIBERO).
    """
    if int(episodes) != episodes or episodes < 1:
        raise ConfigError(f"--episodes must be a positive integer, got {episodes!r}")
    world = make_env(env, image_size=image_size)
    if int(variants) != variants or not 1 <= variants <= world.variants_max:
        raise ConfigError(f"--variants must be in [1, {world.variants_max}] for --env {env}, got {variants!r}")
    cap = int(max_steps if max_steps is not None else getattr(world, "max_steps", 60))
    if cap < 1:
        raise ConfigError(f"--max-steps must be positive, got {max_steps!r}")
    from tqdm import tqdm

    report = RolloutReport(
        model=policy.name, env=env, seed=int(seed), episodes=int(episodes), variants=int(variants), max_steps=cap
    )
    t_all = time.perf_counter()
    total = int(episodes) * int(variants)
    with tqdm(
        total=total, unit="ep", desc=f"rollout {Path(policy.name).name}", disable=not progress, leave=False
    ) as bar:
        for i in range(int(episodes)):
            env_seed = initial_state_seed(seed, i)
            for v in range(int(variants)):
                t0 = time.perf_counter()
                obs = world.reset(env_seed, i, v)
                policy.reset()
                success, steps = False, 0
                while steps < cap and not success:
                    obs, success = world.step(policy.act(world.env, obs, steps))
                    steps += 1
                report.outcomes.append(
                    Outcome(
                        episode=len(report.outcomes),
                        initial_state=i,
                        variant=v,
                        task=world.task,
                        seed=env_seed,
                        success=bool(success),
                        steps=steps,
                        wall_s=round(time.perf_counter() - t0, 4),
                    )
                )
                bar.update(1)
                bar.set_postfix(success=f"{report.success_rate:.0%}")
    report.wall_s = round(time.perf_counter() - t_all, 3)
    return report


def write_outcomes(report: RolloutReport, out: str | Path) -> tuple[Path, Path]:
    """Write ``OUT.json`` and ``OUT.csv`` (``out`` with or without either suffix); returns both paths."""
    out = Path(out)
    stem = out.with_suffix("") if out.suffix in (".json", ".csv") else out
    stem.parent.mkdir(parents=True, exist_ok=True)
    js, cs = stem.with_name(stem.name + ".json"), stem.with_name(stem.name + ".csv")
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=FIELDS, lineterminator="\n")
    w.writeheader()
    for o in report.outcomes:
        w.writerow({**asdict(o), "success": int(o.success)})
    atomic_write(cs, buf.getvalue())
    atomic_write(js, json.dumps(report.to_json(), indent=1) + "\n")
    return js, cs


def read_outcomes(path: str | Path) -> list[Outcome]:
    """The outcome rows of a ``.json`` or ``.csv`` file written by :func:`write_outcomes`; one-line errors."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: no such outcomes file")
    try:
        if path.suffix == ".json":
            rows = json.loads(path.read_text())["outcomes"]
        else:
            rows = list(csv.DictReader(io.StringIO(path.read_text())))
        out = [
            Outcome(
                episode=int(r["episode"]),
                initial_state=int(r["initial_state"]),
                variant=int(r["variant"]),
                task=str(r["task"]),
                seed=int(r["seed"]),
                success=_flag(r["success"]),
                steps=int(r["steps"]),
                wall_s=float(r["wall_s"]),
            )
            for r in rows
        ]
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ConfigError(
            f"{path}: not an outcomes file written by cachekit rollout ({type(e).__name__}: {e})"
        ) from None
    if not out:
        raise ConfigError(f"{path}: holds no episodes")
    return out


def _flag(value: Any) -> bool:
    if isinstance(value, bool):
        return value
    if str(value) in ("0", "1"):
        return str(value) == "1"
    raise ValueError(f"success must be 0 or 1, got {value!r}")
