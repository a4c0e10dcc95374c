"""``cachekit verify`` and ``cachekit diff``: is what is stored what was written, and are two caches the same.

verify recomputes every row digest from the decoded bytes of every shard of every array (in
parallel), compares them with the stored row digests and the manifest's shard fingerprints, and
recomputes the array and cache fingerprints. It reports every problem, not only the first.

diff compares two caches by content it has verified: it runs verify's scan on both sides, so a
damaged copy is never called identical because its manifest still carries the original's
fingerprints. Rows are compared by digests recomputed from the decoded bytes (independent of
codecs, chunking and shard size); for differing arrays it names the differing shards (of the first
cache), the first differing rows and the largest absolute difference. A side whose stored bytes do
not match its own manifest is reported as damaged, with verify's problems, and the two caches are
then never identical (exit 1, like any difference).
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .errors import ChecksumError
from .fingerprint import array_fingerprint, cache_fingerprint, row_digests, shard_fingerprint
from .reader import CacheReader
from .store import stray_keys

__all__ = ["DiffReport", "Problem", "VerifyReport", "diff", "verify"]


@dataclass
class Problem:
    """One thing verify found wrong."""

    array: str
    shard: int | None
    kind: str  # "checksum", "decode", "fingerprint", "metadata"
    detail: str
    rows: list[int] = field(default_factory=list)


@dataclass
class VerifyReport:
    """What verify checked and found."""

    location: str
    fingerprint: str | None
    recomputed_fingerprint: str | None
    shards: int
    arrays: int
    problems: list[Problem]
    #: Objects in the store that are no part of the cache (a journal or torn ``*.partial`` temporary
    #: left by a crash, a file put there): a warning, not a failure, since no reader or server ever
    #: returns them as content; ``cachekit build --resume`` removes a build's leftovers.
    strays: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        """True when every check held (stray objects are warnings: see ``strays``)."""
        return not self.problems and self.fingerprint == self.recomputed_fingerprint

    def to_json(self) -> dict[str, Any]:
        """JSON-able form (``--json``)."""
        return {**asdict(self), "ok": self.ok}


def _check_shard(reader: CacheReader, shard: int) -> tuple[list[Problem], dict[str, np.ndarray]]:
    problems: list[Problem] = []
    computed: dict[str, np.ndarray] = {}
    try:
        stored = reader.row_digests(shard)
    except ChecksumError as e:
        return [Problem(e.array or "checksums/rows", shard, "checksum", str(e))], computed
    start, stop = reader.shard_range(shard)
    rec = reader.manifest.shards[shard]
    for j, name in enumerate(reader.array_names):
        try:
            data = reader.decode_shard(name, shard)
        except ChecksumError as e:
            problems.append(Problem(name, shard, "decode", str(e)))
            continue
        digests = row_digests(data)
        computed[name] = digests
        bad = np.flatnonzero(digests != stored[:, j])
        if bad.size:
            problems.append(Problem(name, shard, "checksum", f"{bad.size} row(s) do not match their digests",
                                    rows=[start + int(b) for b in bad[:10]]))
        elif shard_fingerprint(digests) != rec.fingerprints[name]:
            problems.append(Problem(name, shard, "fingerprint", "shard fingerprint differs from the manifest"))
    return problems, computed


def _scan(location: str, workers: int, storage_options: dict[str, Any] | None,
          ) -> tuple[VerifyReport, dict[str, np.ndarray | None]]:
    """verify's work, plus each array's row digests recomputed from its decoded bytes (None for an
    array with a shard that could not be decoded). Also lists stray objects (``VerifyReport.strays``,
    a warning) where the store can be listed."""
    reader = CacheReader(location, storage_options=storage_options)  # manifest + metadata checks raise here
    report, digests = _verify(reader, location, workers, storage_options)
    report.strays = stray_keys(reader.objects, reader.manifest)
    return report, digests


def _verify(reader: CacheReader, location: str, workers: int, storage_options: dict[str, Any] | None,
            ) -> tuple[VerifyReport, dict[str, np.ndarray | None]]:
    problems: list[Problem] = []
    try:
        reader.check_metadata()
    except ChecksumError as e:
        problems.append(Problem(e.array or "?", None, "metadata", str(e)))
        report = VerifyReport(location, reader.fingerprint, None, reader.num_shards, len(reader.array_names), problems)
        return report, dict.fromkeys(reader.array_names)
    local = threading.local()

    def task(shard: int) -> tuple[list[Problem], dict[str, np.ndarray]]:
        if not hasattr(local, "reader"):
            local.reader = CacheReader(location, storage_options=storage_options)
        return _check_shard(local.reader, shard)

    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        results = list(pool.map(task, range(reader.num_shards)))
    per_array: dict[str, list[np.ndarray | None]] = {n: [] for n in reader.array_names}
    for probs, computed in results:
        problems += probs
        for n in per_array:
            per_array[n].append(computed.get(n))
    digests: dict[str, np.ndarray | None] = {}
    for n, parts in per_array.items():
        have = [d for d in parts if d is not None]
        digests[n] = None if len(have) < len(parts) else (np.concatenate(have) if have else np.empty(0, np.uint64))
    recomputed = None
    if not problems:
        fps = {}
        for spec in reader.manifest.arrays:
            d = digests[spec.name]
            if d is None:  # (digests are missing only for a shard that reported a problem: not reached)
                continue
            fps[spec.name] = array_fingerprint(spec.name, spec.dtype, spec.row_shape, d)
            if fps[spec.name] != reader.manifest.array_fingerprints[spec.name]:
                problems.append(Problem(spec.name, None, "fingerprint", "array fingerprint differs from the manifest"))
        recomputed = cache_fingerprint(fps)
    report = VerifyReport(
        location, reader.fingerprint, recomputed, reader.num_shards, len(reader.array_names), problems
    )
    return report, digests


def verify(location: str, *, workers: int = 2, storage_options: dict[str, Any] | None = None) -> VerifyReport:
    """Check every shard of every array of the cache at ``location``; see the module docstring.
    Also lists stray objects (``VerifyReport.strays``, a warning) where the store can be listed."""
    return _scan(location, workers, storage_options)[0]


@dataclass
class ArrayDiff:
    """How one array differs between two caches."""

    array: str
    identical: bool
    detail: str = ""
    differing_rows: int = 0
    differing_shards: list[int] = field(default_factory=list)
    first_rows: list[int] = field(default_factory=list)
    max_abs_diff: float | int | None = None


@dataclass
class DiffReport:
    """Result of :func:`diff`."""

    a: str
    b: str
    fingerprint_a: str | None
    fingerprint_b: str | None
    arrays: list[ArrayDiff]
    #: verify's problems with each side's stored bytes (empty: that side is intact).
    damaged_a: list[Problem] = field(default_factory=list)
    damaged_b: list[Problem] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        """True when both caches are intact and hold the same content."""
        return (not self.damaged_a and not self.damaged_b and self.fingerprint_a == self.fingerprint_b
                and all(d.identical for d in self.arrays))

    def to_json(self) -> dict[str, Any]:
        """JSON-able form (``--json``)."""
        return {**asdict(self), "identical": self.identical}


def _max_abs_diff(a: np.ndarray, b: np.ndarray) -> float | int:
    """Largest |a - b|: exact for integers of any width (Python ints), float64 for floats and bf16."""
    if a.dtype.kind in "iub":
        flat_a, flat_b = a.reshape(-1), b.reshape(-1)
        bad = np.flatnonzero(flat_a != flat_b)
        return max((abs(int(flat_a[i]) - int(flat_b[i])) for i in bad), default=0)
    return float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))


def _side(location: str, workers: int, storage_options: dict[str, Any] | None,
          ) -> tuple[CacheReader | None, list[Problem], dict[str, np.ndarray | None]]:
    """One side of a diff: its reader (None when its manifest itself is damaged), verify's problems, its digests."""
    try:
        report, digests = _scan(location, workers, storage_options)
    except ChecksumError as e:  # the manifest no longer matches its own digest: nothing in it can be trusted
        return None, [Problem(e.array or "zarr.json", e.shard, "manifest", str(e))], {}
    return CacheReader(location, storage_options=storage_options), report.problems, digests


def diff(a: str, b: str, *, max_rows: int = 4096, workers: int = 2,
         storage_options: dict[str, Any] | None = None) -> DiffReport:
    """Compare the verified content of caches ``a`` and ``b`` (see the module docstring).

    The max |difference| is taken over at most ``max_rows`` differing rows. ``workers`` threads verify each
    side. A cache that cannot be opened at all (no manifest, unreadable) raises, as for verify.
    """
    ra, problems_a, digests_a = _side(a, workers, storage_options)
    rb, problems_b, digests_b = _side(b, workers, storage_options)
    if ra is None or rb is None:
        return DiffReport(
            a, b, ra.fingerprint if ra else None, rb.fingerprint if rb else None, [], problems_a, problems_b
        )
    out: list[ArrayDiff] = []
    for name in sorted(set(ra.array_names) | set(rb.array_names)):
        if name not in ra.specs or name not in rb.specs:
            out.append(ArrayDiff(name, False, f"only in {'the first' if name in ra.specs else 'the second'} cache"))
            continue
        sa, sb = ra.specs[name], rb.specs[name]
        if (sa.dtype, sa.row_shape, ra.rows) != (sb.dtype, sb.row_shape, rb.rows):
            out.append(
                ArrayDiff(name, False, f"{ra.rows}x{sa.row_shape} {sa.dtype} vs {rb.rows}x{sb.row_shape} {sb.dtype}")
            )
            continue
        da, db = digests_a.get(name), digests_b.get(name)
        if da is None or db is None:
            sides = " and ".join(w for w, d in (("the first", da), ("the second", db)) if d is None)
            out.append(ArrayDiff(name, False, f"cannot be compared: undecodable in {sides} cache"))
            continue
        rows = np.flatnonzero(da != db)
        if not rows.size:
            out.append(ArrayDiff(name, True))
            continue
        sample = rows[:max_rows]
        try:
            mad = _max_abs_diff(ra.read_indices(sample, [name])[name], rb.read_indices(sample, [name])[name])
        except ChecksumError:  # the differing rows are the damaged ones: their values cannot be read verified
            mad = None
        shards = sorted({int(r) // ra.manifest.shard_rows for r in rows})
        out.append(ArrayDiff(name, False, "content differs", int(rows.size), shards, [int(r) for r in rows[:10]], mad))
    return DiffReport(a, b, ra.fingerprint, rb.fingerprint, out, problems_a, problems_b)
