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

from cachekit.teachers import CogactTeacher, OftTeacher, load_teacher, save_teacher
from tests._upstream import STATISTICS, UP_COGACT, UP_OFT, tokenizer, write_cogact, write_oft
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
            ema = {
                k: (v + 0.5 if k.startswith("action_model.") and v.is_floating_point() else v) for k, v in state.items()
            }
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
        assert set(t.mapping.summary()["mapped_per_file"]) == {
            "model-00001-of-00002.safetensors",
            "model-00002-of-00002.safetensors",
            "action_head--150000_checkpoint.pt",
            "proprio_projector--150000_checkpoint.pt",
        }


@pytest.mark.slow
@pytest.mark.parametrize("family", list(CLASSES))
def test_upstream_cachekit_and_imported_builds_have_one_fingerprint(family, dirs, toy_root, tmp_path):
    ours, up, _ = dirs[family]
    extra = ["--tokenizer", str(dirs["tok"])] if family == "cogact" else []
    imported = tmp_path / "imported"
    res = json.loads(run_cli("import-teacher", str(up), str(imported), *extra, "--json").stdout)
    from cachekit.teachers.checkpoint import checkpoint_digest

    assert res == {"src": str(up), "path": str(imported), "weights_digest": checkpoint_digest(imported)}
    assert (imported / "model.safetensors").is_file() and (imported / "dataset_statistics.json").is_file()
    prints = {}
    for name, src, flags in (("cachekit", ours, []), ("upstream", up, extra), ("imported", imported, [])):
        res = run_cli(
            "build",
            "--dataset",
            str(toy_root),
            "--teacher",
            str(src),
            "--out",
            str(tmp_path / f"{name}.zarr"),
            "--num-workers",
            "0",
            "--quiet",
            "--shard-rows",
            "32",
            "--batch-size",
            "8",
            "--episodes",
            "0-1",
            "--json",
            "--unnorm-key",
            "libero_10",
            *flags,
        )
        prints[name] = json.loads(res.stdout)["fingerprint"]
    assert len(set(prints.values())) == 1, prints
    from cachekit.reader import CacheReader

    m = CacheReader(str(tmp_path / "upstream.zarr")).manifest
    acts = m.provenance.preprocessing["actions"]
    assert (
        acts["statistics"]["unnorm_key"] == "libero_10_no_noops"
        and acts["statistics"]["source"] == "dataset_statistics.json"
    )
    assert acts["eps"] == 1e-8 and acts["zero"] == [False] * 4 + [True, False, False]
    assert m.provenance.teacher.config["upstream"]["layout"] in ("openvla-oft", "cogact")
    res = json.loads(
        run_cli(
            "verify",
            str(tmp_path / "upstream.zarr"),
            "--recompute",
            "--shards",
            "1",
            "--teacher",
            str(up),
            *extra,
            "--json",
        ).stdout
    )
    assert res["ok"]


def test_inspect_teacher(dirs):
    oft = json.loads(run_cli("inspect-teacher", str(dirs["oft"][1]), "--json").stdout)
    assert (oft["family"], oft["layout"]) == ("oft", "openvla-oft")
    assert oft["statistics"] == {
        "origin": "dataset_statistics.json",
        "keys": ["libero_10_no_noops"],
        "chosen": "libero_10_no_noops",
    }
    t, state = _ours("oft")
    assert oft["parameters"]["total"] == sum(v.numel() for v in state.values())
    assert oft["parameters"]["action_head"] == sum(v.numel() for k, v in state.items() if k.startswith("action_head."))
    assert oft["keys"]["mapped"] == len(state)
    text = run_cli("inspect-teacher", str(dirs["cogact"][1]), "--tokenizer", str(dirs["tok"])).stdout
    assert (
        "cogact teacher, cogact layout" in text
        and "ema_diffusion/net.history_embedder.linear.bias: unused by CogACT" in text
    )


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
        # Llama-2-7B (LlamaConfig's defaults) padded to 32064
        m = LlamaForCausalLM(LlamaConfig(vocab_size=32064, rms_norm_eps=1e-5))
    return {prefix + k: tuple(v.shape) for k, v in m.state_dict().items()}


def test_full_size_oft_key_set_maps_completely():
    from cachekit.teachers.upstream import KeyMapping, Source
    from cachekit.teachers.upstream_oft import _map_vlm_key, _strip_module, _towers

    up = {
        **_timm_keys("vit_large_patch14_reg4_dinov2", "vision_backbone.featurizer.", rename_gamma=True),
        **_timm_keys("vit_so400m_patch14_siglip_224", "vision_backbone.fused_featurizer.", rename_gamma=True),
        "projector.fc1.weight": (8704, 2176),
        "projector.fc1.bias": (8704,),
        "projector.fc2.weight": (4096, 8704),
        "projector.fc2.bias": (4096,),
        "projector.fc3.weight": (4096, 4096),
        "projector.fc3.bias": (4096,),
        **_llama_7b_keys("language_model."),
    }
    head = {
        "module.model.layer_norm1.weight": (28672,),
        "module.model.layer_norm1.bias": (28672,),
        "module.model.fc1.weight": (4096, 28672),
        "module.model.fc1.bias": (4096,),
        "module.model.layer_norm2.weight": (4096,),
        "module.model.layer_norm2.bias": (4096,),
        "module.model.fc2.weight": (7, 4096),
        "module.model.fc2.bias": (7,),
    }
    for i in range(2):
        head |= {
            f"module.model.mlp_resnet_blocks.{i}.ffn.0.weight": (4096,),
            f"module.model.mlp_resnet_blocks.{i}.ffn.0.bias": (4096,),
            f"module.model.mlp_resnet_blocks.{i}.ffn.1.weight": (4096, 4096),
            f"module.model.mlp_resnet_blocks.{i}.ffn.1.bias": (4096,),
        }
    proprio = {
        "module.fc1.weight": (4096, 8),
        "module.fc1.bias": (4096,),
        "module.fc2.weight": (4096, 4096),
        "module.fc2.bias": (4096,),
    }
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
    assert sum(np.prod(s) for s in [*up.values(), *head.values(), *proprio.values()]) == sum(
        p.numel() for p in model.parameters()
    )
    dino, siglip = _towers({k: s.shape for k, s in mapping.mapped.items()}, "oft-7b")
    assert (dino, siglip) == preset.config.vision  # the towers read from the shapes are the preset's


def test_full_size_cogact_key_set_maps_completely():
    from cachekit.teachers.upstream import KeyMapping, Source
    from cachekit.teachers.upstream_cogact import _llm, _target

    parts = {
        "vision_backbone": {
            **_timm_keys("vit_large_patch14_reg4_dinov2", "dino_featurizer.", rename_gamma=False),
            **_timm_keys("vit_so400m_patch14_siglip_224", "siglip_featurizer.", rename_gamma=False),
        },
        "projector": {
            "projector.0.weight": (8704, 2176),
            "projector.0.bias": (8704,),
            "projector.2.weight": (4096, 8704),
            "projector.2.bias": (4096,),
            "projector.4.weight": (4096, 4096),
            "projector.4.bias": (4096,),
        },
        "llm_backbone": _llama_7b_keys("llm."),
    }
    H, mlp = 768, 3072  # DiT-B
    net = {
        "net.history_embedder.linear.weight": (H, 7),
        "net.history_embedder.linear.bias": (H,),
        "net.x_embedder.linear.weight": (H, 7),
        "net.x_embedder.linear.bias": (H,),
        "net.t_embedder.mlp.0.weight": (H, 256),
        "net.t_embedder.mlp.0.bias": (H,),
        "net.t_embedder.mlp.2.weight": (H, H),
        "net.t_embedder.mlp.2.bias": (H,),
        "net.z_embedder.linear.weight": (H, 4096),
        "net.z_embedder.linear.bias": (H,),
        "net.z_embedder.uncondition": (1, 4096),
        "net.positional_embedding": (17, H),
        "net.final_layer.linear.weight": (7, H),
        "net.final_layer.linear.bias": (7,),
    }
    for i in range(12):
        net |= {
            f"net.blocks.{i}.attn.qkv.weight": (3 * H, H),
            f"net.blocks.{i}.attn.qkv.bias": (3 * H,),
            f"net.blocks.{i}.attn.proj.weight": (H, H),
            f"net.blocks.{i}.attn.proj.bias": (H,),
            f"net.blocks.{i}.mlp.fc1.weight": (mlp, H),
            f"net.blocks.{i}.mlp.fc1.bias": (mlp,),
            f"net.blocks.{i}.mlp.fc2.weight": (H, mlp),
            f"net.blocks.{i}.mlp.fc2.bias": (H,),
        }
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
    assert sorted(mapping.ignored) == [
        "action_model/net.history_embedder.linear.bias",
        "action_model/net.history_embedder.linear.weight",
    ]
    assert _llm({k: s.shape for k, s in mapping.mapped.items()}, "x") == load_teacher(
        "cogact-7b"
    ).config.llm.model_copy(update={"vocab_size": 32064})


# -- bad inputs: one line, exit 2 ------------------------------------------------------------------------------


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_json(path: Path, **changes) -> None:
    obj = json.loads(path.read_text())
    obj.update(changes)
    path.write_text(json.dumps(obj))


def test_bad_upstream_checkpoints(dirs, tmp_path):
    from safetensors.torch import load_file, save_file

    oft, cog, tok = dirs["oft"][1], dirs["cogact"][1], ["--tokenizer", str(dirs["tok"])]
    cases: list[tuple[Path, list[str], str]] = []
    shard = "model-00001-of-00002.safetensors"  # holds the language model (keys sorted: language_model.* first)
    d = _copy(oft, tmp_path / "misshaped")
    part = load_file(str(d / shard))
    key = next(k for k in sorted(part) if k.endswith("mlp.up_proj.weight"))
    part[key] = torch.zeros(part[key].shape[0] + 1, part[key].shape[1], dtype=part[key].dtype)
    save_file(part, str(d / shard))
    cases.append((d, [], f"{shard}:{key} has shape (173, 128), the model expects (172, 128)"))
    d = _copy(oft, tmp_path / "unexpected")
    part = load_file(str(d / shard))
    part["language_model.model.extra.weight"] = torch.zeros(2)
    save_file(part, str(d / shard))
    idx = json.loads((d / "model.safetensors.index.json").read_text())
    idx["weight_map"]["language_model.model.extra.weight"] = shard
    (d / "model.safetensors.index.json").write_text(json.dumps(idx))
    cases.append((d, [], f"unexpected {shard}:language_model.model.extra.weight (shape (2,)"))
    d = _copy(oft, tmp_path / "missingkey")
    head = torch.load(d / "action_head--150000_checkpoint.pt", weights_only=True)
    del head["module.model.fc2.bias"]
    torch.save(head, d / "action_head--150000_checkpoint.pt")
    cases.append((d, [], "missing action_head.model.fc2.bias (shape (7,))"))
    d = _copy(oft, tmp_path / "nohead")
    (d / "action_head--150000_checkpoint.pt").unlink()
    cases.append((d, [], "no action_head--*_checkpoint.pt"))
    d = _copy(oft, tmp_path / "twoheads")
    shutil.copy(d / "action_head--150000_checkpoint.pt", d / "action_head--50000_checkpoint.pt")
    cases.append(
        (d, [], "several action_head files (action_head--150000_checkpoint.pt, action_head--50000_checkpoint.pt)")
    )
    d = _copy(oft, tmp_path / "pickled")
    torch.save({"model.fc1.weight": torch.nn.Linear(2, 2)}, d / "proprio_projector--150000_checkpoint.pt")
    cases.append((d, [], "refusing"))
    d = _copy(oft, tmp_path / "missingshard")
    (d / shard).unlink()
    cases.append((d, [], f"names missing shard(s) {shard}"))
    d = _copy(oft, tmp_path / "loraonly")
    for f in d.glob("model*"):
        f.unlink()
    (d / "lora_adapter").mkdir()
    (d / "lora_adapter" / "adapter_config.json").write_text("{}")
    cases.append((d, [], "no merged weights (model*.safetensors), only lora_adapter/"))
    d = _copy(oft, tmp_path / "vision")
    _edit_json(d / "config.json", vision_backbone_id="siglip-vit-so400m")
    cases.append((d, [], "vision_backbone_id 'siglip-vit-so400m' is not supported"))
    d = _copy(oft, tmp_path / "notok")
    (d / "tokenizer.json").unlink()
    cases.append((d, [], "no tokenizer.json"))
    d = _copy(oft, tmp_path / "twostats")
    (d / "dataset_statistics.json").write_text(
        json.dumps({**STATISTICS, "libero_goal_no_noops": STATISTICS["libero_10_no_noops"]})
    )
    cases.append((d, [], "choose one with --unnorm-key (libero_10_no_noops, libero_goal_no_noops)"))
    cases.append(
        (
            oft,
            ["--unnorm-key", "bridge"],
            "--unnorm-key 'bridge' is not in dataset_statistics.json (keys: libero_10_no_noops)",
        )
    )
    d = _copy(oft, tmp_path / "nostats")
    (d / "dataset_statistics.json").unlink()
    cases.append((d, ["--unnorm-key", "libero_10"],
                  "--unnorm-key 'libero_10' given but it has no dataset_statistics.json nor norm_stats"))
    d = _copy(oft, tmp_path / "badstats")
    (d / "dataset_statistics.json").write_text("{not json")
    cases.append((d, [], "dataset_statistics.json is not readable JSON"))
    d = _copy(oft, tmp_path / "llm")
    _edit_json(d / "config.json", llm_backbone_id="mistral-v0.1-7b-pure")
    cases.append((d, [], "llm_backbone_id 'mistral-v0.1-7b-pure' is not a Llama-2 backbone"))
    d = _copy(cog, tmp_path / "twockpts")
    (ckpt,) = (d / "checkpoints").glob("*.pt")
    shutil.copy(ckpt, d / "checkpoints" / "step-000001.pt")
    names = ", ".join(sorted(p.name for p in (d / "checkpoints").glob("*.pt")))
    cases.append((d, tok, f"expected one checkpoints/*.pt, found {names}"))
    d = _copy(cog, tmp_path / "basevlm")
    vla = {**json.loads((d / "config.json").read_text())["vla"], "base_vlm": "prism-clip-224px+7b"}
    _edit_json(d / "config.json", vla=vla)
    cases.append((d, tok, "vla.base_vlm 'prism-clip-224px+7b' is not a DINOv2+SigLIP 224px Prismatic VLM"))
    cases.append((cog, [], "ships no tokenizer: pass --tokenizer DIR"))
    cases.append((cog, ["--tokenizer", str(tmp_path)], "no tokenizer.json there"))
    d = _copy(cog, tmp_path / "nockpt")
    shutil.rmtree(d / "checkpoints")
    cases.append((d, tok, "expected one checkpoints/*.pt, found none"))
    d = _copy(cog, tmp_path / "dit")
    _edit_json(d / "config.json", action_model_type="DiT-XL")
    cases.append((d, tok, "action_model_type 'DiT-XL' is not one of DiT-S, DiT-B, DiT-L"))
    d = _copy(cog, tmp_path / "ditsize")
    _edit_json(d / "config.json", action_model_type="DiT-B")
    cases.append((d, tok, "ema_diffusion/net.blocks.0.attn.proj.bias has shape (384,), the model expects (768,)"))
    d = tmp_path / "novision"
    t, state = _ours("cogact")
    write_cogact(state, d, vision=False)
    cases.append((d, tok, "has no vision_backbone weights (CogACT then takes the towers from the base VLM download"))
    for d, flags, msg in cases:
        res = run_cli("inspect-teacher", str(d), *flags, check=2)
        err = res.stderr.strip()
        assert msg in err and "\n" not in err and "Traceback" not in err, (d.name, err)
    assert "it exists" in run_cli("import-teacher", str(oft), str(tmp_path), check=2).stderr


# -- normalization ---------------------------------------------------------------------------------------------


def test_checkpoint_statistics_normalize_with_upstreams_formula(dirs):
    """Known values computed here from upstream's rule, written out independently of the implementation."""
    t = load_teacher(str(dirs["oft"][1]), unnorm_key="libero_10")
    t.bind({})  # the dataset's statistics are not used: the checkpoint carries its own
    a = np.array([[0.25, 0.4, 2.0, -0.2, 0.7, 0.3, 0.6]], np.float32)
    got = t.normalizer(a)
    s = STATISTICS["libero_10_no_noops"]["action"]
    want = []
    for i, x in enumerate(a[0]):
        lo, hi = np.float32(s["q01"][i]), np.float32(s["q99"][i])
        y = np.float32(2) * (x - lo) / (hi - lo + np.float32(1e-8)) - np.float32(1)
        y = min(max(y, -1.0), 1.0) if s["mask"][i] else x
        want.append(0.0 if s["min"][i] == s["max"][i] else y)
    np.testing.assert_array_equal(got[0], np.array(want, np.float32))
    # zeroed constant dim, raw gripper, clipped
    assert got[0, 4] == 0.0 and got[0, 6] == np.float32(0.6) and got[0, 2] == 1.0
    from cachekit.teachers.statistics import checkpoint_normalizers, select_statistics

    # q01 == q99 but min != max: upstream's 1e-8 sends x == q01 to -1 and x > q01 to +1 (the old rule gave 0)
    entry = {
        "action": {"q01": [0.2, 0.0], "q99": [0.2, 1.0], "min": [-1.0, 0.0], "max": [1.0, 1.0], "mask": [True, True]}
    }
    norm, _ = checkpoint_normalizers(
        select_statistics({"k": entry}, None, where="x", origin="test"), action_dim=2, proprio_dim=None, where="x"
    )
    assert norm(np.array([0.2, 0.25], np.float32)).tolist() == [-1.0, -0.5]
    assert norm(np.array([0.2000001, 0.75], np.float32)).tolist() == [1.0, 0.5]
    p = t.proprio_normalizer(np.array([0.5, -3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5], np.float32))
    assert p[0] == np.float32(2 * 1.5 / (2 + 1e-8) - 1) and p[1] == -1.0 and p[7] == 0.0  # min == max (0.5): zeroed


def test_normalize_and_unnormalize_known_answers_with_upstreams_eps():
    """Values worked by hand from upstream's rules: training normalizes with
    ``clip(2 (x - q01) / (q99 - q01 + 1e-8) - 1, -1, 1)`` where ``mask`` (RLDS ``normalize_action_and_proprio``),
    deployment un-normalizes with ``0.5 (n + 1) (q99 - q01 + 1e-8) + q01`` where ``mask``
    (OpenVLA-OFT's ``_unnormalize_actions``)."""
    from cachekit.teachers.base import ActionNormalizer

    norm = ActionNormalizer(q01=(-0.5, 0.2, 0.0), q99=(1.5, 0.2, 1.0), mask=(True, True, False), eps=1e-8)
    # 2 * 1.5 / 2 - 1 = 0.5; q01 == q99: x == q01 -> -1 and x > q01 -> +1 (the 1e-8 is the whole span); unmasked: raw
    assert norm(np.array([1.0, 0.2, 0.7], np.float32)).tolist() == [0.5, -1.0, np.float32(0.7)]
    assert norm(np.array([-1.0, 0.25, 0.7], np.float32)).tolist() == [-1.0, 1.0, np.float32(0.7)]  # clipped
    # 0.5 * 1.5 * 2.00000001 - 0.5 = 1.0000000075; 0.5 * 1 * 1e-8 + 0.2 = 0.200000005; unmasked: as given
    assert norm.inverse(np.array([0.5, 0.0, 0.3], np.float32)).tolist() == [1.0, np.float32(0.2), np.float32(0.3)]
    # and on many values, upstream's formula in float64 (as upstream evaluates it: numpy arrays of the json lists)
    n = np.random.default_rng(0).uniform(-1, 1, (64, 3)).astype(np.float32)
    lo, hi = np.array([-0.5, 0.2, 0.0]), np.array([1.5, 0.2, 1.0])
    want = np.where([True, True, False], 0.5 * (n + 1) * (hi - lo + 1e-8) + lo, n)
    np.testing.assert_allclose(norm.inverse(n), want, rtol=0, atol=2e-7)


def test_dataset_statistics_kind_is_recorded_honestly():
    t = load_teacher("tiny-oft")
    t.bind(
        {"action": {"min": [-1.0] * 7, "max": [1.0] * 7}, "observation.state": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}
    )
    cfg = t.preprocessing_config()
    assert cfg["actions"]["kind"] == "bounds_min_max" and cfg["proprio"]["kind"] == "bounds_q99"
    # LeRobot stats: the old rule, goldens unchanged
    assert "statistics" not in cfg["actions"] and "eps" not in cfg["actions"]
    syn = load_teacher("synthetic-oft")
    syn.bind({"action": {"min": [-1.0] * 7, "max": [1.0] * 7}})
    assert syn.preprocessing_config()["actions"]["kind"] == "bounds_min_max"


# -- frames: LIBERO's orientation and OFT's evaluation JPEG round trip ------------------------------------------


def test_rotation_and_jpeg_round_trip_options(tmp_path):
    import io

    from PIL import Image

    img = np.random.default_rng(3).integers(0, 256, (64, 48, 3), dtype=np.uint8)
    plain, rot = load_teacher("tiny-oft"), load_teacher("tiny-oft", rotate_180=True)
    flipped = np.ascontiguousarray(img[::-1, ::-1])
    assert np.array_equal(rot.prepare_image(img), plain.prepare_image(flipped))
    assert not np.array_equal(rot.prepare_image(img), plain.prepare_image(img))
    jpeg = load_teacher("tiny-oft", jpeg_quality=95)
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, "JPEG", quality=95)  # what the option does first, done here by hand
    decoded = np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))
    assert np.array_equal(jpeg.prepare_image(img), plain.prepare_image(decoded))
    assert jpeg.config.jpeg_quality == 95 and jpeg.provenance().config_digest != plain.provenance().config_digest
    jpeg.bind(
        {"action": {"q01": [-1.0] * 7, "q99": [1.0] * 7}, "observation.state": {"q01": [-1.0] * 8, "q99": [1.0] * 8}}
    )
    assert jpeg.preprocessing_config()["jpeg_round_trip"] == "PIL JPEG quality 95"
    err = run_cli("plan", "--teacher", "tiny-oft", "--rows", "10", "--jpeg-quality", "0", check=2).stderr.strip()
    assert "--jpeg-quality must be 1..100" in err and "\n" not in err
    assert (
        "transformer teachers only"
        in run_cli("plan", "--teacher", "synthetic-oft", "--rows", "10", "--rotate-180", check=2).stderr
    )


def test_oft_single_file_plain_keys_inline_stats_and_lora_listed(dirs, tmp_path):
    """One model.safetensors, component keys without DDP's prefix, norm_stats inline in config.json (no
    dataset_statistics.json), a lora_adapter/ next to merged weights: loads, and the adapter is listed as ignored."""
    from safetensors.torch import load_file, save_file

    src = dirs["oft"][1]
    d = _copy(src, tmp_path / "single")
    merged = {}
    for f in sorted(d.glob("model-*.safetensors")):
        merged.update(load_file(str(f)))
        f.unlink()
    (d / "model.safetensors.index.json").unlink()
    save_file(merged, str(d / "model.safetensors"))
    for comp in ("action_head", "proprio_projector"):
        p = d / f"{comp}--150000_checkpoint.pt"
        torch.save({k.removeprefix("module."): v for k, v in torch.load(p, weights_only=True).items()}, p)
    (d / "dataset_statistics.json").unlink()
    _edit_json(d / "config.json", norm_stats=STATISTICS)
    (d / "lora_adapter").mkdir()
    (d / "lora_adapter" / "adapter_model.safetensors").write_bytes(b"")
    t = load_teacher(str(d))
    assert t.causal is False  # OFT's bidirectional attention (test_teachers checks what the mask does)
    assert t.statistics.origin == "config.json norm_stats" and t.statistics.key == "libero_10_no_noops"
    assert t.mapping.summary()["ignored"] == {
        "lora_adapter/adapter_model.safetensors": "LoRA adapter: the merged weights are used"
    }
    state = dirs["oft"][2]
    for k, v in t.model.state_dict().items():
        assert torch.equal(v, state[k]), k
    assert t.weight_files == [
        "action_head--150000_checkpoint.pt",
        "model.safetensors",
        "proprio_projector--150000_checkpoint.pt",
    ]


@pytest.mark.slow
def test_upstream_teacher_prepares_in_spawned_workers(dirs, toy_root, tmp_path):
    """The build's DataLoader workers get the upstream teacher by pickle (config, tokenizer, statistics, mapping; never
    weights)."""
    import pickle

    t = load_teacher(str(dirs["oft"][1]))
    _ = t.model
    blob = pickle.dumps(t)
    assert len(blob) < 2_000_000 and pickle.loads(blob)._model is None
    res = run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        str(dirs["oft"][1]),
        "--out",
        str(tmp_path / "w.zarr"),
        "--num-workers",
        "1",
        "--quiet",
        "--episodes",
        "0",
        "--shard-rows",
        "16",
        "--json",
    )
    assert json.loads(res.stdout)["rows"] > 0
