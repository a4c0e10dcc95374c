"""The embedded toy dataset: a scripted 2-D reaching task recorded as a real LeRobot v3.0 dataset.

cachekit's demo, tests and benchmarks need a small dataset laid out exactly like the LeRobot datasets
it serves (the IPEC-COMMUNITY LIBERO ports). :class:`ToyEnv` is a deterministic 2-D world (arena
``[-1, 1]^2``, four coloured targets, an end-effector point) rendered with numpy into a top-down view
and a 3x zoomed wrist view; :func:`expert_action` is a scripted proportional controller with seeded
noise; :func:`make_toy_dataset` records expert episodes with lerobot's own writer
(``LeRobotDataset.create`` / ``add_frame`` / ``save_episode`` / ``finalize``, videos encoded by
lerobot) and :func:`load_toy_dataset` opens the result offline.

Features: ``observation.images.image`` and ``observation.images.wrist_image`` (video, ``(H, W, 3)``),
``observation.state`` (float32, 8) and ``action`` (float32, 7, LIBERO's
``[dx, dy, dz, droll, dpitch, dyaw, gripper]``); with ``goal_camera=True`` also
``observation.images.goal_image``, the view the CogACT toy teacher sees (see :class:`ToyEnv`). Build one
from the command line with::

    cachekit toy-dataset /tmp/toy --episodes 8 --seed 0

(``python -m cachekit.toy``, once a second command line with other flags, now only says so.)

Coordinates: world ``x`` grows to the right, ``y`` upwards; in an ``S x S`` agent view the centre of
pixel ``(row, col)`` is at ``x = -1 + (col + 0.5) * 2 / S``, ``y = 1 - (row + 0.5) * 2 / S``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .tasks import COLOR_NAMES, TASKS  # the instructions (and target names), shared with the teachers' presets

if TYPE_CHECKING:  # lerobot (and torch) are imported lazily: ToyEnv itself needs numpy only
    from lerobot.datasets import LeRobotDataset

__all__ = [
    "ACTION_DIM",
    "COLORS",
    "COLOR_NAMES",
    "GOAL_IMAGE_KEY",
    "IMAGE_KEY",
    "MAX_STEP",
    "STATE_DIM",
    "SUCCESS_RADIUS",
    "TASKS",
    "WRIST_IMAGE_KEY",
    "ToyEnv",
    "episode_seed",
    "expert_action",
    "goal_lens",
    "load_toy_dataset",
    "make_toy_dataset",
    "rollout_episode",
    "toy_features",
]

#: RGB colour of each target, keyed by name.
COLORS: dict[str, tuple[int, int, int]] = {
    "red": (220, 40, 40),
    "green": (40, 200, 60),
    "blue": (50, 90, 230),
    "yellow": (230, 210, 40),
}

IMAGE_KEY = "observation.images.image"
WRIST_IMAGE_KEY = "observation.images.wrist_image"
GOAL_IMAGE_KEY = "observation.images.goal_image"
STATE_DIM = 8
ACTION_DIM = 7
#: Largest per-step translation along each axis (world units); actions are clipped to it.
MAX_STEP = 0.1
#: Success when the end effector is within this distance of the target with the gripper closed.
SUCCESS_RADIUS = 0.05

TARGET_RADIUS = 0.12
EE_RADIUS = 0.07
WRIST_ZOOM = 3.0
ARENA_COLOR = (40, 40, 40)  # inside [-1, 1]^2
OUTSIDE_COLOR = (0, 0, 0)  # only visible in the wrist view, near the walls
EE_OPEN_COLOR = (150, 150, 150)  # grey: gripper open
EE_CLOSED_COLOR = (255, 255, 255)  # white: gripper closed
TARGET_SPAN = 0.8  # targets are placed in [-0.8, 0.8]^2
TARGET_MIN_SEPARATION = 0.4
EE_SPAN = 0.9
EE_MIN_START_DISTANCE = 0.5
EXPERT_GAIN = 0.5
EXPERT_NOISE = 0.005
EXTRA_FRAMES_AFTER_SUCCESS = 3
#: The goal view's lens, per axis: pixel offset ``u`` in [-1, 1] from its centre sees world offset ``a u + b u^3``.
GOAL_LENS = (0.7, 1.3)
# RGB codec preference: lerobot 0.6.1's default libsvtav1 (AV1), then fallbacks for PyAV builds without
# it, limited to names lerobot's RGBEncoderConfig accepts (it rejects e.g. "libx264" and "mpeg4").
PREFERRED_CODECS = ("libsvtav1", "h264", "libaom-av1", "hevc")


class ToyEnv:
    """A deterministic 2-D reaching task with four coloured targets, rendered with numpy.

    Parameters
    ----------
    image_size : int, default 64
        Height and width ``S`` of both rendered views, in pixels (at least 16).

    Notes
    -----
    The observation is a dict with

    * ``"image"``: uint8 ``(S, S, 3)``, top-down view of the whole arena: targets are filled discs of
      radius 0.12 on a dark grey background, the end effector a disc of radius 0.07 drawn on top
      (grey while the gripper is open, white once closed).
    * ``"wrist_image"``: uint8 ``(S, S, 3)``, the same scene 3x zoomed and centred on the end effector
      (outside the arena is black).
    * ``"goal_image"``: uint8 ``(S, S, 3)``, the CogACT toy teacher's camera (CogACT reads no proprio): centred
      on the end effector (drawn as a ring), showing only the **named** target, through a lens that is
      fine near the centre and wide at the edges (:func:`goal_lens`, world offsets up to 2 in view). The
      target's position in it *is* the offset below: the same stand-in for perception, given as an image.
    * ``"state"``: float32 ``(8,)`` = ``[x, y, ox, oy, gripper, 0, 0, 0]``, where ``(ox, oy)`` is the
      offset from the end effector to the named target (world units) and ``gripper`` is -1 (open) or
      +1 (closed). The offset stands in for perception the demo's tiny teachers cannot learn in
      minutes on two CPU cores (the velocity held here before let them copy the last step instead:
      docs/performance.md, "The paper in miniature"). The frames still show everything.

    An action is float32 ``(7,)`` = ``[dx, dy, 0, 0, 0, 0, gripper]``; ``dx, dy`` are clipped to
    ``[-0.1, 0.1]``, the position to the arena, and the gripper closes when ``action[6] > 0``.
    Episode randomness (target layout, start position) and the expert's noise come from
    ``numpy.random.default_rng`` streams spawned from the reset seed, so everything is reproducible.
    """

    def __init__(self, image_size: int = 64) -> None:
        if int(image_size) != image_size or image_size < 16:
            raise ValueError(f"image_size must be an integer >= 16, got {image_size!r}")
        self.image_size = int(image_size)
        grid = -1.0 + (np.arange(self.image_size) + 0.5) * (2.0 / self.image_size)  # pixel centres
        # (S, S) grids of pixel-centre offsets; x varies along columns, y decreases down the rows.
        self._gx, self._gy = np.meshgrid(grid, -grid)
        self.targets = np.zeros((len(COLOR_NAMES), 2))
        self.task_index = 0
        self.position = np.zeros(2)
        self.velocity = np.zeros(2)
        self.gripper = -1.0
        self.noise_rng = np.random.default_rng(0)
        self._agent_background: np.ndarray | None = None

    @property
    def task(self) -> str:
        """str: The language instruction of the current episode, e.g. ``"move to the red target"``."""
        return TASKS[self.task_index]

    @property
    def target(self) -> np.ndarray:
        """numpy.ndarray: ``(2,)`` world position of the named target."""
        return self.targets[self.task_index]

    def reset(self, seed: int, task_index: int | None = None) -> dict[str, np.ndarray]:
        """Start a new episode.

        Parameters
        ----------
        seed : int
            Non-negative seed for the target layout, start position and the expert's noise.
        task_index : int or None, optional
            Index into :data:`TASKS`; drawn from the seed when None.

        Returns
        -------
        dict
            The first observation (see the class notes).
        """
        if int(seed) != seed or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        layout_seq, noise_seq = np.random.SeedSequence(int(seed)).spawn(2)
        rng = np.random.default_rng(layout_seq)
        self.noise_rng = np.random.default_rng(noise_seq)
        if task_index is None:
            task_index = int(rng.integers(len(TASKS)))
        if int(task_index) != task_index or not 0 <= task_index < len(TASKS):
            raise ValueError(f"task_index must be in [0, {len(TASKS)}), got {task_index!r}")
        self.task_index = int(task_index)
        self.targets = self._sample_targets(rng)
        self.position = self._sample_start(rng, self.target)
        self.velocity = np.zeros(2)
        self.gripper = -1.0
        self._agent_background = self._render_scene(self._gx, self._gy)
        return self.observation()

    @staticmethod
    def _sample_targets(rng: np.random.Generator) -> np.ndarray:
        targets: list[np.ndarray] = []
        for _ in range(10_000):
            candidate = rng.uniform(-TARGET_SPAN, TARGET_SPAN, size=2)
            if all(np.linalg.norm(candidate - t) >= TARGET_MIN_SEPARATION for t in targets):
                targets.append(candidate)
                if len(targets) == len(COLOR_NAMES):
                    return np.stack(targets)
        raise RuntimeError("could not place the targets; the layout constants are inconsistent")

    @staticmethod
    def _sample_start(rng: np.random.Generator, target: np.ndarray) -> np.ndarray:
        for _ in range(10_000):
            candidate = rng.uniform(-EE_SPAN, EE_SPAN, size=2)
            if np.linalg.norm(candidate - target) >= EE_MIN_START_DISTANCE:
                return candidate
        raise RuntimeError("could not place the end effector; the layout constants are inconsistent")

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        """Apply one action.

        Parameters
        ----------
        action : numpy.ndarray
            ``(7,)`` = ``[dx, dy, dz, droll, dpitch, dyaw, gripper]``; only ``dx``, ``dy`` (clipped to
            ``[-0.1, 0.1]``) and the sign of ``gripper`` have an effect.

        Returns
        -------
        observation : dict
            The observation after the step.
        success : bool
            True when the end effector is within 0.05 of the named target with the gripper closed.
        """
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(f"action must be a finite array of shape ({ACTION_DIM},), got {action!r}")
        delta = np.clip(action[:2], -MAX_STEP, MAX_STEP)
        new_position = np.clip(self.position + delta, -1.0, 1.0)
        self.velocity = new_position - self.position
        self.position = new_position
        self.gripper = 1.0 if action[6] > 0 else -1.0
        return self.observation(), self.is_success()

    def is_success(self) -> bool:
        """Whether the current state is a success.

        Returns
        -------
        bool
            True when the end effector is within 0.05 of the target with the gripper closed.
        """
        close = float(np.linalg.norm(self.position - self.target)) <= SUCCESS_RADIUS
        return bool(close and self.gripper > 0)

    def observation(self) -> dict[str, np.ndarray]:
        """Render the current observation.

        Returns
        -------
        dict
            ``"image"``, ``"wrist_image"`` (uint8 ``(S, S, 3)``) and ``"state"`` (float32 ``(8,)``).
        """
        if self._agent_background is None:
            raise RuntimeError("call reset() before observation()")
        image = self._agent_background.copy()
        self._draw_end_effector(image, self._gx, self._gy)
        wx = self.position[0] + self._gx / WRIST_ZOOM
        wy = self.position[1] + self._gy / WRIST_ZOOM
        wrist = self._render_scene(wx, wy)
        self._draw_end_effector(wrist, wx, wy)
        gx, gy = self.position[0] + goal_lens(self._gx), self.position[1] + goal_lens(self._gy)
        goal = self._render_scene(gx, gy, only=self.task_index)
        self._draw_end_effector(goal, gx, gy, ring=True)
        state = np.array(
            [*self.position, *(self.target - self.position), self.gripper, 0.0, 0.0, 0.0], dtype=np.float32
        )
        return {"image": image, "wrist_image": wrist, "goal_image": goal, "state": state}

    def _render_scene(self, x: np.ndarray, y: np.ndarray, only: int | None = None) -> np.ndarray:
        """Arena and targets (target ``only`` alone when given) at the world coordinates ``(x, y)`` of each pixel."""
        image = np.empty(x.shape + (3,), dtype=np.uint8)
        inside = (np.abs(x) <= 1.0) & (np.abs(y) <= 1.0)
        image[...] = OUTSIDE_COLOR
        image[inside] = ARENA_COLOR
        r2 = TARGET_RADIUS**2
        for k, (name, (tx, ty)) in enumerate(zip(COLOR_NAMES, self.targets, strict=True)):
            if only is None or k == only:
                image[(x - tx) ** 2 + (y - ty) ** 2 <= r2] = COLORS[name]
        return image

    def _draw_end_effector(self, image: np.ndarray, x: np.ndarray, y: np.ndarray, ring: bool = False) -> None:
        ex, ey = self.position
        colour = EE_CLOSED_COLOR if self.gripper > 0 else EE_OPEN_COLOR
        d2 = (x - ex) ** 2 + (y - ey) ** 2
        image[(d2 <= EE_RADIUS**2) & (d2 >= (0.6 * EE_RADIUS) ** 2 if ring else True)] = colour


def goal_lens(u: np.ndarray | float) -> np.ndarray:
    """World offset seen at pixel offset ``u`` (in [-1, 1], per axis) from the goal view's centre: 0.7 u + 1.3 u^3."""
    u = np.asarray(u, dtype=np.float64)
    return GOAL_LENS[0] * u + GOAL_LENS[1] * u**3


def expert_action(env: ToyEnv) -> np.ndarray:
    """The scripted expert: a proportional controller toward the named target.

    The translation is ``0.5 * (target - position)`` plus Gaussian noise (std 0.005, drawn from
    ``env.noise_rng``), scaled down so neither axis exceeds :data:`MAX_STEP`. The gripper command is
    +1 (close) once the end effector is within :data:`SUCCESS_RADIUS` of the target, else -1.

    Parameters
    ----------
    env : ToyEnv
        An environment after :meth:`ToyEnv.reset`; its noise generator advances by two draws.

    Returns
    -------
    numpy.ndarray
        float32 ``(7,)`` action ``[dx, dy, 0, 0, 0, 0, gripper]``.
    """
    offset = env.target - env.position
    move = EXPERT_GAIN * offset + env.noise_rng.normal(0.0, EXPERT_NOISE, size=2)
    largest = float(np.max(np.abs(move)))
    if largest > MAX_STEP:
        move = move * (MAX_STEP / largest)
    action = np.zeros(ACTION_DIM, dtype=np.float32)
    action[:2] = move
    action[6] = 1.0 if float(np.linalg.norm(offset)) <= SUCCESS_RADIUS else -1.0
    return action


def episode_seed(seed: int, episode_index: int) -> int:
    """Derive the environment seed of one episode of a toy dataset.

    Parameters
    ----------
    seed : int
        The dataset seed given to :func:`make_toy_dataset`.
    episode_index : int
        The episode's index ``k``.

    Returns
    -------
    int
        ``numpy.random.default_rng([seed, k]).integers(2**31)``, a non-negative int.
    """
    return int(np.random.default_rng([int(seed), int(episode_index)]).integers(2**31))


def rollout_episode(seed: int, task_index: int, *, image_size: int = 64, max_steps: int = 60) -> dict[str, Any]:
    """Roll the scripted expert out for one episode, exactly as :func:`make_toy_dataset` records it.

    Frame ``t`` holds the observation before step ``t`` and the action taken from it. Recording stops
    3 frames after the first successful step, or after ``max_steps`` frames.

    Parameters
    ----------
    seed : int
        Environment seed (see :func:`episode_seed`).
    task_index : int
        Index into :data:`TASKS`.
    image_size : int, default 64
        Rendered image size.
    max_steps : int, default 60
        Maximum number of frames.

    Returns
    -------
    dict
        ``"image"``, ``"wrist_image"``, ``"goal_image"`` (uint8 ``(T, S, S, 3)``), ``"state"`` (float32 ``(T, 8)``),
        ``"action"`` (float32 ``(T, 7)``), ``"targets"`` (``(4, 2)``), ``"task"`` (str) and
        ``"success_step"`` (the frame whose action first reached success, or None).
    """
    if int(max_steps) != max_steps or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    env = ToyEnv(image_size)
    obs = env.reset(seed, task_index)
    frames: dict[str, list[np.ndarray]] = {"image": [], "wrist_image": [], "goal_image": [], "state": [], "action": []}
    success_step: int | None = None
    for t in range(int(max_steps)):
        action = expert_action(env)
        for key in ("image", "wrist_image", "goal_image", "state"):
            frames[key].append(obs[key])
        frames["action"].append(action)
        if success_step is not None and t - success_step >= EXTRA_FRAMES_AFTER_SUCCESS:
            break
        obs, success = env.step(action)
        if success and success_step is None:
            success_step = t
    out: dict[str, np.ndarray | str | int | None] = {k: np.stack(v) for k, v in frames.items()}
    out.update(targets=env.targets.copy(), task=env.task, success_step=success_step)
    return out


def toy_features(image_size: int = 64, goal_camera: bool = False) -> dict[str, dict]:
    """The LeRobot feature specification of the toy dataset (``goal_camera``: with the goal view), as
    ``LeRobotDataset.create`` expects it: feature name -> ``{"dtype", "shape", "names"}``."""
    image = {"dtype": "video", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
    state_names = ["x", "y", "ox", "oy", "gripper", "pad_0", "pad_1", "pad_2"]
    action_names = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    cameras = (IMAGE_KEY, WRIST_IMAGE_KEY, GOAL_IMAGE_KEY) if goal_camera else (IMAGE_KEY, WRIST_IMAGE_KEY)
    return {
        **{key: dict(image) for key in cameras},
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": state_names},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": action_names},
    }


def _rgb_encoder():
    """The RGB encoder config: lerobot's defaults, single-threaded, with a codec this PyAV build has.

    lerobot 0.6.1 encodes with libsvtav1 (AV1, crf 30, GOP 2, preset 12) by default; when a PyAV build
    lacks it we fall back to the next of :data:`PREFERRED_CODECS` it has. ``encoder_threads=1`` (set
    in :func:`make_toy_dataset`) pins SVT-AV1's ``lp``/x264's ``threads`` so that encoded frames do not
    depend on the machine's core count.
    """
    from lerobot.configs import RGBEncoderConfig
    from lerobot.datasets import detect_available_encoders_pyav

    available = detect_available_encoders_pyav(list(PREFERRED_CODECS))
    if not available:
        raise RuntimeError(f"none of the video encoders {PREFERRED_CODECS} is available in PyAV")
    return RGBEncoderConfig(vcodec=available[0])


@contextlib.contextmanager
def _quiet_encoding() -> Iterator[None]:
    """Silence a build's ~350 lines of chatter: SVT-AV1's banner (C stderr; ``SVT_LOG=1`` keeps errors,
    a caller's own SVT_LOG wins), a ``datasets`` "Map" bar per episode, and FFmpeg's notes (lerobot's
    encoder calls ``av.logging.restore_default_callback()``, so FFmpeg prints to stderr thereafter)."""
    import av.logging
    import datasets.utils as ds_utils

    svt_was_set = "SVT_LOG" in os.environ
    bars_were_enabled = not ds_utils.are_progress_bars_disabled()
    os.environ.setdefault("SVT_LOG", "1")
    ds_utils.disable_progress_bars()
    av.logging.set_libav_level(av.logging.ERROR)
    try:
        yield
    finally:
        av.logging.set_libav_level(av.logging.INFO)  # FFmpeg's default level
        if bars_were_enabled:
            ds_utils.enable_progress_bars()
        if not svt_was_set:
            os.environ.pop("SVT_LOG", None)


def make_toy_dataset(
    out: str | Path,
    *,
    episodes: int = 8,
    seed: int = 0,
    image_size: int = 64,
    fps: int = 10,
    repo_id: str = "cachekit/toy",
    max_steps: int = 60,
    goal_camera: bool = False,
) -> Path:
    """Record the scripted expert as a LeRobot v3.0 dataset with lerobot's own writer.

    Episode ``k`` resets :class:`ToyEnv` with ``episode_seed(seed, k)`` on task ``k % 4`` and records
    :func:`rollout_episode`; videos are encoded by lerobot (libsvtav1 by default, see
    :data:`PREFERRED_CODECS`) single-threaded, one camera after the other.

    Determinism: the same arguments always give bitwise-identical parquet data (states, actions,
    tasks, timestamps, episode lengths). With libsvtav1 (lerobot's default, used whenever PyAV has
    it) the MP4 files, hence the decoded frames, are bitwise identical too on the same machine and
    library versions (checked with and without ``lp=1``); not across CPUs or SVT-AV1 builds. With
    the h264 fallback they are not: x264 gave run-to-run differences in a few frames even with
    ``threads=1``; then only the parquet data is reproducible.

    Parameters
    ----------
    out : str or pathlib.Path
        Dataset root to create; must not exist or be an empty directory.
    episodes : int, default 8
        Number of episodes.
    seed : int, default 0
        Dataset seed.
    image_size : int, default 64
        Height and width of both camera views.
    fps : int, default 10
        Frame rate stored in the dataset.
    repo_id : str, default "cachekit/toy"
        Repository id written into the metadata (nothing is uploaded).
    max_steps : int, default 60
        Maximum frames per episode.
    goal_camera : bool, default False
        Also record ``observation.images.goal_image`` (the CogACT toy teacher's view, see :class:`ToyEnv`).

    Returns
    -------
    pathlib.Path
        The dataset root (``out``).

    Raises
    ------
    FileExistsError
        If ``out`` exists and is not an empty directory.
    """
    out = Path(out)
    limits = (("episodes", episodes, 1), ("fps", fps, 1), ("max_steps", max_steps, 1), ("seed", seed, 0))
    for name, value, least in (*limits, ("image_size", image_size, 16)):
        if int(value) != value or value < least:
            raise ValueError(f"{name} must be an integer >= {least}, got {value!r}")
    if out.exists():
        if not out.is_dir() or any(out.iterdir()):
            raise FileExistsError(f"refusing to overwrite existing path: {out}")
        out.rmdir()  # LeRobotDatasetMetadata.create insists on creating the root itself

    from lerobot.datasets import LeRobotDataset, VideoEncodingManager

    rgb_encoder = _rgb_encoder()
    try:
        dataset = LeRobotDataset.create(
            repo_id=repo_id,
            fps=int(fps),
            features=toy_features(image_size, goal_camera),
            root=out,
            robot_type="cachekit_toy_2d",
            use_videos=True,
            video_backend="pyav",  # avoids probing torchcodec, which warns loudly when it cannot load
            rgb_encoder=rgb_encoder,
            encoder_threads=1,
        )
        # VideoEncodingManager (what lerobot's recorder uses) finalizes the dataset, i.e. writes the
        # parquet footers and episode metadata, and removes the then-empty images/ staging folder.
        with _quiet_encoding(), VideoEncodingManager(dataset):
            for k in range(int(episodes)):
                ep = rollout_episode(
                    episode_seed(seed, k), k % len(TASKS), image_size=image_size, max_steps=max_steps
                )
                for t in range(len(ep["state"])):
                    goal = {GOAL_IMAGE_KEY: ep["goal_image"][t]} if goal_camera else {}
                    dataset.add_frame(
                        {
                            IMAGE_KEY: ep["image"][t],
                            WRIST_IMAGE_KEY: ep["wrist_image"][t],
                            **goal,
                            "observation.state": ep["state"][t],
                            "action": ep["action"][t],
                            "task": ep["task"],
                        }
                    )
                # parallel_encoding=True forks a process pool per episode: slower for tiny videos.
                dataset.save_episode(parallel_encoding=False)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)  # we created out (it was absent or empty)
        raise
    return out


def load_toy_dataset(
    root: str | Path,
    *,
    delta_timestamps: dict[str, list[float]] | None = None,
    repo_id: str = "cachekit/toy",
    return_uint8: bool = False,
    video_backend: str = "pyav",
) -> LeRobotDataset:
    """Open a toy dataset from disk with ``LeRobotDataset``, without touching the Hub.

    Parameters
    ----------
    root : str or pathlib.Path
        Dataset root written by :func:`make_toy_dataset`.
    delta_timestamps : dict or None, optional
        Passed to ``LeRobotDataset`` (e.g. ``{"action": [k / fps for k in range(8)]}``).
    repo_id : str, default "cachekit/toy"
        Repository id (only a label for a local dataset).
    return_uint8 : bool, default False
        Return video frames as uint8 ``(C, H, W)`` instead of float32 in ``[0, 1]``.
    video_backend : str, default "pyav"
        lerobot's video decoder ("pyav" or "torchcodec").

    Returns
    -------
    lerobot.datasets.LeRobotDataset
        The dataset in read mode.

    Raises
    ------
    FileNotFoundError
        If ``root`` holds no ``meta/info.json`` (lerobot would otherwise try the Hub).
    """
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(f"no LeRobot dataset at {root} (meta/info.json missing)")
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(
        repo_id,
        root=root,
        delta_timestamps=delta_timestamps,
        video_backend=video_backend,
        return_uint8=return_uint8,
    )


if __name__ == "__main__":  # the one CLI has this (python -m cachekit.toy had other flags)
    raise SystemExit("python -m cachekit.toy is now `cachekit toy-dataset OUT [--episodes N] [--seed S] "
                     "[--image-size PX] [--fps F] [--max-steps N]` (the same flags, one CLI)")
