"""Request metrics in the Prometheus text exposition format (version 0.0.4), written by hand.

prometheus_client is not a dependency (yet); this module keeps to the small part of the format the
server needs and gets it exactly right: ``# HELP`` / ``# TYPE`` lines, counters named ``*_total``,
label values escaped (backslash, double quote, newline), histograms as cumulative ``_bucket``
series ending in ``le="+Inf"`` plus ``_sum`` and ``_count``, and samples of one metric together.

Metrics (``endpoint`` is the route template, e.g. ``/v1/caches/{name}/objects/{key}``, never the raw
path, so the label set stays small):

* ``cachekit_http_requests_total{endpoint,method,status}``: responses sent;
* ``cachekit_http_response_body_bytes_total{endpoint}``: body bytes handed to the server;
* ``cachekit_http_errors_total{endpoint,status}``: responses with status >= 400;
* ``cachekit_http_request_duration_seconds{endpoint}``: time from request to last body byte;
* ``cachekit_http_requests_in_progress{endpoint}``: responses being sent now;
* ``cachekit_caches{status}``: caches found at the last scan, by status.

Each server process counts for itself; with ``--workers N`` a scrape reads the worker that happened
to answer (docs/server.md).
"""

from __future__ import annotations

import math
import threading
from collections import defaultdict
from collections.abc import Iterable, Mapping

__all__ = ["DEFAULT_BUCKETS", "CONTENT_TYPE", "Metrics"]

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"
#: Seconds: small metadata requests (sub-ms) up to whole-shard transfers of a few hundred MB.
DEFAULT_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)

Labels = tuple[tuple[str, str], ...]


def _escape(value: str) -> str:
    return value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n")


def _labels(labels: Labels, extra: tuple[str, str] | None = None) -> str:
    items = list(labels) + ([extra] if extra else [])
    if not items:
        return ""
    return "{" + ",".join(f'{k}="{_escape(v)}"' for k, v in items) + "}"


def _number(v: float) -> str:
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    if float(v).is_integer() and abs(v) < 2**53:
        return str(int(v))
    return repr(float(v))


class Metrics:
    """Counters and one latency histogram per endpoint; thread-safe, no global registry."""

    def __init__(self, buckets: Iterable[float] = DEFAULT_BUCKETS):
        self.buckets = tuple(sorted(buckets))
        self._lock = threading.Lock()
        self._requests: dict[Labels, int] = defaultdict(int)
        self._bytes: dict[Labels, int] = defaultdict(int)
        self._errors: dict[Labels, int] = defaultdict(int)
        self._in_progress: dict[Labels, int] = defaultdict(int)
        self._hist_counts: dict[Labels, list[int]] = {}
        self._hist_sum: dict[Labels, float] = defaultdict(float)

    def started(self, endpoint: str) -> None:
        """A response began."""
        with self._lock:
            self._in_progress[(("endpoint", endpoint),)] += 1

    def observe(self, endpoint: str, method: str, status: int, body_bytes: int, seconds: float) -> None:
        """A response ended (``started`` was called for it)."""
        ep = (("endpoint", endpoint),)
        with self._lock:
            self._in_progress[ep] -= 1
            self._requests[(("endpoint", endpoint), ("method", method), ("status", str(status)))] += 1
            self._bytes[ep] += body_bytes
            if status >= 400:
                self._errors[(("endpoint", endpoint), ("status", str(status)))] += 1
            counts = self._hist_counts.setdefault(ep, [0] * (len(self.buckets) + 1))
            for i, le in enumerate(self.buckets):
                if seconds <= le:
                    counts[i] += 1
                    break
            else:
                counts[-1] += 1
            self._hist_sum[ep] += seconds

    def render(self, caches_by_status: Mapping[str, int] | None = None) -> str:
        """The exposition text of every metric."""
        out: list[str] = []

        def family(name: str, kind: str, help_: str, samples: Mapping[Labels, float]) -> None:
            out.append(f"# HELP {name} {help_}")
            out.append(f"# TYPE {name} {kind}")
            for labels in sorted(samples):
                out.append(f"{name}{_labels(labels)} {_number(samples[labels])}")

        with self._lock:
            family("cachekit_http_requests_total", "counter", "HTTP responses sent.", dict(self._requests))
            family("cachekit_http_response_body_bytes_total", "counter", "HTTP response body bytes sent.", dict(self._bytes))
            family("cachekit_http_errors_total", "counter", "HTTP responses with status >= 400.", dict(self._errors))
            family("cachekit_http_requests_in_progress", "gauge", "HTTP responses being sent.", dict(self._in_progress))
            name = "cachekit_http_request_duration_seconds"
            out.append(f"# HELP {name} Time from request to the last body byte handed to the server.")
            out.append(f"# TYPE {name} histogram")
            for labels in sorted(self._hist_counts):
                cumulative = 0
                counts = self._hist_counts[labels]
                for le, c in zip((*self.buckets, math.inf), counts, strict=True):
                    cumulative += c
                    out.append(f"{name}_bucket{_labels(labels, ('le', _number(le)))} {cumulative}")
                out.append(f"{name}_sum{_labels(labels)} {_number(self._hist_sum[labels])}")
                out.append(f"{name}_count{_labels(labels)} {cumulative}")
        if caches_by_status is not None:
            family("cachekit_caches", "gauge", "Caches found under the root at the last scan, by status.",
                   {(("status", s),): n for s, n in caches_by_status.items()})
        return "\n".join(out) + "\n"
