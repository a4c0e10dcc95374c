"""``cachekit verify --recompute``: is this the cache this teacher produces on these inputs?

Reruns the teacher on sampled shards, from the cached ``inputs/*`` (not from the dataset), in
exactly the batches the build used (cut from each shard's start, ``build.batch_size`` rows), and
compares every ``teacher/*`` array with what is stored: bitwise by default, or within a tolerance
in units in the last place (ulps) of the stored dtype, reporting max |Δ| in ulps and the fraction
of differing elements either way. A teacher whose weights or config digest differ from the
manifest is refused unless ``force`` (it would "prove" nothing about this cache).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .determinism import deterministic
from .dtypes import numpy_dtype, to_numpy
from .errors import TeacherError
from .reader import CacheReader
from .teachers import load_teacher

__all__ = ["RecomputeReport", "recompute", "ulps"]


def _ordered(bits: np.ndarray) -> np.ndarray:
    """Map IEEE bit patterns (as signed ints) to integers ordered like the floats they encode."""
    b = bits.astype(np.int64)
    width = bits.dtype.itemsize * 8
    return np.where(b < 0, -(1 << (width - 1)) - b, b)


def ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Elementwise distance in units in the last place between two float arrays of one dtype."""
    if a.dtype != b.dtype:
        raise ValueError(f"dtypes differ: {a.dtype} vs {b.dtype}")
    if a.dtype.kind not in "fV" and a.dtype != numpy_dtype("bfloat16"):
        return np.abs(a.astype(np.int64) - b.astype(np.int64))
    view = {2: np.int16, 4: np.int32, 8: np.int64}[a.dtype.itemsize]
    return np.abs(_ordered(np.ascontiguousarray(a).view(view)) - _ordered(np.ascontiguousarray(b).view(view)))


@dataclass
class ArrayResult:
    """Comparison of one teacher array over the recomputed shards."""

    array: str
    elements: int
    differing: int
    max_ulps: int
    max_abs_diff: float

    @property
    def fraction_differing(self) -> float:
        """Share of elements that are not bitwise equal."""
        return self.differing / self.elements if self.elements else 0.0


@dataclass
class RecomputeReport:
    """Result of :func:`recompute`."""

    location: str
    teacher: str
    shards: list[int]
    tolerance_ulps: int
    arrays: list[ArrayResult] = field(default_factory=list)
    forced: bool = False

    @property
    def ok(self) -> bool:
        """True when every element is within the tolerance (bitwise equal for tolerance 0)."""
        return all(a.max_ulps <= self.tolerance_ulps for a in self.arrays)

    def to_json(self) -> dict[str, Any]:
        """JSON-able form."""
        d = asdict(self)
        for a, obj in zip(d["arrays"], self.arrays, strict=True):
            a["fraction_differing"] = obj.fraction_differing
        return {**d, "ok": self.ok}


def _pick_shards(num_shards: int, count: int | None, seed: int) -> list[int]:
    if count is None or count >= num_shards:
        return list(range(num_shards))
    if count <= 0:
        raise TeacherError(f"--shards takes a positive number of shards or 'all', got {count}")
    rng = np.random.default_rng(seed)
    return sorted(int(s) for s in rng.choice(num_shards, size=count, replace=False))


def recompute(location: str, teacher: str, *, shards: int | None = None, seed: int = 0, tolerance_ulps: int = 0,
              force: bool = False, teacher_options: dict[str, Any] | None = None,
              storage_options: dict[str, Any] | None = None) -> RecomputeReport:
    """Rerun ``teacher`` on ``shards`` sampled shards (None: all) of the cache and compare its outputs.

    ``teacher_options`` go to :func:`~cachekit.teachers.load_teacher` (``tokenizer``, ``ema``, ``unnorm_key``);
    ``storage_options`` to the cache's store (fsspec's for ``s3://``, cachekit's for ``http(s)://``)."""
    reader = CacheReader(location, storage_options=storage_options)
    model = load_teacher(teacher, **(teacher_options or {}))
    mine, theirs = model.provenance(), reader.manifest.provenance.teacher
    mismatch = [k for k in ("family", "weights_digest", "config_digest") if getattr(mine, k) != getattr(theirs, k)]
    if mismatch and not force:
        raise TeacherError(
            f"teacher {teacher} is not the teacher of {location}: its {', '.join(mismatch)} differ "
            f"(cache: {theirs.name}, weights {theirs.weights_digest[:16]}); pass --force to compare anyway"
        )
    with deterministic():  # the build's settings for this comparison only: the caller's come back after it
        targets = [n for n in reader.array_names if n.startswith("teacher/")]
        inputs = [n for n in reader.array_names if n.startswith("inputs/")]
        batch_size = reader.manifest.provenance.build.batch_size
        picked = _pick_shards(reader.num_shards, shards, seed)
        acc = {n: ArrayResult(n, 0, 0, 0, 0.0) for n in targets}
        for s in picked:
            start, stop = reader.shard_range(s)
            cached_in = reader.read_shard(s, inputs, torch=True)  # tensors the teacher may write (remote: copies)
            cached_out = reader.read_shard(s, targets)
            for b in range(0, stop - start, batch_size):
                sl = slice(b, min(b + batch_size, stop - start))
                out = model.forward({k: v[sl] for k, v in cached_in.items()})
                for n in targets:
                    got, want = to_numpy(out[n]), cached_out[n][sl]
                    if got.shape != want.shape or got.dtype != want.dtype:
                        raise TeacherError(
                            f"teacher {teacher} returns {n} as {got.shape} {got.dtype}, the cache holds {want.shape} "
                            f"{want.dtype}"
                        )
                    d = ulps(got, want)
                    r = acc[n]
                    r.elements += d.size
                    r.differing += int(np.count_nonzero(d))
                    r.max_ulps = max(r.max_ulps, int(d.max(initial=0)))
                    r.max_abs_diff = max(
                        r.max_abs_diff,
                        float(np.max(np.abs(got.astype(np.float64) - want.astype(np.float64)), initial=0.0)),
                    )
    return RecomputeReport(location, teacher, picked, tolerance_ulps, list(acc.values()), forced=bool(mismatch))
