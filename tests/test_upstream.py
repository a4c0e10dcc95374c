"""Published checkpoints as teachers: OpenVLA-OFT and CogACT directories in their upstream layouts.

Fixtures are written by the tests (tests/_upstream.py) in the upstream file layouts, with the weights of
a cachekit-layout checkpoint: both load to the same tensors and build caches with the same fingerprint,
as does the ``import-teacher`` rewrite. The 7B key sets come from timm's and transformers' own
constructors on the meta device (no weights) and must map completely. Every bad input is one line, exit 2.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from tests._upstream import STATISTICS, UP_COGACT, UP_OFT, tokenizer, write_cogact, write_oft
from cachekit.errors import TeacherError
from cachekit.teachers import CogactTeacher, OftTeacher, load_teacher, save_teacher
from tests.conftest import run_cli

CLASSES = {"oft": (OftTeacher, UP_OFT), "cogact": (CogactTeacher, UP_COGACT)}


def _ours(family: str):
    cls, cfg = CLASSES[family]
    t = cls(cfg, name=family, tokenizer=tokenizer())
    return t, t.build_model("cpu").state_dict()


@pytest.fixture(scope="module")
def dirs(tmp_path_factory):
    """Per family: cachekit layout (with the same statistics), upstream layout, and a tokenizer dir for CogACT."""
    root = tmp_path_factory.mktemp("up")
    tokenizer().save_pretrained(str(root / "tok"))
    out = {}
    for family in CLASSES:
        t, state = _ours(family)
        ours = save_teacher(t, root / f"{family}-cachekit")
        (ours / "dataset_statistics.json").write_text(json.dumps(STATISTICS))
        if family == "oft":
            up = write_oft(state, root / "oft-upstream")
        else:
            ema = {k: (v + 0.5 if k.startswith("action_model.") and v.is_floating_point() else v) for k, v in state.items()}
            up = write_cogact(ema, root / "cogact-upstream", ema=state)  # EMA = the cachekit weights; raw ones differ
        out[family] = (ours, up, state)
    out["tok"] = root / "tok"
    return out


def _opts(family, dirs):
    return {"tokenizer": str(dirs["tok"])} if family == "cogact" else {}


@pytest.mark.parametrize("family", list(CLASSES))
def test_upstream_layout_loads_the_same_weights(family, dirs):
    ours, up, state = dirs[family]
    t = load_teacher(str(up), **_opts(family, dirs))
    assert t._model is None and t.layout == ("openvla-oft" if family == "oft" else "cogact")
    assert t.config == CLASSES[family][1]
    for k, v in t.model.state_dict().items():
        assert v.dtype == state[k].dtype and torch.equal(v, state[k]), k
    p, q = t.provenance(), load_teacher(str(up), **_opts(family, dirs)).provenance()
    assert p == q and set(p.config["upstream"]["files"]) == set(t.weight_files)  # same download, same teacher
    ignored = t.mapping.summary()["ignored"]
    if family == "cogact":
        assert ignored["ema_diffusion/net.history_embedder.linear.weight"].startswith("unused")
        assert all(why.startswith("EMA weights used") for k, why in ignored.items() if k.startswith("action_model/"))
        raw = load_teacher(str(up), ema=False, **_opts(family, dirs))
        w = raw.model.state_dict()["action_model.net.x_embedder.linear.weight"]
        assert torch.equal(w, state["action_model.net.x_embedder.linear.weight"] + 0.5)
    else:
        assert ignored == {}
        assert set(t.mapping.summary()["mapped_per_file"]) == {"model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors",
                                                               "action_head--150000_checkpoint.pt", "proprio_projector--150000_checkpoint.pt"}


@pytest.mark.slow
@pytest.mark.parametrize("family", list(CLASSES))
def test_upstream_cachekit_and_imported_builds_have_one_fingerprint(family, dirs, toy_root, tmp_path):
    ours, up, _ = dirs[family]
    extra = ["--tokenizer", str(dirs["tok"])] if family == "cogact" else []
    imported = tmp_path / "imported"
    run_cli("import-teacher", str(up), str(imported), *extra)
    assert (imported / "model.safetensors").is_file() and (imported / "dataset_statistics.json").is_file()
    prints = {}
    for name, src, flags in (("cachekit", ours, []), ("upstream", up, extra), ("imported", imported, [])):
        res = run_cli("build", "--dataset", str(toy_root), "--teacher", str(src), "--out", str(tmp_path / f"{name}.zarr"), "--num-workers", "0",
                      "--quiet", "--shard-rows", "32", "--batch-size", "8", "--episodes", "0-1", "--json", "--unnorm-key", "libero_10", *flags)
        prints[name] = json.loads(res.stdout)["fingerprint"]
    assert len(set(prints.values())) == 1, prints
    from cachekit.reader import CacheReader

    m = CacheReader(str(tmp_path / "upstream.zarr")).manifest
    acts = m.provenance.preprocessing["actions"]
    assert acts["statistics"]["unnorm_key"] == "libero_10_no_noops" and acts["statistics"]["source"] == "dataset_statistics.json"
    assert acts["eps"] == 1e-8 and acts["zero"] == [False] * 4 + [True, False, False]
    assert m.provenance.teacher.config["upstream"]["layout"] in ("openvla-oft", "cogact")
    res = json.loads(run_cli("verify", str(tmp_path / "upstream.zarr"), "--recompute", "1", "--teacher", str(up), *extra, "--json").stdout)
    assert res["ok"]


def test_inspect_teacher(dirs):
    oft = json.loads(run_cli("inspect-teacher", str(dirs["oft"][1]), "--json").stdout)
    assert (oft["family"], oft["layout"]) == ("oft", "openvla-oft")
    assert oft["statistics"] == {"origin": "dataset_statistics.json", "keys": ["libero_10_no_noops"], "chosen": "libero_10_no_noops"}
    t, state = _ours("oft")
    assert oft["parameters"]["total"] == sum(v.numel() for v in state.values())
    assert oft["parameters"]["action_head"] == sum(v.numel() for k, v in state.items() if k.startswith("action_head."))
    assert oft["keys"]["mapped"] == len(state)
    text = run_cli("inspect-teacher", str(dirs["cogact"][1]), "--tokenizer", str(dirs["tok"])).stdout
    assert "cogact teacher, cogact layout" in text and "ema_diffusion/net.history_embedder.linear.bias: unused by CogACT" in text


# -- the 7B key sets, from the upstream constructors on the meta device --------------------------------------


def _timm_keys(name: str, prefix: str, *, rename_gamma: bool) -> dict[str, tuple[int, ...]]:
    import timm

    with torch.device("meta"):
        m = timm.create_model(name, pretrained=False, num_classes=0, img_size=224)
    out = {}
    for k, v in m.state_dict().items():
        if rename_gamma and k.endswith((".ls1.gamma", ".ls2.gamma")):
            k = k[: -len("gamma")] + "scale_factor"  # the HF port's LayerScale patch
        out[prefix + k] = tuple(v.shape)
    return out


def _llama_7b_keys(prefix: str) -> dict[str, tuple[int, ...]]:
    from transformers import LlamaConfig, LlamaForCausalLM

    with torch.device("meta"):
        m = LlamaForCausalLM(LlamaConfig(vocab_size=32064, rms_norm_eps=1e-5))  # Llama-2-7B (LlamaConfig's defaults) padded to 32064
    return {prefix + k: tuple(v.shape) for k, v in m.state_dict().items()}


def test_full_size_oft_key_set_maps_completely():
    from cachekit.teachers.upstream import KeyMapping, Source
    from cachekit.teachers.upstream_oft import _map_vlm_key, _strip_module, _towers

    up = {**_timm_keys("vit_large_patch14_reg4_dinov2", "vision_backbone.featurizer.", rename_gamma=True),
          **_timm_keys("vit_so400m_patch14_siglip_224", "vision_backbone.fused_featurizer.", rename_gamma=True),
          "projector.fc1.weight": (8704, 2176), "projector.fc1.bias": (8704,), "projector.fc2.weight": (4096, 8704),
          "projector.fc2.bias": (4096,), "projector.fc3.weight": (4096, 4096), "projector.fc3.bias": (4096,), **_llama_7b_keys("language_model.")}
    head = {"module.model.layer_norm1.weight": (28672,), "module.model.layer_norm1.bias": (28672,), "module.model.fc1.weight": (4096, 28672),
            "module.model.fc1.bias": (4096,), "module.model.layer_norm2.weight": (4096,), "module.model.layer_norm2.bias": (4096,),
            "module.model.fc2.weight": (7, 4096), "module.model.fc2.bias": (7,)}
    for i in range(2):
        head |= {f"module.model.mlp_resnet_blocks.{i}.ffn.0.weight": (4096,), f"module.model.mlp_resnet_blocks.{i}.ffn.0.bias": (4096,),
                 f"module.model.mlp_resnet_blocks.{i}.ffn.1.weight": (4096, 4096), f"module.model.mlp_resnet_blocks.{i}.ffn.1.bias": (4096,)}
    proprio = {"module.fc1.weight": (4096, 8), "module.fc1.bias": (4096,), "module.fc2.weight": (4096, 4096), "module.fc2.bias": (4096,)}
    mapping = KeyMapping()
    for k, s in up.items():
        mapping.add(_map_vlm_key(k) or k, Source("model.safetensors", k, s))
    for k, s in head.items():
        mapping.add("action_head." + _strip_module(k), Source("head.pt", k, s))
    for k, s in proprio.items():
        mapping.add("proprio_projector." + _strip_module(k), Source("proprio.pt", k, s))
    preset = load_teacher("oft-7b")
    model = preset.build_model("meta")
    mapping.check({k: tuple(v.shape) for k, v in model.state_dict().items()}, "oft-7b")
    assert sum(np.prod(s) for s in [*up.values(), *head.values(), *proprio.values()]) == sum(p.numel() for p in model.parameters())
    dino, siglip = _towers({k: s.shape for k, s in mapping.mapped.items()}, "oft-7b")
    assert (dino, siglip) == preset.config.vision  # the towers read from the shapes are the preset's


def test_full_size_cogact_key_set_maps_completely():
    from cachekit.teachers.upstream import KeyMapping, Source
    from cachekit.teachers.upstream_cogact import _llm, _target

    parts = {"vision_backbone": {**_timm_keys("vit_large_patch14_reg4_dinov2", "dino_featurizer.", rename_gamma=False),
                                 **_timm_keys("vit_so400m_patch14_siglip_224", "siglip_featurizer.", rename_gamma=False)},
             "projector": {"projector.0.weight": (8704, 2176), "projector.0.bias": (8704,), "projector.2.weight": (4096, 8704),
                           "projector.2.bias": (4096,), "projector.4.weight": (4096, 4096), "projector.4.bias": (4096,)},
             "llm_backbone": _llama_7b_keys("llm.")}
    H, mlp = 768, 3072  # DiT-B
    net = {"net.history_embedder.linear.weight": (H, 7), "net.history_embedder.linear.bias": (H,), "net.x_embedder.linear.weight": (H, 7),
           "net.x_embedder.linear.bias": (H,), "net.t_embedder.mlp.0.weight": (H, 256), "net.t_embedder.mlp.0.bias": (H,),
           "net.t_embedder.mlp.2.weight": (H, H), "net.t_embedder.mlp.2.bias": (H,), "net.z_embedder.linear.weight": (H, 4096),
           "net.z_embedder.linear.bias": (H,), "net.z_embedder.uncondition": (1, 4096), "net.positional_embedding": (17, H),
           "net.final_layer.linear.weight": (7, H), "net.final_layer.linear.bias": (7,)}
    for i in range(12):
        net |= {f"net.blocks.{i}.attn.qkv.weight": (3 * H, H), f"net.blocks.{i}.attn.qkv.bias": (3 * H,), f"net.blocks.{i}.attn.proj.weight": (H, H),
                f"net.blocks.{i}.attn.proj.bias": (H,), f"net.blocks.{i}.mlp.fc1.weight": (mlp, H), f"net.blocks.{i}.mlp.fc1.bias": (mlp,),
                f"net.blocks.{i}.mlp.fc2.weight": (H, mlp), f"net.blocks.{i}.mlp.fc2.bias": (H,)}
    parts["action_model"] = net
    mapping, used = KeyMapping(), 0
    for part, keys in parts.items():
        for k, s in keys.items():
            target = _target(part, k)
            if target is None:
                mapping.ignored[f"{part}/{k}"] = "unused"
                continue
            mapping.add(target, Source("ckpt.pt", f"{part}/{k}", s))
            used += int(np.prod(s))
    model = load_teacher("cogact-7b").build_model("meta")
    mapping.check({k: tuple(v.shape) for k, v in model.state_dict().items()}, "cogact-7b")
    assert used == sum(p.numel() for p in model.parameters())
    assert sorted(mapping.ignored) == ["action_model/net.history_embedder.linear.bias", "action_model/net.history_embedder.linear.weight"]
    assert _llm({k: s.shape for k, s in mapping.mapped.items()}, "x") == load_teacher("cogact-7b").config.llm.model_copy(update={"vocab_size": 32064})
