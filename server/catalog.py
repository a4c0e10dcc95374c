"""Which caches live under the server's root, and which of them may be served.

A cache is a directory at depth 1 or 2 under the root (or the root itself) holding a ``zarr.json``
whose root attributes carry a cachekit manifest; its name is its path relative to the root with '/'
(the root itself is named after its directory). Directories are never entered through symbolic
links, hidden directories ('.'-prefixed) are skipped, a cache is never searched for caches inside
it, and a name must consist of URL-unreserved characters and contain no segment ``objects`` or
``manifest`` (see :mod:`cachekit.server.paths`); anything else is logged and skipped.

Each cache found is checked once per change of its ``zarr.json`` (inode, size, mtime):

* the manifest is parsed and its self-digest checked (:func:`cachekit.manifest.parse_manifest`);
* :class:`~cachekit.reader.CacheReader` refuses it unless it is complete;
* every metadata document (``zarr.json`` of arrays and groups) must match the manifest's
  ``metadata_digests`` (these are the bytes a Zarr client reads to decode what it fetches), and the stored row digests
  of every shard must match the manifest's shard fingerprints (``CacheReader.row_digests``).

Shard objects themselves are not re-read at scan time (that is ``cachekit verify``); a client that
reads through cachekit's reader checks every row against its digest anyway.
"""

from __future__ import annotations

import logging
import os
import stat
import time
from dataclasses import dataclass, field

import xxhash

from ..errors import (
    CacheNotFoundError,
    ChecksumError,
    FormatVersionError,
    IncompleteCacheError,
    ManifestError,
)
from ..reader import CacheReader
from ..schemas import CacheEntry, CacheStatus, Manifest
from .paths import valid_name_segment

__all__ = ["Catalog", "ServedCache", "discover", "inspect_cache"]

log = logging.getLogger("cachekit.server")


@dataclass(frozen=True)
class ServedCache:
    """One cache as the server sees it."""

    name: str
    path: str  # real path of the cache directory
    status: CacheStatus
    reason: str | None = None
    manifest: Manifest | None = None
    stamp: tuple[int, int, int] = (0, 0, 0)  # (inode, size, mtime_ns) of its zarr.json when checked

    @property
    def served(self) -> bool:
        """Only complete, checked caches are served."""
        return self.status == "complete" and self.manifest is not None

    def entry(self, prefix: str) -> CacheEntry:
        """The API's description of this cache (``prefix``: the caches endpoint, e.g. ``/v1/caches``)."""
        m = self.manifest
        return CacheEntry(
            name=self.name,
            status=self.status,
            served=self.served,
            reason=self.reason,
            rows=m.rows if m else None,
            shards=m.num_shards if m else None,
            fingerprint=m.fingerprint if m and self.served else None,
            manifest_url=f"{prefix}/{self.name}/manifest" if self.served else None,
            store_url=f"{prefix}/{self.name}/objects/" if self.served else None,
        )


def _stamp(path: str) -> tuple[int, int, int] | None:
    """Identity of ``path/zarr.json`` when it is a regular file (not a link), else None."""
    try:
        st = os.lstat(os.path.join(path, "zarr.json"))
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode):
        return None
    return st.st_ino, st.st_size, st.st_mtime_ns


def _subdirs(path: str) -> list[str]:
    try:
        with os.scandir(path) as it:
            return sorted(e.name for e in it if not e.name.startswith(".") and e.is_dir(follow_symlinks=False))
    except OSError as e:
        log.warning("cannot list %s: %s", path, e.strerror or e)
        return []


def discover(root: str) -> dict[str, str]:
    """``{name: real path}`` of every directory under ``root`` that looks like a Zarr store (depth <= 2)."""
    root = os.path.realpath(root)
    if _stamp(root) is not None:
        name = os.path.basename(root)
        return {name: root} if valid_name_segment(name) else {}
    found: dict[str, str] = {}
    for top in _subdirs(root):
        top_path = os.path.join(root, top)
        if _stamp(top_path) is not None:
            found[top] = top_path
            continue
        if os.path.lexists(os.path.join(top_path, "zarr.json")):
            continue  # a zarr.json that is a link or not a file: neither a cache nor a folder of caches
        for sub in _subdirs(top_path):
            sub_path = os.path.join(top_path, sub)
            if _stamp(sub_path) is not None:
                found[f"{top}/{sub}"] = sub_path
    out: dict[str, str] = {}
    for name, path in found.items():
        if all(valid_name_segment(s) for s in name.split("/")):
            out[name] = path
        else:
            log.warning(
                "not serving %r: a cache name may use only A-Z a-z 0-9 - . _ ~ and no segment 'objects' or 'manifest'",
                name,
            )
    return out


def inspect_cache(name: str, path: str) -> ServedCache | None:
    """Check one candidate; None when it is a Zarr store but not a cachekit cache."""
    stamp = _stamp(path) or (0, 0, 0)

    def clean(e: BaseException) -> str:  # never show the server's own paths to clients
        return str(e).replace(path, name)

    try:
        reader = CacheReader(path, allow_incomplete=True)
    except CacheNotFoundError:
        return None
    except FormatVersionError as e:
        return ServedCache(name, path, "unsupported", clean(e), stamp=stamp)
    except (ManifestError, ChecksumError) as e:
        return ServedCache(name, path, "invalid", clean(e), stamp=stamp)
    except (OSError, ValueError) as e:
        return ServedCache(name, path, "invalid", f"cannot be read: {type(e).__name__}: {clean(e)}", stamp=stamp)
    manifest = reader.manifest
    try:
        CacheReader(path)  # its completeness check and message ("k of n shards committed")
    except IncompleteCacheError as e:
        return ServedCache(name, path, "incomplete", clean(e), manifest, stamp)
    except (ManifestError, ChecksumError, OSError, ValueError) as e:
        return ServedCache(name, path, "invalid", clean(e), manifest, stamp)
    try:
        for (
            key,
            want,
        ) in manifest.metadata_digests.items():  # also checked by row_digests, but a cache may have no shard
            raw = reader.objects.get(key)
            got = xxhash.xxh3_128_hexdigest(raw) if raw is not None else None
            if got != want:
                raise ChecksumError(f"metadata {key} does not match the manifest", array=key.removesuffix("/zarr.json"),
                                    expected=want, actual=got)
        for shard in range(reader.num_shards):
            reader.row_digests(shard)
    except (ChecksumError, ManifestError) as e:
        return ServedCache(name, path, "invalid", clean(e), manifest, stamp)
    except (OSError, ValueError, KeyError) as e:
        # zarr raises ValueError/KeyError on damaged metadata; one bad cache must not hide the others
        return ServedCache(name, path, "invalid", f"cannot be read: {type(e).__name__}: {clean(e)}", manifest, stamp)
    return ServedCache(name, path, "complete", None, manifest, stamp)


@dataclass
class Catalog:
    """The caches under ``root``; :meth:`scan` refreshes it (blocking: run it off the event loop).

    Re-checks only caches whose ``zarr.json`` changed since the last scan, so a rescan of an
    unchanged root costs a directory listing and one ``lstat`` per cache.
    """

    root: str
    caches: dict[str, ServedCache] = field(default_factory=dict)
    scanned_at: float = float("-inf")

    def __post_init__(self) -> None:
        self.root = os.path.realpath(self.root)

    def scan(self) -> dict[str, ServedCache]:
        """Rescan the root; returns (and keeps) the new ``{name: ServedCache}``."""
        new: dict[str, ServedCache] = {}
        for name, path in discover(self.root).items():
            old = self.caches.get(name)
            stamp = _stamp(path)
            if old is not None and old.path == path and stamp == old.stamp:
                new[name] = old
                continue
            checked = inspect_cache(name, path)
            if checked is not None:
                if checked.served != (old.served if old else False) or old is None:
                    log.info("cache %s: %s%s", name, checked.status, f" ({checked.reason})" if checked.reason else "")
                new[name] = checked
        self.caches = new
        self.scanned_at = time.monotonic()
        return new

    def stale(self, max_age: float) -> bool:
        """True when the last scan is older than ``max_age`` seconds."""
        return time.monotonic() - self.scanned_at > max_age
