"""Every error cachekit raises on purpose, in one hierarchy.

Each error also inherits the built-in a caller would naturally catch (``FileNotFoundError`` for a
missing cache, ``ValueError`` for bad input), so generic handlers keep working. The CLI turns any
``CachekitError`` into one readable line and an exit code: ``exit_code`` says which. The codes
(``EXIT_*`` below; sysexits.h's values for the I/O and internal failures, so scripts and
supervisors that know those read them right):

====  =========================================================================================
0     success
1     a check ran and found a difference (``verify``, ``diff``, ``verify --recompute``)
2     unusable input or usage: bad flags, a dataset or cache that cannot be used as given
70    internal error: an uncaught exception, a bug in cachekit (rerun with ``--debug``)
74    I/O failure: disk full, permission denied, the network or a remote server failing
130   interrupted (Ctrl-C)
141   the reader of the output went away (``cachekit info X | head``): quiet, as for SIGPIPE
====  =========================================================================================
"""

from __future__ import annotations

__all__ = [
    "EXIT_DIFFERENT",
    "EXIT_INTERNAL",
    "EXIT_INTERRUPTED",
    "EXIT_IO",
    "EXIT_OK",
    "EXIT_PIPE",
    "EXIT_USAGE",
    "BackwardCompatibilityError",
    "CacheExistsError",
    "CacheNotFoundError",
    "CachekitError",
    "ChecksumError",
    "CompatibilityError",
    "ConfigError",
    "DatasetError",
    "ForwardCompatibilityError",
    "FormatVersionError",
    "IncompleteCacheError",
    "ManifestError",
    "RemoteError",
    "ResumeMismatchError",
    "ShapeError",
    "StorageError",
    "TeacherError",
    "UnknownArrayError",
]


EXIT_OK = 0
EXIT_DIFFERENT = 1
EXIT_USAGE = 2
EXIT_INTERNAL = 70  # sysexits EX_SOFTWARE
EXIT_IO = 74  # sysexits EX_IOERR
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it
EXIT_PIPE = 141  # 128 + SIGPIPE, as a shell reports a process killed by it


class CachekitError(Exception):
    """Base of every error cachekit raises on purpose."""

    exit_code: int = EXIT_USAGE


class CacheNotFoundError(CachekitError, FileNotFoundError):
    """No cache (no Zarr group with a cachekit manifest) at the given location."""


class CacheExistsError(CachekitError, FileExistsError):
    """The output location already holds something and overwriting was not asked for."""


class ManifestError(CachekitError, ValueError):
    """The manifest is missing, unparseable or fails validation against the schema."""


class FormatVersionError(ManifestError):
    """The cache was written in a format version this cachekit cannot read."""


class ForwardCompatibilityError(FormatVersionError):
    """The cache is newer than this cachekit: upgrade cachekit to read it."""


class BackwardCompatibilityError(FormatVersionError):
    """The cache is older than the oldest format this cachekit reads: rebuild it."""


class IncompleteCacheError(CachekitError, RuntimeError):
    """The cache exists but its build has not finished (or was interrupted)."""


class RemoteError(CachekitError, ConnectionError):
    """A remote cache could not be read: the server refused (401, 403, 4xx) or kept failing (connection
    errors, 5xx, truncated bodies) through every retry. The message names the object and the attempts.
    Failing through every retry is an I/O failure (exit 74: the cache may be fine, the way to it is
    not); a refusal (a missing or refused token, another 4xx, an untrusted certificate) is the
    caller's to fix: ``usage=True``, exit 2."""

    exit_code = EXIT_IO

    def __init__(self, message: str, *, usage: bool = False):
        super().__init__(message)
        if usage:
            self.exit_code = EXIT_USAGE


class StorageError(CachekitError, OSError):
    """Reading or writing storage failed for a reason outside the input: disk full, permission
    denied, an I/O error. The message names the path (and, for a full disk, how many bytes were
    needed and how many are free). Exit 74. ``errno`` and ``filename`` are those of the failure."""

    exit_code = EXIT_IO

    def __str__(self) -> str:  # OSError would prefix "[Errno N]" once errno is set: keep the one line
        return str(self.args[0]) if self.args else ""


class ResumeMismatchError(CachekitError, ValueError):
    """A resume whose saved state does not match: ``build --resume`` on a cache built with other
    settings, or a sampler/loader state from another cache, seed, world size or batch plan."""


class UnknownArrayError(CachekitError, KeyError):
    """An array name that the cache does not hold."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class ShapeError(CachekitError, ValueError):
    """Data whose shape or dtype does not match the array it is written to."""


class DatasetError(CachekitError, ValueError):
    """The source dataset is unusable: not LeRobot v3, missing keys, bad values, empty episodes."""


class TeacherError(CachekitError, ValueError):
    """The teacher cannot be loaded or does not fit the dataset."""


class ConfigError(CachekitError, ValueError):
    """Invalid configuration; the message lists every problem found, not just the first."""

    def __init__(self, problems: list[str] | str):
        self.problems = [problems] if isinstance(problems, str) else list(problems)
        super().__init__("; ".join(self.problems))


class CompatibilityError(CachekitError, RuntimeError):
    """An installed package no longer behaves as the private API cachekit relies on (see
    :mod:`cachekit.compat`): the message names the package, its installed version, the version the
    behaviour was verified against and what changed. Pin the verified version, or update
    ``cachekit/compat.py`` and its guard tests (tests/test_compat.py). Exit 70: cachekit's to fix."""

    exit_code = EXIT_INTERNAL


class ChecksumError(CachekitError, OSError):
    """Stored bytes that do not match their recorded digest: corruption in storage or transit.

    Carries the array, shard and row where the mismatch was found and both digests.
    """

    exit_code = EXIT_DIFFERENT

    def __init__(
        self,
        message: str,
        *,
        array: str | None = None,
        shard: int | None = None,
        row: int | None = None,
        expected: str | None = None,
        actual: str | None = None,
    ):
        self.array, self.shard, self.row = array, shard, row
        self.expected, self.actual = expected, actual
        where = ", ".join(
            f"{k} {v}" for k, v in (("array", array), ("shard", shard), ("row", row)) if v is not None
        )
        detail = f" (expected {expected}, got {actual})" if expected is not None else ""
        super().__init__(f"{message}{': ' + where if where else ''}{detail}")
