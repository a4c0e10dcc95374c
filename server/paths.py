"""Object keys from URLs, and opening them without ever leaving the cache directory.

Two steps, both strict:

1. :func:`split_target` and :func:`key_segments` work on the **raw** request path (still
   percent-encoded, as the client sent it), decoding each segment exactly once. A segment that is
   empty, starts with '.', or whose decoded form holds '/', '\\', NUL, '%' (double encoding) or a
   control character is refused. Zarr keys (``zarr.json``, ``teacher/hidden/c/3/0``) never need any
   of those, so nothing legitimate is lost, and ``..`` in any spelling never reaches the file system.
2. :func:`open_beneath` opens the file relative to the cache directory one component at a time
   (``openat`` with ``O_NOFOLLOW``), so no symbolic link is ever followed by the kernel. A link met
   on the way is read (the link itself lies inside the cache) and its target resolved *lexically*:
   a target outside the cache directory is refused before anything outside is looked at.

Keys that name no part of a cache are refused as well, whatever is on disk: the build's journal
(``_journal/...``, removed once the cache is sealed; one left by a crash is not content) and the
temporary files of atomic writes (``*.<32 hex>.partial``: a torn object, never a stored one).

A refusal is :class:`ObjectNotFound` (the server answers 404: for the client the object does not
exist); a genuine I/O failure is an ``OSError`` (the server answers 5xx, never 404).
"""

from __future__ import annotations

import errno
import os
import stat
from dataclasses import dataclass
from urllib.parse import unquote

from ..store import JOURNAL_PREFIX, is_temporary

__all__ = [
    "MAX_KEY_LENGTH",
    "ObjectNotFound",
    "OpenObject",
    "key_segments",
    "open_beneath",
    "split_target",
    "valid_name_segment",
]

MAX_KEY_LENGTH = 1024
MAX_SEGMENTS = 32
MAX_LINK_HOPS = 40  # Linux's own limit on symlinks followed in one lookup
_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
# O_NONBLOCK: opening a FIFO someone swapped in must not hang a thread; regular files ignore it.
_FILE_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK
#: Characters a cache name may use: RFC 3986 "unreserved", so a name never needs percent-encoding.
NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-._~")
#: Path segments that separate a cache name from what follows in a URL; no cache name uses them.
RESERVED_SEGMENTS = frozenset({"objects", "manifest"})


class ObjectNotFound(Exception):
    """The key names no object inside the cache (or names one the server refuses to expose)."""


def _decode_segment(raw: str) -> str | None:
    """``raw`` percent-decoded once, or None when the result is not an acceptable path segment."""
    try:
        seg = unquote(raw, errors="strict")
    except UnicodeDecodeError:
        return None
    if not seg or seg[0] == "." or any(c in "/\\%" or not c.isprintable() for c in seg):
        return None
    return seg


def valid_name_segment(seg: str) -> bool:
    """True for a directory name that may be part of a cache name."""
    return bool(seg) and seg[0] != "." and seg not in RESERVED_SEGMENTS and set(seg) <= NAME_CHARS


def split_target(raw_rest: str) -> tuple[str, str, str] | None:
    """Split the raw path after ``/v1/caches/`` into ``(name, kind, raw_key)``.

    ``kind`` is ``"objects"`` or ``"manifest"``; the name is the 1 or 2 segments before the first
    segment that is one of those words (no cache name contains them, so the split is unique even
    when a key itself holds ``objects``). None when the path has no such shape.
    """
    segs = raw_rest.split("/")
    for i in (1, 2):
        if len(segs) <= i:
            return None
        word = _decode_segment(segs[i])
        if word in RESERVED_SEGMENTS:
            names = [_decode_segment(s) for s in segs[:i]]
            if any(n is None or not valid_name_segment(n) for n in names):
                return None
            if word == "manifest":
                return ("/".join(names), word, "") if len(segs) == i + 1 else None  # type: ignore[arg-type]
            return "/".join(names), word, "/".join(segs[i + 1:])  # type: ignore[arg-type]
    return None


def key_segments(raw_key: str) -> list[str] | None:
    """The decoded segments of an object key taken from the raw URL, or None if any is refused."""
    if not raw_key or len(raw_key) > 3 * MAX_KEY_LENGTH:
        return None
    raw = raw_key.split("/")
    if len(raw) > MAX_SEGMENTS:
        return None
    out: list[str] = []
    for r in raw:
        seg = _decode_segment(r)
        if seg is None:
            return None
        out.append(seg)
    if sum(len(s) + 1 for s in out) > MAX_KEY_LENGTH:
        return None
    if out[0] == JOURNAL_PREFIX.rstrip("/") or is_temporary(out[-1]):
        return None  # a build's journal or a torn temporary file: never content (module docstring)
    return out


@dataclass
class OpenObject:
    """A regular file opened for reading: its descriptor and identity. The caller closes ``fd``."""

    fd: int
    size: int
    inode: int
    mtime_ns: int

    def close(self) -> None:
        """Close the descriptor (idempotent)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


def open_beneath(base: str, segments: list[str]) -> OpenObject:
    """Open ``base/segments...`` for reading, following links only while they stay inside ``base``.

    ``base`` must be a real (symlink-free) absolute directory path. Raises :class:`ObjectNotFound`
    when the path does not lead to a regular file inside ``base``; ``OSError`` on I/O failure.
    """
    pending = list(segments)
    stack: list[int] = []  # descriptors of the directories walked into, base first
    hops = 0
    try:
        stack.append(os.open(base, _DIR_FLAGS))
        while pending:
            seg = pending.pop(0)
            if seg in ("", "."):  # only from link targets: the request's segments were checked
                continue
            if seg == "..":
                if len(stack) == 1:
                    raise ObjectNotFound("link target leaves the cache")
                os.close(stack.pop())
                continue
            try:
                st = os.stat(seg, dir_fd=stack[-1], follow_symlinks=False)
            except (FileNotFoundError, NotADirectoryError):
                raise ObjectNotFound("no such object") from None
            if stat.S_ISLNK(st.st_mode):
                hops += 1
                if hops > MAX_LINK_HOPS:
                    raise ObjectNotFound("too many levels of symbolic links")
                target = os.readlink(seg, dir_fd=stack[-1])
                if os.path.isabs(target):
                    norm = os.path.normpath(target)
                    if not norm.startswith(base.rstrip("/") + "/"):
                        raise ObjectNotFound("link target outside the cache")
                    while len(stack) > 1:
                        os.close(stack.pop())
                    target = norm[len(base.rstrip("/")) + 1:]
                pending[:0] = target.split("/")
                continue
            if (len(stack) == 1 and seg == JOURNAL_PREFIX.rstrip("/")) or (not pending and is_temporary(seg)):
                raise ObjectNotFound("not part of the cache")  # also when a link inside the cache leads here
            if pending:
                if not stat.S_ISDIR(st.st_mode):
                    raise ObjectNotFound("no such object")
                stack.append(_open_or_missing(seg, _DIR_FLAGS, stack[-1]))
                continue
            if not stat.S_ISREG(st.st_mode):
                raise ObjectNotFound("not a stored object")
            fd = _open_or_missing(seg, _FILE_FLAGS, stack[-1])
            fst = os.fstat(fd)
            if not stat.S_ISREG(fst.st_mode):  # swapped between the stat and the open
                os.close(fd)
                raise ObjectNotFound("not a stored object")
            return OpenObject(fd=fd, size=fst.st_size, inode=fst.st_ino, mtime_ns=fst.st_mtime_ns)
        raise ObjectNotFound("the key names a directory")
    finally:
        for d in stack:
            os.close(d)


def _open_or_missing(seg: str, flags: int, dir_fd: int) -> int:
    try:
        return os.open(seg, flags, dir_fd=dir_fd)
    except OSError as e:
        # ELOOP: it became a symlink after our stat (O_NOFOLLOW refused it); ENOENT/ENOTDIR: it went away.
        if e.errno in (errno.ELOOP, errno.ENOENT, errno.ENOTDIR, errno.ENXIO):
            raise ObjectNotFound("no such object") from None
        raise
