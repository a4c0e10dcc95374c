"""The ``cachekit`` command's shape: --version, --debug on either side of the subcommand, verify's
--recompute flags, one spelling per concept, --json wherever a command produces a result."""

from __future__ import annotations

import argparse
import json
import tomllib
from pathlib import Path

import pytest

import cachekit
from cachekit.cli import _parser, main
from cachekit.errors import EXIT_USAGE, CacheNotFoundError

from .conftest import REPO, run_cli

# subcommands without --json, and why: neither prints a result a script would read
NO_JSON = {
    "serve": "runs until interrupted; its results are HTTP responses",
    "demo": "writes its results (results.json, the table, the plot) under --out",
}


def test_version_in_a_fresh_interpreter() -> None:
    proc = run_cli("--version", subprocess_=True)
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert proc.stdout == f"cachekit {version}\n" and cachekit.__version__ == version


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_before_or_after_the_subcommand_shows_the_exception(where: str, tmp_path: Path) -> None:
    missing = str(tmp_path / "missing.zarr")
    argv = ["--debug", "info", missing] if where == "before" else ["info", missing, "--debug"]
    with pytest.raises(CacheNotFoundError):
        main(argv)
    res = run_cli("info", missing, check=EXIT_USAGE)  # without it: one line, no traceback
    assert (
        res.stderr.count("\n") == 1
        and res.stderr.startswith("cachekit info: error: ")
        and "Traceback" not in res.stderr
    )


def test_debug_after_the_subcommand_in_a_fresh_interpreter(tmp_path: Path) -> None:
    # an uncaught exception: 1
    res = run_cli("info", str(tmp_path / "missing.zarr"), "--debug", check=1, subprocess_=True)
    assert "Traceback (most recent call last)" in res.stderr and "CacheNotFoundError" in res.stderr


@pytest.mark.parametrize("flags", [["--teacher", "synthetic-oft"], ["--tolerance", "3"], ["--force"], ["--shards", "2"],
                                   ["--seed", "1"], ["--unnorm-key", "libero_10"], ["--tolerance", "0", "--force"]],
                         ids=lambda f: "+".join(f))
def test_recompute_flags_without_recompute_are_an_error(flags: list[str], tmp_path: Path) -> None:
    res = run_cli("verify", str(tmp_path / "c.zarr"), *flags, check=EXIT_USAGE)
    named = [f for f in flags if f.startswith("--")]
    assert (
        res.stderr
        == f"cachekit verify: error: {', '.join(named)} {'applies' if len(named) == 1 else 'apply'} only with "
        "--recompute (rerunning the teacher); "
        "without it verify checks stored digests and needs no teacher\n"
    )


@pytest.mark.parametrize("argv", [["verify", "C", "--recompute", "2", "--teacher", "t"],
                                  ["verify", "--recompute", "all", "C", "--teacher", "t"]], ids=["after", "before"])
def test_recompute_takes_no_value(argv: list[str]) -> None:
    res = run_cli(*argv, check=EXIT_USAGE)
    extra = "2" if "2" in argv else "C"
    assert res.stderr.endswith(f"cachekit: error: unrecognized arguments: {extra} (--recompute takes no value; "
                               "the number of shards is --shards N)\n")


def test_the_cache_after_recompute_is_the_cache(tmp_path: Path) -> None:
    cache = str(tmp_path / "c.zarr")
    ns = _parser().parse_args(["verify", "--recompute", cache, "--teacher", "synthetic-oft"])
    assert (ns.cache, ns.recompute, ns.shards) == (cache, True, None)
    res = run_cli("verify", "--recompute", cache, "--teacher", "synthetic-oft", check=EXIT_USAGE)
    assert res.stderr == f"cachekit verify: error: no cache at {cache}: no zarr.json (not a Zarr v3 group)\n"


def test_threads_and_the_old_workers_spelling(tmp_path: Path) -> None:
    for cmd in (["verify", "c"], ["diff", "a", "b"]):
        assert _parser().parse_args([*cmd, "--threads", "3"]).threads == 3
        assert _parser().parse_args([*cmd, "--workers", "5"]).threads == 5
    assert "processes (not threads)" in _subcommands()["serve"].format_help()


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_command_with_a_result_has_json() -> None:
    subs = _subcommands()
    lacking = sorted(name for name, p in subs.items() if "--json" not in p._option_string_actions)
    assert lacking == sorted(NO_JSON)
    assert all("--debug" in p._option_string_actions for p in subs.values())


def test_json_of_toy_dataset_init_teacher(tmp_path: Path) -> None:
    out = json.loads(
        run_cli(
            "toy-dataset", str(tmp_path / "toy"), "--episodes", "1", "--seed", "3", "--image-size", "32", "--json",
            "--goal-camera",
        ).stdout
    )
    want = {"root": str(tmp_path / "toy"), "episodes": 1, "seed": 3, "image_size": 32, "fps": 10, "max_steps": 60,
            "goal_camera": True}
    assert out == want
    info = json.loads((tmp_path / "toy" / "meta" / "info.json").read_text())
    assert {k for k in info["features"] if k.startswith("observation.images.")} == {
        "observation.images.image", "observation.images.wrist_image", "observation.images.goal_image"
    }
    res = json.loads(run_cli("init-teacher", "tiny-oft", str(tmp_path / "t"), "--json").stdout)
    from cachekit.teachers import load_teacher

    assert res["preset"] == "tiny-oft" and res["path"] == str(tmp_path / "t")
    assert res["weights_digest"] == load_teacher(str(tmp_path / "t")).provenance().weights_digest
