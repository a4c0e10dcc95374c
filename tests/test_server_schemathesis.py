"""The HTTP API against its own OpenAPI schema, by property-based fuzzing (schemathesis).

schemathesis is in the ``test`` extra and pinned in requirements.lock, so this module always runs
(an import error fails it, never skips it). It loads ``/openapi.json`` from a live
server (uvicorn on 127.0.0.1, the root of tests/test_server.py plus a cache named like the schema's
examples) and, for every operation, checks that no generated request gets a 5xx, and that every
status code, content type, header and JSON body is one the schema documents. Unsupported methods
must be 405 with ``Allow``.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from cachekit.server import ServerConfig

from ._factories import random_arrays, write_cache
from .test_server import build_root, live_server


@pytest.fixture(scope="module")
def api_schema(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    root = build_root(tmp_path_factory.mktemp("schemathesis"))
    # The name in the schema's examples, so the explicit-examples phase reaches a served cache.
    write_cache(root / "oft.zarr", random_arrays(np.random.default_rng(0), 20), shard_rows=8, chunk_rows=4)
    with live_server(ServerConfig(root=Path(root), port=0)) as base:
        yield schemathesis.openapi.from_url(f"{base}/openapi.json")


#: Every operation of the schema (test_every_operation_is_covered keeps this list honest).
OPERATIONS = [
    ("GET", "/healthz"),
    ("GET", "/metrics"),
    ("GET", "/v1/caches"),
    ("GET", "/v1/caches/{name}"),
    ("GET", "/v1/caches/{name}/manifest"),
    ("GET", "/v1/caches/{name}/objects/{key}"),
    ("HEAD", "/v1/caches/{name}/objects/{key}"),
]


CHECKS = ("not_a_server_error", "status_code_conformance", "content_type_conformance",
          "response_headers_conformance", "response_schema_conformance", "unsupported_method")


def _checks() -> list[Any]:
    from schemathesis import checks as core
    from schemathesis.specs.openapi import checks as openapi

    found = {n: getattr(core, n, None) or getattr(openapi, n, None) for n in CHECKS}
    missing = [n for n, c in found.items() if c is None]
    if missing:  # a renamed check must fail here, not quietly shrink what is checked
        raise AssertionError(f"schemathesis {schemathesis.__version__} has no check named {missing}")
    return list(found.values())


def test_every_check_exists() -> None:
    assert len(_checks()) == len(CHECKS) == 6


def _run(strategy: Any, examples: int) -> None:
    # Driven through Hypothesis directly (operation.as_strategy) rather than schemathesis's pytest
    # plugin: its lazy fixture loader relies on a pytest internal (Node._nodeid) that pytest 9 lacks.
    @given(case=strategy)
    @settings(max_examples=examples, deadline=None, database=None, suppress_health_check=list(HealthCheck))
    def check(case: Any) -> None:
        case.call_and_validate(checks=_checks())

    check()


def test_every_operation_is_covered(api_schema: Any) -> None:
    found = {(r.ok().method.upper(), r.ok().path) for r in api_schema.get_all_operations()}
    assert found == set(OPERATIONS)


@pytest.mark.parametrize(("method", "path"), OPERATIONS, ids=[f"{m} {p}" for m, p in OPERATIONS])
def test_operation_conforms_to_its_schema(api_schema: Any, method: str, path: str) -> None:
    from schemathesis import GenerationMode

    operation = api_schema[path][method]
    _run(operation.as_strategy(GenerationMode.POSITIVE), 40)
    if "{" in path:  # real names and keys too: generated strings almost never name a served cache
        _run(
            operation.as_strategy(
                path_parameters={"name": "oft.zarr", **({"key": "zarr.json"} if "{key}" in path else {})}
            ),
            5,
        )
