"""`cachekit plan`: exact logical sizes, measured codec ratios and build rates."""

from __future__ import annotations

import json
from pathlib import Path

from .conftest import run_cli


def test_plan_without_dataset_gives_exact_oft_sizes() -> None:
    p = json.loads(run_cli("plan", "--teacher", "synthetic-oft", "--rows", "101468", "--json").stdout)
    hidden = next(a for a in p["arrays"] if a["name"] == "teacher/hidden")
    assert hidden["bytes_per_row"] == 56 * 4096 * 2
    assert hidden["logical_bytes"] == 101468 * 56 * 4096 * 2  # 46.55 GB: what a user must see first
    assert hidden["estimated_stored_bytes"] == hidden["logical_bytes"]  # stored uncompressed
    assert p["shards"] == -(-101468 // 256) and p["measured"] is False
    text = run_cli("plan", "--teacher", "synthetic-oft", "--rows", "101468").stdout
    assert "46.55 GB" in text


def test_plan_with_dataset_measures(toy_root: Path) -> None:
    p = json.loads(run_cli("plan", "--teacher", "synthetic-cogact", "--dataset", str(toy_root), "--sample-rows", "8",
                           "--num-workers", "3", "--shard-rows", "16", "--json").stdout)
    rows = json.loads((toy_root / "meta" / "info.json").read_text())["total_frames"]
    assert p["measured"] and p["sample_rows"] == 8 and p["rows"] == rows and p["shards"] == -(-rows // 16)
    # the estimate is the slower of the two measured stages (decode + prepare scales with the workers)
    prep, fwd = p["prepare_rows_per_s"], p["forward_rows_per_s"]
    assert p["estimated_rows_per_s"] == min(3 * prep, fwd)
    assert p["bottleneck"] == ("teacher forward" if fwd <= 3 * prep else "decode + prepare")
    assert p["estimated_build_s"] == rows / p["estimated_rows_per_s"]
    for a in p["arrays"]:
        assert a["logical_bytes"] == a["bytes_per_row"] * rows, a["name"]
        assert a["estimated_stored_bytes"] == a["logical_bytes"] / a["ratio"], a["name"]
        if a["codec"] == "none":
            assert a["ratio"] == 1.0, a["name"]
    frames = next(a for a in p["arrays"] if a["name"] == "inputs/image_primary")
    assert frames["bytes_per_row"] == 224 * 224 * 3 and frames["ratio"] > 1.5  # rendered frames compress; measured


def test_plan_needs_rows_or_dataset() -> None:
    assert "needs --dataset, or --rows" in run_cli("plan", "--teacher", "synthetic-oft", check=2).stderr


def test_plan_is_a_model_and_json_is_its_dump() -> None:
    from cachekit.plan import format_plan, plan
    from cachekit.schemas import BuildPlan

    p = plan("synthetic-oft", rows=1000, shard_rows=64)
    assert isinstance(p, BuildPlan) and (p.rows, p.shards, p.measured, p.sample_rows) == (1000, 16, False, None)
    res = run_cli("plan", "--teacher", "synthetic-oft", "--rows", "1000", "--shard-rows", "64", "--json")
    assert res.stdout == p.model_dump_json(indent=2) + "\n" and BuildPlan.model_validate_json(res.stdout) == p
    text = run_cli("plan", "--teacher", "synthetic-oft", "--rows", "1000", "--shard-rows", "64").stdout
    assert text == format_plan(p) + "\n"
