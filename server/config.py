"""The server's configuration: one pydantic-settings model, checked all at once, passed to workers by environment.

``cachekit serve`` builds a :class:`ServerConfig` from its flags. With ``--workers 1`` the app is
made in-process by :func:`cachekit.server.create_app`; with more, uvicorn spawns workers that each
call :func:`cachekit.server.app.app_from_env`, so the configuration travels as ``CACHEKIT_SERVE_*``
environment variables (:meth:`ServerConfig.to_env` / :meth:`ServerConfig.from_env`, see
:mod:`cachekit.options`). The bearer token itself never goes into the environment (other local
users can read a process's environment on some systems): only the token file's path does, and
every worker reads the file once.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from ..errors import ConfigError
from ..options import EnvOptions, Size

__all__ = ["ENV_PREFIX", "ServerConfig", "read_token"]

ENV_PREFIX = "CACHEKIT_SERVE_"
MiB = 1 << 20


class ServerConfig(EnvOptions):
    """Everything ``cachekit serve`` needs; see docs/server.md for what each setting changes.

    Construction checks every field and raises one :class:`~cachekit.errors.ConfigError` listing
    each bad one (the root must be a directory, the token file readable)."""

    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, frozen=True)

    root: Path
    """Directory scanned for caches (depth 1 and 2); nothing outside it is ever served."""
    host: str = "127.0.0.1"
    """Address to bind. Loopback by default: exposing caches to a network is a deliberate choice."""
    port: int = Field(8000, ge=0, le=65535)
    """TCP port (0: any free port, for tests)."""
    token_file: Path | None = None
    """File holding the bearer token (surrounding whitespace stripped); None: no authentication."""
    workers: int = Field(1, ge=1)
    """Server processes sharing the port (uvicorn's supervisor)."""
    chunk_bytes: Size = Field(8 * MiB, ge=64 * 1024)
    """Bytes of an object mapped (or, under 1 MiB, read) and handed to the socket at once. Small
    chunks cost a thread hop and an event-loop round trip each; 8 MiB keeps one stream near the
    loopback limit with ~2 chunks mapped per open response (docs/server.md, "Performance")."""
    rescan_seconds: float = Field(2.0, ge=0)
    """A listing (or a lookup of an unknown name) older than this rescans the root."""
    digest_cache_entries: int = Field(65536, ge=0)
    """Objects whose integrity digest is remembered (LRU); ~200 bytes each."""
    io_threads: int = Field(8, ge=1)
    """Threads for file opens, reads and digests (the event loop never blocks on the disk)."""
    log_level: str = "info"
    """uvicorn's log level."""
    access_log: bool = False
    """One log line per request (off by default: a Zarr client makes thousands of range requests)."""
    header_timeout: float = Field(10.0, gt=0)
    """Seconds a connection may take to send a complete request head, from its opening or the end of
    its previous response (nginx's ``client_header_timeout``); then it is closed (408 if it sent part)."""
    keep_alive_timeout: float = Field(5.0, gt=0)
    """Seconds an idle keep-alive connection stays open after a response (uvicorn's ``timeout_keep_alive``)."""
    max_connections: int = Field(1024, ge=1)
    """Open connections per worker; beyond it, connections waiting for a request are closed oldest
    first (capped below the process's descriptor limit; nginx's ``worker_connections``)."""
    max_header_bytes: Size = Field(16 * 1024, ge=1024)
    """Request line plus headers of one request; more is answered 431 (nginx's ``large_client_header_buffers``)."""
    max_headers: int = Field(100, ge=8)
    """Header fields of one request; more is answered 431."""

    @field_validator("root")
    @classmethod
    def _root_is_a_directory(cls, root: Path) -> Path:
        if not root.is_dir():
            raise ValueError(f"root {root} is not a directory")
        return root

    @field_validator("token_file")
    @classmethod
    def _token_is_readable(cls, path: Path | None) -> Path | None:
        if path is not None:
            try:
                read_token(path)
            except ConfigError as e:
                raise ValueError(str(e)) from None
        return path

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **given: Any) -> ServerConfig:
        """The configuration :meth:`to_env` wrote (``CACHEKIT_SERVE_ROOT`` is required)."""
        return super().from_env(environ, **given)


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
