"""LIBERO worlds for ``cachekit rollout --env libero_10|libero_spatial|...``, through lerobot's own LIBERO env.

A thin adapter over ``lerobot.envs.libero.LiberoEnv`` (lerobot 0.6.1), mapping its observations to
what the OFT teacher adapter's ``prepare`` reads, as OpenVLA-OFT's LIBERO evaluation does:

- ``image`` = the agent view, ``wrist_image`` = the eye-in-hand view, both rotated 180 degrees
  (LIBERO renders them upside down; OFT's eval flips both axes);
- ``state`` (8) = end-effector position (3), the axis-angle of its quaternion (3), gripper qpos (2);
- the task is the suite task's language instruction; initial state ``i`` is task ``i mod n_tasks``
  with LIBERO's fixed init state ``i // n_tasks``; variant ``v`` reruns it with simulator seed ``v``;
- success is LIBERO's ``check_success``; the cap is lerobot's per-suite ``TASK_SUITE_MAX_STEPS``.

What it needs, none of which this repository can install for you: ``hf-libero`` (the packaged
LIBERO, with MuJoCo and robosuite; pin it against requirements.lock, it otherwise pulls another
torch), LIBERO's scene assets under ``libero/libero/assets`` (not in the wheel; LIBERO fetches them
on first use, from a hub), and an offscreen OpenGL (``MUJOCO_GL=egl`` on a GPU machine, ``osmesa``
on a CPU). Without them constructing a world fails with one line naming what is missing. The action
convention (OFT's gripper: -1 open, +1 close after the inverse transform) matches LIBERO's.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..errors import ConfigError

__all__ = ["LiberoWorld", "libero_state"]

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10", "libero_90")
_NEEDS = (
    "LIBERO rollouts need hf-libero with its scene assets (libero/libero/assets, fetched from a hub on first use) "
    "and an offscreen OpenGL (MUJOCO_GL=egl); "
)


def _quat2axisangle(q: np.ndarray) -> np.ndarray:
    """robosuite's ``quat2axisangle`` (x, y, z, w quaternion -> axis * angle), as OFT's LIBERO eval uses."""
    q = np.asarray(q, np.float64).copy()
    q[3] = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - q[3] * q[3])
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(q[3]) / den


def libero_state(robot_state: dict[str, Any]) -> np.ndarray:
    """The 8-D proprio OFT's LIBERO policies read: eef position, eef axis-angle, gripper qpos."""
    eef = robot_state["eef"]
    return np.concatenate([eef["pos"], _quat2axisangle(eef["quat"]), robot_state["gripper"]["qpos"]]).astype(np.float32)


class LiberoWorld:
    """One LIBERO suite behind the rollout interface (see the module docstring)."""

    variants_max = 1_000_000

    def __init__(self, suite: str):
        if suite not in SUITES:
            raise ConfigError(f"--env {suite!r}: unknown LIBERO suite (suites: {', '.join(SUITES)})")
        try:
            from lerobot.envs import libero as lerobot_libero
        except ImportError as e:  # lerobot imports `libero` at the top of its module
            raise ConfigError(_NEEDS + f"cannot import it here ({e})") from None
        try:
            self._suite = lerobot_libero._get_suite(suite)
        except (OSError, ValueError, ImportError) as e:
            raise ConfigError(_NEEDS + f"cannot open suite {suite} ({e})") from None
        self._module = lerobot_libero
        self.name = suite
        self.max_steps = lerobot_libero.TASK_SUITE_MAX_STEPS.get(suite, 500)
        self.n_tasks = len(self._suite.tasks)
        self.env: Any = None
        self._key: tuple[int, int] | None = None

    def reset(self, seed: int, initial_state: int, variant: int) -> dict[str, np.ndarray]:
        """Task ``initial_state % n_tasks`` at LIBERO init state ``initial_state // n_tasks``, simulator seed
        ``variant``."""
        task_id, init_id = initial_state % self.n_tasks, initial_state // self.n_tasks
        if self._key != (task_id, init_id):
            if self.env is not None:
                self.env.close()
            self.env = self._module.LiberoEnv(self._suite, task_id, self.name, obs_type="pixels_agent_pos",
                                              episode_index=init_id, n_envs=1)
            self._key = (task_id, init_id)
        self.env.init_state_id = init_id  # reset() advances it; every variant restarts from the same state
        obs, _ = self.env.reset(seed=int(variant))
        return self._observation(obs)

    @property
    def task(self) -> str:
        """The suite task's language instruction."""
        return self.env.task_description

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        """One simulator step: (observation, success)."""
        obs, _, _, _, info = self.env.step(np.asarray(action, np.float64))
        return self._observation(obs), bool(info.get("is_success", False))

    def _observation(self, obs: dict[str, Any]) -> dict[str, np.ndarray]:
        pixels = obs["pixels"]
        return {"image": np.ascontiguousarray(pixels["image"][::-1, ::-1]),
                "wrist_image": np.ascontiguousarray(pixels["image2"][::-1, ::-1]),
                "state": libero_state(obs["robot_state"])}
