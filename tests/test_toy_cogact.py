"""The CogACT toy teacher's two stages (cachekit.toy_cogact) and the goal view's way into a rollout."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cachekit.teachers import load_teacher
from cachekit.toy import TASKS, ToyEnv, goal_lens
from cachekit.toy_cogact import goal_pixel_offset, pretrain_vlm, scene_batch, train_action_head


@pytest.fixture(autouse=True)
def one_thread():
    """One intra-op thread, as the demo runs these (on 2 shared cores two threads run several times slower)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _weights(t):
    return {k: v.clone() for k, v in t.model.state_dict().items()}


def test_scene_batch_points_at_the_named_target():
    """Pre-training scenes: the goal view as primary input, the instruction's tokens, and the target's pixel
    offset, which the lens maps back onto the world offset from the end effector to the named target."""
    t = load_teacher("tiny-cogact")
    env, rng = ToyEnv(64), np.random.default_rng(3)
    batch, target = scene_batch(t, env, rng, 5)
    assert batch["inputs/image_primary"].shape == (5, 32, 32, 3) and batch["inputs/image_primary"].dtype == torch.uint8
    assert target.shape == (5, 2) and batch["inputs/token_ids"].shape == (5, t.config.max_prompt_tokens)
    # the last scene is the env's current one: its target and the instruction it was drawn with
    np.testing.assert_allclose(goal_lens(target[-1].numpy().astype(np.float64)), env.target - env.position, atol=1e-6)
    n = int(batch["inputs/attention_mask"][-1].sum())
    assert batch["inputs/token_ids"][-1, :n].tolist() == t.tokenize(TASKS[env.task_index])
    view = t.prepare_image(env.observation()["goal_image"])
    np.testing.assert_array_equal(batch["inputs/image_primary"][-1].numpy(), view)
    assert np.isclose(goal_pixel_offset(np.array(goal_lens(0.8)))[()], 0.8)


def test_pretrain_vlm_trains_the_vlm_alone_and_is_deterministic():
    runs = []
    for _ in range(2):
        t = load_teacher("tiny-cogact")
        before = _weights(t)
        losses = pretrain_vlm(t, steps=4, batch_size=3, seed=5)
        runs.append((losses, _weights(t)))
    (l1, w1), (l2, w2) = runs
    assert len(l1) == 4 and l1 == l2 and all(torch.equal(w1[k], w2[k]) for k in w1)
    dit = [k for k in w1 if k.startswith("action_model.")]
    # the backbone's blocks, the projector and the towers' first block (features come from the second-to-last)
    parts = ("language_model.model.layers.", "projector.", "vision_backbone.featurizers.")
    body = [k for k in w1 if k.startswith(parts)
            and ".blocks.1." not in k and ".norm." not in k and "attn_pool" not in k]
    assert dit and all(torch.equal(w1[k], before[k]) for k in dit)
    assert len(body) > 50 and all(not torch.equal(w1[k], before[k]) for k in body)
    with pytest.raises(ValueError, match="CogACT-family teacher, got 'oft'"):
        pretrain_vlm(load_teacher("tiny-oft"), steps=1)


def _probe_r2(t, batch, target) -> float:
    """Held-out R^2 of an independent least-squares probe from the cognition feature to the pointing target."""
    with torch.no_grad():
        feats = t.cognition(batch).float().numpy()
    X, y = np.c_[feats, np.ones(len(feats))], target.numpy()
    fit, test = slice(0, 192), slice(192, None)
    w = np.linalg.lstsq(X[fit], y[fit], rcond=None)[0]
    return float(1 - ((X[test] @ w - y[test]) ** 2).sum() / ((y[test] - y[fit].mean(0)) ** 2).sum())


def test_pretraining_learns_to_point():
    """200 steps make the cognition feature point at the named target on fresh scenes far better than the
    preset's random features do (measured: probe R^2 0.50 against 0.22)."""
    scenes = scene_batch(load_teacher("tiny-cogact"), ToyEnv(64), np.random.default_rng(99), 256)
    untrained = _probe_r2(load_teacher("tiny-cogact"), *scenes)
    t = load_teacher("tiny-cogact")
    pretrain_vlm(t, steps=200, batch_size=16, seed=0)
    trained = _probe_r2(t, *scenes)
    assert trained > 0.4 and trained > untrained + 0.15, (trained, untrained)


def test_train_action_head_from_a_cache(toy_root, tmp_path):
    from cachekit.build import BuildOptions, build

    cache = tmp_path / "c.zarr"
    build(BuildOptions(dataset=str(toy_root), teacher="tiny-cogact", out=str(cache), num_workers=0, progress=False))
    runs = []
    for _ in range(2):
        t = load_teacher("tiny-cogact")
        before = _weights(t)
        losses = train_action_head(t, str(cache), steps=120, seed=1)
        runs.append((losses, _weights(t)))
    (l1, w1), (l2, w2) = runs
    assert l1 == l2 and all(torch.equal(w1[k], w2[k]) for k in w1)
    changed = {k for k in w1 if not torch.equal(w1[k], before[k])}
    assert changed and all(k.startswith("action_model.") for k in changed)  # the backbone stays frozen
    assert np.mean(l1[-20:]) < 0.5 * np.mean(l1[:20])  # noise prediction improves from the random DiT


def test_rollout_reads_the_camera_the_build_mapped(tmp_path, toy_root):
    """A model built on the goal view is rolled out on it without --map: the --stats cache's key map says so
    (toy world only); --map still overrides it, and other worlds keep the defaults."""
    from cachekit.loop.rollout import build_cameras
    from cachekit.toy import make_toy_dataset

    from .conftest import run_cli

    data = make_toy_dataset(tmp_path / "g", episodes=1, seed=0, max_steps=6, goal_camera=True)
    cache = tmp_path / "c.zarr"
    run_cli("build", "--dataset", str(data), "--teacher", "tiny-cogact", "--out", str(cache), "--map",
            "primary=observation.images.goal_image", "--num-workers", "0", "--quiet")
    assert build_cameras("toy", str(cache)) == {"primary": "goal_image"}
    assert build_cameras("libero_10", str(cache)) == {} and build_cameras("toy", None) == {}
    assert build_cameras("toy", str(data)) == {}  # a dataset root: no build, no key map
    plain = tmp_path / "p.zarr"
    run_cli("build", "--dataset", str(toy_root), "--teacher", "tiny-oft", "--out", str(plain), "--num-workers", "0",
            "--quiet")
    assert build_cameras("toy", str(plain)) == {"primary": "image", "wrist": "wrist_image"}
    run_cli("init-teacher", "tiny-cogact", str(tmp_path / "m"))
    args = ["rollout", "--model", str(tmp_path / "m"), "--stats", str(cache), "--episodes", "2", "--variants", "2",
            "--max-steps", "6", "--quiet", "--json"]
    runs = {}
    for name, extra in (("auto", []), ("goal", ["--map", "primary=goal_image"]), ("agent", ["--map", "primary=image"])):
        out = json.loads(run_cli(*args, *extra, "--out", str(tmp_path / name)).stdout)
        runs[name] = [{k: v for k, v in o.items() if k != "wall_s"} for o in out["outcomes"]]
    assert runs["auto"] == runs["goal"] and len(runs["auto"]) == 4
    from cachekit.loop.policy import load_policy
    from cachekit.toy import ToyEnv

    env = ToyEnv()
    obs = env.reset(3, 1)
    goal = load_policy(str(tmp_path / "m"), stats=str(cache), cameras={"primary": "goal_image"})
    agent = load_policy(str(tmp_path / "m"), stats=str(cache))
    assert not np.array_equal(goal.chunk(obs, env.task, 1, 0), agent.chunk(obs, env.task, 1, 0))  # it is another view
