"""`cachekit build` end to end, through the CLI as a user runs it, on real LeRobot datasets."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from cachekit.errors import IncompleteCacheError
from cachekit.reader import CacheReader

from .conftest import REPO, copy_dataset, free_port, run_cli, set_info, write_lerobot_dataset

FAST = ["--num-workers", "0", "--quiet", "--shard-rows", "16", "--batch-size", "4"]


def build(
    dataset: Path, out: Path, teacher: str = "synthetic-oft", *extra: str, check: int | None = 0
) -> subprocess.CompletedProcess[str]:
    return run_cli(
        "build", "--dataset", str(dataset), "--teacher", teacher, "--out", str(out), *FAST, *extra, check=check
    )


def fingerprint(path: Path) -> str:
    return json.loads(run_cli("info", str(path), "--json").stdout)["fingerprint"]


@pytest.fixture(scope="module")
def oft_cache(toy_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("oft") / "oft.zarr"
    build(toy_root, out)
    return out


def _parquet(root: Path) -> dict[str, np.ndarray]:
    tables = [pq.read_table(p) for p in sorted((root / "data").rglob("*.parquet"))]
    return {
        c: np.concatenate([t.column(c).to_numpy() for t in tables])
        for c in ("episode_index", "frame_index", "index", "task_index")
    }


def test_oft_cache_layout_and_index(oft_cache: Path, toy_root: Path) -> None:
    info = json.loads(run_cli("info", str(oft_cache), "--json").stdout)
    src = _parquet(toy_root)
    rows = len(src["index"])
    assert info["status"] == "complete" and info["rows"] == rows and info["shards"] == -(-rows // 16)
    shapes = {a["name"]: (a["dtype"], tuple(a["shape"])) for a in info["arrays"]}
    assert shapes["teacher/hidden"] == ("bfloat16", (rows, 56, 4096))
    assert shapes["teacher/actions"] == ("float32", (rows, 8, 7))
    assert shapes["inputs/image_primary"] == ("uint8", (rows, 224, 224, 3))
    assert shapes["inputs/image_wrist"] == ("uint8", (rows, 224, 224, 3))
    assert shapes["inputs/proprio"] == ("float32", (rows, 8))
    assert shapes["targets/action_is_pad"] == ("bool", (rows, 8))
    r = CacheReader(str(oft_cache))
    idx = r.read_rows(0, rows, ["index/episode_index", "index/frame_index", "index/source_row", "index/task_index"])
    assert np.array_equal(idx["index/episode_index"], src["episode_index"])
    assert np.array_equal(idx["index/frame_index"], src["frame_index"])
    assert np.array_equal(idx["index/source_row"], src["index"])
    assert np.array_equal(idx["index/task_index"], src["task_index"])
    # pad mask: True exactly for the steps past each episode's last frame
    pad = r.read_rows(0, rows, ["targets/action_is_pad"])["targets/action_is_pad"]
    ep, fr = src["episode_index"], src["frame_index"]
    lengths = {e: int((ep == e).sum()) for e in np.unique(ep)}
    want = np.array([[f + k >= lengths[e] for k in range(8)] for e, f in zip(ep, fr, strict=True)])
    assert np.array_equal(pad, want)
    prov = info["provenance"]
    assert prov["build"]["deterministic"] == {
        "torch_seed": 0,
        "deterministic_algorithms": True,
        "cudnn_benchmark": False,
        "tf32": False,
        "cpu_threads": 1,
        "eval_mode": True,
        "batches_aligned_to_shards": True,
    }
    assert prov["dataset"]["key_map"] == {
        "primary": "observation.images.image",
        "wrist": "observation.images.wrist_image",
        "state": "observation.state",
        "action": "action",
    }
    assert prov["dataset"]["source_digest"] == independent_source_digest(toy_root, r.manifest, 16)


def independent_source_digest(root: Path, manifest, shard_rows: int) -> str:
    """The cache's source digest recomputed from lerobot's own LeRobotDataset (not cachekit's source
    reader): per row xxh3-64 over the decoded frames (HWC uint8, cameras in the teacher's order), state,
    action chunk, pad mask and task text; per shard xxh3-128 over those (little-endian uint64); then
    xxh3-128 over the shard digests -- as docs/format.md describes it."""
    import xxhash
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from cachekit.source import default_video_backend

    keys = manifest.provenance.dataset.key_map
    fps, horizon = manifest.provenance.dataset.fps, manifest.provenance.dataset.action_horizon
    ds = LeRobotDataset("local/toy", root=root, delta_timestamps={keys["action"]: [k / fps for k in range(horizon)]},
                        return_uint8=True, video_backend=default_video_backend())
    rows = []
    for i in range(len(ds)):
        item = ds[i]
        h = xxhash.xxh3_64()
        for cam in ("primary", "wrist"):
            h.update(np.ascontiguousarray(item[keys[cam]].numpy().transpose(1, 2, 0)))
        for part in (
            item[keys["state"]].numpy(),
            item[keys["action"]].numpy(),
            item[f"{keys['action']}_is_pad"].numpy(),
        ):
            h.update(np.ascontiguousarray(part))
        h.update(item["task"].encode())
        rows.append(h.intdigest())
    shards = [
        xxhash.xxh3_128_hexdigest(np.array(rows[s : s + shard_rows], "<u8").tobytes())
        for s in range(0, len(rows), shard_rows)
    ]
    assert shards == [rec.source_digest for rec in manifest.shards]
    total = xxhash.xxh3_128()
    for d in shards:
        total.update(bytes.fromhex(d))
    return total.hexdigest()


def test_determinism_settings_recorded_are_those_the_teacher_ran_under(
    toy_root: Path, tmp_path: Path, monkeypatch
) -> None:
    """The provenance's ``deterministic`` block is what was in effect during every forward pass."""
    import torch

    from cachekit.build import BuildOptions
    from cachekit.build import build as build_cache
    from cachekit.teachers.synthetic import SyntheticTeacher

    seen = []
    forward = SyntheticTeacher.forward

    def recording(self, batch):
        seen.append({"deterministic_algorithms": torch.are_deterministic_algorithms_enabled(),
                     "cudnn_benchmark": torch.backends.cudnn.benchmark,
                     "tf32": torch.backends.cuda.matmul.allow_tf32 or torch.backends.cudnn.allow_tf32,
                     "cpu_threads": torch.get_num_threads(),
                     "cudnn_deterministic": torch.backends.cudnn.deterministic,
                     "cublas_workspace": os.environ.get("CUBLAS_WORKSPACE_CONFIG")})
        return forward(self, batch)

    monkeypatch.setattr(SyntheticTeacher, "forward", recording)
    before = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(False)  # the opposite of what a build needs, so the build must set it
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", True)
    try:
        m = build_cache(
            BuildOptions(
                dataset=str(toy_root),
                teacher="synthetic-oft",
                out=str(tmp_path / "d.zarr"),
                shard_rows=16,
                batch_size=4,
                num_workers=0,
                progress=False,
                episodes=[0],
            ),
            log=lambda _: None,
        )
    finally:
        torch.use_deterministic_algorithms(before)
    det = m.provenance.build.deterministic
    assert seen and all(s == seen[0] for s in seen)
    in_effect = seen[0]
    assert {k: in_effect[k] for k in ("deterministic_algorithms", "cudnn_benchmark", "tf32", "cpu_threads")} == \
        {k: det[k] for k in ("deterministic_algorithms", "cudnn_benchmark", "tf32", "cpu_threads")}
    assert (
        in_effect["deterministic_algorithms"] is True
        and in_effect["cpu_threads"] == 1
        and in_effect["cudnn_deterministic"]
    )
    assert in_effect["cublas_workspace"] in (":4096:8", ":16:8")  # a caller's own deterministic setting is kept


def test_cached_inputs_are_exactly_what_prepare_produced(oft_cache: Path, toy_root: Path) -> None:
    from cachekit.source import PreparedRows, open_source
    from cachekit.teachers import load_teacher

    teacher = load_teacher("synthetic-oft")
    source = open_source(str(toy_root), teacher)
    teacher.bind(source.role_stats())
    rows = PreparedRows(source, teacher)
    r = CacheReader(str(oft_cache))
    for i in (0, 7, len(rows) - 1):
        want = rows[i]
        got = r.read_indices([i])
        for name in r.array_names:
            if name.startswith("teacher/"):
                continue
            assert (
                got[name][0].tobytes() == np.asarray(want[name]).tobytes()
                and got[name].dtype == np.asarray(want[name]).dtype
            ), name
    # and the teacher outputs are the teacher's forward on those inputs
    import torch

    batch = {k: torch.from_numpy(np.stack([rows[i][k] for i in (3, 4)])) for k in rows[0] if k.startswith("inputs/")}
    out = teacher.forward(batch)
    got = r.read_indices([3, 4], ["teacher/hidden", "teacher/actions"], torch=True)
    assert torch.equal(got["teacher/hidden"].view(torch.int16), out["teacher/hidden"].view(torch.int16))
    assert torch.equal(got["teacher/actions"], out["teacher/actions"])


def test_rebuild_gives_same_fingerprint_whatever_the_sharding(oft_cache: Path, toy_root: Path, tmp_path: Path) -> None:
    ref = fingerprint(oft_cache)
    again = tmp_path / "again.zarr"
    build(toy_root, again)
    assert fingerprint(again) == ref
    other = tmp_path / "other.zarr"
    run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        "synthetic-oft",
        "--out",
        str(other),
        "--num-workers",
        "2",
        "--quiet",
        "--shard-rows",
        "32",
        "--chunk-rows",
        "8",
        "--batch-size",
        "4",
    )
    assert fingerprint(other) == ref
    assert run_cli("diff", str(oft_cache), str(other)).stdout.strip().endswith("identical content")


def test_cogact_cache(toy_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "cog.zarr"
    build(toy_root, out, "synthetic-cogact")
    info = json.loads(run_cli("info", str(out), "--json").stdout)
    shapes = {a["name"]: (a["dtype"], tuple(a["shape"][1:])) for a in info["arrays"]}
    assert shapes["teacher/hidden"] == ("bfloat16", (4096,))
    assert shapes["teacher/actions"] == ("float32", (16, 7))
    assert "inputs/image_wrist" not in shapes and "inputs/proprio" not in shapes
    assert run_cli("verify", str(out)).returncode == 0


def _journal(out: Path) -> int:
    j = out / "_journal"
    return len([p for p in j.iterdir() if p.suffix == ".json"]) if j.exists() else 0


@pytest.mark.parametrize("kill_at", ["created", "after-1", "after-4", "delay-0.4"])
def test_sigkill_then_resume_gives_identical_fingerprint(
    kill_at: str, oft_cache: Path, toy_root: Path, tmp_path: Path
) -> None:
    out = tmp_path / "killed.zarr"
    # more shards: more kill points
    small = [
        "--num-workers",
        "0",
        "--quiet",
        "--shard-rows",
        "8",
        "--chunk-rows",
        "8",
        "--batch-size",
        "4",
    ]
    cmd = [
        sys.executable,
        "-m",
        "cachekit",
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        "synthetic-oft",
        "--out",
        str(out),
        *small,
    ]
    proc = subprocess.Popen(
        cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env={**os.environ, "HF_HUB_OFFLINE": "1"}
    )
    try:
        deadline = time.monotonic() + 120
        started = None
        while proc.poll() is None and time.monotonic() < deadline:
            if (out / "zarr.json").exists():
                started = started or time.monotonic()
                if kill_at == "created" or (kill_at.startswith("after-") and _journal(out) >= int(kill_at[6:])):
                    break
                if kill_at.startswith("delay-") and time.monotonic() - started >= float(kill_at[6:]):
                    break
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the build finished before the kill point"
    with pytest.raises(IncompleteCacheError, match="incomplete"):
        CacheReader(str(out))
    assert run_cli("verify", str(out), check=2, subprocess_=True).stderr.count("\n") == 1
    res = run_cli(
        "build", "--dataset", str(toy_root), "--teacher", "synthetic-oft", "--out", str(out), *small, "--resume"
    )
    assert fingerprint(out) == fingerprint(oft_cache), res.stderr
    assert not (out / "_journal").exists() or _journal(out) == 0


def test_existing_output_is_never_overwritten(oft_cache: Path, toy_root: Path) -> None:
    before = fingerprint(oft_cache)
    res = build(toy_root, oft_cache, check=2)
    assert "already exists" in res.stderr and "--resume" in res.stderr and "Traceback" not in res.stderr
    assert fingerprint(oft_cache) == before
    res = build(toy_root, oft_cache, "synthetic-oft", "--resume")
    assert "already complete" in res.stderr


def test_resume_with_other_settings_is_refused(toy_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.zarr"
    build(toy_root, out)
    res = run_cli("build", "--dataset", str(toy_root), "--teacher", "synthetic-oft", "--out", str(out), "--resume",
                  "--num-workers", "0", "--quiet", "--shard-rows", "16", "--batch-size", "2", check=2)
    assert "cannot resume" in res.stderr and "batch_size" in res.stderr
    res = build(toy_root, out, "synthetic-cogact", "--resume", check=2)
    assert "cannot resume" in res.stderr and "teacher" in res.stderr


def one_line_error(res: subprocess.CompletedProcess[str]) -> str:
    lines = [ln for ln in res.stderr.splitlines() if ln.strip()]
    assert lines and "Traceback" not in res.stderr, res.stderr
    return lines[-1]


def test_not_a_lerobot_dataset(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    msg = one_line_error(build(tmp_path / "empty", tmp_path / "o.zarr", check=2))
    assert "not a LeRobot dataset" in msg and "meta/info.json" in msg
    msg = one_line_error(build(tmp_path / "missing", tmp_path / "o.zarr", check=2))
    assert "not found" in msg
    assert not (tmp_path / "o.zarr").exists()


def test_old_lerobot_version_is_refused(toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "old")
    set_info(ds, codebase_version="v2.1")
    msg = one_line_error(build(ds, tmp_path / "o.zarr", check=2))
    assert "v2.1" in msg and "v3" in msg
    assert not (tmp_path / "o.zarr").exists()


def test_renamed_keys_are_named_and_map_fixes_them(tmp_path: Path) -> None:
    ds = write_lerobot_dataset(
        tmp_path / "renamed", image_keys=("observation.images.front_cam", "observation.images.hand_cam")
    )
    msg = one_line_error(build(ds, tmp_path / "o.zarr", check=2))
    assert "role 'wrist'" in msg and "--map wrist=KEY" in msg and "role 'primary'" in msg
    assert not (tmp_path / "o.zarr").exists()
    build(
        ds,
        tmp_path / "o.zarr",
        "synthetic-oft",
        "--map",
        "primary=observation.images.front_cam",
        "--map",
        "wrist=observation.images.hand_cam",
    )
    info = json.loads(run_cli("info", str(tmp_path / "o.zarr"), "--json").stdout)
    assert info["provenance"]["dataset"]["key_map"]["wrist"] == "observation.images.hand_cam"
    msg = one_line_error(build(ds, tmp_path / "p.zarr", "synthetic-oft", "--map", "wrist=nope", check=2))
    assert "--map wrist=nope: no such key" in msg
    msg = one_line_error(build(ds, tmp_path / "p.zarr", "synthetic-oft", "--map", "elbow=x", check=2))
    assert "unknown role 'elbow'" in msg


@pytest.mark.parametrize(("keys", "state", "action"), [
    # HuggingFaceVLA/libero, lerobot/libero
    (("observation.images.image", "observation.images.image2"), "observation.state", "action"),
    (("image", "wrist_image"), "state", "actions"),  # physical-intelligence/libero
], ids=["huggingfacevla", "physical-intelligence"])
def test_libero_port_key_names_are_found_without_map(tmp_path: Path, keys: tuple[str, str], state: str,
                                                      action: str) -> None:
    from cachekit.source import open_source
    from cachekit.teachers import load_teacher

    ds = write_lerobot_dataset(tmp_path / "port", image_keys=keys, state_key=state, action_key=action, episodes=1)
    src = open_source(str(ds), load_teacher("tiny-oft"))
    assert src.key_map == {"primary": keys[0], "wrist": keys[1], "state": state, "action": action}


def test_wrong_action_dimension(tmp_path: Path) -> None:
    ds = write_lerobot_dataset(tmp_path / "six", action_dim=6)
    msg = one_line_error(build(ds, tmp_path / "o.zarr", check=2))
    assert "action (action) has shape (6,)" in msg and "expects (7,)" in msg


def _poke_parquet(root: Path, column: str, row: int, value: float) -> None:
    import pyarrow as pa

    path = sorted((root / "data").rglob("*.parquet"))[0]
    table = pq.read_table(path)
    values = np.stack(table.column(column).to_numpy(zero_copy_only=False)).astype(np.float32)
    values[row, 0] = value
    col = pa.array(list(values), type=table.schema.field(column).type)
    pq.write_table(table.set_column(table.schema.get_field_index(column), column, col), path)


@pytest.mark.parametrize("column,value", [("action", float("nan")), ("observation.state", float("inf"))])
def test_non_finite_values_are_named(column: str, value: float, toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "bad")
    _poke_parquet(ds, column, 5, value)
    msg = one_line_error(build(ds, tmp_path / "o.zarr", check=2))
    assert f"{column} has NaN or inf at episode 0, frame 5" in msg
    assert not (tmp_path / "o.zarr").exists()


def test_empty_episode_is_refused(toy_root: Path, tmp_path: Path) -> None:
    ds = copy_dataset(toy_root, tmp_path / "empty-ep")
    path = sorted((ds / "meta" / "episodes").rglob("*.parquet"))[0]
    table = pq.read_table(path)
    import pyarrow as pa

    lengths = table.column("length").to_numpy().copy()
    lengths[1] = 0
    pq.write_table(table.set_column(table.schema.get_field_index("length"), "length", pa.array(lengths)), path)
    msg = one_line_error(build(ds, tmp_path / "o.zarr", check=2))
    assert "episodes [1] are empty" in msg


def test_bad_flags(toy_root: Path, tmp_path: Path) -> None:
    msg = one_line_error(
        run_cli(
            "build",
            "--dataset",
            str(toy_root),
            "--teacher",
            "synthetic-oft",
            "--out",
            str(tmp_path / "o"),
            "--shard-rows",
            "20",
            "--chunk-rows",
            "16",
            check=2,
        )
    )
    assert "--shard-rows 20 must be a multiple of --chunk-rows 16" in msg
    msg = one_line_error(build(toy_root, tmp_path / "o.zarr", "no-such-teacher", check=2))
    assert "unknown teacher 'no-such-teacher'" in msg
    res = run_cli(
        "--debug",
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        "nope",
        "--out",
        str(tmp_path / "o"),
        check=None,
        subprocess_=True,
    )
    assert res.returncode != 0 and "Traceback" in res.stderr and "TeacherError: unknown teacher 'nope'" in res.stderr


def test_torchrun_two_ranks_match_one(oft_cache: Path, toy_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "ddp.zarr"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc-per-node",
        "2",
        "--master-port",
        str(free_port()),
        "-m",
        "cachekit",
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        "synthetic-oft",
        "--out",
        str(out),
        *FAST,
    ]
    res = subprocess.run(
        cmd,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"},
    )
    assert res.returncode == 0, res.stderr
    m = CacheReader(str(out)).manifest
    assert m.provenance.build.world_size == 2
    assert m.fingerprint == fingerprint(oft_cache)


def test_prompt_longer_than_the_context_is_refused_before_work(tmp_path: Path) -> None:
    ds = write_lerobot_dataset(tmp_path / "long", task="pick up " + "the very small red block and " * 12 + "stop")
    msg = one_line_error(build(ds, tmp_path / "o.zarr", check=2))
    assert "exceed the teacher's context of 64 tokens" in msg
    assert not (tmp_path / "o.zarr").exists()


def test_a_rank_that_dies_leaves_a_resumable_cache(oft_cache: Path, toy_root: Path, tmp_path: Path) -> None:
    import psutil

    out = tmp_path / "ddp-killed.zarr"
    small = ["--num-workers", "0", "--quiet", "--shard-rows", "8", "--chunk-rows", "8", "--batch-size", "4"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
           str(free_port()), "-m", "cachekit", "build", "--dataset", str(toy_root), "--teacher", "synthetic-oft",
           "--out", str(out), *small]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": "1"})
    try:
        deadline = time.monotonic() + 180
        while proc.poll() is None and time.monotonic() < deadline and _journal(out) < 2:
            time.sleep(0.01)
        ranks = psutil.Process(proc.pid).children()
        assert ranks, "torchrun started no rank processes"
        ranks[-1].send_signal(signal.SIGKILL)  # one rank dies; torchrun tears the other down
    finally:
        proc.wait(timeout=120)
    assert proc.returncode != 0
    with pytest.raises(IncompleteCacheError):
        CacheReader(str(out))
    run_cli("build", "--dataset", str(toy_root), "--teacher", "synthetic-oft", "--out", str(out), *small, "--resume")
    assert fingerprint(out) == fingerprint(oft_cache)


def test_codec_auto_is_chosen_once_recorded_and_never_changes_the_fingerprint(
    toy_root: Path, tmp_path: Path, monkeypatch
) -> None:
    import cachekit.build as b
    from cachekit.errors import ResumeMismatchError
    from cachekit.schemas import CodecSpec

    frames = ["inputs/image_primary", "inputs/image_wrist"]
    opts = dict(
        dataset=str(toy_root), teacher="synthetic-oft", shard_rows=16, batch_size=4, num_workers=0, progress=False
    )
    calls: list[int] = []
    prepare = b.PreparedRows.__getitem__
    monkeypatch.setattr(b.PreparedRows, "__getitem__", lambda self, i: (calls.append(i), prepare(self, i))[1])
    auto = b.build(b.BuildOptions(out=str(tmp_path / "auto.zarr"), **opts), log=lambda _s: None)
    monkeypatch.undo()
    assert sorted(calls) == list(range(auto.rows))  # the rows auto measured on are not decoded a second time
    plain = b.build(
        b.BuildOptions(out=str(tmp_path / "none.zarr"), codecs={f: "none" for f in frames}, **opts), log=lambda _s: None
    )
    assert auto is not None and plain is not None
    assert auto.fingerprint == plain.fingerprint  # codecs never change content identity
    assert plain.codec_choices == {} and all(plain.array(f).codec == CodecSpec() for f in frames)
    assert set(auto.codec_choices) == set(frames) and auto.format_version == 2
    for f in frames:  # the toy's rendered frames compress: auto keeps a compressor, and says so
        choice = auto.codec_choices[f]
        assert auto.array(f).codec == choice.chosen and choice.chosen.name != "none" and choice.ratio >= 1.25
        assert choice.sample_rows == 16 and len(choice.trials) == 4
    assert CacheReader(str(tmp_path / "auto.zarr")).read_shard(0)["inputs/image_primary"].shape[0] == 16

    # resume keeps the recorded choice: the interrupted build is created (choice recorded), then dies
    out = tmp_path / "resumed.zarr"
    monkeypatch.setattr(b, "_run", lambda *a, **k: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        b.build(b.BuildOptions(out=str(out), **opts), log=lambda _s: None)
    monkeypatch.undo()
    recorded = json.loads((out / "zarr.json").read_text())["attributes"]["cachekit"]["codec_choices"]
    monkeypatch.setattr(b, "choose_codec", lambda *a, **k: pytest.fail("a resumed build decided the codec again"))
    resumed = b.build(b.BuildOptions(out=str(out), resume=True, **opts), log=lambda _s: None)
    assert resumed is not None and resumed.fingerprint == auto.fingerprint
    assert {f: c.model_dump(mode="json") for f, c in resumed.codec_choices.items()} == recorded
    # an explicit codec on resume that is not the recorded one is another build, and so is auto for a codec set by hand
    with pytest.raises(ResumeMismatchError, match="other arrays"):
        b.build(
            b.BuildOptions(out=str(out), resume=True, codecs={f: "none" for f in frames}, **opts), log=lambda _s: None
        )
    with pytest.raises(ResumeMismatchError, match="inputs/image_primary with codec none, chosen by hand"):
        b.build(b.BuildOptions(out=str(tmp_path / "none.zarr"), resume=True, **opts), log=lambda _s: None)


def test_codec_flag_is_checked(toy_root: Path, tmp_path: Path) -> None:
    msg = one_line_error(build(toy_root, tmp_path / "o.zarr", "synthetic-oft", "--codec", "inputs/nope=zstd", check=2))
    assert "--codec names ['inputs/nope']" in msg and "inputs/image_primary" in msg
    msg = one_line_error(
        build(toy_root, tmp_path / "o.zarr", "synthetic-oft", "--codec", "inputs/image_primary", check=2)
    )
    assert "--codec expects ARRAY=NAME" in msg
    msg = one_line_error(
        build(toy_root, tmp_path / "o.zarr", "synthetic-oft", "--codec", "inputs/image_primary=gzip", check=2)
    )
    assert "codec 'gzip'" in msg
    assert not (tmp_path / "o.zarr").exists()
    res = build(
        toy_root,
        tmp_path / "z.zarr",
        "synthetic-oft",
        "--codec",
        "inputs/image_wrist=zstd:1",
        "--codec",
        "teacher/hidden=none",
    )
    m = CacheReader(str(tmp_path / "z.zarr")).manifest
    assert m.array("inputs/image_wrist").codec.model_dump() == {"name": "zstd", "level": 1, "shuffle": "none"}
    assert list(m.codec_choices) == ["inputs/image_primary"]
    # what auto chose is in the summary on stdout (stderr stays for problems) and in --json, spelled as --codec takes it
    c = m.codec_choices["inputs/image_primary"]
    spelled = "none" if c.chosen.name == "none" else f"{c.chosen.name}:{c.chosen.level}" + (
        f":{c.chosen.shuffle}" if c.chosen.shuffle != "none" else ""
    )
    assert res.stdout.splitlines()[1:] == [
        f"  codec auto for inputs/image_primary: {spelled} (ratio {c.ratio:.2f} on {c.sample_rows} rows)"
    ]
    assert "codec auto" not in res.stderr
    again = build(toy_root, tmp_path / "j.zarr", "synthetic-oft", "--codec", f"inputs/image_wrist={spelled}", "--json")
    assert json.loads(again.stdout)["codec_choices"] == {"inputs/image_primary": spelled}
    assert CacheReader(str(tmp_path / "j.zarr")).manifest.array("inputs/image_wrist").codec == c.chosen


def test_a_build_the_codec_sample_covers_starts_no_workers(toy_root: Path, tmp_path: Path) -> None:
    """Episode 0 alone fits in auto's 32 sample rows: every batch comes from them, no DataLoader worker
    starts, and the content equals a build that decodes every row in its workers."""
    import cachekit.build as b

    opts = dict(dataset=str(toy_root), teacher="synthetic-oft", shard_rows=64, batch_size=4, episodes=[0],
                num_workers=2, progress=False)
    small = b.build(b.BuildOptions(out=str(tmp_path / "a.zarr"), **opts), log=lambda _s: None)
    frames = {"inputs/image_primary": "none", "inputs/image_wrist": "none"}
    plain = b.build(b.BuildOptions(out=str(tmp_path / "b.zarr"), codecs=frames, **opts), log=lambda _s: None)
    assert small is not None and plain is not None and small.rows <= b.AUTO_SAMPLE_ROWS
    assert small.fingerprint == plain.fingerprint
