"""Conformance suite for the transformer teachers (tiny-oft, tiny-cogact), plus family-specific checks.

One suite, parametrized over the families: declared arrays vs what ``prepare``/``forward`` return,
determinism (twice, across fresh instances, across batch compositions), checkpoint round trips,
episode-end masks, and the position of the cached hidden states checked against an independent
reading of the sequence. Family checks: OFT's bidirectional attention and zeroed placeholders,
CogACT's causal attention and seeded sampling. Rows are built directly as ``SourceRow`` objects;
one end-to-end test builds a cache from the toy dataset.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import xxhash

from cachekit.errors import TeacherError
from cachekit.teachers import TEACHERS, load_teacher, save_teacher
from cachekit.teachers.base import SourceRow
from cachekit.teachers.prismatic import LLAMA2_7B, WEIGHTS_FILE, file_digest

FAMILIES = ["tiny-oft", "tiny-cogact"]
STATS = {"action": {"q01": [-0.1] * 6 + [-1.0], "q99": [0.1] * 6 + [1.0]},
         "observation.state": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}
TASKS = ["move to the red target", "pick up the black bowl and place it on the plate",
         "open the top drawer", "put the cream cheese in the bowl and close the microwave"]
TORCH_DTYPES = {torch.bfloat16: "bfloat16", torch.float32: "float32"}


def make_row(i: int, horizon: int, *, task: str | None = None, pad_from: int | None = None) -> SourceRow:
    rng = np.random.default_rng(100 + i)
    actions = (rng.standard_normal((horizon, 7)) * 0.1).astype(np.float32)
    actions[:, 6] = rng.choice([-1.0, 1.0], horizon)
    pad = np.zeros(horizon, bool)
    if pad_from is not None:
        pad[pad_from:] = True
        actions[pad_from:] = actions[pad_from - 1]  # lerobot repeats the last action past the end
    return SourceRow(
        images={
            "primary": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
            "wrist": rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        },
        state=rng.uniform(-1.5, 1.5, 8).astype(np.float32),
        actions=actions,
        action_is_pad=pad,
        task=task or TASKS[i % len(TASKS)],
        episode_index=i // 3,
        frame_index=i % 3,
        index=i,
        task_index=i % len(TASKS),
    )


@pytest.fixture(autouse=True, scope="module")
def deterministic_algorithms():
    """Builds run the teacher under torch's deterministic mode: so does every test here."""
    before = torch.are_deterministic_algorithms_enabled()
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")  # what a build sets, for cuBLAS on a GPU
    torch.use_deterministic_algorithms(True)
    yield
    torch.use_deterministic_algorithms(before)


def fresh(name: str):
    t = load_teacher(name)
    t.bind(STATS)
    return t


@pytest.fixture(scope="module", params=FAMILIES)
def teacher(request):
    return fresh(request.param)


def prepared(teacher, rows: list[SourceRow]) -> dict[str, torch.Tensor]:
    preps = [teacher.prepare(r) for r in rows]
    return {k: torch.from_numpy(np.stack([p[k] for p in preps])) for k in preps[0]}


def inputs_of(batch: dict[str, torch.Tensor], idx: list[int] | None = None) -> dict[str, torch.Tensor]:
    return {k: (v if idx is None else v[idx]) for k, v in batch.items() if k.startswith("inputs/")}


@pytest.fixture(scope="module")
def rows(teacher) -> list[SourceRow]:
    H = teacher.spec.action_horizon
    return [make_row(i, H, pad_from=H - 3 if i == 2 else None) for i in range(4)]


@pytest.fixture(scope="module")
def batch(teacher, rows):
    return prepared(teacher, rows)


@pytest.fixture(scope="module")
def outputs(teacher, batch):
    return teacher.forward(inputs_of(batch))


# -- conformance -----------------------------------------------------------------------------------


def test_declared_arrays_match_prepare_and_forward(teacher, rows, outputs):
    spec = {a.name: a for a in teacher.spec.arrays}
    prep = teacher.prepare(rows[0])
    assert set(prep) == {n for n in spec if not n.startswith("teacher/")}
    for k, v in prep.items():
        assert (v.shape, str(v.dtype)) == (spec[k].row_shape, spec[k].dtype), k
    assert set(outputs) == {n for n in spec if n.startswith("teacher/")}
    for k, v in outputs.items():
        assert (tuple(v.shape[1:]), TORCH_DTYPES[v.dtype]) == (spec[k].row_shape, spec[k].dtype), k
        assert v.shape[0] == len(rows) and torch.isfinite(v.float()).all()


def test_forward_is_deterministic_across_calls_and_instances(teacher, batch, outputs):
    again = teacher.forward(inputs_of(batch))
    other = fresh(teacher.name).forward(inputs_of(batch))  # a new instance: same seeded init
    for k in outputs:
        assert torch.equal(outputs[k], again[k]) and torch.equal(outputs[k], other[k]), k
    assert teacher.provenance() == fresh(teacher.name).provenance()


def test_rows_do_not_depend_on_batch_composition(teacher, batch, outputs):
    """Every row's inputs (and CogACT's sampling noise) are its own; the arithmetic may differ by float
    rounding only (CPU GEMM kernels are picked by shape), so compare within 1e-5."""
    for idx in ([2], [3, 0], [1, 3, 2, 0]):
        part = teacher.forward(inputs_of(batch, idx))
        for k in outputs:
            torch.testing.assert_close(
                part[k].float(), outputs[k][idx].float(), rtol=0, atol=1e-5 if k == "teacher/actions" else 2e-2
            )
        if teacher.family == "cogact":
            assert torch.equal(
                teacher.initial_noise(inputs_of(batch, idx)), teacher.initial_noise(inputs_of(batch))[idx]
            )


def test_prepare_is_deterministic_and_pickles_small(teacher, rows):
    a, b = teacher.prepare(rows[1]), teacher.prepare(rows[1])
    assert all(np.array_equal(a[k], b[k]) for k in a)
    teacher.model  # noqa: B018  (built: it must still not travel)
    blob = pickle.dumps(teacher)  # what spawn workers receive: config + tokenizer, never the weights
    assert teacher._model is not None and len(blob) < 200_000
    clone = pickle.loads(blob)
    assert clone._model is None
    c = clone.prepare(rows[1])
    assert all(np.array_equal(a[k], c[k]) for k in a)


def test_targets_and_episode_end_mask(teacher, rows, batch):
    H = teacher.spec.action_horizon
    assert batch["targets/action_is_pad"][2].tolist() == [False] * (H - 3) + [True] * 3
    assert not batch["targets/action_is_pad"][[0, 1, 3]].any()
    raw = rows[0].actions
    want = np.clip(2 * (raw[:, :6] + 0.1) / 0.2 - 1, -1, 1)  # BOUNDS_Q99 with q01 = -0.1, q99 = 0.1
    np.testing.assert_allclose(batch["targets/actions"][0, :, :6].numpy(), want, rtol=0, atol=1e-6)
    # gripper: OFT's RLDS pipeline clips to [0, 1] and inverts (raw -1 open -> 1, +1 close -> 0), not normalized
    assert batch["targets/actions"][0, :, 6].tolist() == [1.0 - max(0.0, g) for g in raw[:, 6]]
    ids, mask = batch["inputs/token_ids"], batch["inputs/attention_mask"]
    assert (ids[~mask] == teacher.tokenizer.pad_token_id).all() and (ids[:, 0] == teacher.tokenizer.bos_token_id).all()


def test_frames_and_load_time_normalization(teacher, rows, batch):
    """Frames: resized (OFT: Lanczos, then the centre 0.9-area crop resized back bilinearly; CogACT:
    bicubic), bit for bit what tests/_resample.py's numpy resampler (independent of PIL) computes;
    collate: each tower's mean/std."""
    from ._resample import resize

    c = teacher.config
    S = c.image_size
    assert c.resize == {"oft": "lanczos", "cogact": "bicubic"}[teacher.family]
    for i, row in enumerate(rows):
        for cam in teacher.spec.cameras:
            img = resize(row.images[cam], (S, S), c.resize)
            if teacher.family == "oft":
                side = S * 0.9**0.5
                img = resize(
                    img, (S, S), "bilinear", box=((S - side) / 2, (S - side) / 2, (S + side) / 2, (S + side) / 2)
                )
            assert np.array_equal(batch[f"inputs/image_{cam}"][i].numpy(), img), (i, cam)
    x = teacher.collate(inputs_of(batch))["inputs/image_primary"]
    assert x.shape == (len(rows), 3 * len(c.vision), S, S) and x.dtype == torch.float32
    raw = batch["inputs/image_primary"].permute(0, 3, 1, 2).double() / 255
    for i, tower in enumerate(c.vision):
        want = (raw - torch.tensor(tower.mean, dtype=torch.float64).view(1, 3, 1, 1)) / torch.tensor(
            tower.std, dtype=torch.float64
        ).view(1, 3, 1, 1)
        torch.testing.assert_close(x[:, 3 * i : 3 * i + 3].double(), want, rtol=0, atol=1e-5)
    assert [t.name for t in c.vision] == ["dino", "siglip"]


def test_save_load_round_trip_is_bitwise(teacher, batch, outputs, tmp_path):
    d = save_teacher(teacher, tmp_path / "ckpt")
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["cachekit_family"] == teacher.family and (d / "tokenizer.json").is_file()
    loaded = load_teacher(str(d))
    assert type(loaded) is type(teacher) and loaded._model is None  # weights load lazily
    loaded.bind(STATS)
    again = loaded.forward(inputs_of(batch))
    for k in outputs:
        assert torch.equal(outputs[k], again[k]), k
    full_a, _ = teacher.hidden_states(inputs_of(batch))
    full_b, _ = loaded.hidden_states(inputs_of(batch))
    assert torch.equal(full_a, full_b)
    p, q = teacher.provenance(), loaded.provenance()
    assert (p.weights_digest, p.config_digest, p.family) == (q.weights_digest, q.config_digest, q.family)
    assert (
        p.weights_digest == xxhash.xxh3_128_hexdigest((d / WEIGHTS_FILE).read_bytes()) == file_digest(d / WEIGHTS_FILE)
    )
    assert q.name == str(d) and p.config == cfg
    assert loaded.preprocessing_config() == teacher.preprocessing_config()  # same tokenizer after the round trip
    assert (
        loaded.prepare(make_row(0, teacher.spec.action_horizon))["inputs/token_ids"].tolist()
        == batch["inputs/token_ids"][0].tolist()
    )
    with pytest.raises(TeacherError, match="not empty"):
        save_teacher(teacher, d)


def test_prompt_too_long_is_rejected_up_front(teacher):
    teacher.check_tasks(TASKS)
    long = "pick up " + "the red bowl and " * 20 + "stop"
    with pytest.raises(TeacherError, match="1 task prompt") as e:
        teacher.check_tasks([*TASKS, long, long])
    assert "max_prompt_tokens=40" in str(e.value)
    with pytest.raises(TeacherError, match="more than max_prompt_tokens"):
        teacher.prepare(make_row(0, teacher.spec.action_horizon, task=long))


def _write_config(d: Path, obj) -> None:
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(obj if isinstance(obj, str) else json.dumps(obj))


def test_bad_checkpoint_directories(teacher, tmp_path):
    good = save_teacher(teacher, tmp_path / "good")
    cfg = json.loads((good / "config.json").read_text())
    cases = {}
    (tmp_path / "empty").mkdir()
    cases["empty"] = "not a checkpoint: no config.json"
    _write_config(tmp_path / "badjson", "{not json")
    cases["badjson"] = "not readable JSON"
    _write_config(tmp_path / "nofamily", {"hidden_size": 3})
    cases["nofamily"] = "no 'cachekit_family'"
    _write_config(tmp_path / "unknown", {**cfg, "cachekit_family": "gr00t"})
    cases["unknown"] = "unknown family 'gr00t'"
    _write_config(tmp_path / "noweights", cfg)
    cases["noweights"] = "missing model.safetensors, tokenizer.json"
    other = "cogact" if teacher.family == "oft" else "oft"
    for name, change, msg in (("wrongfamily", {"cachekit_family": other}, "invalid config.json"),
                              ("extra", {"hidden": 1}, "invalid config.json: hidden: Extra inputs"),
                              ("shapes", {"llm": {**cfg["llm"], "intermediate_size": 96}}, "weights do not fit")):
        shutil.copytree(good, tmp_path / name)
        _write_config(tmp_path / name, {**cfg, **change})
        cases[name] = msg
    shutil.copytree(good, tmp_path / "truncated")
    (tmp_path / "truncated" / WEIGHTS_FILE).write_bytes(b"\x08\x00")
    cases["truncated"] = "not a readable safetensors file"
    for name, msg in cases.items():
        with pytest.raises(TeacherError) as e:
            load_teacher(str(tmp_path / name))
        assert msg in str(e.value) and "\n" not in str(e.value), (name, str(e.value))
    with pytest.raises(TeacherError, match="unknown teacher"):
        load_teacher(str(tmp_path / "nowhere"))


def test_family_table_names_every_family():
    """The checkpoint family table is written out, not filled by imports: it names every adapter class
    that declares a family (and only those), each under the name its config writes."""
    from cachekit.teachers.families import FAMILIES as table  # (FAMILIES here: this file's preset names)
    from cachekit.teachers.prismatic import PrismaticTeacher

    def subclasses(c):
        return [c, *(s for d in c.__subclasses__() for s in subclasses(d))]

    declared = {c.family: c for c in subclasses(PrismaticTeacher) if "family" in c.__dict__}
    assert table == declared and set(table) == {"oft", "cogact"}
    for family, cls in table.items():
        assert cls.config_cls.model_fields["cachekit_family"].default == family


# -- where the cached hidden states come from ------------------------------------------------------------


def test_cached_positions_match_an_independent_reading(teacher, batch, outputs):
    """Find the positions from the token ids the LLM saw (not from the adapter's index arithmetic)."""
    full, seq = teacher.hidden_states(inputs_of(batch))
    tok = teacher.tokenizer
    space, eos = tok.convert_tokens_to_ids("\u2581"), tok.eos_token_id
    P = teacher.config.patches_per_image
    for b in range(full.shape[0]):
        ids = seq.token_ids[b].tolist()
        valid = seq.valid[b].tolist()
        n = int(batch["inputs/attention_mask"][b].sum())
        last = max(i for i, v in enumerate(valid) if v)
        assert all(valid[: last + 1]) and not any(valid[last + 1:])  # right padding only
        assert ids[0] == tok.bos_token_id
        if teacher.family == "oft":
            assert ids[1 : 2 * P + 1] == [-1] * (2 * P) and ids[2 * P + 1] == -2  # both images, then proprio
            s = max(i for i in range(last + 1) if ids[i] == space)
            assert (
                ids[s + 1 : s + 57] == [teacher.config.action_placeholder_id] * 56 and ids[s + 57] == eos == ids[last]
            )
            assert s == 2 * P + n  # the documented layout
            want = full[b, s : s + 56]  # the space token through the 55th placeholder
            assert (seq.embeds[b, s + 1 : s + 57] == 0).all()
        else:
            assert ids[1 : P + 1] == [-1] * P
            s = max(i for i in range(last + 1) if ids[i] == eos)
            assert s == last == P + n - 1 and ids[s - 1] == space
            want = full[b, s]
        assert torch.equal(outputs["teacher/hidden"][b], want.to(torch.bfloat16))
    lengths = batch["inputs/attention_mask"].sum(1)
    assert len(set(lengths.tolist())) > 1  # the batch really mixes prompt lengths


def _perturbed(teacher, batch):
    """A copy of the batch with the last prompt word (before the space) replaced in row 0, and its position."""
    b = {k: v.clone() for k, v in inputs_of(batch).items()}
    n = int(b["inputs/attention_mask"][0].sum())
    k = n - 2 if teacher.family == "oft" else n - 3  # OFT: ... word, space | CogACT: ... word, space, </s>
    b["inputs/token_ids"][0, k] = teacher.tokenizer.convert_tokens_to_ids("drawer")
    prefix = 2 * teacher.config.patches_per_image + 1 if teacher.family == "oft" else teacher.config.patches_per_image
    return b, k + prefix


def test_attention_direction(teacher, batch):
    full, seq = teacher.hidden_states(inputs_of(batch))
    pert, pos = _perturbed(teacher, batch)
    full2, seq2 = teacher.hidden_states(pert)
    assert seq2.token_ids[0, pos] != seq.token_ids[0, pos]
    earlier = (full[0, :pos] - full2[0, :pos]).abs().amax(-1)
    if teacher.family == "oft":  # bidirectional: BOS, patches and proprio all see the later word
        assert (earlier > 0).all()
    else:  # causal: nothing before the change moves, bit for bit
        assert torch.equal(full[0, :pos], full2[0, :pos]) and not torch.equal(full[0, pos:], full2[0, pos:])
    assert torch.equal(full[1:], full2[1:])
    padded = {k: v.clone() for k, v in inputs_of(batch).items()}  # pad keys are masked: their ids change nothing
    padded["inputs/token_ids"][~padded["inputs/attention_mask"]] = 7
    full3, seq3 = teacher.hidden_states(padded)
    assert torch.equal(full3[seq3.valid], full[seq.valid])


def test_oft_placeholder_embeddings_are_zeroed():
    t = fresh("tiny-oft")
    assert t.tokenizer.convert_tokens_to_ids("<act>") == t.config.action_placeholder_id
    H = t.spec.action_horizon
    b = inputs_of(prepared(t, [make_row(i, H) for i in range(2)]))
    before = t.forward(b)
    table = t.model.language_model.get_input_embeddings().weight
    assert table[t.config.action_placeholder_id].abs().sum() > 0
    with torch.no_grad():
        table[t.config.action_placeholder_id].normal_()  # whatever the placeholder's embedding, it is zeroed
    after = t.forward(b)
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_cogact_sampling_is_seeded_per_row(tmp_path):
    t = fresh("tiny-cogact")
    rows = [make_row(i, 16) for i in range(3)]
    b = inputs_of(prepared(t, rows))
    noise = t.initial_noise(b)
    assert torch.equal(noise[[2, 0]], t.initial_noise(inputs_of(b, [2, 0])))
    assert not torch.equal(noise[0], noise[1])
    cog = t.cognition(b).detach()
    raw = t.sample_actions(cog, noise, clip=False)
    torch.testing.assert_close(raw[[1]], t.sample_actions(cog[[1]], noise[[1]], clip=False), rtol=1e-5, atol=1e-5)
    assert not torch.equal(raw, t.sample_actions(cog, noise + 1, clip=False))  # the noise matters
    assert torch.equal(t.forward(b)["teacher/actions"], raw.clamp(-1, 1))
    other = t.sample_actions(cog.flip(0), noise, clip=False)  # the condition matters
    assert not torch.equal(raw[0], other[0])


def test_cogact_ddim_with_guidance_equals_guided_diffusions_respaced_sampler():
    """CogACT's predict_action path written out as guided-diffusion runs it: the 100-step squaredcos_cap_v2
    schedule respaced to "ddim10" (new betas 1 - abar_t / abar_prev over the kept steps, whose alphas then
    accumulate again), the model called on [x, x] with [cognition, uncondition] and its noise guided
    eps_u + 1.5 (eps_c - eps_u), DDIM with eta 0 and no clipping of x0, in float64."""
    import math

    am = fresh("tiny-cogact").model.action_model.eval()
    assert (am.cfg.diffusion_steps, am.cfg.ddim_steps, am.cfg.cfg_scale) == (100, 10, 1.5)
    abar = [math.cos((t / 100 + 0.008) / 1.008 * math.pi / 2) ** 2 for t in range(101)]
    betas = [min(1 - abar[t + 1] / abar[t], 0.999) for t in range(100)]
    full = np.cumprod(1 - np.array(betas))
    kept = list(range(0, 100, 10))  # space_timesteps(100, "ddim10")
    last, new_betas = 1.0, []
    for t in kept:
        new_betas.append(1 - full[t] / last)
        last = full[t]
    ac = np.cumprod(1 - np.array(new_betas))
    ac_prev = np.append(1.0, ac[:-1])
    g = torch.Generator().manual_seed(3)
    cond = torch.randn(2, am.net.z_embedder.uncondition.shape[-1], generator=g)
    noise = torch.randn(2, 16, 7, generator=g)
    z = torch.cat([cond[:, None], am.net.z_embedder.uncondition.expand(2, 1, -1)])
    x = noise.double()
    with torch.no_grad():
        for i in reversed(range(10)):
            out = am.net(torch.cat([x, x]).float(), torch.full((4,), kept[i], dtype=torch.long), z).double()
            eps = out[2:] + 1.5 * (out[:2] - out[2:])
            x0 = x / math.sqrt(ac[i]) - math.sqrt(1 / ac[i] - 1) * eps
            eps = (x / math.sqrt(ac[i]) - x0) / math.sqrt(1 / ac[i] - 1)  # guided-diffusion's eps from x0
            x = x0 * math.sqrt(ac_prev[i]) + math.sqrt(1 - ac_prev[i]) * eps
        got = am.sample(cond, noise)
    assert got.dtype == torch.float32
    torch.testing.assert_close(got.double(), x, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(got, noise, atol=1e-2)


def test_losses_are_reproducible_and_differentiable():
    for name in FAMILIES:
        t = fresh(name)
        H = t.spec.action_horizon
        b = prepared(t, [make_row(i, H) for i in range(2)])
        kw = {"generator": torch.Generator().manual_seed(0)} if name == "tiny-cogact" else {}
        loss = t.loss(b, **kw)
        loss.backward()
        grads = [p.grad for p in t.model.language_model.parameters() if p.grad is not None]
        assert torch.isfinite(loss) and grads and any(g.abs().sum() > 0 for g in grads)
        kw = {"generator": torch.Generator().manual_seed(0)} if name == "tiny-cogact" else {}
        assert torch.equal(loss.detach(), t.loss(b, **kw).detach())


# -- real-size configs -----------------------------------------------------------------------------


def test_7b_presets_build_on_meta_with_llama2_7b_counts():
    from transformers import LlamaForCausalLM

    with torch.device("meta"):
        llama = LlamaForCausalLM(LLAMA2_7B.llama())
    assert sum(p.numel() for p in llama.parameters()) == 6_738_415_616  # Llama-2-7B, embeddings and LM head included
    oft = load_teacher("oft-7b")
    m = oft.build_model("meta")
    count = lambda mod: sum(p.numel() for p in mod.parameters())  # noqa: E731
    lm = count(m.language_model)
    assert lm == 6_738_415_616 + 2 * 64 * 4096 and round(lm / 1e9, 2) == 6.74  # OpenVLA pads the vocab to 32064
    assert count(m.projector) == 2176 * 8704 + 8704 + 8704 * 4096 + 4096 + 4096 * 4096 + 4096
    assert count(m.proprio_projector) == 8 * 4096 + 4096 + 4096 * 4096 + 4096
    assert m.action_head.model.fc1.in_features == 7 * 4096 and m.action_head.model.fc2.out_features == 7
    assert oft.config.sequence_length() == 512 + 64 + 58
    assert oft.spec.array("teacher/hidden").row_shape == (56, 4096)
    with pytest.raises(TeacherError, match="planning preset"):
        oft.provenance()
    cog = load_teacher("cogact-7b").build_model("meta")
    assert count(cog.language_model) == lm and cog.action_model.net.z_embedder.linear.in_features == 4096
    assert len(cog.action_model.net.blocks) == 12 and cog.action_model.net.x_embedder.linear.out_features == 768
    assert {"tiny-oft", "tiny-cogact", "oft-7b", "cogact-7b"} <= set(TEACHERS)


# -- end to end ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def toy_dataset(tmp_path_factory):
    from cachekit.toy import make_toy_dataset

    return make_toy_dataset(tmp_path_factory.mktemp("toy") / "toy", episodes=2)


@pytest.mark.slow
@pytest.mark.parametrize("name", FAMILIES)
def test_build_a_cache_and_recompute_it(name, toy_dataset, tmp_path):
    """A real build from the toy dataset; the reader returns the declared shapes, and rerunning the teacher on
    the cached inputs (``verify --recompute``) reproduces every teacher array bit for bit -- CogACT's
    sampled actions too, since their noise is seeded from the cached inputs."""
    from cachekit.build import BuildOptions, build
    from cachekit.reader import CacheReader
    from cachekit.recompute import recompute

    out = str(tmp_path / "cache")
    manifest = build(
        BuildOptions(dataset=str(toy_dataset), teacher=name, out=out, num_workers=0, shard_rows=16, progress=False),
        log=lambda s: None,
    )
    assert manifest is not None and manifest.status == "complete" and manifest.provenance.teacher.name == name
    reader = CacheReader(out)
    spec = load_teacher(name).spec
    got = reader.read_rows(0, reader.rows, ["teacher/hidden", "teacher/actions"])
    for k, v in got.items():
        assert v.shape == (reader.rows, *spec.array(k).row_shape) and str(v.dtype) == spec.array(k).dtype, k
        assert np.isfinite(v.astype(np.float32)).all()
    report = recompute(out, name)
    assert report.ok and all(a.differing == 0 for a in report.arrays)
