"""Tests of cachekit.toy: the environment, the expert and the LeRobot v3.0 dataset they record.

Everything is real: the dataset is written by lerobot's writer and read back by ``LeRobotDataset``
(offline). The dataset is built once per module; the whole file runs in ~15 s on 2 cores, most of it
importing lerobot.
"""

from __future__ import annotations

import os

os.environ["HF_HUB_OFFLINE"] = "1"  # before anything imports huggingface_hub: never reach the Hub

import json
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch

from cachekit import toy

FPS = 10
EPISODES = 8
SEED = 0
SIZE = 64
CHUNK = 8
KEYS = (toy.IMAGE_KEY, toy.WRIST_IMAGE_KEY)
RAW_KEY = {toy.IMAGE_KEY: "image", toy.WRIST_IMAGE_KEY: "wrist_image"}
# Video is lossy (AV1, crf 30, yuv420p). Measured on this build of the default dataset: mean absolute
# difference 2.5 levels over all frames (both cameras), worst single frame 3.3 (agent view) and 6.0
# (wrist view; its discs are 3x larger, so more chroma edges). Bounds leave headroom for other builds.
MEAN_ABS_DIFF_ALL = 4.0
MEAN_ABS_DIFF_FRAME = 9.0


def read_data(root: Path) -> dict[str, np.ndarray]:
    """The frame table of a dataset, read with pyarrow (independently of lerobot's reader)."""
    files = sorted((root / "data").rglob("*.parquet"))
    table = pa.concat_tables([pq.read_table(f) for f in files])
    out = {}
    for name in ("observation.state", "action"):
        out[name] = np.asarray(table.column(name).to_pylist(), dtype=np.float32)
    for name in ("episode_index", "frame_index", "index", "task_index"):
        out[name] = table.column(name).to_numpy()
    out["timestamp"] = table.column("timestamp").to_numpy()
    return out


def episode_lengths(data: dict[str, np.ndarray]) -> list[int]:
    return np.bincount(data["episode_index"]).tolist()


BUILD_SECONDS: list[float] = []  # the root fixture's build time, for test_default_dataset_builds_in_seconds


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    start = time.perf_counter()
    out = toy.make_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", episodes=EPISODES, seed=SEED)
    BUILD_SECONDS.append(time.perf_counter() - start)
    return out


@pytest.fixture(scope="module")
def again(tmp_path_factory) -> Path:
    """A second build of the default dataset, same seed."""
    return toy.make_toy_dataset(tmp_path_factory.mktemp("again") / "ds", episodes=EPISODES, seed=SEED)


@pytest.mark.timing
def test_default_dataset_builds_in_seconds(root):
    # The brief: "the default (8 episodes) must build in a few seconds" (measured ~1.2 s here,
    # lerobot's import excluded; the first call also pays a few seconds of imports).
    assert BUILD_SECONDS and BUILD_SECONDS[0] < 30


@pytest.fixture(scope="module")
def rollouts() -> list[dict]:
    return [
        toy.rollout_episode(toy.episode_seed(SEED, k), k % 4, image_size=SIZE) for k in range(EPISODES)
    ]


@pytest.fixture(scope="module")
def dataset(root):
    return toy.load_toy_dataset(root)


@pytest.fixture(scope="module")
def dataset_uint8(root):
    return toy.load_toy_dataset(root, return_uint8=True)


# ── the dataset, through lerobot ──────────────────────────────────────────────────────────────────


def test_loads_as_lerobot_v30(root, dataset, rollouts):
    from lerobot.datasets import LeRobotDataset

    assert isinstance(dataset, LeRobotDataset)
    meta = dataset.meta
    # lerobot 0.6.1: meta.info is a DatasetInfo dataclass; info["..."] still works but is deprecated
    assert meta.info.codebase_version == "v3.0"
    assert json.loads((root / "meta" / "info.json").read_text())["codebase_version"] == "v3.0"
    assert meta.fps == FPS
    lengths = [len(r["state"]) for r in rollouts]
    assert meta.total_episodes == EPISODES == dataset.num_episodes
    assert meta.total_frames == sum(lengths) == len(dataset)
    assert [int(n) for n in meta.episodes["length"]] == lengths
    assert set(meta.video_keys) == set(KEYS)
    assert sorted(meta.tasks.index) == sorted(toy.TASKS)
    for key in KEYS:
        ft = meta.features[key]
        assert ft["dtype"] == "video"
        assert tuple(ft["shape"]) == (SIZE, SIZE, 3)
        assert ft["names"] == ["height", "width", "channels"]
        assert ft["info"]["video.height"] == ft["info"]["video.width"] == SIZE
    assert meta.features["observation.state"]["dtype"] == "float32"
    assert tuple(meta.features["observation.state"]["shape"]) == (8,)
    assert meta.features["action"]["dtype"] == "float32"
    assert tuple(meta.features["action"]["shape"]) == (7,)
    assert not (root / "images").exists()  # the PNG staging folder is cleaned up


def test_getitem_types_and_layout(dataset, dataset_uint8):
    for idx in (0, len(dataset) // 2, len(dataset) - 1):
        item, item8 = dataset[idx], dataset_uint8[idx]
        for key in KEYS:
            frame, frame8 = item[key], item8[key]
            # lerobot returns channel-first float32 in [0, 1] by default, uint8 with return_uint8
            assert frame.dtype == torch.float32 and frame.shape == (3, SIZE, SIZE)
            assert frame8.dtype == torch.uint8 and frame8.shape == (3, SIZE, SIZE)
            assert 0.0 <= frame.min() and frame.max() <= 1.0
            assert torch.equal(frame, frame8.to(torch.float32) / 255)
        assert item["observation.state"].dtype == torch.float32 and item["observation.state"].shape == (8,)
        assert item["action"].dtype == torch.float32 and item["action"].shape == (7,)
        assert item["task"] == toy.TASKS[int(item["episode_index"]) % 4]
        assert item["timestamp"].item() == pytest.approx(int(item["frame_index"]) / FPS, abs=1e-6)


def test_parquet_matches_rollouts(root, rollouts):
    data = read_data(root)
    assert episode_lengths(data) == [len(r["state"]) for r in rollouts]
    np.testing.assert_array_equal(data["index"], np.arange(len(data["index"])))
    start = 0
    for r in rollouts:
        n = len(r["state"])
        sl = slice(start, start + n)
        np.testing.assert_array_equal(data["observation.state"][sl], r["state"])
        np.testing.assert_array_equal(data["action"][sl], r["action"])
        np.testing.assert_array_equal(data["frame_index"][sl], np.arange(n))
        assert len(set(data["task_index"][sl].tolist())) == 1
        start += n


def test_decoded_frames_match_rendering(dataset_uint8, rollouts):
    meta = dataset_uint8.meta
    per_frame = []
    for k, r in enumerate(rollouts):
        first = int(meta.episodes[k]["dataset_from_index"])
        for t in range(len(r["state"])):
            item = dataset_uint8[first + t]
            for key in KEYS:
                decoded = item[key].permute(1, 2, 0).numpy().astype(np.int16)
                rendered = r[RAW_KEY[key]].astype(np.int16)
                diff = float(np.abs(decoded - rendered[t]).mean())
                per_frame.append(diff)
                assert diff < MEAN_ABS_DIFF_FRAME, (k, t, key, diff)
                # frame alignment: where neighbouring renders differ clearly, the decoded frame
                # is closer to its own render than to the neighbours
                for s in (t - 1, t + 1):
                    if 0 <= s < len(rendered):
                        gap = float(np.abs(rendered[s] - rendered[t]).mean())
                        if gap > 2 * MEAN_ABS_DIFF_FRAME:
                            assert diff < float(np.abs(decoded - rendered[s]).mean()), (k, t, s)
    assert np.mean(per_frame) < MEAN_ABS_DIFF_ALL


def test_action_chunks_and_padding(root, rollouts):
    ds = toy.load_toy_dataset(root, delta_timestamps={"action": [k / FPS for k in range(CHUNK)]})
    index = 0
    for r in rollouts:
        n = len(r["action"])
        for t in range(n):
            item = ds[index]
            remaining = n - 1 - t  # steps left after this frame in the episode
            expected_pad = np.array([j > remaining for j in range(CHUNK)])
            assert int(expected_pad.sum()) == max(0, CHUNK - 1 - remaining)
            expected_chunk = r["action"][np.minimum(t + np.arange(CHUNK), n - 1)]
            assert item["action"].shape == (CHUNK, 7)
            np.testing.assert_array_equal(item["action_is_pad"].numpy(), expected_pad)
            np.testing.assert_array_equal(item["action"].numpy(), expected_chunk)
            index += 1
    assert index == len(ds)


# ── determinism and the expert ────────────────────────────────────────────────────────────────────


def test_builds_are_deterministic(root, again, tmp_path):
    a, b = read_data(root), read_data(again)
    assert episode_lengths(a) == episode_lengths(b)
    for name in ("observation.state", "action", "task_index", "timestamp"):
        assert a[name].tobytes() == b[name].tobytes(), name
    other = read_data(toy.make_toy_dataset(tmp_path / "other", episodes=4, seed=SEED + 1))
    n = min(len(a["observation.state"]), len(other["observation.state"]))
    assert not np.array_equal(a["observation.state"][:n], other["observation.state"][:n])


def test_av1_videos_are_bitwise_reproducible(root, again):
    # With libsvtav1 (lerobot's default) the MP4 files, hence the decoded frames, are bitwise equal.
    # The h264 fallback (PyAV builds without SVT-AV1) is documented as not reproducible: then this
    # test says so by skipping, and a build that fell back although SVT-AV1 is there fails it.
    from lerobot.datasets import detect_available_encoders_pyav

    if "libsvtav1" not in detect_available_encoders_pyav(["libsvtav1"]):
        pytest.skip("this PyAV build has no libsvtav1: the toy videos use a fallback codec, not reproducible bitwise")
    ds_a = toy.load_toy_dataset(root, return_uint8=True)
    ds_b = toy.load_toy_dataset(again, return_uint8=True)
    for key in KEYS:
        assert ds_a.meta.features[key]["info"]["video.codec"] == "av1", key
        files_a = sorted((root / "videos" / key).rglob("*.mp4"))
        files_b = sorted((again / "videos" / key).rglob("*.mp4"))
        assert [f.read_bytes() for f in files_a] == [f.read_bytes() for f in files_b], key
        for idx in (0, len(ds_a) // 2, len(ds_a) - 1):
            assert torch.equal(ds_a[idx][key], ds_b[idx][key])


def test_expert_succeeds_with_varied_lengths(root):
    data = read_data(root)
    lengths = episode_lengths(data)
    assert len(set(lengths)) > 1
    start = 0
    for k, n in enumerate(lengths):
        states = data["observation.state"][start : start + n]
        actions = data["action"][start : start + n]
        start += n
        # Replay the recorded actions in a fresh env: it reproduces the recorded states and succeeds.
        env = toy.ToyEnv(SIZE)
        obs = env.reset(toy.episode_seed(SEED, k), k % 4)
        successes = []
        for t in range(n):
            np.testing.assert_array_equal(obs["state"], states[t])
            obs, success = env.step(actions[t])
            successes.append(success)
        first = successes.index(True)  # raises if the expert never succeeded
        assert n == first + 1 + 3, "episodes end 3 frames after the first success"
        last = states[-1]
        assert np.linalg.norm(last[:2] - env.target) <= toy.SUCCESS_RADIUS and last[4] == 1.0
        assert np.all(actions[:, 2:6] == 0) and set(np.unique(actions[:, 6])) <= {-1.0, 1.0}
        assert np.all(np.abs(actions[:, :2]) <= toy.MAX_STEP + 1e-7)


def test_existing_output_is_refused(tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("x")
    with pytest.raises(FileExistsError, match=str(full)):
        toy.make_toy_dataset(full, episodes=1)
    assert (full / "keep.txt").read_text() == "x"
    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(FileExistsError, match=str(a_file)):
        toy.make_toy_dataset(a_file, episodes=1)
    empty = tmp_path / "empty"
    empty.mkdir()
    assert toy.make_toy_dataset(empty, episodes=1, max_steps=5) == empty
    assert toy.load_toy_dataset(empty).meta.total_frames == 5


def test_load_missing_dataset_does_not_touch_the_hub(tmp_path):
    missing = tmp_path / "missing"
    with pytest.raises(FileNotFoundError):
        toy.load_toy_dataset(missing)
    assert not missing.exists()


# ── the environment ───────────────────────────────────────────────────────────────────────────────


def world_to_pixel(x: float, y: float, size: int) -> tuple[int, int]:
    """(row, col) of the pixel containing world point (x, y), from the documented convention."""
    col = int(np.floor((x + 1.0) / 2.0 * size))
    row = int(np.floor((1.0 - y) / 2.0 * size))
    return row, col


@pytest.mark.parametrize("size", [64, 96])
@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_targets_are_drawn_where_they_are(seed, size):
    env = toy.ToyEnv(size)
    obs = env.reset(seed, task_index=seed % 4)
    image = obs["image"]
    assert image.dtype == np.uint8 and image.shape == (size, size, 3)
    clear = toy.TARGET_RADIUS + toy.EE_RADIUS + 4.0 / size  # end effector disc cannot cover it
    for name, (tx, ty) in zip(toy.COLOR_NAMES, env.targets, strict=True):
        if name != toy.COLOR_NAMES[env.task_index] and np.hypot(*(env.position - (tx, ty))) < clear:
            continue
        row, col = world_to_pixel(tx, ty, size)
        assert tuple(image[row, col]) == toy.COLORS[name], (name, row, col)
    named = toy.COLOR_NAMES[env.task_index]
    assert env.task == f"move to the {named} target" == toy.TASKS[env.task_index]
    # the end effector: grey disc in the agent view, centred in the wrist view
    row, col = world_to_pixel(*env.position, size)
    assert tuple(image[row, col]) == (150, 150, 150)
    wrist = obs["wrist_image"]
    assert tuple(wrist[size // 2, size // 2]) == (150, 150, 150)
    # a corner of the arena far from every disc shows the plain dark background
    corners = [(-0.99, -0.99), (-0.99, 0.99), (0.99, -0.99), (0.99, 0.99)]
    discs = np.vstack([env.targets, env.position])
    for cx, cy in corners:
        if np.min(np.hypot(discs[:, 0] - cx, discs[:, 1] - cy)) > 0.3:
            row, col = world_to_pixel(cx, cy, size)
            assert tuple(image[row, col]) == (40, 40, 40)


def test_wrist_view_is_a_3x_zoom():
    env = toy.ToyEnv(SIZE)
    env.reset(7, 0)
    # put the end effector next to the red target: the target appears in the wrist view at 3x scale
    env.position = env.target + np.array([0.15, 0.0])
    wrist = env.observation()["wrist_image"]
    # target centre, relative to the end effector, in wrist-view world units
    row, col = world_to_pixel(-0.15 * 3, 0.0, SIZE)
    assert tuple(wrist[row, col]) == toy.COLORS["red"]
    # target radius 0.12 -> 0.36 half-extent in the zoomed frame: just outside it is background
    row, col = world_to_pixel(-0.15 * 3 - 0.36 - 0.08, 0.0, SIZE)
    assert tuple(wrist[row, col]) != toy.COLORS["red"]


@pytest.mark.parametrize("seed", [0, 3, 11])
def test_goal_view_shows_only_the_named_target_where_the_lens_puts_it(seed):
    """The goal view (the CogACT toy teacher's camera): centred on the end effector (a ring), only the
    named target drawn, at the pixel offset u with goal_lens(u) = target - position (per axis)."""
    from cachekit.toy_cogact import goal_pixel_offset

    env = toy.ToyEnv(SIZE)
    env.reset(seed, task_index=seed % 4)
    env.position = env.target + np.array([-0.3, 0.2])  # the target 0.3 right of and 0.2 below the end effector
    goal = env.observation()["goal_image"]
    u = goal_pixel_offset(np.array([0.3, -0.2]))
    np.testing.assert_allclose(toy.goal_lens(u), [0.3, -0.2], atol=1e-12)  # the lens's inverse, independently
    # by hand: 0.7 u + 1.3 u^3 = 0.3 at u = 0.34937... (0.24456 + 0.05544); pixel (x, y) = (u, -v) in [-1, 1]
    assert 0.3493 < u[0] < 0.3494 and abs(0.7 * 0.34937 + 1.3 * 0.34937**3 - 0.3) < 1e-4
    col, row = int((u[0] + 1) / 2 * SIZE), int((1 - u[1]) / 2 * SIZE)
    named = toy.COLORS[toy.COLOR_NAMES[env.task_index]]
    assert tuple(goal[row, col]) == named
    colours = {tuple(c) for c in goal.reshape(-1, 3)}
    others = {toy.COLORS[n] for n in toy.COLOR_NAMES} - {named}
    assert not colours & others and named in colours  # the other three targets are not drawn
    c = SIZE // 2  # the end effector is a ring at the centre: grey (open) around, background inside
    assert tuple(goal[c, c]) != (150, 150, 150) and (150, 150, 150) in colours
    env.gripper = 1.0
    assert (255, 255, 255) in {tuple(x) for x in env.observation()["goal_image"].reshape(-1, 3)}
    assert np.array_equal(goal_pixel_offset(np.array([9.0, -9.0])), [1.5, -1.5])  # out of view: clipped


def test_goal_camera_is_recorded_only_when_asked(tmp_path):
    plain = toy.toy_features(32)
    assert toy.GOAL_IMAGE_KEY not in plain and toy.toy_features(32, goal_camera=True).keys() - plain.keys() == {
        toy.GOAL_IMAGE_KEY
    }
    root = toy.make_toy_dataset(tmp_path / "g", episodes=1, seed=0, image_size=32, max_steps=6, goal_camera=True)
    item = toy.load_toy_dataset(root, return_uint8=True)[2]
    ep = toy.rollout_episode(toy.episode_seed(0, 0), 0, image_size=32, max_steps=6)
    decoded = item[toy.GOAL_IMAGE_KEY].permute(1, 2, 0).numpy().astype(np.int16)
    assert float(np.abs(decoded - ep["goal_image"][2].astype(np.int16)).mean()) < MEAN_ABS_DIFF_FRAME


def test_step_semantics():
    env = toy.ToyEnv(SIZE)
    obs = env.reset(11, 2)
    assert obs["state"].dtype == np.float32 and obs["state"].shape == (8,)
    assert obs["state"][4] == -1.0 and np.all(obs["state"][5:] == 0)
    start = env.position.copy()
    big = np.array([5.0, -5.0, 0, 0, 0, 0, 1.0], dtype=np.float32)
    obs, _ = env.step(big)
    moved = env.position - start
    expected = np.clip(start + [0.1, -0.1], -1, 1) - start
    np.testing.assert_allclose(moved, expected)
    np.testing.assert_allclose(obs["state"][:2], env.position.astype(np.float32))
    np.testing.assert_allclose(obs["state"][2:4], (env.target - env.position).astype(np.float32), rtol=1e-6)
    assert obs["state"][4] == 1.0 and tuple(obs["image"][world_to_pixel(*env.position, SIZE)]) == (
        255,
        255,
        255,
    )
    with pytest.raises(ValueError):
        env.step(np.zeros(6, dtype=np.float32))
    with pytest.raises(ValueError):
        env.step(np.full(7, np.nan, dtype=np.float32))
    # reset is deterministic, including the expert's noise stream
    a = toy.ToyEnv(SIZE)
    b = toy.ToyEnv(SIZE)
    oa, ob = a.reset(5, 1), b.reset(5, 1)
    for _ in range(5):
        np.testing.assert_array_equal(oa["image"], ob["image"])
        np.testing.assert_array_equal(oa["wrist_image"], ob["wrist_image"])
        act_a, act_b = toy.expert_action(a), toy.expert_action(b)
        np.testing.assert_array_equal(act_a, act_b)
        (oa, _), (ob, _) = a.step(act_a), b.step(act_b)


@pytest.mark.timing
def test_rendering_is_fast():
    env = toy.ToyEnv(SIZE)
    env.reset(0, 0)
    env.observation()
    n = 200
    start = time.perf_counter()
    for _ in range(n):
        env.observation()
    # both views together: ~0.2 ms here; the bound only guards against a non-vectorised renderer
    assert (time.perf_counter() - start) / n < 2e-3
