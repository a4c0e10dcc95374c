"""cachekit recover / eval: tiny real models (tiny-oft, tiny-cogact) on caches built from the toy LeRobot dataset.

Each family gets one teacher checkpoint and one cache (module fixtures, built with the real build);
the student is a copy of the teacher's directory (a dense model is its own student), so the cache's
teacher directory can be deleted before training: nothing in recovery may read it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cachekit.errors import ConfigError
from cachekit.recover.losses import diffusion_loss, lambda_at

from .conftest import run_cli
from .test_dataset_ddp import free_port

REPO = Path(__file__).resolve().parents[1]
FAMILIES = ("oft", "cogact")
FAST = ("--batch-size", "4", "--lora-rank", "4", "--quiet")


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """Per family: (teacher dir, student dir = a copy, cache path); the toy dataset has 2 episodes."""
    from cachekit.build import BuildOptions, build
    from cachekit.teachers import load_teacher, save_teacher
    from cachekit.toy import make_toy_dataset

    tmp = tmp_path_factory.mktemp("recover")
    data = make_toy_dataset(tmp / "toy", episodes=2)
    out = {}
    for fam in FAMILIES:
        teacher = tmp / f"teacher-{fam}"
        save_teacher(load_teacher(f"tiny-{fam}"), teacher)
        cache = str(tmp / f"{fam}.zarr")
        build(
            BuildOptions(
                dataset=str(data), teacher=str(teacher), out=cache, num_workers=0, shard_rows=16, progress=False
            ),
            log=lambda s: None,
        )
        student = tmp / f"student-{fam}"
        shutil.copytree(teacher, student)
        out[fam] = (teacher, student, cache)
    # the demo's path: a cache of the random toy-oft preset (6 blocks, prunable)
    toy = str(tmp / "toy-oft.zarr")
    build(
        BuildOptions(dataset=str(data), teacher="toy-oft", out=toy, num_workers=0, shard_rows=16, progress=False),
        log=lambda s: None,
    )
    save_teacher(load_teacher("toy-oft"), tmp / "toy-oft")
    out["toy"] = (None, tmp / "toy-oft", toy)
    return out


def recover_cli(*args: str, check: int | None = 0):
    return run_cli("recover", *args, check=check)


def log_terms(run: Path) -> list[tuple]:
    return [(r["step"], r["loss"], r["task"], r["kd"], r["lambda"], r["lr"])
            for r in map(json.loads, (run / "log.jsonl").read_text().splitlines())]


# -- components ---------------------------------------------------------------------------------------------------


def test_lambda_ramps_linearly_from_zero():
    assert [lambda_at(s, 3.0, 4) for s in range(6)] == [0.0, 0.75, 1.5, 2.25, 3.0, 3.0]
    assert lambda_at(0, 2.0, 0) == 2.0
    with pytest.raises(ConfigError):
        lambda_at(0, -1.0, 0)


def test_diffusion_loss_draws_per_row_as_the_teachers_loss_does():
    """Row i of the batched per-row loss equals ActionModel.loss on that row alone with Generator(seed_i)."""
    from cachekit.teachers import load_teacher

    am = load_teacher("tiny-cogact").model.action_model.train()
    g = torch.Generator().manual_seed(5)
    x0, cond = torch.randn(3, 16, 7, generator=g), torch.randn(3, 64, generator=g)
    seeds = [11, 12, 13]
    with torch.no_grad():
        per_row = [
            float(am.loss(x0[i : i + 1], cond[i : i + 1], generator=torch.Generator().manual_seed(s)))
            for i, s in enumerate(seeds)
        ]
        batched = [float(diffusion_loss(am, x0[i:i + 1], cond[i:i + 1], [s])) for i, s in enumerate(seeds)]
        whole = float(diffusion_loss(am, x0, cond, seeds))
    assert batched == per_row
    assert whole == pytest.approx(sum(per_row) / 3, rel=1e-6)


@pytest.mark.parametrize("fam", FAMILIES)
def test_lora_covers_the_backbone_and_for_oft_the_vision_path(fam):
    """The adapted modules, against a list made here from the policy's Linear layers by where they sit: every
    decoder projection; for OFT also the towers' attention/MLP and the projector; never a head or the LM head."""
    from cachekit.recover.lora import apply_lora, set_trainable
    from cachekit.teachers import load_teacher

    policy = load_teacher(f"tiny-{fam}").build_model("cpu")
    linears = [n for n, m in policy.named_modules() if isinstance(m, torch.nn.Linear)]
    want = {n for n in linears if n.startswith("language_model.model.layers.")}
    if fam == "oft":
        want |= {n for n in linears if n.startswith("projector.")
                 or (n.startswith("vision_backbone.") and ".blocks." in n and n.rsplit(".", 2)[-2] in ("attn", "mlp"))}
    assert any(n.startswith("vision_backbone.") for n in linears)
    assert any(n.startswith(("action_head.", "action_model.")) for n in linears)
    peft_model = apply_lora(policy, fam, rank=2, alpha=4, seed=0)
    got = {n.removeprefix("base_model.model.") for n, m in peft_model.named_modules()
           if hasattr(m, "lora_A") and len(m.lora_A)}
    assert got == want
    trainable = set_trainable(policy, fam, lora=True, head="freeze")
    assert trainable and all("lora_" in n for n in trainable)


# -- the invariant ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fam", FAMILIES)
def test_one_step_from_the_cache_equals_one_step_with_the_teacher_in_the_loop(world, fam):
    """Same rows, float32, CPU: H_T read from the cache vs computed by the teacher now -> same loss, gradients,
    weights."""
    from cachekit.dataset import CacheDataset
    from cachekit.loader import CacheLoader
    from cachekit.recover.losses import RecoveryLoss
    from cachekit.teachers import load_teacher

    teacher_dir, student_dir, cache = world[fam]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the build's teacher pass runs on one intra-op thread
    try:
        batch = next(
            iter(CacheLoader(CacheDataset(cache, arrays=["inputs/", "targets/", "teacher/hidden"]), 4, seed=3))
        )
        in_loop = {k: v for k, v in batch.items() if k != "teacher/hidden"}
        in_loop["teacher/hidden"] = load_teacher(str(teacher_dir)).forward(in_loop)["teacher/hidden"]
        results = []
        for b in (batch, in_loop):
            student = load_teacher(str(student_dir))
            with torch.no_grad():  # a student unlike its teacher, the same in both runs
                gen = torch.Generator().manual_seed(0)
                for p in student.model.parameters():
                    p.add_(0.01 * torch.randn(p.shape, generator=gen))
            student.model.train()
            loss_fn = RecoveryLoss(student, distill=True, seed=0)
            opt = torch.optim.AdamW(student.model.parameters(), lr=1e-3)
            out = loss_fn(b, 3.0, 0)
            out["loss"].backward()
            grads = {n: p.grad.clone() for n, p in student.model.named_parameters() if p.grad is not None}
            opt.step()
            results.append((out, grads, {n: p.detach().clone() for n, p in student.model.named_parameters()}))
    finally:
        torch.set_num_threads(threads)
    (a, ga, wa), (b_, gb, wb) = results
    assert float(a["kd"].detach()) > 1e-6, "the student must differ from its teacher for the check to mean anything"
    for k in ("loss", "task", "kd"):
        assert torch.equal(a[k], b_[k]), k
    assert ga.keys() == gb.keys() and len(ga) > 10
    assert all(torch.equal(ga[n], gb[n]) for n in ga)
    assert all(torch.equal(wa[n], wb[n]) for n in wa)


# -- runs ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("fam", FAMILIES)
def test_resume_continues_bitwise(world, fam, tmp_path):
    """4 steps in one go == 2 steps, then --resume to 4 (new loader, new model, restored state): same log terms, same
    bytes."""
    _, student, cache = world[fam]
    base = ("--cache", cache, "--student", str(student), "--objective", "sft+kd", "--ramp-steps", "3", *FAST)
    recover_cli(*base, "--steps", "4", "--save-every", "2", "--out", str(tmp_path / "a"))
    recover_cli(*base, "--steps", "2", "--out", str(tmp_path / "b"))
    recover_cli(*base, "--steps", "4", "--resume", "--out", str(tmp_path / "b"))
    a, b = log_terms(tmp_path / "a"), log_terms(tmp_path / "b")
    assert [t[0] for t in a] == [1, 2, 3, 4] and a == b
    assert [t[4] for t in a] == [
        0.0,
        1.0 * (3 if fam == "oft" else 2) / 3,
        2.0 * (3 if fam == "oft" else 2) / 3,
        3 if fam == "oft" else 2,
    ]
    for f in ("model.safetensors", "adapter_model.safetensors"):
        assert (tmp_path / "a" / "final" / f).read_bytes() == (tmp_path / "b" / "final" / f).read_bytes(), f
    assert len(list((tmp_path / "a" / "checkpoints").iterdir())) == 1
    from cachekit.teachers import load_teacher

    before, after = (
        load_teacher(str(student)).model.state_dict(),
        load_teacher(str(tmp_path / "a" / "final")).model.state_dict(),
    )
    head = [k for k in before if k.startswith("action_head" if fam == "oft" else "action_model")]
    # OFT trains its head, CogACT freezes it
    assert head and all(torch.equal(before[k], after[k]) == (fam == "cogact") for k in head)
    # an unmerged final cannot be a student again (its adapter would be stacked under new ones)
    _one_line_exit_2(
        recover_cli(
            "--cache",
            cache,
            "--student",
            str(tmp_path / "a" / "final"),
            "--objective",
            "sft",
            "--steps",
            "1",
            "--out",
            str(tmp_path / "c"),
            check=None,
        ),
        "unmerged LoRA adapter",
    )


def test_sft_full_finetune_never_opens_the_teacher_and_writes_a_loadable_student(world, tmp_path):
    """The loop's path (--objective sft --full-finetune): the teacher directory is gone, no opened path is under it;
    the final student loads, differs from the start, and records the cache fingerprint and config."""
    from cachekit.reader import CacheReader
    from cachekit.teachers import load_teacher

    teacher, student, cache = world["oft"]
    hidden = teacher.with_name(teacher.name + "-away")
    opened: list[str] = []

    def audit(event, args):
        if event == "open" and args and isinstance(args[0], str | bytes | os.PathLike):
            opened.append(os.fsdecode(args[0]))

    teacher.rename(hidden)
    sys.addaudithook(audit)
    try:
        res = json.loads(
            recover_cli(
                "--cache",
                cache,
                "--student",
                str(student),
                "--objective",
                "sft",
                "--full-finetune",
                "--steps",
                "3",
                "--out",
                str(tmp_path / "run"),
                "--json",
                *FAST,
            ).stdout
        )
    finally:
        hidden.rename(teacher)
        opened_copy, opened[:] = list(opened), []
    assert not [p for p in opened_copy if str(teacher) in p or str(hidden) in p]
    assert any(str(student) in p for p in opened_copy)
    final = Path(res["final"])
    rec = json.loads((final / "recovery.json").read_text())
    assert rec["cache_fingerprint"] == CacheReader(cache).fingerprint and rec["steps"] == 3 and rec["lora"] is None
    assert rec["config"]["objective"] == "sft" and rec["config"]["lam"] == 0.0 and rec["pruning"] is None
    assert not (final / "adapter_config.json").exists()
    before, after = load_teacher(str(student)).model.state_dict(), load_teacher(str(final)).model.state_dict()
    changed = [k for k in before if not torch.equal(before[k], after[k])]
    assert any(k.startswith("language_model.model.layers") for k in changed) and any(
        k.startswith("action_head") for k in changed
    )
    assert all(torch.equal(before[k], after[k]) for k in before if "lm_head" in k)
    assert [r["step"] for r in map(json.loads, (tmp_path / "run" / "log.jsonl").read_text().splitlines())] == [1, 2, 3]


def test_unmerged_and_merged_finals_load_and_compute_the_trained_model(world, tmp_path):
    """Without --merge the adapter sits beside the base weights and loads unmerged (the training forward, exactly);
    with --merge the weights hold W + BA and agree to float rounding."""
    from cachekit.dataset import CacheDataset
    from cachekit.recover.losses import RecoveryLoss
    from cachekit.teachers import load_teacher

    _, student, cache = world["oft"]
    args = ("--cache", cache, "--student", str(student), "--objective", "sft+kd", "--steps", "2", *FAST)
    recover_cli(*args, "--out", str(tmp_path / "u"))
    recover_cli(*args, "--out", str(tmp_path / "m"), "--merge")
    u, m = tmp_path / "u" / "final", tmp_path / "m" / "final"
    assert (u / "adapter_config.json").is_file() and not (m / "adapter_config.json").exists()
    batch = CacheDataset(cache, arrays=["inputs/", "targets/"]).fetch([0, 1, 2])
    outs = []
    for d in (u, m, student):
        s = load_teacher(str(d))
        with torch.no_grad():
            outs.append(RecoveryLoss(s, distill=False).student_outputs(batch))
    assert torch.allclose(outs[0], outs[1], atol=1e-5) and not torch.allclose(outs[0], outs[2], atol=1e-4)
    assert load_teacher(str(u)).weights_digest() != load_teacher(str(m)).weights_digest()


@pytest.mark.parametrize("fam", FAMILIES)
def test_eval_compares_model_and_teacher_on_the_same_rows(world, fam):
    """The teacher evaluated on its own cache: its predictions are the cached ones (CogACT: from the same seeded
    noise); the errors match an independent numpy reading of the cache."""
    from cachekit.reader import CacheReader

    teacher, _, cache = world[fam]
    rep = json.loads(run_cli("eval", "--cache", cache, "--model", str(teacher), "--json").stdout)
    r = CacheReader(cache)
    got = r.read_rows(0, r.rows, ["targets/actions", "teacher/actions", "targets/action_is_pad"])
    acts = r.manifest.provenance.preprocessing["actions"]
    lo, hi, mask = (np.array(acts[k], np.float64) for k in ("q01", "q99", "mask"))

    def units(a):
        return np.where(mask.astype(bool), (a + 1) / 2 * (hi - lo) + lo, a)

    keep = ~got["targets/action_is_pad"]
    err = np.abs(units(got["teacher/actions"].astype(np.float64)) - units(got["targets/actions"].astype(np.float64)))[
        keep
    ]
    assert rep["rows"] == r.rows
    assert rep["teacher_vs_targets"]["action_l1"] == pytest.approx(err.mean(), rel=1e-5)
    assert rep["teacher_vs_targets"]["per_dim_l1"] == pytest.approx(err.mean(0).tolist(), rel=1e-5, abs=1e-12)
    assert rep["model_vs_teacher"]["action_l1_normalized"] < 1e-5  # the teacher's own predictions
    assert rep["model_vs_targets"]["action_l1"] == pytest.approx(rep["teacher_vs_targets"]["action_l1"], rel=1e-4)
    assert 0 < rep["hidden_mse"] < 1e-4  # bf16 rounding of the teacher's own states only


# -- bad input ----------------------------------------------------------------------------------------------------


def _one_line_exit_2(proc, *needles: str) -> None:
    err = proc.stderr.strip()
    assert proc.returncode == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in err, (n, err)


def test_bad_input_is_one_line_exit_2(world, tmp_path):
    from cachekit.reader import CacheReader
    from cachekit.writer import CacheWriter

    _, student, cache = world["oft"]
    _, cog_student, cog_cache = world["cogact"]
    base = ("--student", str(student), "--steps", "2", "--out", str(tmp_path / "r"), *FAST)
    _one_line_exit_2(
        recover_cli("--cache", cache, *base, "--objective", "kd", check=None),
        "cannot compute objective 'kd'",
        "sft, sft+kd",
    )
    _one_line_exit_2(
        recover_cli(
            "--cache",
            cache,
            "--student",
            "synthetic-oft",
            "--objective",
            "sft",
            "--steps",
            "2",
            "--out",
            str(tmp_path / "r"),
            check=None,
        ),
        "cannot compute objective 'sft'",
    )
    _one_line_exit_2(
        recover_cli("--cache", cache, *base, "--objective", "sft+kd", "--lambda", "-1", check=None),
        "--lambda must be >= 0",
    )
    _one_line_exit_2(
        recover_cli(
            "--cache",
            cache,
            "--student",
            str(student),
            "--steps",
            "0",
            "--out",
            str(tmp_path / "r"),
            "--objective",
            "sft",
            check=None,
        ),
        "--steps must be > 0",
    )
    _one_line_exit_2(
        recover_cli("--cache", cog_cache, *base, "--objective", "sft", check=None),
        "'cogact' teacher",
        "the cache has no inputs/proprio",
    )
    # a student pruned from another teacher (toy-oft, same family and inputs) than the cache's (tiny-oft)
    other = tmp_path / "other-student"
    run_cli(
        "prune",
        "--teacher",
        str(world["toy"][1]),
        "--ratio",
        "0.5",
        "--criterion",
        "magnitude",
        "--out",
        str(other),
        "--quiet",
    )
    toy_digest = json.loads((other / "pruning.json").read_text())["teacher"]["weights_digest"]
    _one_line_exit_2(
        recover_cli(
            "--cache",
            cache,
            "--student",
            str(other),
            "--objective",
            "sft",
            "--steps",
            "2",
            "--out",
            str(tmp_path / "r"),
            check=None,
        ),
        toy_digest,
        "comes from teacher weights",
    )
    # sft+kd on a cache without teacher states: the same rows and provenance, teacher/* left out
    src = CacheReader(cache)
    keep = [a for a in src.manifest.arrays if not a.name.startswith("teacher/")]
    bare = str(tmp_path / "bare.zarr")
    with CacheWriter.create(
        bare, arrays=keep, rows=src.rows, shard_rows=src.manifest.shard_rows, provenance=src.manifest.provenance
    ) as w:
        for s in w.pending_shards():
            a, b = w.shard_range(s)
            w.submit_shard(
                s, src.read_rows(a, b, [k.name for k in keep]), source_digest=src.manifest.shards[s].source_digest
            )
        w.finish()
    _one_line_exit_2(recover_cli("--cache", bare, *base, "--objective", "sft+kd", check=None), "has no teacher/hidden")
    recover_cli("--cache", bare, *base, "--objective", "sft", "--steps", "1")  # SFT needs no teacher states
    # a resume from another config names every differing field
    _one_line_exit_2(
        recover_cli(
            "--cache",
            bare,
            "--student",
            str(student),
            "--objective",
            "sft",
            "--steps",
            "2",
            "--out",
            str(tmp_path / "r"),
            "--resume",
            "--lr",
            "1e-3",
            "--batch-size",
            "2",
            "--quiet",
            check=None,
        ),
        "3 field(s)",
        "lr: 0.0005 -> 0.001",
        "batch_size: 4 -> 2",
        "lora_rank: 4 -> 32",
    )
    _one_line_exit_2(recover_cli("--cache", bare, *base, "--objective", "sft", check=None), "pass --resume")
    # --cache may move on resume, but only to the same cache: the loader's saved position names the fingerprint
    _one_line_exit_2(recover_cli("--cache", cache, *base, "--objective", "sft", "--resume", check=None), "fingerprint")


# -- torchrun ------------------------------------------------------------------------------------------------------


def test_torchrun_two_ranks_average_their_own_partitions(world, tmp_path):
    """2 ranks (gloo): the first step's logged loss is the mean of each rank's loss on its own partition's first
    batch."""
    from cachekit.dataset import CacheDataset
    from cachekit.recover.losses import RecoveryLoss
    from cachekit.sampler import CacheSampler
    from cachekit.teachers import load_teacher

    _, student, cache = world["oft"]
    run = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-addr", "127.0.0.1",
           "--master-port", str(free_port()), "-m", "cachekit", "recover", "--cache", cache, "--student", str(student),
           "--objective", "sft+kd", "--steps", "2", "--out", str(run), *FAST]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=400)
    assert proc.returncode == 0, proc.stderr[-4000:]
    logged = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in logged] == [1, 2] and json.loads((run / "config.json").read_text())["world_size"] == 2
    assert (run / "final" / "adapter_model.safetensors").is_file()
    ds = CacheDataset(cache, arrays=["inputs/", "targets/", "teacher/hidden"])
    firsts = [list(next(iter(CacheSampler(ds, 4, seed=0, world_size=2, rank=r, drop_last_batch=True)))) for r in (0, 1)]
    assert not set(firsts[0]) & set(firsts[1])
    s = load_teacher(str(student))
    losses = []
    with torch.no_grad():
        for rows in firsts:
            losses.append(float(RecoveryLoss(s, distill=True).forward(ds.fetch(rows), 3.0, 0)["loss"]))
    assert logged[0]["loss"] == pytest.approx(sum(losses) / 2, rel=1e-5)


# -- the demo's path: a toy teacher trained from its random preset's cache, then pruned and recovered ----------------


def test_toy_teacher_trained_then_pruned_student_recovered_and_evaluated(world, tmp_path):
    """toy-oft: SFT full fine-tuning from the preset's cache (what the demo's teachers go through), and a
    width-pruned student of the preset (cachekit prune) recovered with SFT+KD from the same cache."""
    from cachekit.prune import teacher_digest_of
    from cachekit.reader import CacheReader
    from cachekit.teachers import load_teacher

    _, toy, cache = world["toy"]
    recover_cli("--cache", cache, "--student", str(toy), "--objective", "sft", "--full-finetune", "--steps", "3",
                "--out", str(tmp_path / "teach"), *FAST)
    losses = [r["loss"] for r in map(json.loads, (tmp_path / "teach" / "log.jsonl").read_text().splitlines())]
    assert len(losses) == 3 and all(np.isfinite(losses))
    run_cli(
        "prune",
        "--teacher",
        str(toy),
        "--ratio",
        "0.5",
        "--criterion",
        "magnitude",
        "--out",
        str(tmp_path / "pruned"),
        "--quiet",
    )
    assert teacher_digest_of(tmp_path / "pruned") == CacheReader(cache).manifest.provenance.teacher.weights_digest
    res = json.loads(
        recover_cli(
            "--cache",
            cache,
            "--student",
            str(tmp_path / "pruned"),
            "--objective",
            "sft+kd",
            "--steps",
            "2",
            "--out",
            str(tmp_path / "rec"),
            "--merge",
            "--json",
            *FAST,
        ).stdout
    )
    final = Path(res["final"])
    assert json.loads((final / "pruning.json").read_text()) == json.loads(
        (tmp_path / "pruned" / "pruning.json").read_text()
    )
    rec = json.loads((final / "recovery.json").read_text())
    assert rec["pruning"]["nominal_ratio"] == 0.5 and rec["steps"] == 2 and rec["lora"]["merged"] is True
    layers = load_teacher(str(final)).config.llm.layers
    assert layers is not None and layers[1].num_attention_heads == 4
    rep = json.loads(run_cli("eval", "--cache", cache, "--model", str(final), "--json").stdout)
    assert rep["rows"] == CacheReader(cache).rows and rep["hidden_mse"] > 0


def test_recover_streams_the_cache_from_cachekit_serve(world, tmp_path):
    """--cache http://.../objects/ (cachekit serve): the same run, the same losses as from the local path."""
    from cachekit.server import ServerConfig

    from ._factories import live_server

    _, student, cache = world["oft"]
    args = ("--student", str(student), "--objective", "sft+kd", "--steps", "2", *FAST)
    recover_cli("--cache", cache, *args, "--out", str(tmp_path / "local"))
    with live_server(ServerConfig(root=Path(cache).parent, port=0)) as url:
        recover_cli("--cache", f"{url}/v1/caches/{Path(cache).name}/objects/", *args, "--out", str(tmp_path / "http"))
    assert log_terms(tmp_path / "http") == log_terms(tmp_path / "local")
