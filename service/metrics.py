"""Prometheus metrics: request counts and latencies per endpoint, job counts, queue depth."""
from __future__ import annotations

from collections.abc import Callable

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest

REGISTRY = CollectorRegistry()

REQUESTS = Counter(
    "sideview_requests_total", "HTTP requests by endpoint and status",
    ["method", "endpoint", "status"], registry=REGISTRY,
)
LATENCY = Histogram(
    "sideview_request_duration_seconds", "HTTP request latency by endpoint",
    ["method", "endpoint"], registry=REGISTRY,
    buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300),
)
JOBS = Gauge("sideview_jobs", "Jobs by status", ["status"], registry=REGISTRY)
QUEUE_DEPTH = Gauge("sideview_queue_depth", "Jobs waiting in the queue", registry=REGISTRY)

#: Called before rendering to refresh gauges that come from elsewhere (the job store).
collectors: list[Callable[[], None]] = []

_KNOWN_PREFIXES = ("/features", "/match", "/texture", "/jobs", "/healthz", "/readyz", "/metrics", "/viewer")


def _endpoint(path: str) -> str:
    # Bound the label cardinality: unknown paths are one label.
    for p in _KNOWN_PREFIXES:
        if path == p or path.startswith(p + "/") or path.startswith(p + "{"):
            return path
    return "other"


def observe_request(method: str, path: str, status: int, seconds: float) -> None:
    ep = _endpoint(path)
    REQUESTS.labels(method, ep, str(status)).inc()
    LATENCY.labels(method, ep).observe(seconds)


def render() -> tuple[bytes, str]:
    for c in collectors:
        try:
            c()
        except Exception:  # a metrics source down must not break /metrics
            pass
    return generate_latest(REGISTRY), CONTENT_TYPE_LATEST
