"""``cachekit prune``: importance against brute-force references, accounting, depth plans, students end to end, errors.

Calibration rows come from real caches built from the toy LeRobot dataset by the toy presets
(saved as checkpoint directories, as a user does). The references are written independently of
``cachekit.prune``: autograd gradients of every weight at once, reduced per head and channel by
explicit index loops; OpenVLA's action bins by comparison with the edges; CKA from transformers'
own ``output_hidden_states``; a removed block as an identity hook on the dense teacher.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cachekit.dataset import CacheDataset
from cachekit.prune import read_pruning
from cachekit.prune.depth import block_cka, choose_blocks, linear_cka
from cachekit.prune.importance import action_token_ids, criterion_arrays, group_scores
from cachekit.prune.plan import backbone_params, plan_width
from cachekit.teachers import CogactTeacher, OftTeacher, load_teacher, save_teacher
from cachekit.teachers.oft import TOY_OFT
from cachekit.teachers.prismatic import LLAMA2_7B, TINY_WORDS, attention_bias, build_word_tokenizer
from tests.conftest import run_cli
from tests.test_students import GQA_OFT

CALIB = 6


@pytest.fixture(scope="module")
def made(tmp_path_factory, toy_root):
    """Checkpoints of toy-oft and toy-cogact and a cache of 2 toy episodes built by each."""
    from cachekit.build import BuildOptions, build

    root = tmp_path_factory.mktemp("prune")
    out = {}
    for name in ("toy-oft", "toy-cogact"):
        d = save_teacher(load_teacher(name), root / name)
        cache = str(root / f"cache-{name}")
        build(
            BuildOptions(
                dataset=str(toy_root),
                teacher=str(d),
                out=cache,
                episodes=[0, 1],
                num_workers=0,
                shard_rows=16,
                progress=False,
            ),
            log=lambda s: None,
        )
        out[name] = (d, cache)
    out["root"] = root
    return out


def calib_rows(made, name, teacher, criterion="action-taylor"):
    return CacheDataset(made[name][1], arrays=criterion_arrays(teacher, criterion)).subset(CALIB, seed=0)


# -- importance -------------------------------------------------------------------------------------------


def reference_scores(teacher, data, loss_of, blocks, batch_size):
    """sum over batches of |w * dL_b/dw|, reduced per KV group / channel by explicit loops over head indices."""
    layers, llm = teacher.model.language_model.model.layers, teacher.config.llm
    hd = llm.head_dim
    names = [
        "self_attn.q_proj",
        "self_attn.k_proj",
        "self_attn.v_proj",
        "self_attn.o_proj",
        "mlp.gate_proj",
        "mlp.up_proj",
        "mlp.down_proj",
    ]
    weights = {(i, n): layers[i].get_submodule(n).weight for i in blocks for n in names}
    groups = {i: np.zeros(llm.widths()[i].num_key_value_heads) for i in blocks}
    chans = {i: np.zeros(llm.widths()[i].intermediate_size) for i in blocks}
    for start in range(0, len(data), batch_size):
        loss = loss_of(data.fetch(list(range(start, min(len(data), start + batch_size)))))
        grads = torch.autograd.grad(loss, list(weights.values()))
        t = {
            k: (w.detach().double() * g.double()).abs().numpy()
            for (k, w), g in zip(weights.items(), grads, strict=True)
        }
        for i in blocks:
            w = llm.widths()[i]
            per = w.num_attention_heads // w.num_key_value_heads
            for j in range(w.num_key_value_heads):
                for h in range(j * per, (j + 1) * per):
                    groups[i][j] += (
                        t[i, "self_attn.q_proj"][h * hd : (h + 1) * hd].sum()
                        + t[i, "self_attn.o_proj"][:, h * hd : (h + 1) * hd].sum()
                    )
                groups[i][j] += (
                    t[i, "self_attn.k_proj"][j * hd : (j + 1) * hd].sum()
                    + t[i, "self_attn.v_proj"][j * hd : (j + 1) * hd].sum()
                )
            for c in range(w.intermediate_size):
                chans[i][c] += (
                    t[i, "mlp.gate_proj"][c].sum() + t[i, "mlp.up_proj"][c].sum() + t[i, "mlp.down_proj"][:, c].sum()
                )
    return groups, chans


def assert_scores_match(got, groups, chans):
    for i in groups:
        np.testing.assert_allclose(got[i].groups.numpy(), groups[i], rtol=2e-5)
        np.testing.assert_allclose(got[i].channels.numpy(), chans[i], rtol=2e-5, atol=1e-12)
        assert got[i].groups.dtype == torch.float32 and (got[i].groups > 0).all()


@pytest.mark.slow
@pytest.mark.parametrize("family", ["toy-oft", "gqa-oft", "toy-cogact"])
def test_action_taylor_equals_a_per_parameter_autograd_reference(made, family):
    if family == "gqa-oft":
        teacher = OftTeacher(GQA_OFT, name="gqa", tokenizer=OftTeacher.preset_tokenizer(GQA_OFT))
        data = calib_rows(made, "toy-oft", teacher)
    else:
        teacher = load_teacher(str(made[family][0]))
        data = calib_rows(made, family, teacher)
    blocks = list(range(1, teacher.config.llm.num_hidden_layers - 1))
    got = group_scores(teacher, "action-taylor", blocks, data, seed=5, batch_size=4, draws=3)
    if isinstance(teacher, CogactTeacher):  # the same draws: one generator from the seed, batch after batch
        gen = torch.Generator().manual_seed(5)
        loss_of = lambda b: teacher.loss(b, generator=gen, repeats=3)  # noqa: E731
    else:
        loss_of = teacher.loss
    assert all(p.grad is None for p in teacher.model.parameters())  # the hooks freed every gradient
    groups, chans = reference_scores(teacher, data, loss_of, blocks, batch_size=4)
    assert_scores_match(got, groups, chans)
    if family == "gqa-oft":
        assert got[1].groups.shape == (2,)


@pytest.mark.slow
def test_openvla_action_tokens_and_ce_taylor(made):
    V = 32000
    a = np.array([-1.5, -1.0, 0.0, 0.5, 1.0, 2.0], np.float32)
    edges = np.linspace(-1.0, 1.0, 256)
    bins = (np.clip(a, -1, 1)[:, None] >= edges[None]).sum(1)  # np.digitize's bin: edges <= value
    assert action_token_ids(a, V).tolist() == (V - bins).tolist() == [31999, 31999, 31872, 31808, 31744, 31744]
    # ce-taylor on a teacher with a large enough base vocabulary (the presets' word tokenizer has ~120 words)
    tok = build_word_tokenizer(TINY_WORDS + tuple(f"w{i}" for i in range(300)))
    cfg = TOY_OFT.model_copy(update={"llm": TOY_OFT.llm.model_copy(update={"vocab_size": 512})})
    teacher = OftTeacher(cfg, name="big-vocab", tokenizer=tok)
    data = calib_rows(made, "toy-oft", teacher, "ce-taylor")
    got = group_scores(teacher, "ce-taylor", [2], data, batch_size=3)

    def ce(b):
        full, seq = teacher.hidden_states(b)
        hidden = torch.stack([full[r, seq.targets[r]] for r in range(full.shape[0])])
        logits = teacher.model.language_model.lm_head(hidden).reshape(-1, 512).float()
        acts = np.clip(b["targets/actions"].numpy().reshape(-1), -1, 1)
        labels = torch.from_numpy(tok.vocab_size - (acts[:, None] >= edges[None]).sum(1))
        return torch.nn.functional.cross_entropy(logits, labels)

    groups, chans = reference_scores(teacher, data, ce, [2], batch_size=3)
    assert_scores_match(got, groups, chans)


def test_magnitude_and_random_scores():
    t = load_teacher("toy-oft")
    got = group_scores(t, "magnitude", [1, 4])
    a = t.model.language_model.model.layers[4].self_attn
    hd = t.config.llm.head_dim
    h3 = (
        sum(w[3 * hd : 4 * hd].pow(2).sum() for w in (a.q_proj.weight, a.k_proj.weight, a.v_proj.weight))
        + a.o_proj.weight[:, 3 * hd : 4 * hd].pow(2).sum()
    )
    assert torch.allclose(got[4].groups[3], h3.sqrt(), rtol=1e-6)
    r1, r2, r3 = (group_scores(t, "random", [1, 2], seed=s) for s in (7, 7, 8))
    assert torch.equal(r1[2].channels, r2[2].channels) and not torch.equal(r1[2].channels, r3[2].channels)


# -- accounting and plans ------------------------------------------------------------------------------------


def test_llama2_7b_accounting_at_the_nine_ratios():
    D, V, L, I, hd = 4096, 32000, 32, 11008, 128  # noqa: E741  (I: the MLP width)
    dense_block = 4 * D * D + 3 * D * I + 2 * D
    dense = 2 * V * D + D + L * dense_block
    assert dense == backbone_params(LLAMA2_7B) == 6_738_415_616
    # kept counts by hand: round((1 - R) * 32) and round((1 - R) * 11008), at least one
    table = {0.30: (22, 7706), 0.50: (16, 5504), 0.70: (10, 3302), 0.80: (6, 2202), 0.90: (3, 1101),
             0.95: (2, 550), 0.97: (1, 330), 0.98: (1, 220), 0.99: (1, 110)}
    for r, (heads, chans) in table.items():
        ws = plan_width(LLAMA2_7B, r)
        assert ws[0] == ws[-1] == LLAMA2_7B.widths()[0]
        assert {(w.num_attention_heads, w.num_key_value_heads, w.intermediate_size) for w in ws[1:-1]} == {
            (heads, heads, chans)
        }
        after = 2 * V * D + D + 2 * dense_block + 30 * (4 * D * hd * heads + 3 * D * chans + 2 * D)
        assert backbone_params(LLAMA2_7B, ws) == after, r
    paper = {0.5: 3.70, 0.7: 2.51, 0.8: 1.86, 0.9: 1.26}
    for r, billions in paper.items():
        assert round(backbone_params(LLAMA2_7B, plan_width(LLAMA2_7B, r)) / 1e9, 2) == billions
    half = backbone_params(LLAMA2_7B, plan_width(LLAMA2_7B, 0.5))
    # the paper's 45.1%: from the rounded billions
    assert round(1 - round(half / 1e9, 2) / round(dense / 1e9, 2), 3) == 0.451
    assert round(1 - half / dense, 4) == 0.4505  # exactly 45.05%
    # and the count formula agrees with a real (meta-device) student of a GQA config
    from cachekit.prune.student import BlockKept, student_config

    ws = plan_width(GQA_OFT.llm, 0.5)
    assert ws[1].num_key_value_heads == 1 and ws[1].num_attention_heads == 2
    blocks = [
        BlockKept(
            block=i,
            kept_heads=list(range(w.num_attention_heads)),
            kept_kv_heads=list(range(w.num_key_value_heads)),
            kept_channels=list(range(w.intermediate_size)),
        )
        for i, w in enumerate(ws)
    ]
    m = OftTeacher(
        student_config(GQA_OFT, blocks=blocks), name="s", tokenizer=OftTeacher.preset_tokenizer(GQA_OFT)
    ).build_model("meta")
    assert sum(p.numel() for p in m.language_model.parameters()) == backbone_params(
        student_config(GQA_OFT, blocks=blocks).llm
    )


def test_depth_plan_lands_on_the_nearest_reachable_reduction():
    block = 4 * 4096 ** 2 + 3 * 4096 * 11008 + 2 * 4096
    sim = [0.99] + [0.5 + 0.01 * i for i in range(30)] + [0.999]  # first and last most similar: still never removed
    for target, k in ((0.30, 10), (0.05, 2), (0.02, 1), (0.5, 17)):
        removed, kept, red = choose_blocks(LLAMA2_7B, sim, target)
        assert len(removed) == k and red == k * block / 6_738_415_616
        assert removed == list(range(30, 30 - k, -1)) and kept == [i for i in range(32) if i not in removed]
        others = [abs(j * block / 6_738_415_616 - target) for j in range(31)]
        assert abs(red - target) == min(others)


@pytest.mark.slow
def test_block_cka_equals_cka_of_transformers_hidden_states(made):
    teacher = load_teacher(str(made["toy-oft"][0]))
    data = CacheDataset(made["toy-oft"][1], arrays="inputs/").subset(CALIB, seed=0)
    got = block_cka(teacher, data, batch_size=4)
    batch = data.fetch(list(range(CALIB)))
    seq = teacher.llm_inputs(teacher._device_batch(batch))
    with torch.no_grad():
        hs = teacher.model.language_model.model(
            inputs_embeds=seq.embeds,
            output_hidden_states=True,
            attention_mask=attention_bias(seq.valid, causal=False, dtype=seq.embeds.dtype),
        ).hidden_states
    # hidden_states[-1] is after the final norm
    at = [torch.cat([h[r, seq.targets[r]] for r in range(CALIB)]) for h in hs]
    for i in range(len(hs) - 2):
        assert got[i] == pytest.approx(linear_cka(at[i], at[i + 1]), rel=1e-5)
    assert linear_cka(
        at[1], 3 * at[1] @ torch.linalg.qr(torch.randn(64, 64, dtype=torch.float64))[0].float()
    ) == pytest.approx(1.0)


# -- the command, end to end ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_width_prune_cli_student_reloads_and_builds_a_cache(made, toy_root):
    d, cache = made["toy-oft"]
    out = made["root"] / "s-oft"
    rep = json.loads(run_cli("prune", "--teacher", str(d), "--cache", cache, "--ratio", "0.5", "--calib", str(CALIB),
                             "--batch-size", "3", "--out", str(out), "--json", "--quiet").stdout)
    rec = read_pruning(out)
    assert rep["student"] == str(out) and rec.model_dump(mode="json") == {
        k: v for k, v in rep.items() if k != "student"
    }
    assert rec.calibration.rows == CALIB and rec.calibration.cache_fingerprint == CacheDataset(cache).fingerprint
    assert rec.teacher.weights_digest == load_teacher(str(d)).weights_digest()
    assert [len(b.kept_heads) for b in rec.blocks] == [8, 4, 4, 4, 4, 8] and [len(b.kept_channels) for b in rec.blocks][
        1
    ] == 128
    assert rec.params.backbone_after == backbone_params(load_teacher(str(out)).config.llm)
    assert rec.effective_reduction == pytest.approx(1 - rec.params.backbone_after / rec.params.backbone_before)
    # the student builds a cache through the same adapter: the teacher's array shapes
    from cachekit.build import BuildOptions, build
    from cachekit.reader import CacheReader

    sc = str(made["root"] / "cache-s-oft")
    build(
        BuildOptions(
            dataset=str(toy_root), teacher=str(out), out=sc, episodes=[0], num_workers=0, shard_rows=16, progress=False
        ),
        log=lambda s: None,
    )
    a, b = CacheReader(cache), CacheReader(sc)
    assert {n: (s.row_shape, s.dtype) for n, s in a.specs.items()} == {
        n: (s.row_shape, s.dtype) for n, s in b.specs.items()
    }
    assert b.manifest.provenance.teacher.weights_digest != a.manifest.provenance.teacher.weights_digest
    text = run_cli(
        "prune", "--teacher", str(d), "--ratio", "0.25", "--criterion", "magnitude", "--out", str(made["root"] / "m")
    ).stdout
    assert "calibration: none" in text and "effective reduction" in text
    # without --calib, a cache smaller than the default 512 rows gives all its rows
    small = json.loads(
        run_cli(
            "prune",
            "--teacher",
            str(d),
            "--cache",
            cache,
            "--ratio",
            "30",
            "--out",
            str(made["root"] / "all-rows"),
            "--json",
            "--quiet",
        ).stdout
    )
    assert small["calibration"]["rows"] == len(CacheDataset(cache)) < 512 and small["nominal_ratio"] == 0.3


@pytest.mark.slow
def test_depth_prune_cogact_reloads_and_equals_identity_blocks(made):
    d, cache = made["toy-cogact"]
    out = made["root"] / "d-cog"
    run_cli(
        "prune",
        "--teacher",
        str(d),
        "--cache",
        cache,
        "--method",
        "depth",
        "--target-reduction",
        "0.3",
        "--calib",
        str(CALIB),
        "--out",
        str(out),
        "--quiet",
    )
    rec = read_pruning(out)
    assert (
        rec.method == "depth"
        and len(rec.kept_blocks) == 4
        and {0, 5} <= set(rec.kept_blocks)
        and len(rec.block_cka) == 6
    )
    student, dense = load_teacher(str(out)), load_teacher(str(d))
    assert student.config.llm.num_hidden_layers == 4
    for i, layer in enumerate(dense.model.language_model.model.layers):
        if i not in rec.kept_blocks:
            layer.register_forward_hook(lambda m, args, output: args[0])
    batch = CacheDataset(cache, arrays="inputs/").fetch([0, 1, 2])
    with torch.no_grad():
        assert torch.equal(student.cognition(batch), dense.cognition(batch))


def test_dry_run_table_from_a_directory_or_preset(made):
    rep = json.loads(run_cli("prune", "--teacher", "cogact-7b", "--ratio", "30%,50%,0.9", "--dry-run", "--json").stdout)
    assert [p["nominal_ratio"] for p in rep["plans"]] == [0.3, 0.5, 0.9] and rep["vocab_size"] == 32064
    paper = json.loads(
        run_cli(
            "prune", "--teacher", "cogact-7b", "--ratio", "30,50,70,80,90,95,97,98,99", "--dry-run", "--json"
        ).stdout
    )
    assert [p["nominal_ratio"] for p in paper["plans"]] == [0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.98, 0.99]
    assert rep["plans"][1]["params"]["backbone_after"] == backbone_params(
        LLAMA2_7B.model_copy(update={"vocab_size": 32064}), plan_width(LLAMA2_7B, 0.5)
    )
    text = run_cli("prune", "--teacher", str(made["toy-oft"][0]), "--ratio", "0.5", "--dry-run").stdout
    assert "no weights read" in text and "50%" in text


@pytest.mark.parametrize("args,message", [
    (["--ratio", "100"], "--ratio 100 (read as 100%) must lie strictly between 0 and 1"),
    (["--ratio", "-0.5"], "--ratio -0.5 must lie strictly between 0 and 1"),
    (["--ratio", "0"], "must lie strictly between 0 and 1"),
    (["--ratio", "half"], "--ratio expects fractions"),
    (["--ratio", "0.5", "--criterion", "fisher"], "unknown --criterion 'fisher'"),
    (["--ratio", "0.5", "--method", "layers"], "unknown --method 'layers'"),
    (["--ratio", "0.5", "--calib", "1000"], "--calib 1000 must lie in 1.."),
    (["--ratio", "0.5,0.7"], "several --ratio values make a --dry-run table"),
    (["--method", "depth"], "needs --target-reduction"),
    (["--ratio", "0.5", "--criterion", "ce-taylor"], "needs a tokenizer of at least 256 base tokens"),
])
def test_bad_input_is_one_line_exit_2(made, args, message):
    d, cache = made["toy-oft"]
    proc = run_cli("prune", "--teacher", str(d), "--cache", cache, "--out", str(made["root"] / "never"), *args, check=2)
    assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (made["root"] / "never").exists()


@pytest.mark.slow
def test_cache_of_another_teacher_or_without_the_arrays(made):
    (od, oc), (cd, cc) = made["toy-oft"], made["toy-cogact"]
    never = str(made["root"] / "never")
    proc = run_cli("prune", "--teacher", str(od), "--cache", cc, "--ratio", "0.5", "--out", never, check=2)
    assert "has no inputs/image_wrist, inputs/proprio" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    other = save_teacher(
        OftTeacher(
            TOY_OFT.model_copy(update={"seed": 9}), name="other", tokenizer=OftTeacher.preset_tokenizer(TOY_OFT)
        ),
        made["root"] / "other-oft",
    )
    args = ["prune", "--teacher", str(other), "--cache", oc, "--ratio", "0.5", "--calib", "2", "--quiet"]
    proc = run_cli(*args, "--out", never, check=2)
    assert (
        "was built by another teacher" in proc.stderr
        and "--force" in proc.stderr
        and len(proc.stderr.strip().splitlines()) == 1
    )
    run_cli(*args, "--out", str(made["root"] / "forced"), "--force")
    assert read_pruning(made["root"] / "forced").teacher.weights_digest == load_teacher(str(other)).weights_digest()
    proc = run_cli(
        "prune",
        "--teacher",
        str(cd),
        "--cache",
        cc,
        "--ratio",
        "0.5",
        "--criterion",
        "ce-taylor",
        "--out",
        never,
        check=2,
    )
    assert "defined for the OFT family" in proc.stderr
    proc = run_cli("prune", "--teacher", "tiny-oft", "--ratio", "0.5", "--dry-run", check=2)
    assert "2 decoder blocks" in proc.stderr
    proc = run_cli("prune", "--teacher", str(od), "--ratio", "0.5", "--out", never, check=2)
    assert "calibration rows: pass --cache" in proc.stderr
    full = made["root"] / "full"
    full.mkdir()
    (full / "x").write_text("")
    proc = run_cli(
        "prune", "--teacher", str(od), "--ratio", "0.5", "--criterion", "random", "--out", str(full), check=2
    )
    assert "already exists and is not empty" in proc.stderr
