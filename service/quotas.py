"""Per-tenant quotas, a per-key request rate, and the service-wide queue ceiling (README "Security and
limits").

``enforce`` runs on every ``/v1`` request, after the key check (``service.dependencies.guard``, the routers'
one dependency):

- requests per second per key (``SYSID_RATE_LIMIT_RPS``, bursts of ``SYSID_RATE_LIMIT_BURST``): a token
  bucket per key in each API process -> ``429`` with ``Retry-After`` (open mode has no keys and no rate);
- a new record (``POST /v1/records``, ``GET /v1/signals/prbs?store=true``) while the tenant holds
  ``SYSID_QUOTA_RECORDS`` records or ``SYSID_QUOTA_STORED_BYTES`` bytes (records' samples and jobs'
  outputs) -> ``429``;
- a submission (``POST /v1/jobs``, ``/v1/jobs/batch``) while the tenant has ``SYSID_QUOTA_ACTIVE_JOBS``
  jobs queued or running -> ``429``; while the whole service has ``SYSID_MAX_QUEUE_LENGTH`` -> ``503``.

Counts come from the listing index (service/index.py): a submission's two checks read the counters its
triggers keep of the active jobs (one small query, whatever the number of jobs); a record's sums what the
tenant stores. A limit of 0 switches that check off.
"""

from __future__ import annotations

import math
import threading
import time

from fastapi import Request
from fastapi.concurrency import run_in_threadpool

from service.problems import TYPE_BASE, ProblemError
from service.tenants import Principal

_STORES = frozenset({"/v1/records"})
_SUBMITS = frozenset({"/v1/jobs", "/v1/jobs/batch"})


class TokenBucket:
    """``rate`` tokens a second up to ``burst``; ``take()`` returns 0 or the seconds until a token."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, float(burst)
        self.tokens, self.stamp = float(burst), time.monotonic()
        self.lock = threading.Lock()

    def take(self) -> float:
        with self.lock:
            now = time.monotonic()
            self.tokens = min(self.burst, self.tokens + (now - self.stamp) * self.rate)
            self.stamp = now
            if self.tokens >= 1.0:
                self.tokens -= 1.0
                return 0.0
            return (1.0 - self.tokens) / self.rate


class RateLimiter:
    """One token bucket per key id (the buckets of keys not seen for a minute are dropped)."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate, self.burst = rate, burst
        self._buckets: dict[str, TokenBucket] = {}
        self._lock = threading.Lock()
        self._swept = time.monotonic()

    def wait_s(self, key_id: str) -> float:
        """0 if the request may go ahead, else how long until it may."""
        with self._lock:
            now = time.monotonic()
            if now - self._swept > 60:
                self._buckets = {k: b for k, b in self._buckets.items() if now - b.stamp < 60}
                self._swept = now
            bucket = self._buckets.get(key_id)
            if bucket is None:
                bucket = self._buckets[key_id] = TokenBucket(self.rate, self.burst)
        return bucket.take()


def _too_many(detail: str, retry_after_s: float, slug: str, **ext: object) -> ProblemError:
    return ProblemError(
        429,
        "Too many requests",
        detail,
        type_=TYPE_BASE + slug,
        headers={"Retry-After": str(max(1, math.ceil(retry_after_s)))},
        **ext,
    )


def _stores_a_record(request: Request) -> bool:
    path = request.scope["path"]  # (not request.url: building it costs more than the whole check)
    if request.method == "POST" and path in _STORES:
        return True
    if path != "/v1/signals/prbs":
        return False
    return request.query_params.get("store", "").lower() in ("true", "1", "yes", "on")


async def enforce(request: Request, principal: Principal) -> None:
    """The rate of the request's key, then the tenant's quotas for what it adds; raise the problem.

    ``async``: it runs on the event loop (a submission's checks are one read of the index's active-job
    counters); only a record's quota, which sums what the tenant stores, goes to the thread pool.

    Parameters
    ----------
    request : Request
        The request (its app's state holds the settings, the rate limiter and the storage).
    principal : Principal
        Who sent it (the key check's answer).
    """
    app = request.app
    settings = app.state.settings
    if principal.key_id is not None and settings.rate_limit_rps > 0:
        wait = app.state.rate_limiter.wait_s(principal.key_id)
        if wait > 0:
            raise _too_many(
                f"more than {settings.rate_limit_rps:g} requests per second with this key "
                f"(SYSID_RATE_LIMIT_RPS, bursts of {settings.rate_limit_burst}); retry after the pause",
                wait,
                "rate-limited",
            )
    index = app.state.storage.index
    if _stores_a_record(request):
        use = await run_in_threadpool(index.usage, principal.tenant)
        for what, used, limit, setting in (
            ("records", use["records"], settings.quota_records, "SYSID_QUOTA_RECORDS"),
            ("stored bytes", use["stored_bytes"], settings.quota_stored_bytes, "SYSID_QUOTA_STORED_BYTES"),
        ):
            if limit and used >= limit:
                raise _too_many(
                    f"quota reached: {used} {what} stored, the limit is {limit} ({setting}); delete records "
                    "or jobs you no longer need",
                    60,
                    "quota-exceeded",
                    quota=setting,
                )
    elif request.method == "POST" and request.scope["path"] in _SUBMITS:
        if not (settings.quota_active_jobs or settings.max_queue_length):
            return
        active, total = index.active_counts(principal.tenant)
        if settings.quota_active_jobs and active >= settings.quota_active_jobs:
            raise _too_many(
                f"quota reached: {active} jobs queued or running, the limit is "
                f"{settings.quota_active_jobs} (SYSID_QUOTA_ACTIVE_JOBS); retry when some have finished",
                5,
                "quota-exceeded",
                quota="SYSID_QUOTA_ACTIVE_JOBS",
            )
        if settings.max_queue_length and total >= settings.max_queue_length:
            raise ProblemError(
                503,
                "Service unavailable",
                f"the service's queue is full ({settings.max_queue_length} jobs queued or running, "
                "SYSID_MAX_QUEUE_LENGTH); nothing was stored, retry later",
                type_=TYPE_BASE + "queue-full",
                headers={"Retry-After": "10"},
            )
