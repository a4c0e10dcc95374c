"""The JSON documents of cachekit's HTTP API (``cachekit serve``): cache listings, health, errors.

The manifest endpoint answers with :class:`~cachekit.schemas.manifest.Manifest` itself; stored
objects are raw bytes. Everything else the server writes as JSON is one of these models, so the
OpenAPI schema (``/openapi.json``) and docs/server.md describe exactly what a client receives.
Models are strict (``extra="forbid"``): a client may validate what it reads with them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "API_VERSION",
    "CacheEntry",
    "CacheList",
    "CacheStatus",
    "ErrorBody",
    "ErrorCode",
    "ErrorDetail",
    "Health",
]

#: The path prefix of every versioned endpoint: ``/v1/...``.
API_VERSION = "v1"

CacheStatus = Literal["complete", "incomplete", "invalid", "unsupported"]
"""``complete``: served. ``incomplete``: its build has not finished. ``invalid``: the manifest, an
array's metadata or the row digests fail their checks. ``unsupported``: a format version this
cachekit does not read."""

ErrorCode = Literal[
    "bad_request",
    "cache_not_found",
    "cache_not_served",
    "internal_error",
    "io_error",
    "method_not_allowed",
    "not_found",
    "range_not_satisfiable",
    "unauthorized",
    "validation_error",
]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CacheEntry(_Strict):
    """One cache found under the server's root, served or not."""

    name: str = Field(description="The cache's path relative to the server root, '/'-separated (depth 1 or 2).")
    status: CacheStatus = Field(description="What the server found; only 'complete' caches are served.")
    served: bool = Field(description="True when the manifest and objects of the cache can be fetched.")
    reason: str | None = Field(None, description="Why the cache is not served (None when it is).")
    rows: int | None = Field(None, description="Rows of every array (None when the manifest is unreadable).")
    shards: int | None = Field(None, description="Number of shards (None when the manifest is unreadable).")
    fingerprint: str | None = Field(None, description="The cache fingerprint (xxh3-128 hex; None unless complete).")
    manifest_url: str | None = Field(None, description="Path of the manifest endpoint (served caches only).")
    store_url: str | None = Field(
        None, description="Path of the Zarr store root: open it with any Zarr v3 HTTP client (served caches only)."
    )


class CacheList(_Strict):
    """``GET /v1/caches``: every cache found under the root, sorted by name."""

    caches: list[CacheEntry] = Field(description="Served and unserved caches alike.")


class Health(_Strict):
    """``GET /healthz``: the process is up and has scanned its root at least once."""

    status: Literal["ok"] = Field(description="Always 'ok' when the server answers.")
    served: int = Field(ge=0, description="Caches being served, as of the last scan.")


class ErrorDetail(_Strict):
    """What went wrong, in a shape that never changes between endpoints."""

    code: ErrorCode = Field(description="Stable machine-readable error code.")
    message: str = Field(description="Human-readable explanation; never a stack trace.")
    status: int = Field(ge=400, le=599, description="The HTTP status code of the response, repeated.")


class ErrorBody(_Strict):
    """The body of every 4xx and 5xx response: ``{"error": {"code", "message", "status"}}``."""

    error: ErrorDetail
