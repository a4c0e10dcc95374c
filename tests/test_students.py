"""The student format: per-block widths in the family config, shrunk blocks, pruning.json, save/load.

The central check: a physically shrunk student computes what the dense teacher computes with the
same heads (GQA: the same KV groups) and channels zeroed -- written here by zeroing weight rows and
columns, independently of the slicing code -- for both families and with grouped-query attention.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from cachekit.errors import TeacherError
from cachekit.fingerprint import digest_json
from cachekit.prune import (
    BlockKept,
    ParamCounts,
    PruningRecord,
    TeacherRef,
    read_pruning,
    save_student,
    slice_width,
    student_config,
    teacher_digest_of,
)
from cachekit.teachers import CogactTeacher, OftTeacher, load_teacher, save_teacher
from cachekit.teachers.cogact import TOY_COGACT
from cachekit.teachers.oft import TINY_OFT, TOY_OFT
from cachekit.teachers.prismatic import LayerWidth, LlmConfig
from tests.test_teachers import STATS, make_row, prepared

GQA_OFT = TINY_OFT.model_copy(
    update={
        "llm": TINY_OFT.llm.model_copy(
            update={"num_attention_heads": 4, "num_key_value_heads": 2, "num_hidden_layers": 3}
        )
    }
)


def teacher_of(cfg, name):
    cls = OftTeacher if cfg.cachekit_family == "oft" else CogactTeacher
    t = cls(cfg, name=name, tokenizer=cls.preset_tokenizer(cfg))
    t.bind(STATS)
    return t


def kept_plan(llm: LlmConfig, seed: int) -> list[BlockKept]:
    """Random kept sets: whole KV groups (query heads follow their KV head), about half the channels."""
    rng = np.random.default_rng(seed)
    out = []
    for i, w in enumerate(llm.widths()):
        g = w.num_attention_heads // w.num_key_value_heads
        kv = sorted(rng.choice(w.num_key_value_heads, max(1, w.num_key_value_heads // 2), replace=False).tolist())
        heads = [h for k in kv for h in range(k * g, (k + 1) * g)]
        ch = sorted(rng.choice(w.intermediate_size, w.intermediate_size // 2 + i, replace=False).tolist())
        out.append(BlockKept(block=i, kept_heads=heads, kept_kv_heads=kv, kept_channels=ch))
    return out


def zeroed_dense(teacher, blocks: list[BlockKept]):
    """The dense teacher with every pruned head's q/k/v rows and o_proj columns, and every pruned channel's
    gate/up rows and down_proj column, set to zero."""
    hd = teacher.config.llm.head_dim
    with torch.no_grad():
        for layer, b in zip(teacher.model.language_model.model.layers, blocks, strict=True):
            a, m = layer.self_attn, layer.mlp
            for h in range(a.q_proj.weight.shape[0] // hd):
                if h not in b.kept_heads:
                    a.q_proj.weight[h * hd:(h + 1) * hd] = 0
                    a.o_proj.weight[:, h * hd:(h + 1) * hd] = 0
            for h in range(a.k_proj.weight.shape[0] // hd):
                if h not in b.kept_kv_heads:
                    a.k_proj.weight[h * hd:(h + 1) * hd] = 0
                    a.v_proj.weight[h * hd:(h + 1) * hd] = 0
            for c in range(m.gate_proj.weight.shape[0]):
                if c not in b.kept_channels:
                    m.gate_proj.weight[c] = 0
                    m.up_proj.weight[c] = 0
                    m.down_proj.weight[:, c] = 0
    return teacher


def record_for(teacher, blocks) -> PruningRecord:
    prov = teacher.provenance()
    return PruningRecord(
        method="width",
        criterion="random",
        nominal_ratio=0.5,
        target_reduction=None,
        teacher=TeacherRef(
            name=prov.name, family=prov.family, weights_digest=prov.weights_digest, config_digest=prov.config_digest
        ),
        calibration=None,
        blocks=blocks,
        params=ParamCounts(backbone_before=2, backbone_after=1),
        effective_reduction=0.5,
    )


@pytest.mark.parametrize("cfg,name", [(TOY_OFT, "toy-oft"), (TOY_COGACT, "toy-cogact"), (GQA_OFT, "gqa-oft")])
def test_shrunk_student_equals_zeroed_dense_teacher(cfg, name, tmp_path):
    blocks = kept_plan(cfg.llm, seed=3)
    teacher = teacher_of(cfg, name)
    batch = prepared(teacher, [make_row(i, teacher.spec.action_horizon) for i in range(3)])
    inputs = {k: v for k, v in batch.items() if k.startswith("inputs/")}
    digest = teacher.weights_digest()
    # the student: slice a fresh copy of the same weights, save, reload
    src = teacher_of(cfg, name)
    slice_width(src.model.language_model, cfg.llm, blocks)
    scfg = student_config(cfg, blocks=blocks)
    assert [w.num_attention_heads for w in scfg.llm.layers] == [len(b.kept_heads) for b in blocks]
    out = save_student(src, src.model, scfg, record_for(teacher, blocks), tmp_path / "student")
    student = load_teacher(str(out))
    student.bind(STATS)
    ref = zeroed_dense(teacher, blocks)
    with torch.no_grad():
        want, _ = ref.hidden_states(inputs)
        got, _ = student.hidden_states(inputs)
        mem, _ = src.hidden_states(inputs)
    assert got.shape == want.shape and got.dtype == torch.float32
    assert torch.equal(got, mem)  # save -> load is exact
    rel = ((got - want).abs().max() / want.abs().max()).item()
    assert rel < 1e-6, rel
    fa, fb = student.forward(inputs), ref.forward(inputs)
    assert fa["teacher/hidden"].shape == fb["teacher/hidden"].shape
    assert torch.allclose(fa["teacher/actions"], fb["teacher/actions"], rtol=1e-5, atol=1e-6)
    assert teacher_digest_of(out) == digest and read_pruning(out).blocks == blocks
    # the shrunk modules on the meta device: the shapes a checkpoint must have
    meta = student.build_model("meta").language_model.model.layers
    for layer, b in zip(meta, blocks, strict=True):
        hd = cfg.llm.head_dim
        assert layer.self_attn.q_proj.weight.shape == (len(b.kept_heads) * hd, cfg.llm.hidden_size)
        assert layer.self_attn.k_proj.weight.shape == (len(b.kept_kv_heads) * hd, cfg.llm.hidden_size)
        assert layer.mlp.down_proj.weight.shape == (cfg.llm.hidden_size, len(b.kept_channels))
        assert layer.self_attn.num_key_value_groups == len(b.kept_heads) // len(b.kept_kv_heads)


def test_dense_config_json_is_unchanged_by_the_widths_field():
    for cfg in (TINY_OFT, TOY_OFT, TOY_COGACT):
        js = cfg.model_dump(mode="json")
        assert "layers" not in js["llm"]
        assert type(cfg).model_validate(js) == cfg
    assert digest_json(TINY_OFT.model_dump(mode="json")) == load_teacher("tiny-oft").provenance().config_digest
    w = LayerWidth(num_attention_heads=2, num_key_value_heads=2, intermediate_size=10)
    pruned = TINY_OFT.llm.model_copy(update={"layers": (w, w)}).model_dump(mode="json")
    assert pruned["layers"] == [{"num_attention_heads": 2, "num_key_value_heads": 2, "intermediate_size": 10}] * 2
    with pytest.raises(ValueError, match="2 entries for 3 blocks"):
        LlmConfig.model_validate({**pruned, "num_hidden_layers": 3})
    with pytest.raises(ValueError, match="must divide"):
        LlmConfig.model_validate({**pruned, "layers": [{**pruned["layers"][0], "num_key_value_heads": 3}] * 2})


def test_teacher_digest_of_dense_directory_and_bad_records(tmp_path):
    t = load_teacher("tiny-oft")
    d = save_teacher(t, tmp_path / "dense")
    assert teacher_digest_of(d) == t.weights_digest() == teacher_digest_of("tiny-oft")
    (d / "pruning.json").write_text(json.dumps({"format": 2}))
    with pytest.raises(TeacherError, match="not a valid pruning record"):
        teacher_digest_of(d)
    with pytest.raises(TeacherError, match="not a checkpoint"):
        teacher_digest_of(tmp_path)
