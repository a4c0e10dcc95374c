"""What ``cachekit info`` and ``cachekit plan`` report: pydantic models, so ``--json`` is their dump.

:func:`cachekit.info.cache_info` returns :class:`CacheInfo` and :func:`cachekit.plan.plan` returns
:class:`BuildPlan`; the CLI prints ``model_dump_json()`` for ``--json`` and the human form
(``format_info`` / ``format_plan``) otherwise. Like the manifest they are strict: a script may
validate what it reads with them.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .manifest import CodecSpec, Provenance

__all__ = ["ArrayInfo", "ArrayPlan", "BuildPlan", "CacheInfo"]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ArrayInfo(_Strict):
    """One array of a cache as ``cachekit info`` describes it."""

    name: str = Field(description="Path inside the group, e.g. 'teacher/hidden'.")
    dtype: str = Field(description="Element type (the manifest's name, e.g. 'bfloat16').")
    shape: list[int] = Field(description="Full shape: rows, then the row shape.")
    chunk_rows: int = Field(description="Rows per chunk (the unit of random reads).")
    codec: CodecSpec = Field(description="The chunk compressor.")
    logical_bytes: int = Field(ge=0, description="Bytes of the decoded array.")
    stored_bytes: int | None = Field(description="Bytes in storage (None until the cache is complete).")
    ratio: float | None = Field(description="logical / stored, rounded to 3 decimals (None when unknown).")
    description: str = Field(description="What the array holds (from the manifest).")


class CacheInfo(_Strict):
    """``cachekit info``: what a cache holds, how it is stored, where it came from."""

    location: str = Field(description="The cache's path or URL, as given.")
    status: Literal["building", "complete"] = Field(description="'complete' once every shard is committed.")
    format_version: int = Field(description="Format version of the cache.")
    rows: int = Field(ge=0, description="Rows of every array.")
    shard_rows: int = Field(gt=0, description="Rows per shard.")
    shards: int = Field(ge=0, description="Number of shards.")
    fingerprint: str | None = Field(description="The cache fingerprint (None until sealed).")
    arrays: list[ArrayInfo] = Field(description="Every array, in the manifest's order.")
    provenance: Provenance = Field(description="The manifest's provenance: dataset, teacher, build, software.")


class ArrayPlan(_Strict):
    """One array of a planned cache."""

    name: str = Field(description="Path inside the group.")
    dtype: str = Field(description="Element type.")
    row_shape: list[int] = Field(description="Shape of one row.")
    bytes_per_row: int = Field(ge=0, description="Decoded bytes of one row (exact).")
    logical_bytes: int = Field(ge=0, description="bytes_per_row x rows (exact).")
    codec: str = Field(description="Name of the chunk compressor.")
    ratio: float | None = Field(
        description="Measured compression ratio on the sample (1.0 for 'none'; None: no sample)."
    )
    estimated_stored_bytes: float | None = Field(description="logical_bytes / ratio (None: no sample to measure on).")


class BuildPlan(_Strict):
    """``cachekit plan``: sizes per array (exact), stored size and build time (measured on a sample)."""

    teacher: str = Field(description="The teacher, as given.")
    dataset: str | None = Field(description="The dataset, as given (None: planned for --rows alone).")
    rows: int = Field(ge=0, description="Rows planned for.")
    shard_rows: int = Field(gt=0, description="Rows per shard.")
    shards: int = Field(ge=0, description="Number of shards.")
    arrays: list[ArrayPlan] = Field(description="Every array the build writes, index arrays included.")
    measured: bool = Field(description="True when a dataset sample was decoded and run (the fields below are set).")
    sample_rows: int | None = Field(None, description="Rows of the sample.")
    prepare_rows_per_s: float | None = Field(None, description="Decode + prepare rate of one worker.")
    forward_rows_per_s: float | None = Field(None, description="Teacher forward rate.")
    estimated_rows_per_s: float | None = Field(None, description="The slower of forward and prepare x workers.")
    estimated_build_s: float | None = Field(None, description="rows / estimated_rows_per_s.")
    bottleneck: Literal["teacher forward", "decode + prepare"] | None = Field(
        None, description="The stage that bounds the rate."
    )
    logical_bytes: int = Field(ge=0, description="Decoded bytes of every array (exact).")
    estimated_stored_bytes: float = Field(
        ge=0, description="Stored bytes; arrays without a measured ratio count as logical."
    )
