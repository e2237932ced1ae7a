"""Prometheus metrics of the API: ``GET /metrics`` (``prometheus-client``, text exposition format).

- ``sysid_http_requests_total{method, route, status}`` and ``sysid_http_request_duration_seconds{method,
  route}``: counted by a middleware under the route's template (``/v1/jobs/{job_id}``), never the raw path
  (no ids as labels); event streams are counted but not timed (their duration is the client's).
- At each scrape, from the counters the listing index keeps as jobs and records change (service/index.py:
  a few small tables, so a scrape costs the same at 10 or 10^6 jobs): ``sysid_jobs{kind, status}`` (the
  stored jobs), ``sysid_job_duration_seconds{kind}`` (a histogram of the run times of the jobs that
  succeeded since the index was built), ``sysid_stored_bytes{what}`` (records' samples, jobs' outputs);
  from the broker: ``sysid_queue_depth`` (jobs waiting in the RQ queue), ``sysid_workers`` (RQ workers
  registered alive) and ``sysid_broker_up``.

Every app has its own registry (``app.state.metrics``), so two apps in one process do not mix counts.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from fastapi import FastAPI, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Histogram, generate_latest
from prometheus_client import Counter as PromCounter
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.index import DURATION_BUCKETS
from service.settings import Settings
from service.storage import Storage

STREAMING_ROUTES = frozenset({"/v1/jobs/{job_id}/events", "/v1/events"})


class StoreCollector(Collector):
    """What the data directory and the broker hold, read at each scrape (the index's counters)."""

    def __init__(self, storage: Storage, settings: Settings) -> None:
        self.storage = storage
        self.settings = settings

    def collect(self) -> Iterator[Metric]:
        figures = self.storage.index.metrics()
        jobs = GaugeMetricFamily("sysid_jobs", "Stored jobs by kind and status.", labels=["kind", "status"])
        for (kind, status), n in sorted(figures["jobs"].items()):
            jobs.add_metric([kind, status], n)
        yield jobs
        yield self._durations(figures["durations"])
        stored = GaugeMetricFamily("sysid_stored_bytes", "Bytes stored: records' samples, jobs' outputs.",
                                   labels=["what"])
        for what in ("records", "jobs"):
            stored.add_metric([what], figures["stored_bytes"].get(what, 0))
        yield stored
        yield from self._broker()

    @staticmethod
    def _durations(durations: dict[str, tuple[dict[float, int], int, float]]) -> Metric:
        h = HistogramMetricFamily(
            "sysid_job_duration_seconds", "Run time of the succeeded jobs by kind.", labels=["kind"]
        )
        for kind, (buckets, count, total) in sorted(durations.items()):
            points: list[tuple[str, float]] = [(str(b), buckets.get(b, 0)) for b in DURATION_BUCKETS]
            points.append(("+Inf", count))
            h.add_metric([kind], points, total)
        return h

    def _broker(self) -> Iterator[Metric]:
        from rq import Worker

        from service import queue as q

        up = GaugeMetricFamily("sysid_broker_up", "1 if the broker answered this scrape.")
        try:
            conn = q.connection(self.settings)
            depth = q.queue(self.settings, conn).count
            workers = Worker.count(queue=q.queue(self.settings, conn))
        except Exception:  # noqa: BLE001 - no broker configured or reachable: the scrape still answers
            up.add_metric([], 0)
            yield up
            return
        up.add_metric([], 1)
        yield up
        yield GaugeMetricFamily("sysid_queue_depth", "Jobs waiting in the queue.", value=depth)
        yield GaugeMetricFamily("sysid_workers", "RQ workers registered alive on the queue.", value=workers)


def _unrouted(path: str) -> str:
    """The label of a request no route matched: the static mounts by their prefix, the rest as one."""
    for prefix in ("/static/docs", "/static/ui"):
        if path.startswith(prefix + "/"):
            return prefix + "/{file}"
    return "(unmatched)"


class RequestMetrics:
    """ASGI middleware: counts each HTTP request under its route template and status, and times it."""

    def __init__(self, app: ASGIApp, requests: PromCounter, latency: Histogram) -> None:
        self.app = app
        self.requests = requests
        self.latency = latency

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = getattr(scope.get("route"), "path", None) or _unrouted(scope["path"])
            self.requests.labels(scope["method"], route, str(status)).inc()
            if route not in STREAMING_ROUTES:
                self.latency.labels(scope["method"], route).observe(time.perf_counter() - start)


def install_metrics(app: FastAPI) -> None:
    """Count every request and serve ``GET /metrics`` (not in the API contract; open like /healthz)."""
    registry = CollectorRegistry()
    requests = PromCounter(
        "sysid_http_requests", "HTTP requests by route and status.", ["method", "route", "status"],
        registry=registry,
    )
    latency = Histogram(
        "sysid_http_request_duration_seconds", "Time to answer a request, by route.", ["method", "route"],
        registry=registry,
    )
    registry.register(StoreCollector(app.state.storage, app.state.settings))
    app.state.metrics = registry

    app.add_middleware(RequestMetrics, requests=requests, latency=latency)

    @app.get("/metrics", include_in_schema=False)
    def metrics() -> Response:
        return Response(generate_latest(registry), media_type=CONTENT_TYPE_LATEST)
