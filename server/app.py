"""The HTTP server of ``cachekit serve``: a FastAPI app factory, its endpoints, and ``serve()``.

``create_app(config)`` builds a fresh app; all state (the catalog of caches, metrics, the I/O thread
pool, remembered digests, the token) lives on ``app.state``, nothing at module level. ``serve``
runs it under uvicorn; with ``workers > 1`` uvicorn's supervisor spawns processes that each call
:func:`app_from_env` and count their metrics together (:mod:`cachekit.server.metrics`).
Endpoints, headers and status codes: docs/server.md (and ``/openapi.json``).

Run it::

    cachekit serve ROOT [--host 127.0.0.1] [--port 8000] [--token-file F] [--workers N]
    zarr.open_array("http://127.0.0.1:8000/v1/caches/NAME/objects/", path="teacher/hidden", mode="r")
"""

from __future__ import annotations

import asyncio
import logging
import os
from collections import Counter
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Annotated, Any, cast

from fastapi import FastAPI, Path, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from .. import __version__
from ..schemas import API_VERSION, CacheEntry, CacheList, ErrorBody, Health, Manifest
from .catalog import Catalog, ServedCache
from .config import ServerConfig, read_token
from .metrics import CONTENT_TYPE as METRICS_CONTENT_TYPE
from .metrics import Metrics, workers_directory
from .middleware import ApiError, AuthMiddleware, MetricsMiddleware, ReadOnlyMiddleware, error_response
from .objects import (
    DIGEST_ALGORITHM,
    DIGEST_HEADER,
    DigestCache,
    ObjectResponse,
    content_type_for,
    new_boundary,
    object_etag,
)
from .paths import ObjectNotFound, OpenObject, key_segments, open_beneath, split_target
from .protocol import ConnectionLimits, protocol_factory, raise_descriptor_limit
from .ranges import (
    ByteRange,
    Unsatisfiable,
    etag_matches_if_none_match,
    if_range_allows,
    multipart_layout,
    parse_range,
    satisfiable_ranges,
)

__all__ = ["app_from_env", "create_app", "serve", "uvicorn_options"]

log = logging.getLogger("cachekit.server")
PREFIX = f"/{API_VERSION}/caches"
_ERRORS = {"model": ErrorBody}
CacheName = Annotated[str, Path(description="The cache's path under the server root, '/'-separated (depth 1 or 2)",
                                examples=["oft.zarr"])]
ObjectKey = Annotated[str, Path(description="A Zarr store key: 'zarr.json', 'teacher/hidden/zarr.json', "
                                            "'teacher/hidden/c/3/0/0', ...", examples=["zarr.json"])]


# -- the catalog, refreshed off the event loop ------------------------------------------------------


async def _caches(app: FastAPI, *, wait: bool) -> dict[str, ServedCache]:
    """The current caches; a stale catalog is rescanned (awaited when ``wait``, else in background)."""
    state = app.state
    catalog: Catalog = state.catalog
    if catalog.stale(state.config.rescan_seconds):
        task: asyncio.Future[Any] | None = state.scan_task
        if task is None or task.done():
            task = asyncio.get_running_loop().run_in_executor(state.io, catalog.scan)
            task.add_done_callback(_log_scan_failure)
            state.scan_task = task
        if wait:
            try:
                await asyncio.shield(task)
            except OSError:
                pass  # logged by the callback; serve what the last good scan found
    return catalog.caches


def _log_scan_failure(task: asyncio.Future[Any]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("scanning the root failed: %s", task.exception())


async def _served_cache(request: Request, name: str) -> ServedCache:
    """The named cache, if it is served; 404 when absent, 409 when found but not served."""
    caches = await _caches(request.app, wait=False)
    cache = caches.get(name)
    if cache is None or not cache.served:
        # Maybe created or finished since the last scan: only a served cache is answered from a
        # stale catalog (its rescan runs in the background).
        caches = await _caches(request.app, wait=True)
        cache = caches.get(name)
    if cache is None:
        raise ApiError(404, "cache_not_found", f"no cache named {name!r} under the server root")
    if not cache.served:
        # Not 404: a Zarr client takes a missing key for fill values, and would read an unfinished
        # cache as zeros. 409: the cache exists but its state does not allow serving it.
        raise ApiError(409, "cache_not_served", f"cache {name!r} is not served ({cache.status}): {cache.reason}")
    return cache


def _target(request: Request, kind: str) -> tuple[str, str]:
    """``(cache name, raw key)`` from the raw request path (see cachekit.server.paths)."""
    raw = request.scope.get("raw_path") or request.scope["path"].encode()
    root = request.scope.get("root_path", "").encode()
    raw_path = raw[len(root):] if root and raw.startswith(root) else raw
    prefix = (PREFIX + "/").encode()
    parsed = split_target(raw_path[len(prefix):].decode("latin-1")) if raw_path.startswith(prefix) else None
    if parsed is None or parsed[1] != kind:
        raise ApiError(404, "not_found", "no such endpoint or object")
    return parsed[0], parsed[2]


# -- endpoints --------------------------------------------------------------------------------------


async def healthz(request: Request) -> Health:
    """Liveness: answers without authentication and without touching the disk."""
    caches = request.app.state.catalog.caches
    return Health(status="ok", served=sum(c.served for c in caches.values()))


async def metrics(request: Request) -> Response:
    """Prometheus text format (version 0.0.4); with several workers, the totals over all of them."""
    state = request.app.state
    # Off the event loop: in multiprocess mode rendering reads every worker's files.
    text = await asyncio.get_running_loop().run_in_executor(state.io, state.metrics.render)
    return Response(text, media_type=METRICS_CONTENT_TYPE)


async def list_caches(request: Request) -> CacheList:
    """Every cache under the root, served or not, with its status and (if not served) the reason."""
    caches = await _caches(request.app, wait=True)
    return CacheList(caches=[caches[n].entry(PREFIX) for n in sorted(caches)])


async def get_cache(request: Request, name: CacheName) -> CacheEntry:
    """One cache's entry (also for caches that are not served)."""
    raw = request.scope.get("raw_path") or request.scope["path"].encode()
    wanted = raw.decode("latin-1").split(PREFIX + "/", 1)[-1]
    caches = await _caches(request.app, wait=False)
    if wanted not in caches:
        caches = await _caches(request.app, wait=True)
    if wanted not in caches:
        raise ApiError(404, "cache_not_found", f"no cache named {wanted!r} under the server root")
    return caches[wanted].entry(PREFIX)


async def get_manifest(request: Request, name: CacheName) -> Response:
    """The cache's manifest (the root attribute ``cachekit`` of its ``zarr.json``), validated."""
    cache = await _served_cache(request, _target(request, "manifest")[0])
    manifest = cast(Manifest, cache.manifest)  # served caches always have one (ServedCache.served)
    etag = f'"{manifest.manifest_digest}"'
    headers = {"etag": etag, "cache-control": "no-cache"}
    if etag_matches_if_none_match(request.headers.get("if-none-match"), etag):
        return Response(status_code=304, headers=headers)
    return Response(manifest.model_dump_json(), media_type="application/json", headers=headers)


async def get_object(request: Request, name: CacheName, key: ObjectKey) -> Response:
    """A stored object, byte for byte: zarr.json files, shard objects, row checksums.

    ``/v1/caches/{name}/objects/`` is a Zarr v3 store root: point zarr-python (fsspec HTTP) or
    TensorStore (http kvstore) at it. Supports ``Range`` (206, multipart for several ranges, 416),
    ``If-None-Match`` (304) and ``If-Range``.
    """
    state = request.app.state
    config: ServerConfig = state.config
    cache_name, raw_key = _target(request, "objects")
    cache = await _served_cache(request, cache_name)
    segments = key_segments(raw_key)
    if segments is None:
        raise ApiError(404, "not_found", "no such object")
    key = "/".join(segments)
    loop = asyncio.get_running_loop()
    try:
        obj: OpenObject = await loop.run_in_executor(state.io, open_beneath, cache.path, segments)
    except ObjectNotFound:
        raise ApiError(404, "not_found", f"cache {cache.name!r} has no object {key!r}") from None
    except OSError as e:
        # The key may well exist: an I/O failure is never reported as absence.
        log.error("opening %s/%s failed: %s", cache.name, key, e)
        raise ApiError(500, "io_error", f"object {key!r} of cache {cache.name!r} could not be opened") from None
    try:
        return await _object_response(request, config, cache, key, obj)
    except BaseException:
        obj.close()
        raise


async def _object_response(
    request: Request, config: ServerConfig, cache: ServedCache, key: str, obj: OpenObject
) -> Response:
    state = request.app.state
    manifest = cast(Manifest, cache.manifest)  # served caches are complete: manifest and fingerprint exist
    etag = object_etag(str(manifest.fingerprint), manifest.manifest_digest, key, obj.size)
    ident = (cache.path, key, obj.inode, obj.size, obj.mtime_ns)
    digests: DigestCache = state.digests
    headers = {
        "accept-ranges": "bytes",
        "etag": etag,
        "cache-control": "no-cache",  # revalidate (cheaply, with the ETag): a name may be rebuilt
        "content-type": content_type_for(key),
        "x-cachekit-fingerprint": str(manifest.fingerprint),  # (served caches always have one, see above)
    }
    head_only = request.method == "HEAD"
    spec = parse_range(request.headers.get("range"))
    if spec is not None and not if_range_allows(request.headers.get("if-range"), etag):
        spec = None
    if etag_matches_if_none_match(request.headers.get("if-none-match"), etag):
        digest = digests.known(ident)
        if digest:
            headers[DIGEST_HEADER] = f"{DIGEST_ALGORITHM}={digest}"
        obj.close()
        return Response(status_code=304, headers={k: v for k, v in headers.items() if k != "content-type"})
    if spec is None:
        try:
            digest = await digests.get(ident, obj)
        except OSError as e:
            log.error("hashing %s/%s failed: %s", cache.name, key, e)
            raise ApiError(500, "io_error", f"object {key!r} of cache {cache.name!r} could not be read") from None
        headers[DIGEST_HEADER] = f"{DIGEST_ALGORITHM}={digest}"
        return ObjectResponse(
            obj,
            status_code=200,
            headers=headers,
            parts=[(b"", ByteRange(0, obj.size))],
            tail=b"",
            content_length=obj.size,
            head_only=head_only,
            chunk_bytes=config.chunk_bytes,
            executor=state.io,
        )
    try:
        ranges = satisfiable_ranges(spec, obj.size)
    except Unsatisfiable:
        obj.close()
        raise ApiError(
            416,
            "range_not_satisfiable",
            f"no requested range overlaps the object's {obj.size} bytes",
            headers={"content-range": f"bytes */{obj.size}", "accept-ranges": "bytes", "etag": etag},
        ) from None
    digest = digests.known(ident)
    if digest:
        headers[DIGEST_HEADER] = f"{DIGEST_ALGORITHM}={digest}"
    if len(ranges) == 1:
        r = ranges[0]
        headers["content-range"] = r.content_range(obj.size)
        return ObjectResponse(
            obj,
            status_code=206,
            headers=headers,
            parts=[(b"", r)],
            tail=b"",
            content_length=r.length,
            head_only=head_only,
            chunk_bytes=config.chunk_bytes,
            executor=state.io,
        )
    boundary = new_boundary()
    part_heads, tail, total = multipart_layout(ranges, obj.size, boundary, headers["content-type"])
    headers["content-type"] = f"multipart/byteranges; boundary={boundary}"
    return ObjectResponse(
        obj,
        status_code=206,
        headers=headers,
        parts=list(zip(part_heads, ranges, strict=True)),
        tail=tail,
        content_length=total,
        head_only=head_only,
        chunk_bytes=config.chunk_bytes,
        executor=state.io,
    )


# -- errors: one JSON shape for every 4xx/5xx ---------------------------------------------------------

_CODES = {
    400: "bad_request",
    401: "unauthorized",
    404: "not_found",
    405: "method_not_allowed",
    416: "range_not_satisfiable",
    422: "validation_error",
}


async def _api_error(request: Request, exc: Exception) -> Response:
    exc = cast(ApiError, exc)
    return error_response(exc.status, exc.code, exc.message, exc.headers)


async def _http_error(request: Request, exc: Exception) -> Response:
    exc = cast(StarletteHTTPException, exc)
    code = _CODES.get(exc.status_code, "internal_error" if exc.status_code >= 500 else "bad_request")
    return error_response(exc.status_code, code, str(exc.detail), dict(exc.headers or {}))


async def _validation_error(request: Request, exc: Exception) -> Response:
    exc = cast(RequestValidationError, exc)
    errors = exc.errors()
    first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
    where = ".".join(str(p) for p in first.get("loc", ())) or "request"
    return error_response(422, "validation_error", f"{where}: {first.get('msg')} ({len(errors)} problem(s))")


async def _internal_error(request: Request, exc: Exception) -> Response:
    # The traceback goes to the server log (uvicorn logs the re-raised exception), never to the client.
    log.error("unhandled error on %s %s: %s: %s", request.method, request.url.path, type(exc).__name__, exc)
    return error_response(500, "internal_error", "internal server error")


# -- the factory ------------------------------------------------------------------------------------


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    loop = asyncio.get_running_loop()
    app.state.metrics.forget_dead_processes()
    caches = await loop.run_in_executor(app.state.io, app.state.catalog.scan)
    served = sorted(n for n, c in caches.items() if c.served)
    log.info(
        "serving %d of %d cache(s) under %s: %s",
        len(served),
        len(caches),
        app.state.catalog.root,
        ", ".join(served) or "-",
    )
    try:
        yield
    finally:
        app.state.metrics.retire()
        app.state.io.shutdown(wait=False, cancel_futures=True)


def create_app(config: ServerConfig) -> FastAPI:
    """A new app serving the caches under ``config.root`` (``config`` was validated when it was made)."""
    token = read_token(config.token_file) if config.token_file is not None else None
    app = FastAPI(
        title="cachekit",
        version=__version__,
        summary="Read-only HTTP access to teacher caches; every served cache is a Zarr v3 store.",
        lifespan=_lifespan,
        docs_url=None,  # Swagger UI loads its assets from a CDN; the schema is at /openapi.json
        redoc_url=None,
    )
    io = ThreadPoolExecutor(max_workers=config.io_threads, thread_name_prefix="cachekit-serve")
    app.state.config = config
    catalog = Catalog(str(config.root))
    app.state.catalog = catalog
    app.state.metrics = Metrics(lambda: Counter(c.status for c in catalog.caches.values()))
    app.state.io = io
    app.state.digests = DigestCache(config.digest_cache_entries, io)
    app.state.scan_task = None

    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _internal_error)

    errors: dict[int | str, dict[str, Any]] = {401: _ERRORS, 404: _ERRORS, 405: _ERRORS}
    object_responses: dict[int | str, dict[str, Any]] = {
        200: {"description": "The whole object", "content": {"application/octet-stream": {}, "application/json": {}}},
        206: {"description": "The requested range(s); several ranges come as multipart/byteranges",
              "content": {"application/octet-stream": {}, "multipart/byteranges": {}}},
        304: {"description": "If-None-Match matched the ETag"},
        409: {"description": "The cache exists but is not served (incomplete or invalid)", **_ERRORS},
        416: {"description": "No requested range overlaps the object", **_ERRORS},
        500: {"description": "I/O failure", **_ERRORS},
        **errors,
    }
    _route(app, "/healthz", healthz, response_model=Health, tags=["service"], summary="Liveness (no authentication)",
           responses={405: _ERRORS})
    _route(app, "/metrics", metrics, tags=["service"], summary="Prometheus metrics", response_class=Response,
           responses={200: {"content": {METRICS_CONTENT_TYPE: {}}}, **errors})
    _route(app, PREFIX, list_caches, response_model=CacheList, tags=["caches"], summary="List caches", responses=errors)
    # Registered before the manifest and cache routes: its template is the most specific.
    _route(
        app,
        PREFIX + "/{name:path}/objects/{key:path}",
        get_object,
        head_in_schema=True,
        tags=["caches"],
        summary="A stored object (the Zarr store root is .../objects/)",
        response_class=Response,
        responses=object_responses,
    )
    _route(
        app,
        PREFIX + "/{name:path}/manifest",
        get_manifest,
        response_model=Manifest,
        tags=["caches"],
        summary="A cache's manifest",
        responses={304: {"description": "If-None-Match matched"}, 409: object_responses[409], **errors},
    )
    _route(
        app,
        PREFIX + "/{name:path}",
        get_cache,
        response_model=CacheEntry,
        tags=["caches"],
        summary="One cache's entry",
        responses=errors,
    )

    app.openapi = lambda: _openapi(app, token is not None)  # type: ignore[method-assign]

    # Outermost last: metrics see every response, then writes are refused, then the token checked.
    app.add_middleware(AuthMiddleware, token=token, open_paths=frozenset({"/healthz"}))
    app.add_middleware(ReadOnlyMiddleware)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    return app


def _openapi(app: FastAPI, with_token: bool) -> dict[str, Any]:
    """FastAPI's schema, plus the bearer scheme on every operation but /healthz when a token is set."""
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, summary=app.summary, routes=app.routes)
    if with_token:
        schema.setdefault("components", {})["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        for path, operations in schema["paths"].items():
            if path != "/healthz":
                for op in operations.values():
                    op["security"] = [{"bearer": []}]
    app.openapi_schema = schema
    return schema


def _route(app: FastAPI, path: str, endpoint: Any, *, head_in_schema: bool = False, **kwargs: Any) -> None:
    """A GET route and its HEAD twin (FastAPI answers HEAD on a GET-only route with 405)."""
    name = endpoint.__name__
    app.add_api_route(path, endpoint, methods=["GET"], operation_id=name, **kwargs)
    app.add_api_route(
        path, endpoint, methods=["HEAD"], operation_id=f"{name}_head", include_in_schema=head_in_schema, **kwargs
    )


def app_from_env() -> FastAPI:
    """uvicorn's factory for worker processes: the configuration comes from ``CACHEKIT_SERVE_*``.

    A worker exits when the supervisor that spawned it dies, even by SIGKILL (it would otherwise
    keep serving the shared port unsupervised): :func:`cachekit.workers.die_with_parent`.
    """
    from ..workers import PARENT_ENV, die_with_parent

    if os.environ.get(PARENT_ENV):
        die_with_parent(int(os.environ[PARENT_ENV]))
    return create_app(ServerConfig.from_env())


def _log_config(level: str) -> dict[str, Any]:
    """uvicorn's logging configuration, plus the server's own logger on uvicorn's handler; repeated
    messages of uvicorn's and asyncio's loggers are rate-limited
    (:class:`~cachekit.server.protocol.RateLimitFilter`)."""
    import copy

    from uvicorn.config import LOGGING_CONFIG

    cfg = copy.deepcopy(LOGGING_CONFIG)
    cfg["filters"] = {"rate_limit": {"()": "cachekit.server.protocol.RateLimitFilter"}}
    cfg["handlers"]["default"]["filters"] = ["rate_limit"]
    cfg["loggers"]["cachekit.server"] = {"handlers": ["default"], "level": level.upper(), "propagate": False}
    cfg["loggers"]["asyncio"] = {"handlers": ["default"], "level": "WARNING", "propagate": False}  # accept() errors
    return cfg


def uvicorn_options(config: ServerConfig) -> dict[str, Any]:
    """The keyword arguments of ``uvicorn.run`` / ``uvicorn.Config`` the server runs under.

    HTTP/1.1 through httptools on asyncio's own event loop: both hand a response body's
    ``memoryview`` to the socket without reading it in user space, which the zero-copy object
    response relies on (``cachekit.server.objects``); h11 would copy every body, and uvloop's
    transport is not needed for speed here. The httptools protocol is cachekit's guarded subclass
    (:mod:`cachekit.server.protocol`): header deadline, head limits, connection limit.
    """
    limits = ConnectionLimits(header_timeout=config.header_timeout, max_header_bytes=config.max_header_bytes,
                              max_headers=config.max_headers, max_connections=config.max_connections)
    return dict(host=config.host, port=config.port, log_level=config.log_level, access_log=config.access_log,
                http=protocol_factory(limits), loop="asyncio", lifespan="on", server_header=False, proxy_headers=False,
                timeout_keep_alive=config.keep_alive_timeout, log_config=_log_config(config.log_level))


def serve(config: ServerConfig) -> None:
    """Run the server in the foreground until interrupted (uvicorn, see :func:`uvicorn_options`).

    With ``workers > 1`` the workers count in prometheus_client's multiprocess mode, so that any of
    them answers ``/metrics`` with the totals: in ``PROMETHEUS_MULTIPROC_DIR`` when it is set, else in
    a private temporary directory removed at exit (:func:`cachekit.server.metrics.workers_directory`).
    """
    import uvicorn

    raise_descriptor_limit()  # before the options: the connection limit is capped below it
    common = uvicorn_options(config)
    if config.workers == 1:
        uvicorn.run(create_app(config), **common)
        return
    # Worker processes are spawned and import the app by name; they read the configuration, and
    # prometheus_client its multiprocess directory, from the environment they inherit from here.
    os.environ.update(config.to_env())
    from ..workers import PARENT_ENV

    os.environ[PARENT_ENV] = str(os.getpid())  # the workers' supervisor: they die with it
    with workers_directory():
        uvicorn.run("cachekit.server.app:app_from_env", factory=True, workers=config.workers, **common)
