"""``cachekit.determinism.deterministic``: the build's reproducibility settings inside the block, the
caller's own settings back after it (normal exit or not). The state is set to non-default values
first, so that leaving the block without restoring it fails these tests."""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import torch

from cachekit.determinism import CUBLAS_KEY, SETTINGS, deterministic

from .conftest import run_cli

cudnn, matmul = torch.backends.cudnn, torch.backends.cuda.matmul


def _state(precision: bool = True) -> dict[str, Any]:
    """The process-wide settings the block changes. (``precision``: torch refuses to report the matmul
    precision inside the block, where the legacy TF32 flags contradict the caller's 'medium'.)"""
    out = {"threads": torch.get_num_threads(), "algorithms": torch.are_deterministic_algorithms_enabled(),
           "warn_only": torch.is_deterministic_algorithms_warn_only_enabled(), "benchmark": cudnn.benchmark,
           "cudnn_deterministic": cudnn.deterministic, "matmul_tf32": matmul.allow_tf32, "cudnn_tf32": cudnn.allow_tf32,
           "cublas": os.environ.get(CUBLAS_KEY)}
    return {**out, "precision": torch.get_float32_matmul_precision()} if precision else out


@pytest.fixture
def unusual(monkeypatch: pytest.MonkeyPatch) -> Iterator[dict[str, Any]]:
    """A caller with settings unlike both torch's defaults and the block's: 3 threads, deterministic
    algorithms in warn-only mode, cuDNN benchmarking, TF32 matmuls at 'medium' precision, cuDNN TF32
    off, its own CUBLAS_WORKSPACE_CONFIG. Put back as torch had them after the test."""
    saved = _state()
    monkeypatch.setenv(CUBLAS_KEY, ":16:8")
    torch.set_num_threads(3)
    torch.use_deterministic_algorithms(True, warn_only=True)
    cudnn.benchmark, cudnn.deterministic = True, False
    torch.set_float32_matmul_precision("medium")
    cudnn.allow_tf32 = False
    expected = _state()
    assert expected == {
        "threads": 3,
        "algorithms": True,
        "warn_only": True,
        "benchmark": True,
        "cudnn_deterministic": False,
        "matmul_tf32": True,
        "cudnn_tf32": False,
        "precision": "medium",
        "cublas": ":16:8",
    }
    yield expected
    torch.set_num_threads(saved["threads"])
    torch.use_deterministic_algorithms(saved["algorithms"], warn_only=saved["warn_only"])
    cudnn.benchmark, cudnn.deterministic = saved["benchmark"], saved["cudnn_deterministic"]
    matmul.allow_tf32, cudnn.allow_tf32 = saved["matmul_tf32"], saved["cudnn_tf32"]
    torch.set_float32_matmul_precision(saved["precision"])


def test_settings_inside_and_the_callers_back_after(unusual: dict[str, Any]) -> None:
    torch.manual_seed(1234)
    expected_draw = torch.rand(4)  # what the caller's random stream gives next...
    torch.manual_seed(1234)
    with deterministic() as settings:
        assert settings == SETTINGS and settings["cpu_threads"] == 1
        assert _state(precision=False) == {"threads": 1, "algorithms": True, "warn_only": False, "benchmark": False,
                                           "cudnn_deterministic": True, "matmul_tf32": False, "cudnn_tf32": False,
                                           "cublas": ":16:8"}
        first = torch.rand(3)
        torch.manual_seed(0)
        assert torch.equal(first, torch.rand(3))  # seeded with 0 on entry
    assert _state() == unusual
    assert torch.equal(torch.rand(4), expected_draw)  # ...still, after the block drew from its own


def test_restored_after_an_error_and_the_variable_removed_again(unusual: dict[str, Any]) -> None:
    del os.environ[CUBLAS_KEY]
    with pytest.raises(RuntimeError, match="inside"):
        with deterministic():
            assert os.environ[CUBLAS_KEY] == ":4096:8"
            raise RuntimeError("inside")
    assert CUBLAS_KEY not in os.environ
    assert _state() == {**unusual, "cublas": None}


def test_blocks_nest(unusual: dict[str, Any]) -> None:
    with deterministic():
        torch.set_num_threads(2)  # the inner block restores what the outer one had, the outer the caller's
        with deterministic():
            assert torch.get_num_threads() == 1
        assert torch.get_num_threads() == 2
    assert _state() == unusual


def test_the_newer_precision_api_is_put_back_exactly() -> None:
    """A caller on torch's ``fp32_precision`` API (where the legacy getters refuse to answer) gets
    every such setting back as it was. In a fresh interpreter: torch keeps hidden state once the
    two APIs were mixed, which no cleanup here could undo for the tests after this one."""
    code = (
        "import torch\n"
        "from cachekit.determinism import deterministic\n"
        "m, conv = torch.backends.cuda.matmul, torch.backends.cudnn.conv\n"
        "m.fp32_precision, conv.fp32_precision = 'tf32', 'ieee'\n"
        "with deterministic():\n"
        "    assert m.fp32_precision == 'ieee', m.fp32_precision\n"
        "assert (m.fp32_precision, conv.fp32_precision) == ('tf32', 'ieee'), (m.fp32_precision, conv.fp32_precision)\n"
        "print('ok')\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


def test_build_and_recompute_leave_the_callers_settings(
    unusual: dict[str, Any], toy_root: Path, tmp_path: Path
) -> None:
    """A trainer that builds a cache and recomputes it as a library keeps its threads and flags; the
    build still ran under the settings it records (the recompute is bitwise)."""
    from cachekit.reader import CacheReader
    from cachekit.recompute import recompute

    out = tmp_path / "c.zarr"
    run_cli("build", "--dataset", str(toy_root), "--teacher", "synthetic-oft", "--out", str(out), "--num-workers", "0",
            "--quiet", "--shard-rows", "32", "--batch-size", "8")
    assert _state() == unusual
    assert CacheReader(str(out)).manifest.provenance.build.deterministic == SETTINGS
    report = recompute(str(out), "synthetic-oft", shards=1)
    assert report.ok and sum(a.elements for a in report.arrays) > 0 and all(a.differing == 0 for a in report.arrays)
    assert _state() == unusual
