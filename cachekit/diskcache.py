"""The remote client's disk cache: whole shard objects of remote caches on local disk, bounded in size.

One directory may be shared by every process of a node (several trainers, DataLoader workers):
files are written under a temporary name and renamed, checked against their trailer digest once per
process, and evicted least recently used first, never while a reader maps them. Used by
:class:`cachekit.remote.RemoteStore` (``cache_dir`` / ``CACHEKIT_CACHE_DIR``); docs/server.md.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import mmap
import os
import threading
import time
from pathlib import Path
from urllib.parse import quote

import numpy as np
import xxhash

__all__ = ["DiskCache"]

log = logging.getLogger("cachekit.remote")
_MAGIC, _TRAILER = b"ckdisk01", 24  # file trailer: 16 digest bytes, then the magic


class DiskCache:
    """Whole shard objects on local disk, shared by every process naming the same directory (docs/server.md).

    ``ROOT/<fingerprint>-<manifest digest[:16]>/<key, %-encoded>``: the object, then its xxh3-128 and a
    magic; written to a temporary name, then renamed; checked once per process. After each write the
    least recently used files (mtime) go until ``limit`` bytes are left, except files a reader maps
    (a shared ``flock`` while mapped; eviction skips what it cannot lock exclusively).
    """

    def __init__(self, root: Path, limit: int):
        self.root, self.limit = Path(root), limit
        self._verified: set[tuple[str, int]] = set()

    def path(self, namespace: str, key: str) -> Path:
        return self.root / namespace / quote(key, safe="")

    def open(self, namespace: str, key: str) -> np.ndarray | None:
        """The cached object, memory-mapped and pinned while any view of it lives; None if absent or bad."""
        path = self.path(namespace, key)
        try:
            fd = os.open(path, os.O_RDONLY)
        except OSError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH)
            st = os.fstat(fd)
            # mmap keeps its own duplicate of fd, and with it the shared lock, until it is unmapped
            mm = mmap.mmap(fd, 0, access=mmap.ACCESS_COPY) if st.st_size >= _TRAILER else None
        except OSError as e:
            log.warning("disk cache: cannot map %s (%s)", path, e)
            return None
        finally:
            os.close(fd)
        data = np.frombuffer(mm, np.uint8) if mm is not None else np.empty(0, np.uint8)
        ident, trailer = (str(path), st.st_ino), data[-_TRAILER:].tobytes()
        if len(trailer) != _TRAILER or trailer[16:] != _MAGIC or (
                ident not in self._verified and xxhash.xxh3_128_digest(data[:-_TRAILER]) != trailer[:16]):
            log.warning("disk cache: %s fails its digest; fetching it again", path)
            self._unlink(path, st.st_ino)
            return None
        self._verified.add(ident)
        with contextlib.suppress(OSError):  # (evicted meanwhile: this mapping stays valid)
            os.utime(path)  # last use, for the LRU order
        return data[:-_TRAILER]

    def _unlink(self, path: Path, ino: int | None = None) -> None:
        with contextlib.suppress(OSError):
            if ino is None or os.stat(path).st_ino == ino:
                os.unlink(path)

    def put(self, namespace: str, key: str, body: np.ndarray, digest: str) -> None:
        """Store ``body`` (best effort: a full or failing disk only logs a warning)."""
        path = self.path(namespace, key)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                f.write(memoryview(body))
                f.write(bytes.fromhex(digest) + _MAGIC)
            os.replace(tmp, path)
            self._verified.add((str(path), os.stat(path).st_ino))
        except OSError as e:
            log.warning("disk cache: cannot write %s (%s)", path, e)
            self._unlink(tmp)
            return
        self.evict()

    def evict(self) -> int:
        """Remove least recently used, unpinned files until the directory fits its limit; bytes left."""
        files, now = [], time.time()
        for ns in (d for d in os.scandir(self.root) if d.is_dir(follow_symlinks=False)):
            for f in os.scandir(ns.path):
                with contextlib.suppress(OSError):
                    st = f.stat(follow_symlinks=False)
                    if not f.name.startswith("."):
                        files.append((st.st_mtime, st.st_size, f.path))
                    elif now - st.st_mtime > 3600:  # a temporary file its writer left behind
                        os.unlink(f.path)
        total = sum(size for _, size, _ in files)
        for _, size, p in sorted(files):
            if total <= self.limit:
                break
            with contextlib.suppress(OSError):  # pinned (a reader maps it: no exclusive lock), or gone already
                fd = os.open(p, os.O_RDONLY)
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    os.unlink(p)
                    total -= size
                finally:
                    os.close(fd)
        return total
