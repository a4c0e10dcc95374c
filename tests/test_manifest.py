"""The manifest schema: golden valid and invalid cases (tests/cases/manifests.json) and the docs example."""

from __future__ import annotations

import copy
import json
import re
from pathlib import Path
from typing import Any

import pytest

import cachekit.errors as errors
from cachekit.fingerprint import digest_json
from cachekit.reader import parse_manifest

CASES = Path(__file__).parent / "cases"
EXAMPLE = json.loads((CASES / "example_manifest.json").read_text())
GOLDEN = json.loads((CASES / "manifests.json").read_text())


def _apply(doc: dict[str, Any], op: dict[str, Any]) -> None:
    if op["path"] == "":  # a field of the manifest itself
        doc.pop(op["pop"])
        return
    parts = [p.replace("~1", "/") for p in op["path"].split("/")]
    node: Any = doc
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last: Any = int(parts[-1]) if isinstance(node, list) else parts[-1]
    if "pop" in op:
        node[last].pop(op["pop"])
    else:
        node[last] = op["value"]


@pytest.mark.parametrize("case", GOLDEN, ids=[c["name"] for c in GOLDEN])
def test_golden_manifest(case: dict[str, Any]) -> None:
    doc = copy.deepcopy(EXAMPLE)
    for op in case["ops"]:
        _apply(doc, op)
    if case["reseal"]:  # the digest of the raw JSON equals the writer's digest of the dumped model
        doc["manifest_digest"] = digest_json({k: v for k, v in doc.items() if k != "manifest_digest"})
    if case["error"] is None:
        m = parse_manifest({"cachekit": doc}, "golden")
        assert m.format_version == (
            1 if "codec_choices" not in doc else 2
        )  # v1: the same manifest without the v2 field
        return
    kind, text = case["error"]
    with pytest.raises(getattr(errors, kind)) as info:
        parse_manifest({"cachekit": doc}, "golden")
    assert type(info.value).__name__ == kind
    assert text in str(info.value)


def test_docs_example_is_the_golden_example_and_validates() -> None:
    doc = (Path(__file__).parents[1] / "docs" / "format.md").read_text()
    block = re.search(r"<!-- example-manifest:begin -->\n```json\n(.*?)\n```\n<!-- example-manifest:end -->", doc, re.S)
    assert block, "docs/format.md lost its example manifest block"
    shown = json.loads(block.group(1))
    assert shown == EXAMPLE
    m = parse_manifest({"cachekit": shown}, "docs/format.md")
    assert m.status == "complete" and m.fingerprint and len(m.shards) == m.num_shards
    assert [a.name for a in m.arrays][:2] == ["inputs/image_primary", "inputs/token_ids"]


def test_missing_manifest_and_non_groups() -> None:
    with pytest.raises(errors.CacheNotFoundError, match="not a cachekit cache"):
        parse_manifest({"other": 1}, "somewhere")
