"""One configuration mechanism (cachekit.options): sizes, every error at once, environment round trips,
storage options from the CLI, and one CLI (``python -m cachekit.toy`` is ``cachekit toy-dataset``)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from cachekit.build import BuildOptions
from cachekit.errors import ConfigError
from cachekit.info import cache_info
from cachekit.options import parse_size
from cachekit.paper import PaperOptions
from cachekit.prune.run import PruneOptions
from cachekit.remote import RemoteOptions
from cachekit.schemas import CacheInfo
from cachekit.server import ServerConfig
from cachekit.store import parse_storage_options

from .conftest import run_cli

# -- sizes -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text,value",
    [
        ("200G", 200 << 30),
        ("512M", 512 << 20),
        ("512MiB", 512 << 20),
        ("64gib", 64 << 30),
        ("1k", 1024),
        (" 7 ", 7),
        ("3T", 3 << 40),
        ("10B", 10),
        (4096, 4096),
    ],
)
def test_sizes_parse_to_bytes(text: object, value: int) -> None:
    assert parse_size(text) == value
    assert RemoteOptions(cache_bytes=text).cache_bytes == value


@pytest.mark.parametrize("bad", ["12x", "1.5G", "-1", "G", True])
def test_bad_sizes_are_refused_by_name(bad: object) -> None:
    with pytest.raises(ConfigError) as e:
        RemoteOptions(cache_bytes=bad)
    assert e.value.problems == [f"cache_bytes: must be a number of bytes such as 8388608, 512M or 200G, got {bad!r}"]


# -- every error at once, each named ------------------------------------------------------------------


def test_build_options_report_every_bad_flag_at_once() -> None:
    with pytest.raises(ConfigError) as e:
        BuildOptions(dataset="d", teacher="t", out="o", batch_size=0, chunk_rows=-4, num_workers=-1, episodes="1-3")
    assert e.value.problems == [
        "--batch-size: must be > 0 (got 0)",
        "--chunk-rows: must be > 0 (got -4)",
        "--episodes: must be a valid list (got '1-3')",
        "--num-workers: must be >= 0 (got -1)",
    ]
    with pytest.raises(ConfigError) as e:  # fields whose flag is not their name are named by their flag
        BuildOptions(dataset="d", teacher="t", out="o", codecs={"inputs/image": 3}, key_overrides=[1])
    assert e.value.problems == [
        "--map: must be a valid dictionary (got [1])",
        "--codec[inputs/image]: must be a valid string (got 3)",
    ]
    with pytest.raises(ConfigError) as e:  # a misspelt codec is reported with the other fields
        BuildOptions(dataset="d", teacher="t", out="o", batch_size=0, codecs={"inputs/image": "gzip", "x": "zstd:3"})
    assert e.value.problems == [
        "--batch-size: must be > 0 (got 0)",
        "--codec inputs/image=gzip: codec 'gzip': expected NAME[:LEVEL[:SHUFFLE]] with NAME one of none, auto, "
        "blosc-lz4, blosc-zstd, zstd",
    ]
    with pytest.raises(ConfigError) as e:  # the cross-field check runs once every field is valid
        BuildOptions(dataset="d", teacher="t", out="o", shard_rows=20, chunk_rows=16)
    assert e.value.problems == ["--shard-rows 20 must be a multiple of --chunk-rows 16"]
    with pytest.raises(ConfigError, match=r"unknown option 'num_worker' \(known: dataset, teacher, out, "):
        BuildOptions(dataset="d", teacher="t", out="o", num_worker=0)
    assert BuildOptions(
        dataset="d", teacher="t", out="o"
    ).model_dump() == {  # the defaults of the dataclass it replaced
        "dataset": "d",
        "teacher": "t",
        "out": "o",
        "root": None,
        "resume": False,
        "batch_size": 8,
        "shard_rows": 256,
        "chunk_rows": 16,
        "key_overrides": {},
        "episodes": None,
        "num_workers": 2,
        "progress": True,
        "video_backend": None,
        "teacher_options": {},
        "storage_options": {},
        "codecs": {},
    }


def test_server_remote_prune_and_paper_options_report_every_problem(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as e:
        ServerConfig(root=tmp_path / "nope", port=-1, workers=0, chunk_bytes="1k", header_timeout=0)
    assert e.value.problems == [
        f"root {tmp_path / 'nope'} is not a directory",
        "port: must be >= 0 (got -1)",
        "workers: must be >= 1 (got 0)",
        "chunk_bytes: must be >= 65536 (got 1024)",
        "header_timeout: must be > 0 (got 0)",
    ]
    with pytest.raises(ConfigError) as e:
        RemoteOptions.parse({"retries": "many", "parallel": 0, "timeout": True, "headers": ["x"], "anon": True}, {})
    assert e.value.problems == [
        "headers: must be a valid dictionary (got ['x'])",
        "retries: must be a valid integer, unable to parse string as an integer (got 'many')",
        "parallel: must be >= 1 (got 0)",
        "timeout: must be a number, got True",
        "unknown storage option for an http(s) cache: 'anon' (known: token, token_file, headers, retries, backoff, "
        "backoff_max, parallel, memory_bytes, cache_dir, cache_bytes, timeout)",
    ]
    with pytest.raises(ConfigError) as e:
        PruneOptions(teacher="t", batch_size=0, draws=-1)
    assert e.value.problems == ["--batch-size: must be > 0 (got 0)", "--draws: must be > 0 (got -1)"]
    with pytest.raises(ConfigError) as e:
        PaperOptions(family="rt2", episodes=0, ratios=(0.5, 1.5), criteria=())
    assert e.value.problems == [
        "--family: must be 'oft' or 'cogact' (got 'rt2')",
        "--episodes: must be >= 1 (got 0)",
        "--ratios must lie in (0, 1), got (0.5, 1.5)",
        "--criteria: Tuple should have at least 1 item after validation, not 0 (got ())",
    ]


def test_a_bad_flag_is_one_line_naming_each_problem(tmp_path: Path, toy_root: Path) -> None:
    res = run_cli(
        "build",
        "--dataset",
        str(toy_root),
        "--teacher",
        "synthetic-oft",
        "--out",
        str(tmp_path / "o.zarr"),
        "--batch-size",
        "0",
        "--num-workers",
        "-1",
        check=2,
    )
    assert res.stderr == (
        "cachekit build: error: --batch-size: must be > 0 (got 0); --num-workers: must be >= 0 (got -1)\n"
    )
    assert not (tmp_path / "o.zarr").exists()


def test_a_validation_error_from_a_model_is_one_line(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import cachekit.info
    from cachekit.schemas import CacheInfo

    def invalid(location: str, **options: object) -> None:  # a document failing its model, as a ValidationError
        CacheInfo.model_validate({"location": location, "rows": -1})

    monkeypatch.setattr(cachekit.info, "cache_info", invalid)
    res = run_cli("info", str(tmp_path), check=2)
    assert res.stderr.count("\n") == 1 and res.stderr.startswith("cachekit info: error: invalid CacheInfo: ")
    assert "rows: must be >= 0 (got -1)" in res.stderr and "status is required" in res.stderr


# -- environment round trips ------------------------------------------------------------------------


def test_server_config_round_trips_through_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    cfg = ServerConfig(
        root=tmp_path,
        port=0,
        token_file=token,
        workers=3,
        chunk_bytes="2M",
        rescan_seconds=0.25,
        access_log=True,
        max_header_bytes="32k",
    )
    env = cfg.to_env()
    assert env["CACHEKIT_SERVE_CHUNK_BYTES"] == str(2 << 20) and env["CACHEKIT_SERVE_ACCESS_LOG"] == "1"
    assert "s3cret" not in json.dumps(env)  # the token's path travels, never the token
    assert ServerConfig.from_env(env) == cfg
    for k, v in env.items():  # os.environ, as a uvicorn worker reads it
        monkeypatch.setenv(k, v)
    assert ServerConfig.from_env() == cfg
    assert ServerConfig(root=tmp_path).workers == 1  # the constructor ignores the environment: a call means one thing
    # sizes as a person writes them; an empty value means the default; every bad variable is named
    assert (
        ServerConfig.from_env(
            {"CACHEKIT_SERVE_ROOT": str(tmp_path), "CACHEKIT_SERVE_CHUNK_BYTES": "4M", "CACHEKIT_SERVE_TOKEN_FILE": ""}
        ).chunk_bytes
        == 4 << 20
    )
    with pytest.raises(ConfigError) as e:
        ServerConfig.from_env({"CACHEKIT_SERVE_PORT": "http", "CACHEKIT_SERVE_ACCESS_LOG": "maybe"})
    assert e.value.problems == [
        "root is required (environment: CACHEKIT_SERVE_ROOT)",
        "port: must be a valid integer, unable to parse string as an integer (got 'http')",
        "access_log: must be a valid boolean, unable to interpret input (got 'maybe')",
    ]


def test_remote_options_round_trip_through_the_environment(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("abc123\n")
    o = RemoteOptions.parse(
        {"token_file": str(token), "cache_dir": str(tmp_path), "cache_bytes": "200G", "retries": 2}, {}
    )
    assert (o.token, o.cache_bytes, o.retries) == ("abc123", 200 << 30, 2)
    env = o.to_env()  # only what the environment may carry
    assert set(env) == {"CACHEKIT_TOKEN", "CACHEKIT_TOKEN_FILE", "CACHEKIT_CACHE_DIR", "CACHEKIT_CACHE_BYTES"}
    back = RemoteOptions.parse({"retries": 2}, env)
    assert back == o
    assert RemoteOptions.parse({}, {"CACHEKIT_RETRIES": "9"}).retries == 5  # not an environment option
    # a token or token file given as an option replaces both variables, even a broken one
    assert RemoteOptions.parse({"token": "given"}, {"CACHEKIT_TOKEN_FILE": str(tmp_path / "missing")}).token == "given"
    with pytest.raises(ConfigError, match="token file .*missing cannot be read"):
        RemoteOptions.parse({}, {"CACHEKIT_TOKEN_FILE": str(tmp_path / "missing")})


# -- storage options from the command line ---------------------------------------------------------------


def test_storage_options_parse_json_values_else_strings(tmp_path: Path) -> None:
    f = tmp_path / "opts.json"
    f.write_text(json.dumps({"key": "from-file", "secret": "s", "client_kwargs": {"region_name": "eu-west-1"}}))
    got = parse_storage_options(
        [
            "key=k",
            "retries=8",
            "anon=false",
            "endpoint_url=http://127.0.0.1:9000/",
            "x==y",
            'client_kwargs={"region_name": "us-east-1"}',
        ],
        f,
    )
    assert got == {
        "key": "k",
        "secret": "s",
        "client_kwargs": {"region_name": "us-east-1"},
        "retries": 8,
        "anon": False,
        "endpoint_url": "http://127.0.0.1:9000/",
        "x": "=y",
    }
    (tmp_path / "list.json").write_text("[1]")
    with pytest.raises(ConfigError) as e:
        parse_storage_options(["novalue", "=v"], tmp_path / "list.json")
    assert e.value.problems == [
        f"--storage-options {tmp_path / 'list.json'} must hold a JSON object, got list",
        "--storage-option expects KEY=VALUE, got 'novalue'",
        "--storage-option expects KEY=VALUE, got '=v'",
    ]
    res = run_cli(
        "info",
        str(tmp_path / "c.zarr"),
        "--storage-option",
        "oops",
        "--storage-options",
        str(tmp_path / "none.json"),
        check=2,
    )
    assert res.stderr.startswith("cachekit info: error: --storage-options ") and "got 'oops'" in res.stderr


@pytest.mark.parametrize("command", ["build", "info", "verify", "diff", "prune", "recover", "eval", "rollout"])
def test_every_command_that_opens_a_cache_takes_storage_options(command: str) -> None:
    text = run_cli(command, "--help").stdout
    assert "--storage-option KEY=VALUE" in text and "--storage-options FILE.json" in text


def test_s3_cache_with_storage_options_on_the_command_line(
    toy_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """build --out s3://, info, verify, diff and verify --recompute against moto's S3 server, credentials
    and endpoint given only as flags: no AWS_* credential variable is set, and no AWS config file is read."""
    pytest.importorskip("s3fs", reason="s3fs is not installed (s3:// needs it)")
    boto3 = pytest.importorskip("boto3")
    from moto.server import ThreadedMotoServer

    for k in [k for k in os.environ if k.startswith("AWS_")]:
        monkeypatch.delenv(k)
    monkeypatch.setenv("AWS_CONFIG_FILE", str(tmp_path / "none"))  # no profile from the machine either
    monkeypatch.setenv("AWS_SHARED_CREDENTIALS_FILE", str(tmp_path / "none"))
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0)
    server.start()
    try:
        host, port = server.get_host_and_port()
        url = f"http://{host}:{port}"
        # moto's backends are global to the process: another test's bucket "caches" (tests/test_dataset.py)
        # would still hold its c.zarr, so this test has its own bucket
        boto3.client(
            "s3", endpoint_url=url, aws_access_key_id="k", aws_secret_access_key="s", region_name="us-east-1"
        ).create_bucket(Bucket="built")
        (tmp_path / "s3.json").write_text(json.dumps({"key": "k", "secret": "s"}))
        flags = ["--storage-options", str(tmp_path / "s3.json"), "--storage-option", f"endpoint_url={url}",
                 "--storage-option", 'client_kwargs={"region_name": "us-east-1"}']
        build = ["build", "--dataset", str(toy_root), "--teacher", "synthetic-oft", "--num-workers", "0", "--quiet",
                 "--shard-rows", "16", "--batch-size", "4"]
        local = run_cli(*build, "--out", str(tmp_path / "local.zarr"), "--json")
        remote = run_cli(*build, "--out", "s3://built/c.zarr", *flags, "--json")
        fingerprint = json.loads(local.stdout)["fingerprint"]
        assert json.loads(remote.stdout)["fingerprint"] == fingerprint
        info = run_cli("info", "s3://built/c.zarr", *flags, "--json").stdout
        options = {"key": "k", "secret": "s", "endpoint_url": url, "client_kwargs": {"region_name": "us-east-1"}}
        model = cache_info("s3://built/c.zarr", storage_options=options)  # the Python entry point, the same options
        assert info == model.model_dump_json(indent=2) + "\n" and CacheInfo.model_validate_json(info) == model
        assert model.fingerprint == fingerprint and model.status == "complete" and model.arrays[0].stored_bytes
        rep = json.loads(run_cli("verify", "s3://built/c.zarr", *flags, "--json").stdout)
        assert rep["ok"] and rep["recomputed_fingerprint"] == fingerprint
        assert "identical content" in run_cli("diff", str(tmp_path / "local.zarr"), "s3://built/c.zarr", *flags).stdout
        res = run_cli(
            "verify", "s3://built/c.zarr", "--recompute", "--teacher", "synthetic-oft", "--shards", "1", *flags
        )
        assert "recompute OK (bitwise)" in res.stdout
    finally:
        server.stop()


# -- one CLI -----------------------------------------------------------------------------------------------


def test_the_toy_dataset_has_one_command_line(tmp_path: Path) -> None:
    import subprocess
    import sys

    old = subprocess.run(
        [sys.executable, "-m", "cachekit.toy", str(tmp_path / "x")], capture_output=True, text=True, timeout=120
    )
    assert old.returncode == 1 and "is now `cachekit toy-dataset OUT" in old.stderr and not (tmp_path / "x").exists()
    res = run_cli(
        "toy-dataset",
        str(tmp_path / "toy"),
        "--episodes",
        "1",
        "--image-size",
        "16",
        "--max-steps",
        "4",
        "--fps",
        "5",
        "--json",
    )
    out = json.loads(res.stdout)
    info = json.loads((tmp_path / "toy" / "meta" / "info.json").read_text())
    assert (out["episodes"], out["fps"], out["max_steps"]) == (1, 5, 4)
    assert (info["total_episodes"], info["total_frames"], info["fps"]) == (1, 4, 5)
