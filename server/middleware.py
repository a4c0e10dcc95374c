"""Pure-ASGI middleware of the server: metrics, read-only, bearer-token authentication; the error shape.

Pure ASGI (not Starlette's ``BaseHTTPMiddleware``, which re-streams every body through a memory
channel) so that they cost nothing per body chunk. Order, outermost first: metrics (sees every
response, including refusals), read-only (405 for any method but GET and HEAD, before
authentication: the answer does not depend on who asks, so it leaks nothing), authentication
(401). Every error body is ``{"error": {"code", "message", "status"}}`` (:class:`ErrorBody`).
"""

from __future__ import annotations

import hmac
import time
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from starlette.responses import JSONResponse
from starlette.routing import Match

from ..schemas import ErrorBody, ErrorDetail
from .metrics import Metrics

__all__ = ["ApiError", "AuthMiddleware", "MetricsMiddleware", "ReadOnlyMiddleware", "error_response"]

Scope = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[MutableMapping[str, Any]]]
Send = Callable[[MutableMapping[str, Any]], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

ALLOWED_METHODS = ("GET", "HEAD")


class ApiError(Exception):
    """An error response with a stable code (raised by endpoints, turned into JSON by a handler)."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status, self.code, self.message, self.headers = status, code, message, headers or {}


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    """The JSON error response every 4xx/5xx uses."""
    body = ErrorBody(error=ErrorDetail(code=code, message=message, status=status))
    return JSONResponse(body.model_dump(mode="json"), status_code=status, headers=headers)


class ReadOnlyMiddleware:
    """405 with ``Allow: GET, HEAD`` for every other method, on every path (existing or not)."""

    def __init__(self, app: ASGIApp):
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and scope["method"] not in ALLOWED_METHODS:
            response = error_response(
                405,
                "method_not_allowed",
                f"{scope['method']} is not allowed: the server is read-only",
                {"allow": ", ".join(ALLOWED_METHODS)},
            )
            await response(scope, receive, send)
            return
        await self.app(scope, receive, send)


class AuthMiddleware:
    """Bearer-token check on every path but ``open_paths``; a no-op when ``token`` is None.

    The token is compared with ``hmac.compare_digest`` (constant time in the token's content).
    """

    def __init__(self, app: ASGIApp, token: bytes | None, open_paths: frozenset[str] = frozenset()):
        self.app = app
        self.token = token
        self.open_paths = open_paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.token is None or scope["type"] != "http" or scope["path"] in self.open_paths:
            await self.app(scope, receive, send)
            return
        given: bytes | None = None
        for name, value in scope["headers"]:
            if name == b"authorization":
                scheme, _, credentials = value.strip().partition(b" ")
                if scheme.lower() == b"bearer":
                    given = credentials.strip()
                break
        if given is None:
            response = error_response(401, "unauthorized", "a bearer token is required (Authorization: Bearer <token>)",
                                      {"www-authenticate": 'Bearer realm="cachekit"'})
        elif not hmac.compare_digest(given, self.token):
            response = error_response(401, "unauthorized", "the bearer token is not valid",
                                      {"www-authenticate": 'Bearer realm="cachekit", error="invalid_token"'})
        else:
            await self.app(scope, receive, send)
            return
        await response(scope, receive, send)


def _endpoint(scope: Scope) -> str:
    """The route template that serves (or would serve) the request: a bounded label set."""
    app = scope.get("app")
    for candidate in getattr(getattr(app, "router", None), "routes", []):
        match, _ = candidate.matches(scope)
        if match != Match.NONE and hasattr(candidate, "path_format"):
            return str(candidate.path_format)
    return "unmatched"


class MetricsMiddleware:
    """Counts requests, body bytes and errors, and times each response to its last byte."""

    def __init__(self, app: ASGIApp, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        endpoint = _endpoint(scope)
        status = 500  # if the app raises before answering, the server sends a 500
        sent = 0
        counting = scope["method"] != "HEAD"

        async def send_and_count(message: MutableMapping[str, Any]) -> None:
            nonlocal status, sent
            if message["type"] == "http.response.start":
                status = int(message["status"])
            elif counting and message["type"] == "http.response.body":
                sent += len(message.get("body", b""))
            await send(message)

        self.metrics.started(endpoint)
        try:
            await self.app(scope, receive, send_and_count)
        finally:
            self.metrics.observe(endpoint, scope["method"], status, sent, time.perf_counter() - start)
