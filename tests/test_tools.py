"""The prepared GPU scripts (tools/): their CPU rehearsal runs, and the wheels the lent machine is sent.

A GPU machine is lent rarely and for minutes, so what it runs must have run here first: these tests
run tools/gpu_check.py's steps at toy sizes on the CPU (the same code paths, the same child
processes) and check tools/device_wheels.py's choice of what to carry.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from .conftest import REPO

TOOLS = REPO / "tools"


def _module(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(name, TOOLS / f"{name}.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _gpu_check(out: Path, *args: str, timeout: float = 600) -> tuple[subprocess.CompletedProcess[str], dict]:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CUDA_VISIBLE_DEVICES": ""}
    proc = subprocess.run([sys.executable, str(TOOLS / "gpu_check.py"), "--out", str(out / "work"),
                           "--report", str(out / "report"), *args], capture_output=True, text=True, timeout=timeout,
                          env=env, cwd=REPO)
    return proc, json.loads((out / "report" / "summary.json").read_text())


@pytest.mark.slow
def test_gpu_check_rehearses_every_gpu_step(tmp_path: Path) -> None:
    """Every step but ``toy`` (whose builds, torchrun and recompute the suite covers elsewhere), on the CPU."""
    proc, s = _gpu_check(tmp_path, "--steps", "oft7b,recover,prune,latency", "--episodes", "2")
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert s["ok"] is True and list(s["steps"]) == ["oft7b", "recover", "prune", "latency"]
    assert (tmp_path / "report" / "log.txt").stat().st_size > 0
    oft = s["steps"]["oft7b"]
    assert oft["size"] == "tiny" and oft["bitwise_across_processes"] is True
    assert oft["first"]["rows"] == oft["second"]["rows"] == oft["forward_only"]["rows"] > 0
    assert oft["build_loop_over_forward"] > 0
    rec = s["steps"]["recover"]
    assert rec["size"] == "toy" and rec["ok"] and len(rec["step_s"]) == 6
    assert 0 < rec["params_trainable"] < rec["params_total"]
    prune = s["steps"]["prune"]
    assert prune["config"] == "toy-oft" and {r["variant"] for r in prune["runs"]} == {"baseline", "importance"}
    assert prune["ratio"] is not None
    lat = s["steps"]["latency"]["families"]
    assert [r["nominal"] for r in lat["oft"]] == [r["nominal"] for r in lat["cogact"]] == [None, 0.5]
    for rows in lat.values():
        dense, student = rows
        assert student["backbone_params"] < dense["backbone_params"] and dense["retained_params"] == 1.0


def test_gpu_check_stops_at_its_budget_and_keeps_a_summary(tmp_path: Path) -> None:
    proc, s = _gpu_check(tmp_path, "--steps", "oft7b,latency", "--budget", "3", timeout=120)
    assert proc.returncode == 1
    assert s["ok"] is False and s["toy_dataset"]["exit"] == 124  # the toy dataset (oft7b needs it) was stopped
    spent = {"skipped": "the --budget ran out"}
    assert s["steps"] == {"oft7b": spent, "latency": spent}
    assert "(stopped: the --budget ran out)" in (tmp_path / "report" / "log.txt").read_text()
    assert s["software"]["zarr"] and s["software"]["outside_declared_ranges"] == []


def test_gpu_check_refuses_a_stale_install(tmp_path: Path) -> None:
    """An installed cachekit (laid out as its wheel installs it) that differs from the tree: exit 2, naming the file."""
    site = tmp_path / "site" / "cachekit"
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(REPO / "cachekit", site, ignore=ignore)
    shutil.copytree(REPO / "schemas", site / "schemas", ignore=ignore)
    shutil.copytree(REPO / "server", site / "server", ignore=ignore)
    with open(site / "toy.py", "a") as f:
        f.write("# built before the last change\n")
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "site"), "CUDA_VISIBLE_DEVICES": ""}
    cmd = [sys.executable, str(TOOLS / "gpu_check.py"), "--out", str(tmp_path / "work"), "--steps", "latency"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=env, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "the installed cachekit is not this tree's (differs: toy.py)" in proc.stderr


def test_gpu_check_refuses_an_unknown_step(tmp_path: Path) -> None:
    cmd = [sys.executable, str(TOOLS / "gpu_check.py"), "--out", str(tmp_path), "--steps", "oft7b,bogus"]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "--steps: unknown bogus" in proc.stderr


def test_device_wheels_carries_what_the_image_lacks() -> None:
    dw = _module("device_wheels")
    why = dw.needed(dw.closure())
    pins = dw.lock_pins()
    assert set(why) <= set(pins)  # every carried wheel has the lock's version
    # what the GPU check imports that the image has no copy of
    assert {"zarr", "numcodecs", "lerobot", "datasets", "av", "pydantic", "pydantic-core", "draccus"} <= set(why)
    # the image's own (the GPU's torch), and what the GPU check does not import (server, S3, tests)
    assert not set(why) & {"torch", "torchvision", "triton", "numpy", "timm", "xxhash", "scipy",
                           "safetensors", "fastapi", "uvicorn", "s3fs", "botocore", "moto", "pytest", "ruff"}
    # in the image, but outside a declared range
    assert why["transformers"] == "the image's 5.17.0: <cachekit> wants <5.6,>=5.4"
    assert why["tokenizers"] == "the image's 0.23.2: transformers wants <=0.23.0,>=0.22.0"
    assert why["fsspec"] == dw.CARRY_ALWAYS["fsspec"] and why["peft"] == dw.CARRY_ALWAYS["peft"]


def test_device_wheels_decision_rules() -> None:
    dw = _module("device_wheels")
    tree = {"a": {"<cachekit>": ">=1"}, "b": {"a": "<2"}, "c": {"a": ">=3"}, "numpy": {"a": "<2.3"}, "d": {"a": ""},
            "peft": {"<cachekit>": ">=0.18"}}
    image = frozenset({"b", "c", "numpy", "d", "peft"})
    versions = {"b": "1.5", "c": "2.0", "numpy": "2.5.2", "peft": "0.18.0"}
    assert dw.needed(tree, image, versions) == {
        "a": "not in the image", "c": "the image's 2.0: a wants >=3", "peft": dw.CARRY_ALWAYS["peft"]}
    assert dw.canonical("Foo_Bar.baz") == "foo-bar-baz"


def test_device_wheels_use_image() -> None:
    """``--use-image`` leaves a package to the image (room under the 64 MiB); one the image lacks is refused."""
    cmd = [sys.executable, str(TOOLS / "device_wheels.py"), "--list"]
    full = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True).stdout
    lean = subprocess.run([*cmd, "--use-image", "transformers,Tokenizers"], capture_output=True, text=True,
                          timeout=120, check=True).stdout
    def names(listing: str) -> set[str]:
        return {line.split("==")[0] for line in listing.splitlines()}

    assert names(full) - names(lean) == {"transformers", "tokenizers"}
    bad = subprocess.run([*cmd, "--use-image", "zarr"], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and bad.stderr.strip() == "device_wheels: --use-image: not in the image: zarr"
