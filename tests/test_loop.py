"""Closed loop: rollouts (pairing, determinism, the deployed action path), paired statistics, latency."""

from __future__ import annotations

import json
import math
from math import comb
from pathlib import Path

import numpy as np
import pytest

from cachekit.errors import ConfigError
from cachekit.loop.rollout import Outcome, initial_state_seed, read_outcomes, rollout, write_outcomes
from cachekit.loop.stats import compare, stars
from tests.conftest import run_cli


def outcomes(successes: list[int], *, variants: int = 1, seed: int = 0) -> list[Outcome]:
    """Outcome rows with the given successes, initial state i // variants, variant i % variants."""
    return [Outcome(episode=i, initial_state=i // variants, variant=i % variants, task=f"t{i % variants}",
                    seed=initial_state_seed(seed, i // variants), success=bool(s), steps=5, wall_s=0.0)
            for i, s in enumerate(successes)]


def pair(only_a: int, only_b: int, both: int = 3, neither: int = 2) -> tuple[list[Outcome], list[Outcome]]:
    a = [1] * only_a + [0] * only_b + [1] * both + [0] * neither
    b = [0] * only_a + [1] * only_b + [1] * both + [0] * neither
    return outcomes(a), outcomes(b)


# -- statistics ----------------------------------------------------------------------------------


def exact_mcnemar(b: int, c: int) -> float:
    """Two-sided exact binomial p by hand: twice the smaller tail of Binomial(b + c, 1/2), capped at 1."""
    n = b + c
    tail = sum(comb(n, k) for k in range(min(b, c) + 1)) / 2**n
    return min(1.0, 2 * tail)


@pytest.mark.parametrize(
    ("only_a", "only_b", "expected"),
    [(2, 8, 112 / 1024), (0, 6, 2 / 64), (0, 12, 2 / 4096), (5, 5, 1.0), (7, 1, 18 / 256)],
)
def test_mcnemar_exact_against_binomial_sums(only_a, only_b, expected):
    a, b = pair(only_a, only_b)
    s = compare(a, b)
    assert (s.only_a, s.only_b) == (only_a, only_b)
    assert s.p_mcnemar == pytest.approx(expected, rel=1e-12)
    assert s.p_mcnemar == pytest.approx(exact_mcnemar(only_a, only_b), rel=1e-12)
    n = only_a + only_b + 5
    assert s.episodes == n and s.success_a == only_a + 3 and s.success_b == only_b + 3
    assert s.diff_points == pytest.approx(100 * (only_b - only_a) / n)


def test_no_discordant_pairs_is_p_one():
    a, b = pair(0, 0)
    assert compare(a, b).p_mcnemar == 1.0


def test_stars_thresholds():
    assert [stars(p) for p in (0.2, 0.05, 0.049, 0.01, 0.0099, 0.001, 0.00099, float("nan"))] == [
        "",
        "",
        "*",
        "*",
        "**",
        "**",
        "***",
        "",
    ]


def t3_two_sided(t: float) -> float:
    """Two-sided p of Student's t with 3 degrees of freedom, from its closed-form CDF."""
    x = abs(t) / math.sqrt(3)
    cdf = 0.5 + (x / (1 + x * x) + math.atan(x)) / math.pi
    return 2 * (1 - cdf)


def test_clustered_t_test_against_formula():
    # 4 initial states x 2 variants; B - A per cluster: +0.5, 0, +1, +0.5
    a = outcomes([0, 1, 1, 1, 0, 0, 0, 1], variants=2)
    b = outcomes([1, 1, 1, 1, 1, 1, 1, 1], variants=2)
    diffs = [0.5, 0.0, 1.0, 0.5]
    mean = sum(diffs) / 4
    sd = math.sqrt(sum((d - mean) ** 2 for d in diffs) / 3)
    t = mean / (sd / math.sqrt(4))
    s = compare(a, b, clustered=True)
    assert s.clusters == 4 and s.mean_cluster_diff == pytest.approx(0.5)
    assert s.t == pytest.approx(t, rel=1e-12) and s.t == pytest.approx(math.sqrt(6), rel=1e-12)
    assert s.p_clustered == pytest.approx(t3_two_sided(t), rel=1e-9)
    assert s.p == s.p_clustered  # the clustered p is the one reported and starred
    assert s.p_mcnemar == pytest.approx(exact_mcnemar(0, 4))


def test_clustered_degenerate_differences():
    same = outcomes([1, 0, 1, 0], variants=2)
    assert (compare(same, same, clustered=True).t, compare(same, same, clustered=True).p_clustered) == (0.0, 1.0)
    up = compare(outcomes([0, 0, 0, 0], variants=2), outcomes([1, 1, 1, 1], variants=2), clustered=True)
    assert up.t == math.inf and up.p_clustered == 0.0
    with pytest.raises(ConfigError, match="at least 2 initial states"):
        compare(outcomes([0, 1], variants=2), outcomes([1, 1], variants=2), clustered=True)


def test_unpaired_files_are_refused_naming_the_first_mismatch(tmp_path):
    a = outcomes([1, 0, 1])
    b = outcomes([1, 0, 1], seed=1)
    with pytest.raises(ConfigError, match=r"do not pair: episode 0 is initial state 0 variant 0 \(seed \d+"):
        compare(a, b)
    with pytest.raises(ConfigError, match="3 vs 2 episodes"):
        compare(a, a[:2])


def test_stats_cli_files_json_and_errors(tmp_path):
    from cachekit.loop.rollout import RolloutReport

    a, b = pair(0, 6)
    pa, pb = tmp_path / "a", tmp_path / "b"
    write_outcomes(RolloutReport(model="A", env="toy", seed=0, episodes=11, variants=1, max_steps=5, outcomes=a), pa)
    write_outcomes(RolloutReport(model="B", env="toy", seed=0, episodes=11, variants=1, max_steps=5, outcomes=b), pb)
    assert read_outcomes(tmp_path / "a.csv") == read_outcomes(tmp_path / "a.json") == a
    out = json.loads(run_cli("stats", str(tmp_path / "a.json"), str(tmp_path / "b.csv"), "--json").stdout)
    assert out["p"] == pytest.approx(2 / 64) and out["stars"] == "*" and out["test"] == "McNemar exact"
    text = run_cli("stats", str(tmp_path / "a.json"), str(tmp_path / "b.json")).stdout
    assert "+54.5 points" in text and "p = 0.03125 *" in text
    write_outcomes(
        RolloutReport(
            model="C", env="toy", seed=1, episodes=11, variants=1, max_steps=5, outcomes=outcomes([1] * 11, seed=1)
        ),
        tmp_path / "c",
    )
    bad = run_cli("stats", str(tmp_path / "a.json"), str(tmp_path / "c.json"), check=2)
    assert "do not pair: episode 0" in bad.stderr and len(bad.stderr.strip().splitlines()) == 1
    (tmp_path / "junk.json").write_text("{}")
    assert (
        "not an outcomes file"
        in run_cli("stats", str(tmp_path / "junk.json"), str(tmp_path / "a.json"), check=2).stderr
    )


# -- rollouts --------------------------------------------------------------------------------------


def without_time(report) -> list[tuple]:
    return [(o.episode, o.initial_state, o.variant, o.task, o.seed, o.success, o.steps) for o in report.outcomes]


def test_expert_rollout_is_deterministic_paired_and_held_out():
    from cachekit.loop.policy import ExpertPolicy
    from cachekit.toy import episode_seed

    r1 = rollout(ExpertPolicy(), episodes=6, variants=4, seed=3, progress=False)
    r2 = rollout(ExpertPolicy(), episodes=6, variants=4, seed=3, progress=False)
    assert without_time(r1) == without_time(r2)
    assert r1.success_rate == 1.0  # the scripted expert solves every episode of the toy world
    assert [(o.initial_state, o.variant) for o in r1.outcomes] == [(i, v) for i in range(6) for v in range(4)]
    assert len({o.task for o in r1.outcomes[:4]}) == 4  # the variants of one initial state name the 4 colours
    assert len({o.seed for o in r1.outcomes}) == 6
    training = {episode_seed(s, k) for s in range(4) for k in range(64)}
    assert not training & {o.seed for o in r1.outcomes}
    other = rollout(ExpertPolicy(), episodes=6, variants=4, seed=4, progress=False)
    assert {o.seed for o in other.outcomes}.isdisjoint({o.seed for o in r1.outcomes})


@pytest.fixture(scope="module")
def oft_model(toy_root, tmp_path_factory) -> tuple[Path, Path]:
    """tiny-oft saved as a checkpoint, and a cache of the toy dataset built with it (its statistics)."""
    d = tmp_path_factory.mktemp("oft")
    run_cli("init-teacher", "tiny-oft", str(d / "model"))
    run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        str(d / "model"),
        "--out",
        str(d / "cache.zarr"),
        "--quiet",
        "--num-workers",
        "0",
        "--shard-rows",
        "64",
    )
    return d / "model", d / "cache.zarr"


def test_unnormalize_inverts_the_targets(oft_model, toy_root):
    """A prepared row's normalized targets, mapped back, are the dataset's own actions (inside q01..q99)."""
    from cachekit.loop.policy import load_policy, observation_row, unnormalize
    from cachekit.toy import load_toy_dataset

    model, cache = oft_model
    policy = load_policy(str(model), stats=str(cache))
    t = policy.teacher
    data = load_toy_dataset(toy_root).hf_dataset.data
    raw = np.asarray(data.column("action").combine_chunks().flatten(), np.float32).reshape(len(data), -1)[:8]
    obs = {
        "image": np.zeros((64, 64, 3), np.uint8),
        "wrist_image": np.zeros((64, 64, 3), np.uint8),
        "state": np.zeros(8, np.float32),
    }
    row = observation_row(obs, "move to the red target", 0, 8, 0)
    goal = np.full((64, 64, 3), 7, np.uint8)  # --map primary=goal_image: that view becomes the primary camera
    mapped = observation_row({**obs, "goal_image": goal}, "move to the red target", 0, 8, 0, {"primary": "goal_image"})
    assert mapped.images["primary"] is goal and set(mapped.images) == {"primary"}
    assert set(row.images) == {"primary", "wrist"} and row.images["primary"] is obs["image"]
    row = type(row)(**{**row.__dict__, "actions": raw})
    back = unnormalize(t, t.prepare(row)["targets/actions"])
    lo, hi = np.asarray(t.normalizer.q01), np.asarray(t.normalizer.q99)
    inside = (raw[:, :2] >= lo[:2]) & (raw[:, :2] <= hi[:2])
    np.testing.assert_allclose(back[:, :2][inside], raw[:, :2][inside], atol=1e-6)
    np.testing.assert_array_equal(back[:, 6], raw[:, 6])  # the gripper, -1 open / +1 closed, exactly
    assert set(np.unique(raw[:, 6])) <= {-1.0, 1.0}


@pytest.mark.parametrize("execute", [None, 3])
def test_model_rollout_pairs_and_repeats(oft_model, tmp_path, execute):
    model, cache = oft_model
    args = [
        "rollout",
        "--model",
        str(model),
        "--stats",
        str(cache),
        "--episodes",
        "2",
        "--variants",
        "2",
        "--max-steps",
        "6",
        "--seed",
        "5",
        "--quiet",
        "--json",
    ] + (["--execute", str(execute)] if execute else [])
    r1 = json.loads(run_cli(*args, "--out", str(tmp_path / "m1")).stdout)
    r2 = json.loads(run_cli(*args, "--out", str(tmp_path / "m2.json")).stdout)
    strip = [{k: v for k, v in o.items() if k != "wall_s"} for o in r1["outcomes"]]
    assert strip == [{k: v for k, v in o.items() if k != "wall_s"} for o in r2["outcomes"]]
    assert all(o["steps"] == 6 and not o["success"] for o in r1["outcomes"])  # random weights never reach a target
    expert = json.loads(
        run_cli(
            "rollout",
            "--model",
            "expert",
            "--episodes",
            "2",
            "--variants",
            "2",
            "--seed",
            "5",
            "--quiet",
            "--json",
            "--out",
            str(tmp_path / "e"),
        ).stdout
    )
    assert [(o["initial_state"], o["variant"], o["seed"], o["task"]) for o in expert["outcomes"]] == \
        [(o["initial_state"], o["variant"], o["seed"], o["task"]) for o in r1["outcomes"]]
    s = json.loads(run_cli("stats", str(tmp_path / "e.json"), str(tmp_path / "m1.csv"), "--clustered", "--json").stdout)
    assert (s["only_a"], s["only_b"], s["diff_points"]) == (4, 0, -100.0)


def test_model_actions_follow_the_chunk(oft_model):
    """Queued actions are the chunk's first ``execute`` steps; the next step queries again."""
    from cachekit.loop.policy import load_policy
    from cachekit.toy import ToyEnv

    model, cache = oft_model
    policy = load_policy(str(model), stats=str(cache), execute=3)
    env = ToyEnv()
    obs = env.reset(7, 1)
    chunk = policy.chunk(obs, env.task, env.task_index, 0)
    assert chunk.shape == (8, 7) and set(np.unique(chunk[:, 6])) <= {-1.0, 1.0}
    got = [policy.act(env, obs, s) for s in range(3)]
    np.testing.assert_array_equal(np.stack(got), chunk[:3])
    assert not policy._queue


def test_cogact_rollout_is_deterministic(toy_root, tmp_path):
    """CogACT's DDIM noise is seeded from the prepared row: the same episodes give the same outcomes and chunks."""
    from cachekit.loop.policy import load_policy
    from cachekit.toy import ToyEnv

    run_cli("init-teacher", "tiny-cogact", str(tmp_path / "model"))
    run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        str(tmp_path / "model"),
        "--out",
        str(tmp_path / "c.zarr"),
        "--quiet",
        "--num-workers",
        "0",
        "--shard-rows",
        "64",
    )
    args = [
        "rollout",
        "--model",
        str(tmp_path / "model"),
        "--stats",
        str(tmp_path / "c.zarr"),
        "--episodes",
        "1",
        "--variants",
        "2",
        "--max-steps",
        "20",
        "--quiet",
        "--json",
    ]
    r1 = json.loads(run_cli(*args, "--out", str(tmp_path / "r1")).stdout)["outcomes"]
    r2 = json.loads(run_cli(*args, "--out", str(tmp_path / "r2")).stdout)["outcomes"]
    assert [{k: v for k, v in o.items() if k != "wall_s"} for o in r1] == [
        {k: v for k, v in o.items() if k != "wall_s"} for o in r2
    ]
    policy = load_policy(str(tmp_path / "model"), stats=str(tmp_path / "c.zarr"))
    env = ToyEnv()
    obs = env.reset(3, 2)
    a, b = (policy.chunk(obs, env.task, env.task_index, 0) for _ in range(2))
    assert a.shape == (16, 7) and np.array_equal(a, b) and policy.execute == 16


def test_rollout_errors(oft_model, tmp_path):
    model, cache = oft_model
    out = str(tmp_path / "x")
    cases = [
        (["--model", "expert", "--variants", "5"], "--variants must be in [1, 4]"),
        (["--model", "expert", "--episodes", "0"], "--episodes must be a positive integer"),
        (["--model", str(tmp_path / "missing")], "not a model directory"),
        (["--model", str(model)], "pass --stats CACHE"),
        (["--model", str(model), "--stats", str(cache), "--execute", "9"], "--execute must be in [1, 8]"),
        (["--model", "expert", "--env", "mars"], "unknown world"),
        (["--model", "expert", "--env", "libero_10"], "LIBERO rollouts need hf-libero"),
        (["--model", "expert", "--map", "left=image"], "--map expects ROLE=KEY with ROLE one of ['primary', 'wrist']"),
        (["--model", "expert", "--map", "primary"], "got 'primary'"),
        (["--model", str(model), "--stats", str(cache), "--map", "primary=goal"], "needs the 'primary' camera"),
    ]
    for args, msg in cases:
        proc = run_cli("rollout", *args, "--out", out, "--quiet", check=2)
        assert msg in proc.stderr, (args, proc.stderr)
        assert len(proc.stderr.strip().splitlines()) == 1


def test_libero_observation_as_oft_evaluates_it():
    """What the LIBERO adapter makes of lerobot's LiberoEnv observation (its _format_raw_obs layout), without
    the simulator: both views rotated 180 degrees, 8-D proprio = eef position, axis-angle, gripper qpos."""
    from cachekit.loop.libero import LiberoWorld, libero_state

    s = math.sqrt(0.5)
    for quat, axis_angle in (((0.0, 0.0, s, s), (0.0, 0.0, math.pi / 2)),  # (x, y, z, w): 90 degrees about z
                             ((1.0, 0.0, 0.0, 0.0), (math.pi, 0.0, 0.0)),  # w = 0: half a turn about x
                             ((0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0))):  # identity
        state = {"eef": {"pos": np.array([0.1, -0.2, 0.9]), "quat": np.array(quat), "mat": np.eye(3)},
                 "gripper": {"qpos": np.array([0.04, -0.03]), "qvel": np.zeros(2)},
                 "joints": {"pos": np.zeros(7), "vel": np.zeros(7)}}
        got = libero_state(state)
        assert got.dtype == np.float32 and got.shape == (8,)
        np.testing.assert_allclose(got, np.array([0.1, -0.2, 0.9, *axis_angle, 0.04, -0.03], np.float32), atol=1e-6)
    rng = np.random.default_rng(0)
    agent, wrist = rng.integers(0, 256, (2, 256, 256, 3), dtype=np.uint8)
    world = LiberoWorld.__new__(LiberoWorld)  # the simulator is not installed here; _observation needs none
    obs = world._observation({"pixels": {"image": agent, "image2": wrist}, "robot_state": state})
    assert np.array_equal(obs["image"], np.rot90(agent, 2)) and np.array_equal(obs["wrist_image"], np.rot90(wrist, 2))
    assert obs["image"].flags["C_CONTIGUOUS"] and np.array_equal(obs["state"], libero_state(state))


# -- latency ---------------------------------------------------------------------------------------


def llama_params(V: int, D: int, I: int, L: int) -> int:  # noqa: E741  (I: the MLP width)
    """Llama parameters by hand: embeddings + L x (q, k, v, o, gate, up, down, 2 norms) + final norm + LM head."""
    return V * D + L * (4 * D * D + 3 * D * I + 2 * D) + D + V * D


def test_bench_latency_on_tiny_models(oft_model, tmp_path):
    model, _ = oft_model
    rep = json.loads(
        run_cli(
            "bench-latency",
            "--model",
            str(model),
            "--teacher",
            str(model),
            "--passes",
            "2",
            "--repeats",
            "2",
            "--warmup",
            "1",
            "--threads",
            "1",
            "--json",
        ).stdout
    )
    s, t = rep["student"], rep["teacher"]
    assert s["backbone_params"] == t["backbone_params"] == llama_params(128, 64, 172, 2) == 115_520
    assert rep["retained_params"] == 1.0
    assert rep["speedup"] == pytest.approx(t["latency_ms"] / s["latency_ms"])
    assert 0 < s["latency_ms"] <= s["median_ms"] <= s["max_ms"] and s["family"] == "oft" and s["batch"] == 1
    assert s["peak_memory_mb"] > 0.4  # the weights alone: 115,520 backbone params and the rest, float32


def test_bench_latency_cogact_and_errors(tmp_path, oft_model):
    run_cli("init-teacher", "tiny-cogact", str(tmp_path / "cogact"))
    text = run_cli(
        "bench-latency",
        "--model",
        str(tmp_path / "cogact"),
        "--passes",
        "1",
        "--repeats",
        "1",
        "--warmup",
        "0",
        "--batch",
        "2",
    ).stdout
    assert "cogact, batch 2, cpu" in text
    model, _ = oft_model
    for args, msg in [(["--model", str(model), "--teacher", str(tmp_path / "cogact")], "is a cogact model"),
                      (["--model", str(model), "--device", "tpu"], "--device must be cpu or cuda"),
                      (["--model", str(model), "--passes", "0"], "--passes must be an integer >= 1")]:
        proc = run_cli("bench-latency", *args, check=2)
        assert msg in proc.stderr and len(proc.stderr.strip().splitlines()) == 1


# -- the paper in miniature ------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("family", ["oft", "cogact"])
def test_demo_pipeline_end_to_end_at_minimal_size(tmp_path, family):
    """./dev demo's whole pipeline, tiny, for both teacher families: every stage runs, the cache checks pass,
    files and table agree, reruns reuse."""
    from cachekit.paper import PaperOptions, run_paper

    opts = dict(episodes=2, heldout_episodes=1, teacher_steps=2, vlm_steps=2, batch_size=4, ratios=(0.5,),
                criteria=("magnitude",), recovery_steps=1, rollout_episodes=2, variants=2, progress=False,
                family=family)
    lines: list[str] = []
    res = run_paper(PaperOptions(out=str(tmp_path / "demo"), **opts), log=lines.append)
    out = tmp_path / "demo"
    assert res["checks"]["verify"] and res["checks"]["recompute"]
    assert res["expert_success"] == 1.0
    (row,) = res["rows"]
    assert (row["criterion"], row["nominal"]) == ("magnitude", 0.5)
    pruning = json.loads((out / "students" / "magnitude-50" / "pruning.json").read_text())
    assert row["effective"] == pruning["effective_reduction"] > 0
    for name in ("expert", "teacher", "magnitude-50", "magnitude-50-sft-s0", "magnitude-50-sft+kd-s0"):
        got = read_outcomes(out / "rollouts" / f"{name}.json")
        assert len(got) == 4 and [o.key() for o in got] == [
            o.key() for o in read_outcomes(out / "rollouts" / "expert.csv")
        ]
    rate = lambda n: sum(o.success for o in read_outcomes(out / "rollouts" / f"{n}.json")) / 4  # noqa: E731
    assert (row["none"], row["sft"], row["sft+kd"]) == (
        rate("magnitude-50"),
        rate("magnitude-50-sft-s0"),
        rate("magnitude-50-sft+kd-s0"),
    )
    trained = out / "runs" / "teacher" / "final"
    assert json.loads((trained / "config.json").read_text())["cachekit_family"] == family
    import torch

    from cachekit.teachers import load_teacher

    # the teacher learns its head from the random init (OFT: with everything else by SFT; CogACT: the VLM is
    # pre-trained first, teachers/vlm, then the DiT alone on its cached cognition features, teachers/dit, then
    # both by SFT from the DiT's cache)
    weights = lambda d: load_teacher(str(out / d)).model.state_dict()  # noqa: E731
    before, after = weights("teachers/init"), weights("runs/teacher/final")
    head = [k for k in before if k.startswith("action_head." if family == "oft" else "action_model.")]
    assert head and all(not torch.equal(before[k], after[k]) for k in head if k.endswith(".weight"))
    if family == "cogact":
        vlm, dit = weights("teachers/vlm"), weights("teachers/dit")
        body = [k for k in before if k.startswith("language_model.model.layers.") and k.endswith(".weight")]
        assert body and all(not torch.equal(before[k], vlm[k]) and torch.equal(vlm[k], dit[k]) for k in body)
        assert all(torch.equal(before[k], vlm[k]) and not torch.equal(vlm[k], dit[k])
                   for k in head if k.endswith(".weight"))  # stage 1 leaves the DiT alone, stage 2 trains it alone
        assert all(not torch.equal(dit[k], after[k]) for k in body)  # stage 3 trains the backbone too
        manifest = json.loads((out / "caches" / "teacher.zarr" / "zarr.json").read_text())
        assert "observation.images.goal_image" in json.dumps(manifest)  # the goal view is the primary camera
    md = (out / "results.md").read_text()
    assert "| magnitude | 50% |" in md and md.startswith("Closed-loop success on 2 x 2")
    assert (out / "success.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(json.loads((out / "timings.json").read_text())) == set(res["timings_s"])
    recovery = json.loads((out / "runs" / "magnitude-50-sft+kd-s0" / "final" / "recovery.json").read_text())
    assert recovery["config"]["objective"] == "sft+kd" and recovery["cache"] == str(out / "caches" / "teacher.zarr")
    from cachekit.toy import load_toy_dataset

    table = load_toy_dataset(out / "dataset").hf_dataset.data  # q01/q99 pooled over every frame, not per-episode means
    actions = np.asarray(table.column("action").combine_chunks().flatten(), np.float64).reshape(len(table), -1)
    stats = json.loads((out / "dataset" / "meta" / "stats.json").read_text())["action"]
    assert (
        stats["q99"] == np.quantile(actions, 0.99, axis=0).tolist()
        and stats["q01"] == np.quantile(actions, 0.01, axis=0).tolist()
    )
    # finished stages are reused (rollouts, runs); the held-out evaluations run again, here in this process
    # (the first run had them in 2 spawned ones): the same table, bit for bit
    again = run_paper(PaperOptions(out=str(out), workers=1, **opts), log=lambda s: None)
    assert again["rows"] == json.loads(json.dumps(res["rows"], default=str))
    bad = run_cli("demo", "--out", str(tmp_path / "x"), "--ratios", "100", check=2)
    assert "--ratio" in bad.stderr
