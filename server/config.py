"""The server's configuration: one frozen dataclass, checked all at once, passed to workers by environment.

``cachekit serve`` builds a :class:`ServerConfig` from its flags. With ``--workers 1`` the app is
made in-process by :func:`cachekit.server.create_app`; with more, uvicorn spawns workers that each
call :func:`cachekit.server.app.app_from_env`, so the configuration travels as ``CACHEKIT_SERVE_*``
environment variables (:meth:`ServerConfig.to_env` / :meth:`ServerConfig.from_env`). The bearer
token itself never goes into the environment (other local users can read a process's environment
on some systems): only the token file's path does, and every worker reads the file once.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path

from ..errors import ConfigError

__all__ = ["ENV_PREFIX", "ServerConfig", "read_token"]

ENV_PREFIX = "CACHEKIT_SERVE_"
MiB = 1 << 20


@dataclass(frozen=True)
class ServerConfig:
    """Everything ``cachekit serve`` needs; see docs/server.md for what each setting changes."""

    root: Path
    """Directory scanned for caches (depth 1 and 2); nothing outside it is ever served."""
    host: str = "127.0.0.1"
    """Address to bind. Loopback by default: exposing caches to a network is a deliberate choice."""
    port: int = 8000
    """TCP port (0: any free port, for tests)."""
    token_file: Path | None = None
    """File holding the bearer token (surrounding whitespace stripped); None: no authentication."""
    workers: int = 1
    """Server processes sharing the port (uvicorn's supervisor)."""
    chunk_bytes: int = 8 * MiB
    """Bytes of an object mapped (or, under 1 MiB, read) and handed to the socket at once. Small
    chunks cost a thread hop and an event-loop round trip each (1 MiB: ~1 GB/s over loopback); 8 MiB
    keeps one stream near the loopback limit with ~2 chunks mapped per open response (docs/server.md)."""
    rescan_seconds: float = 2.0
    """A listing (or a lookup of an unknown name) older than this rescans the root."""
    digest_cache_entries: int = 65536
    """Objects whose integrity digest is remembered (LRU); ~200 bytes each."""
    io_threads: int = 8
    """Threads for file opens, reads and digests (the event loop never blocks on the disk)."""
    log_level: str = "info"
    """uvicorn's log level."""
    access_log: bool = False
    """One log line per request (off by default: a Zarr client makes thousands of range requests)."""
    header_timeout: float = 10.0
    """Seconds a connection may take to send a complete request head, from its opening or the end of
    its previous response (nginx's ``client_header_timeout``); then it is closed (408 if it sent part)."""
    keep_alive_timeout: float = 5.0
    """Seconds an idle keep-alive connection stays open after a response (uvicorn's ``timeout_keep_alive``)."""
    max_connections: int = 1024
    """Open connections per worker; beyond it, connections waiting for a request are closed oldest
    first (capped below the process's descriptor limit; nginx's ``worker_connections``)."""
    max_header_bytes: int = 16 * 1024
    """Request line plus headers of one request; more is answered 431 (nginx's ``large_client_header_buffers``)."""
    max_headers: int = 100
    """Header fields of one request; more is answered 431."""

    def problems(self) -> list[str]:
        """Every problem with this configuration (empty when it is usable)."""
        out: list[str] = []
        root = Path(self.root)
        if not root.is_dir():
            out.append(f"root {root} is not a directory")
        if not 0 <= self.port <= 65535:
            out.append(f"port {self.port} is outside 0..65535")
        if self.workers < 1:
            out.append(f"workers must be >= 1, got {self.workers}")
        if self.chunk_bytes < 64 * 1024:
            out.append(f"chunk_bytes must be >= 64 KiB, got {self.chunk_bytes}")
        if self.rescan_seconds < 0:
            out.append(f"rescan_seconds must be >= 0, got {self.rescan_seconds}")
        if self.digest_cache_entries < 0:
            out.append(f"digest_cache_entries must be >= 0, got {self.digest_cache_entries}")
        if self.io_threads < 1:
            out.append(f"io_threads must be >= 1, got {self.io_threads}")
        for name in ("header_timeout", "keep_alive_timeout"):
            if not getattr(self, name) > 0:
                out.append(f"{name} must be > 0 seconds, got {getattr(self, name)}")
        if self.max_connections < 1:
            out.append(f"max_connections must be >= 1, got {self.max_connections}")
        if self.max_header_bytes < 1024:
            out.append(f"max_header_bytes must be >= 1024, got {self.max_header_bytes}")
        if self.max_headers < 8:
            out.append(f"max_headers must be >= 8, got {self.max_headers}")
        if self.token_file is not None:
            try:
                read_token(self.token_file)
            except ConfigError as e:
                out.extend(e.problems)
        return out

    def validate(self) -> ServerConfig:
        """Raise :class:`~cachekit.errors.ConfigError` listing every problem; return self when none."""
        problems = self.problems()
        if problems:
            raise ConfigError(problems)
        return self

    # -- passing the configuration to uvicorn's worker processes ----------------------------------

    def to_env(self) -> dict[str, str]:
        """``CACHEKIT_SERVE_*`` variables that :meth:`from_env` turns back into this configuration."""
        out: dict[str, str] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            key = ENV_PREFIX + f.name.upper()
            if value is None:
                out[key] = ""
            elif isinstance(value, bool):
                out[key] = "1" if value else "0"
            else:
                out[key] = str(Path(value).resolve()) if isinstance(value, Path) else str(value)
        return out

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> ServerConfig:
        """The configuration :meth:`to_env` wrote (``CACHEKIT_SERVE_ROOT`` is required)."""
        env = os.environ if environ is None else environ
        problems: list[str] = []
        kwargs: dict[str, object] = {}
        for f in fields(cls):
            key = ENV_PREFIX + f.name.upper()
            if key not in env:
                if f.name == "root":
                    problems.append(f"{key} is not set")
                continue
            raw = env[key]
            try:
                if f.name in ("root",):
                    kwargs[f.name] = Path(raw)
                elif f.name == "token_file":
                    kwargs[f.name] = Path(raw) if raw else None
                elif f.name in ("port", "workers", "chunk_bytes", "digest_cache_entries", "io_threads", "max_connections",
                                "max_header_bytes", "max_headers"):
                    kwargs[f.name] = int(raw)
                elif f.name in ("rescan_seconds", "header_timeout", "keep_alive_timeout"):
                    kwargs[f.name] = float(raw)
                elif f.name == "access_log":
                    kwargs[f.name] = raw not in ("", "0", "false", "False")
                else:
                    kwargs[f.name] = raw
            except ValueError:
                problems.append(f"{key}={raw!r} is not a valid {f.name}")
        if problems:
            raise ConfigError(problems)
        return cls(**kwargs)  # type: ignore[arg-type]


def read_token(path: str | os.PathLike[str]) -> bytes:
    """The bearer token in ``path``: surrounding whitespace stripped, printable ASCII, non-empty."""
    try:
        text = Path(path).read_bytes()
    except OSError as e:
        raise ConfigError(f"token file {path} cannot be read ({e.strerror or e})") from None
    token = text.strip()
    if not token:
        raise ConfigError(f"token file {path} is empty")
    # RFC 6750's b64token alphabet is narrower; any visible ASCII without spaces is accepted so that
    # hex, base64 and URL-safe tokens all work, but a token a header cannot carry is refused here.
    if any(b < 0x21 or b > 0x7E for b in token):
        raise ConfigError(f"token file {path} holds whitespace or non-ASCII bytes inside the token")
    return token
