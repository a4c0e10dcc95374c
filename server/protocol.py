"""The HTTP/1.1 connection protocol ``cachekit serve`` runs under: uvicorn's httptools protocol plus
the limits a server exposed to a network needs, and rate-limited logging of repeated errors.

uvicorn on its own times out only idle keep-alive connections *after* a response, and any byte
received cancels that timer; a socket that never sends a request, or sends its headers one byte at a
time, is kept forever, and neither the request head's size nor its number of headers is bounded. An
adversarial run opened 21,000 such sockets without a token: the process ran out of descriptors,
``accept()`` failed in a loop (one traceback each time, ~90 MB of log in 40 s) and authenticated
clients and ``/healthz`` timed out. :class:`GuardedHttpToolsProtocol` adds, per connection:

* a **header deadline** (:attr:`ConnectionLimits.header_timeout`): from the moment the connection
  opens, or its previous response ends, the next request's head must be complete within this many
  seconds, however the bytes trickle in; otherwise the connection is closed (with 408 and a JSON body
  when part of a request arrived, silently when nothing did);
* **head limits**: more than :attr:`ConnectionLimits.max_header_bytes` bytes of request line and
  headers, or more than :attr:`ConnectionLimits.max_headers` header fields, is answered 431 and
  closed before the app sees anything;
* a **connection limit** per worker process (:attr:`ConnectionLimits.max_connections`): when a
  new connection would exceed it, connections that wait for a request (idle keep-alives, sockets that
  never sent one, slow heads) are closed oldest first to make room, so clients with a request in
  flight keep being served; when every connection is busy, the new one is closed at once. The limit is
  capped below the process's descriptor limit (:func:`descriptor_headroom`), so ``accept()`` does not
  run out of descriptors first.

:class:`RateLimitFilter` is attached to uvicorn's and asyncio's loggers: a message repeated within
:attr:`RateLimitFilter.interval` seconds is dropped and counted, and resource errors (``OSError``)
are logged on one line without their traceback.

The protocol is handed to uvicorn as ``functools.partial(GuardedHttpToolsProtocol, limits=...)``
(:func:`protocol_factory`): uvicorn accepts any callable as ``http``, and a partial of a module-level
class with a frozen dataclass argument pickles into ``--workers N``'s spawned processes.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import resource
import time
from asyncio import TimerHandle
from dataclasses import dataclass
from typing import Any

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

__all__ = ["ConnectionLimits", "GuardedHttpToolsProtocol", "RateLimitFilter", "descriptor_headroom", "protocol_factory"]

#: Descriptors kept for everything but client connections: the listening socket, open cache objects
#: (up to 3 per response in flight), the I/O threads' files, logs, metrics files.
RESERVED_DESCRIPTORS = 256


@dataclass(frozen=True)
class ConnectionLimits:
    """Per-connection and per-process limits of :class:`GuardedHttpToolsProtocol`."""

    header_timeout: float = 10.0
    """Seconds a connection may take to send a complete request head (counted from its opening or the
    end of its previous response)."""
    max_header_bytes: int = 16 * 1024
    """Bytes of request line plus header fields accepted in one request head."""
    max_headers: int = 100
    """Header fields accepted in one request."""
    max_connections: int = 1024
    """Open connections per worker process; idle ones are closed oldest first beyond it."""


def descriptor_headroom() -> int:
    """Client connections this process can hold: its soft descriptor limit less :data:`RESERVED_DESCRIPTORS`."""
    soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    return max(16, (soft if soft != resource.RLIM_INFINITY else 1 << 20) - RESERVED_DESCRIPTORS)


def raise_descriptor_limit() -> int:
    """Raise this process's soft descriptor limit to its hard limit (inherited by workers); returns it."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard != soft:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):  # e.g. an infinite hard limit the kernel caps lower: keep the soft one
            pass
    return soft


class _HeadTooLarge(Exception):
    """Raised in a parser callback; the parser re-raises it wrapped, and the protocol answers 431."""


def _error_bytes(status: int, reason: str, code: str, message: str) -> bytes:
    body = json.dumps({"error": {"code": code, "message": message, "status": status}}).encode()
    head = (f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\ncontent-length: {len(body)}\r\n"
            "connection: close\r\n\r\n").encode("ascii")
    return head + body


class GuardedHttpToolsProtocol(HttpToolsProtocol):
    """uvicorn's httptools protocol with a header deadline, head limits and a connection limit (module docstring)."""

    def __init__(self, *args: Any, limits: ConnectionLimits, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.limits = limits
        self._head_timer: TimerHandle | None = None
        self._head_bytes = 0  # raw bytes received while a head is awaited (for the 408 decision)
        self._head_size = 0  # request line + header bytes of the current head (for the 431 limit)
        self._head_fields = 0
        self._rejection: bytes | None = None
        self._waiting_since = time.monotonic()

    # -- whether this connection waits for a request (and may be closed to make room) --------------

    @property
    def waiting(self) -> bool:
        """True between requests: no response in progress or queued."""
        return (self.cycle is None or self.cycle.response_complete) and not self.pipeline

    def _arm_head_timer(self) -> None:
        self._cancel_head_timer()
        self._head_bytes = self._head_fields = 0
        self._waiting_since = time.monotonic()
        self._head_timer = self.loop.call_later(self.limits.header_timeout, self._head_timeout)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        if self._head_bytes:  # part of a request came: say why it is cut off
            self.transport.write(
                _error_bytes(
                    408,
                    "Request Timeout",
                    "bad_request",
                    f"the request head was not complete within {self.limits.header_timeout:g} s",
                )
            )
        self.transport.close()

    def _make_room(self) -> None:
        """Close waiting connections, oldest first, until this one fits; or this one, if none waits."""
        excess = len(self.connections) - self.limits.max_connections
        if excess <= 0:
            return
        idle = sorted((c for c in self.connections if c is not self and isinstance(c, GuardedHttpToolsProtocol)
                       and c.waiting and not c.transport.is_closing()), key=lambda c: c._waiting_since)
        for c in idle[:excess]:
            c.transport.close()
            c.connections.discard(c)  # counted free now; connection_lost follows on the next loop turn
        if len(idle) < excess:
            self.transport.close()
            self.connections.discard(self)

    # -- protocol and parser callbacks -------------------------------------------------------------

    def connection_made(self, transport: Any) -> None:
        super().connection_made(transport)
        self._arm_head_timer()
        self._make_room()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._head_timer is not None:  # bytes of a head in progress (or before it): bounded
            self._head_bytes += len(data)
        super().data_received(data)

    def on_url(self, url: bytes) -> None:
        self._count(len(url), 0)
        super().on_url(url)

    def on_header(self, name: bytes, value: bytes) -> None:
        self._count(len(name) + len(value) + 4, 1)
        super().on_header(name, value)

    def _count(self, nbytes: int, fields: int) -> None:
        # on_url/on_header bytes, not data_received's: a pipelined burst may carry several requests
        self._head_fields += fields
        self._head_size += nbytes
        if self._head_fields > self.limits.max_headers:
            self._reject(f"more than {self.limits.max_headers} header fields")
        if self._head_size > self.limits.max_header_bytes:
            self._reject(f"request line and headers exceed {self.limits.max_header_bytes} bytes")

    def _reject(self, why: str) -> None:
        self._rejection = _error_bytes(431, "Request Header Fields Too Large", "bad_request", why)
        raise _HeadTooLarge(why)

    def send_400_response(self, msg: str) -> None:
        """uvicorn answers a parser error (ours included: callbacks' exceptions come back wrapped) here."""
        if self._rejection is None:
            super().send_400_response(msg)
            return
        self.transport.write(self._rejection)
        self.transport.close()

    def on_message_begin(self) -> None:
        self._head_size = 0
        self._head_fields = 0
        super().on_message_begin()

    def on_headers_complete(self) -> None:
        self._cancel_head_timer()
        super().on_headers_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing() and self.waiting:
            self._arm_head_timer()


def protocol_factory(limits: ConnectionLimits) -> functools.partial[GuardedHttpToolsProtocol]:
    """What ``uvicorn.Config(http=...)`` gets: the guarded protocol bound to ``limits`` (picklable), its
    connection limit capped at :func:`descriptor_headroom` of this process (workers inherit its limit)."""
    capped = dataclasses.replace(limits, max_connections=min(limits.max_connections, descriptor_headroom()))
    return functools.partial(GuardedHttpToolsProtocol, limits=capped)


class RateLimitFilter(logging.Filter):
    """Drops a message repeated within ``interval`` seconds (counting it); OSErrors lose their traceback.

    Keyed by logger and the message's first line, so "socket.accept() out of system resource" logged
    once per accept retry becomes one line per interval, with the number of repeats it stands for.
    """

    def __init__(self, interval: float = 10.0) -> None:
        super().__init__()
        self.interval = interval
        self._last: dict[tuple[str, str], tuple[float, int]] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        """Whether ``record`` is logged (it may be rewritten: suppressed count, traceback dropped)."""
        key = (record.name, str(record.msg).split("\n", 1)[0][:200])
        now = time.monotonic()
        last, dropped = self._last.get(key, (-float("inf"), 0))
        if now - last < self.interval:
            self._last[key] = (last, dropped + 1)
            return False
        if len(self._last) > 1024:  # bounded memory under a flood of distinct messages
            self._last.clear()
        self._last[key] = (now, 0)
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, OSError):
            record.msg = f"{record.getMessage()}: {type(exc).__name__}: {exc}"
            record.args, record.exc_info, record.exc_text = None, None, None
        if dropped:
            record.msg = (
                f"{record.getMessage()} ({dropped} similar message(s) in the last {now - last:.0f} s not logged)"
            )
            record.args = None
        return True
