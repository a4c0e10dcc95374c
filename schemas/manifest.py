"""The cache manifest: the single definition of what a cachekit cache says about itself.

The manifest lives in the root group's attributes under the key ``"cachekit"``. It is written twice:
once when the store is created (``status="building"``, no shard records yet) and once, last, when
every shard is committed (``status="complete"``). Everything read from disk is validated with
``extra="forbid"`` so a misspelt or foreign field is an error, not silently ignored.

See docs/format.md for the layout and one complete example, which the tests validate against these
models.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

__all__ = [
    "ArraySpec",
    "BuildConfig",
    "CodecChoice",
    "CodecSpec",
    "CodecTrial",
    "DTYPES",
    "DatasetProvenance",
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "MIN_FORMAT_VERSION",
    "Manifest",
    "Provenance",
    "ShardRecord",
    "TeacherProvenance",
]

FORMAT_NAME = "cachekit"
#: The format version this code writes. Readers accept MIN_FORMAT_VERSION..FORMAT_VERSION.
#: v2 adds the optional manifest field ``codec_choices`` (a v1 reader would refuse it as an unknown
#: field, so its writer says v2); a v1 cache is a v2 cache without it and reads unchanged.
FORMAT_VERSION = 2
MIN_FORMAT_VERSION = 1

DTYPES = (
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
    "float16", "bfloat16", "float32", "float64",
)
Dtype = Literal[
    "bool", "uint8", "int8", "uint16", "int16", "uint32", "int32", "uint64", "int64",
    "float16", "bfloat16", "float32", "float64",
]

_HEX128 = r"^[0-9a-f]{32}$"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CodecSpec(_Strict):
    """How one array's chunks are compressed (inside Zarr's sharding codec)."""

    name: Literal["none", "blosc-lz4", "blosc-zstd", "zstd", "auto"] = Field(
        "none", description="Compressor applied to each chunk after the little-endian bytes codec. 'auto' "
        "exists only in a teacher's declaration or a build's request: the build measures the candidates "
        "on the first shard and stores the one it chose (see Manifest.codec_choices); never in a manifest."
    )
    level: int = Field(0, ge=0, le=22, description="Compression level (ignored for 'none').")
    shuffle: Literal["none", "byte", "bit"] = Field(
        "none", description="Blosc shuffle filter; 'byte' helps multi-byte dtypes such as bf16."
    )


class CodecTrial(_Strict):
    """One candidate codec as ``auto`` measured it on the sample."""

    codec: CodecSpec
    ratio: float = Field(gt=0, description="Logical bytes / stored bytes of the sample's chunks.")
    decode_gb_per_s: float = Field(
        ge=0, description="Logical GB/s decoding the sample's chunks (one thread, best of 3)."
    )


class CodecChoice(_Strict):
    """What ``auto`` chose for one array, and the measurements it chose from."""

    chosen: CodecSpec = Field(description="The codec stored (equal to the array's codec).")
    ratio: float = Field(gt=0, description="Logical / stored bytes of the chosen codec on the sample.")
    sample_rows: int = Field(gt=0, description="Rows measured: the first rows of the first shard, whole chunks.")
    rule: str = Field(description="The rule applied, in words.")
    trials: list[CodecTrial] = Field(default_factory=list, description="Every candidate measured.")


class ArraySpec(_Strict):
    """One array of the cache. Every array is aligned on the row axis (axis 0)."""

    name: str = Field(description="Path inside the group, '<role>/<name>', e.g. 'teacher/hidden'.")
    dtype: Dtype = Field(description="Element type; 'bfloat16' is the registered Zarr extension name.")
    row_shape: tuple[int, ...] = Field(description="Shape of one row (the array is (rows, *row_shape)).")
    chunk_rows: int = Field(gt=0, description="Rows per chunk: the unit of decoding and random reads.")
    codec: CodecSpec = Field(default_factory=CodecSpec, description="Chunk compression.")
    description: str = Field("", description="What the array holds, in the user's words.")

    @field_validator("name")
    @classmethod
    def _name_has_role(cls, v: str) -> str:
        role, _, rest = v.partition("/")
        if role not in ("inputs", "targets", "teacher", "index") or not rest or "/" in rest:
            raise ValueError(f"array name {v!r} must be '<inputs|targets|teacher|index>/<name>'")
        return v

    @field_validator("row_shape")
    @classmethod
    def _positive_dims(cls, v: tuple[int, ...]) -> tuple[int, ...]:
        if any(d <= 0 for d in v):
            raise ValueError(f"row_shape {v} has a non-positive dimension")
        return v


class ShardRecord(_Strict):
    """A committed shard: its row range and the content fingerprint of each array over it."""

    index: int = Field(ge=0, description="Shard number; shard i holds rows [i*S, min((i+1)*S, rows)).")
    start: int = Field(ge=0, description="First row (inclusive).")
    stop: int = Field(gt=0, description="Last row (exclusive).")
    fingerprints: dict[str, str] = Field(
        description="Array name -> xxh3-128 (hex) of the shard's row digests for that array."
    )
    source_digest: str = Field(
        pattern=_HEX128, description="xxh3-128 of the digests of the raw dataset rows read for the shard."
    )

    @field_validator("fingerprints")
    @classmethod
    def _hex(cls, v: dict[str, str]) -> dict[str, str]:
        import re

        bad = [k for k, h in v.items() if not re.fullmatch(_HEX128, h)]
        if bad:
            raise ValueError(f"fingerprints of {bad} are not 32 lowercase hex digits")
        return v


class DatasetProvenance(_Strict):
    """Which dataset rows the cache was built from."""

    repo_id: str = Field(description="LeRobot repo id (for a local root, the id recorded in it).")
    root: str | None = Field(None, description="Local dataset root, when one was given.")
    revision: str | None = Field(None, description="Hub revision or the dataset's codebase version.")
    codebase_version: str = Field(description="LeRobot format version of the dataset, e.g. 'v3.0'.")
    fps: float = Field(gt=0, description="Frames per second of the dataset.")
    episodes: list[int] | None = Field(None, description="Episodes used; None means all.")
    total_frames: int = Field(ge=0, description="Rows taken from the dataset (= cache rows).")
    key_map: dict[str, str] = Field(description="Cache role -> dataset key actually used.")
    action_horizon: int = Field(gt=0, description="Length of the action chunk read per row.")
    source_digest: str = Field(
        "", description="xxh3-128 over the per-shard source digests, in shard order ('' while building)."
    )


class TeacherProvenance(_Strict):
    """Which teacher produced the targets."""

    name: str = Field(description="Teacher name or checkpoint directory.")
    family: str = Field(description="Adapter family, e.g. 'synthetic-oft', 'oft', 'cogact'.")
    weights_digest: str = Field(description="xxh3-128 of the weights (streamed), or of the synthetic seed.")
    config: dict[str, Any] = Field(description="The teacher's resolved configuration.")
    config_digest: str = Field(pattern=_HEX128, description="xxh3-128 of the canonical JSON of config.")


class BuildConfig(_Strict):
    """How the build ran; recorded so a cache says how it was made."""

    shard_rows: int = Field(gt=0, description="Rows per shard (a multiple of every chunk_rows).")
    batch_size: int = Field(gt=0, description="Teacher batch size; batches never span shards.")
    num_workers: int = Field(ge=0, description="DataLoader decode workers.")
    world_size: int = Field(1, ge=1, description="Processes that wrote shards.")
    deterministic: dict[str, Any] = Field(default_factory=dict, description="Determinism settings enforced.")


class Provenance(_Strict):
    """Everything that decides the cache's content, plus the software that produced it."""

    dataset: DatasetProvenance
    teacher: TeacherProvenance
    preprocessing: dict[str, Any] = Field(description="The teacher's prepare() configuration.")
    build: BuildConfig
    software: dict[str, str] = Field(description="Package -> version (python, torch, zarr, lerobot, ...).")
    created_at: str = Field(description="UTC time the store was created, ISO 8601.")


class Manifest(_Strict):
    """The root attribute ``"cachekit"`` of a cache."""

    format: Literal["cachekit"] = Field(description="Always 'cachekit'.")
    format_version: int = Field(description="Format version of the layout described here.")
    status: Literal["building", "complete"] = Field(description="'complete' only after every shard committed.")
    rows: int = Field(ge=0, description="Number of rows of every array.")
    shard_rows: int = Field(gt=0, description="Rows per shard.")
    arrays: list[ArraySpec] = Field(description="Content arrays, in row-digest column order.")
    provenance: Provenance
    shards: list[ShardRecord] = Field(default_factory=list, description="One record per shard (complete only).")
    array_fingerprints: dict[str, str] = Field(default_factory=dict, description="Array -> xxh3-128 hex.")
    fingerprint: str | None = Field(None, description="Cache fingerprint: xxh3-128 over the array fingerprints.")
    metadata_digests: dict[str, str] = Field(
        default_factory=dict, description="Array path -> xxh3-128 of its zarr.json bytes (complete only)."
    )
    codec_choices: dict[str, CodecChoice] = Field(
        default_factory=dict,
        description="Array -> how the build chose its codec, for arrays requested as 'auto' "
        "(format v2; absent, i.e. empty, when no array was).",
    )
    manifest_digest: str = Field("", description="xxh3-128 of this manifest's canonical JSON without this field.")

    @property
    def num_shards(self) -> int:
        """Number of shards the rows divide into (the last may be short)."""
        return -(-self.rows // self.shard_rows)

    def array(self, name: str) -> ArraySpec:
        """The spec of array ``name`` (KeyError if absent; readers raise UnknownArrayError)."""
        for spec in self.arrays:
            if spec.name == name:
                return spec
        raise KeyError(name)

    @model_validator(mode="after")
    def _consistent(self) -> Manifest:
        problems: list[str] = []
        names = [a.name for a in self.arrays]
        if len(set(names)) != len(names):
            problems.append(f"duplicate array names in {names}")
        for a in self.arrays:
            if a.codec.name == "auto":
                problems.append(f"{a.name}: codec 'auto' is a build request, a manifest names the codec chosen")
            choice = self.codec_choices.get(a.name)
            if choice is not None and choice.chosen != a.codec:
                problems.append(
                    f"{a.name}: codec_choices says {choice.chosen.name}, the array is stored with {a.codec.name}"
                )
            if self.shard_rows % a.chunk_rows:
                problems.append(f"shard_rows {self.shard_rows} is not a multiple of {a.name}.chunk_rows {a.chunk_rows}")
        if self.status == "complete":
            if len(self.shards) != self.num_shards:
                problems.append(f"complete cache lists {len(self.shards)} shards, rows need {self.num_shards}")
            for i, rec in enumerate(self.shards):
                want = (i, i * self.shard_rows, min((i + 1) * self.shard_rows, self.rows))
                if (rec.index, rec.start, rec.stop) != want:
                    problems.append(
                        f"shard record {i} covers {rec.index}:[{rec.start},{rec.stop}), expected "
                        f"{want[0]}:[{want[1]},{want[2]})"
                    )
                if set(rec.fingerprints) != set(names):
                    problems.append(
                        f"shard {i} fingerprints name {sorted(rec.fingerprints)}, arrays are {sorted(names)}"
                    )
            if set(self.array_fingerprints) != set(names):
                problems.append("array_fingerprints do not name every array")
            if self.fingerprint is None:
                problems.append("complete cache has no fingerprint")
        if set(self.codec_choices) - set(names):
            problems.append(
                f"codec_choices name arrays not in the cache: {sorted(set(self.codec_choices) - set(names))}"
            )
        if self.codec_choices and self.format_version < 2:
            problems.append(f"codec_choices needs format_version >= 2, the manifest says {self.format_version}")
        if problems:
            raise ValueError("; ".join(problems))
        return self
