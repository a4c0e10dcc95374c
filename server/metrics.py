"""Request metrics through prometheus_client, summed over every worker of ``cachekit serve --workers N``.

With ``--workers N`` uvicorn's supervisor spawns N processes sharing the listening socket, and a
scrape of ``/metrics`` reaches whichever worker accepts the connection; for every scrape to report
the server's totals, the workers count in prometheus_client's multiprocess mode: each process writes
its values to memory-mapped files (one per process and kind of metric) in the directory named by
``PROMETHEUS_MULTIPROC_DIR``, and the answering worker renders the merge of all the files.
prometheus_client chooses where values live once, when it is first imported, from that variable; so
:func:`cachekit.server.app.serve` sets it (:func:`workers_directory`) before the workers are spawned,
and a :class:`Metrics` asks which choice was made (:func:`multiprocess_dir`) instead of reading the
variable again.

Without the variable (``--workers 1``, apps created in-process by tests) values live in the process
and every :class:`Metrics` renders its own :class:`~prometheus_client.CollectorRegistry`: several apps
in one process never share a series, and prometheus_client's global registry is never touched.

Metrics (``endpoint`` is the route template, e.g. ``/v1/caches/{name}/objects/{key}``, never the raw
path, so the label set stays small):

* ``cachekit_http_requests_total{endpoint,method,status}``: responses sent;
* ``cachekit_http_response_body_bytes_total{endpoint}``: body bytes handed to the server;
* ``cachekit_http_errors_total{endpoint,status}``: responses with status >= 400;
* ``cachekit_http_request_duration_seconds{endpoint}``: time from request to last body byte;
* ``cachekit_http_requests_in_progress{endpoint}``: responses being sent now. Multiprocess mode
  ``livesum``: the sum over live workers; a worker's share leaves the sum when it stops
  (:meth:`Metrics.retire`) or, if it was killed, when the next worker starts
  (:meth:`Metrics.forget_dead_processes`);
* ``cachekit_caches{status}``: caches found at the last scan, by status. Never stored in files:
  computed at scrape time from the answering worker's catalog. Every worker scans the same root, so
  they agree up to one rescan interval; a sum over workers would count each cache N times, and the
  value a worker set last would keep statuses no cache has any more.

The exposition is the text format 0.0.4 (:data:`CONTENT_TYPE`), escaping by prometheus_client. The
``*_created`` samples it adds in single-process mode (multiprocess mode has none) are left out, so a
scrape shows the same series with one worker or many.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping

from prometheus_client import (
    CONTENT_TYPE_PLAIN_0_0_4,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
)
from prometheus_client.metrics import MetricWrapperBase
from prometheus_client.metrics_core import GaugeMetricFamily, Metric

from ..compat import live_gauge_pids, prometheus_multiprocess
from ..errors import ConfigError

__all__ = ["CONTENT_TYPE", "DEFAULT_BUCKETS", "MULTIPROC_ENV", "Metrics", "multiprocess_dir", "workers_directory"]

log = logging.getLogger("cachekit.server")

CONTENT_TYPE = CONTENT_TYPE_PLAIN_0_0_4
MULTIPROC_ENV = "PROMETHEUS_MULTIPROC_DIR"
#: Seconds: small metadata requests (sub-ms) up to whole-shard transfers of a few hundred MB.
DEFAULT_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)


def multiprocess_dir() -> str | None:
    """The directory this process counts in under multiprocess mode; None when values live in-process.

    The mode is prometheus_client's choice at its first import
    (:func:`~cachekit.compat.prometheus_multiprocess`): a variable set later changes nothing, and is
    logged: this process's counts would be missing from the sums.
    """
    path = os.environ.get(MULTIPROC_ENV) or os.environ.get(MULTIPROC_ENV.lower())  # (the old spelling works too)
    if not prometheus_multiprocess():
        if path is not None:
            log.warning("%s is set, but prometheus_client was imported before it was: this process counts for itself",
                        MULTIPROC_ENV)
        return None
    if not path or not os.path.isdir(path):
        raise ConfigError(f"{MULTIPROC_ENV}={path!r} is not a directory")
    return path


@contextlib.contextmanager
def workers_directory() -> Iterator[str]:
    """``PROMETHEUS_MULTIPROC_DIR`` for worker processes started inside the block; yields its path.

    A directory the user named is used as it is and kept (empty it between runs: its counters
    would otherwise be added to the new ones). Otherwise a private one (mode 0700) is made, named in
    this process's environment, which spawned workers inherit, and removed with the variable at exit.
    """
    given = os.environ.get(MULTIPROC_ENV)
    if given is not None:
        if not os.path.isdir(given):
            raise ConfigError(f"{MULTIPROC_ENV}={given!r} is not a directory")
        yield given
        return
    with tempfile.TemporaryDirectory(prefix="cachekit-metrics-") as path:
        os.environ[MULTIPROC_ENV] = path
        try:
            yield path
        finally:
            del os.environ[MULTIPROC_ENV]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # someone else's process, alive
    return True


class _InProcess:
    """A single-process app's own metrics, without prometheus_client's ``*_created`` samples."""

    def __init__(self, metrics: Iterable[MetricWrapperBase]):
        self.metrics = tuple(metrics)

    def collect(self) -> Iterator[Metric]:
        for metric in self.metrics:
            for family in metric.collect():
                family.samples = [s for s in family.samples if not s.name.endswith("_created")]
                yield family


class _Caches:
    """``cachekit_caches{status}``, computed at each scrape from the answering process's catalog."""

    def __init__(self, caches_by_status: Callable[[], Mapping[str, int]]):
        self.caches_by_status = caches_by_status

    def collect(self) -> Iterator[Metric]:
        family = GaugeMetricFamily("cachekit_caches", "Caches found under the root at the last scan, by status.",
                                   labels=("status",))
        for status, n in sorted(self.caches_by_status().items()):
            family.add_metric((status,), n)
        yield family


class Metrics:
    """One app's metrics: what :class:`~cachekit.server.middleware.MetricsMiddleware` records and
    ``/metrics`` renders; ``caches_by_status`` is called at each scrape."""

    def __init__(self, caches_by_status: Callable[[], Mapping[str, int]], buckets: Iterable[float] = DEFAULT_BUCKETS):
        self.directory = multiprocess_dir()
        # registry=None: nothing goes into prometheus_client's global registry.
        self.requests = Counter(
            "cachekit_http_requests", "HTTP responses sent.", ("endpoint", "method", "status"), registry=None
        )
        self.body_bytes = Counter("cachekit_http_response_body_bytes", "HTTP response body bytes sent.", ("endpoint",),
                                  registry=None)
        self.errors = Counter(
            "cachekit_http_errors", "HTTP responses with status >= 400.", ("endpoint", "status"), registry=None
        )
        self.duration = Histogram("cachekit_http_request_duration_seconds",
                                  "Time from request to the last body byte handed to the server.", ("endpoint",),
                                  buckets=tuple(sorted(buckets)), registry=None)
        self.in_progress = Gauge("cachekit_http_requests_in_progress", "HTTP responses being sent.", ("endpoint",),
                                 multiprocess_mode="livesum", registry=None)
        self.registry = CollectorRegistry()
        if self.directory is None:
            self.registry.register(
                _InProcess((self.requests, self.body_bytes, self.errors, self.in_progress, self.duration))
            )
        else:
            multiprocess.MultiProcessCollector(self.registry, path=self.directory)
        self.registry.register(_Caches(caches_by_status))

    def started(self, endpoint: str) -> None:
        """A response began."""
        self.in_progress.labels(endpoint).inc()

    def observe(self, endpoint: str, method: str, status: int, body_bytes: int, seconds: float) -> None:
        """A response ended (``started`` was called for it)."""
        self.in_progress.labels(endpoint).dec()
        self.requests.labels(endpoint, method, str(status)).inc()
        self.body_bytes.labels(endpoint).inc(body_bytes)
        if status >= 400:
            self.errors.labels(endpoint, str(status)).inc()
        self.duration.labels(endpoint).observe(seconds)

    def render(self) -> bytes:
        """The exposition text (:data:`CONTENT_TYPE`): in multiprocess mode, the totals of every process."""
        return generate_latest(self.registry)

    def forget_dead_processes(self) -> None:
        """Drop the live gauges (in-progress) of processes that died without :meth:`retire`, e.g. a
        killed worker that uvicorn replaced; a no-op in single-process mode."""
        if self.directory is None:
            return
        for pid in sorted(live_gauge_pids(self.directory)):
            if not _alive(pid):
                multiprocess.mark_process_dead(pid, self.directory)

    def retire(self) -> None:
        """This process stops serving: its share of the live gauges leaves the sums (multiprocess mode)."""
        if self.directory is not None:
            multiprocess.mark_process_dead(os.getpid(), self.directory)
