"""The webhook dispatcher: POSTs the finished jobs queued in the broker to their ``callback_url``.

``service/webhooks.py`` describes the delivery (queue, body, headers, signature). The dispatcher runs on
threads of the worker supervisor (``python -m worker``), beside the RQ workers, never in them: a slow or
failing receiver holds a dispatcher thread, not a job slot.

Each pass claims the deliveries that are due (a Lua script moves their score ``LEASE_S`` into the future,
so the dispatchers of several hosts never try one delivery at the same time, and a dispatcher that dies
mid-try leaves it to be claimed again after the lease), then tries each on a thread pool: the job's
tenant's secret signs the body (``service.tenants.WebhookSecrets``), and the try is appended to the job
document's ``deliveries`` (``delivery``, ``event``, ``attempt``, ``at``, ``status_code``, ``ok``,
``error``). A 2xx answer ends the delivery; otherwise the next try is due after 1, 2, 4 and 8 s (five
tries in all). Every try is counted from the job document, so retries survive restarts of any process.
"""

from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import httpx
import redis

from service.jobs import now_iso
from service.settings import Settings
from service.storage import NotFound, Storage
from service.tenants import WebhookSecrets
from service.webhooks import (
    DUE_KEY,
    MAX_TRIES,
    RETRY_DELAYS_S,
    body,
    delivery_id,
    signature,
    wants_delivery,
)

log = logging.getLogger("sysid.webhooks")
TIMEOUT_S = 10.0  # one try's connect + answer time
LEASE_S = 60.0  # a claimed delivery is claimed again after this long (its dispatcher died mid-try)
POLL_S = 0.2
THREADS = 4

# ARGV: now, lease until, at most n -> the due job ids, now leased
_CLAIM = """
local ids = redis.call('ZRANGEBYSCORE', KEYS[1], '-inf', ARGV[1], 'LIMIT', 0, tonumber(ARGV[3]))
for _, id in ipairs(ids) do redis.call('ZADD', KEYS[1], 'XX', ARGV[2], id) end
return ids
"""


def tries_of(doc: dict[str, Any], delivery: str) -> list[dict[str, Any]]:
    """The recorded tries of ``delivery`` in the job document ``doc``."""
    return [d for d in doc.get("deliveries") or [] if d.get("delivery") == delivery]


class Dispatcher:
    """Claims due deliveries from the broker and tries them on a thread pool (see the module docstring).

    Parameters
    ----------
    settings : Settings
        The broker, the data directory and ``SYSID_WEBHOOK_SECRET`` (the default tenant's secret).
    conn : redis.Redis
        The broker.
    storage : Storage, optional
        The data directory (opened from ``settings`` if not given).
    threads : int
        Deliveries tried at the same time.
    """

    def __init__(
        self, settings: Settings, conn: redis.Redis, storage: Storage | None = None, threads: int = THREADS
    ) -> None:
        self.conn = conn
        self.storage = storage or Storage(settings.data_dir)
        self.secrets = WebhookSecrets(self.storage.root, settings.webhook_secret)
        self.threads = threads
        self._claim = conn.register_script(_CLAIM)
        self._pool = ThreadPoolExecutor(threads, thread_name_prefix="webhook")
        self._busy = threading.Semaphore(threads)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # ------------------------------------------------------------------ loop
    def start(self) -> None:
        """Run :meth:`run` on a daemon thread."""
        self._thread = threading.Thread(target=self.run, name="webhook-dispatcher", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop claiming; wait up to ``timeout`` s for the tries under way (the rest are claimed again)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self._pool.shutdown(wait=False, cancel_futures=True)

    def run(self) -> None:
        """Claim and try due deliveries until :meth:`stop` (a lost broker is retried every second)."""
        while not self._stop.is_set():
            try:
                claimed = self.claim_and_submit()
            except (redis.RedisError, OSError) as exc:
                log.warning("webhook dispatcher: broker unreachable (%s)", exc)
                self._stop.wait(1.0)
                continue
            if not claimed:
                self._stop.wait(POLL_S)

    def claim_and_submit(self) -> int:
        """Claim as many due deliveries as there are free threads and start trying them; returns how many."""
        free = 0
        while self._busy.acquire(blocking=False):
            free += 1
        if free == 0:
            return 0
        now = time.time()
        ids = [i.decode() if isinstance(i, bytes) else str(i) for i in self._claim(
            keys=[DUE_KEY], args=[now, now + LEASE_S, free]
        )]
        for _ in range(free - len(ids)):
            self._busy.release()
        for job_id in ids:
            self._pool.submit(self._try_released, job_id)
        return len(ids)

    def _try_released(self, job_id: str) -> None:
        try:
            self.try_delivery(job_id)
        except Exception:  # noqa: BLE001 - logged; the lease makes the delivery due again
            log.exception("webhook of %s: try failed unexpectedly", job_id)
        finally:
            self._busy.release()

    # ------------------------------------------------------------------ one try
    def try_delivery(self, job_id: str) -> bool | None:
        """One try of job ``job_id``'s delivery (claimed by this dispatcher).

        Returns True once delivered, False when the tries are used up, None when another try is due
        (rescheduled in the broker).
        """
        try:
            doc = self.storage.load_job(job_id)
        except NotFound:  # deleted meanwhile: nobody to tell
            self.conn.zrem(DUE_KEY, job_id)
            return False
        if not wants_delivery(doc):
            self.conn.zrem(DUE_KEY, job_id)
            return False
        delivery = delivery_id(job_id, doc["status"])
        tries = tries_of(doc, delivery)
        if any(t.get("ok") for t in tries) or len(tries) >= MAX_TRIES:  # done already (queued twice)
            self.conn.zrem(DUE_KEY, job_id)
            return bool(any(t.get("ok") for t in tries))
        attempt = len(tries) + 1
        entry = self._post(doc, delivery, attempt)
        try:
            self.storage.update_job(job_id, lambda d: _appended(d, entry))
        except NotFound:
            self.conn.zrem(DUE_KEY, job_id)
            return False
        if entry["ok"] or attempt >= MAX_TRIES:
            self.conn.zrem(DUE_KEY, job_id)
            if not entry["ok"]:
                log.warning("webhook of %s to %s: given up after %d tries", job_id, doc["callback_url"],
                            attempt)
            return bool(entry["ok"])
        self.conn.zadd(DUE_KEY, {job_id: time.time() + RETRY_DELAYS_S[attempt - 1]}, xx=True)
        log.info("webhook of %s to %s: try %d failed (%s)", job_id, doc["callback_url"], attempt,
                 entry["error"] or entry["status_code"])
        return None

    def _post(self, doc: dict[str, Any], delivery: str, attempt: int) -> dict[str, Any]:
        payload = body(doc)
        event = f"job.{doc['status']}"
        secret = self.secrets.get(doc.get("tenant")).secret
        headers = {
            "Content-Type": "application/json",
            "User-Agent": "sysid-webhooks/1",
            "X-Sysid-Event": event,
            "X-Sysid-Delivery": delivery,
            "X-Sysid-Signature": signature(payload, secret, int(time.time())),
        }
        entry: dict[str, Any] = {
            "delivery": delivery,
            "event": event,
            "attempt": attempt,
            "at": now_iso(),
            "status_code": None,
            "ok": False,
            "error": None,
        }
        try:
            r = httpx.post(doc["callback_url"], content=payload, headers=headers, timeout=TIMEOUT_S,
                           follow_redirects=False)
            entry.update(status_code=r.status_code, ok=200 <= r.status_code < 300)
        except httpx.HTTPError as exc:
            entry["error"] = f"{type(exc).__name__}: {exc}"[:500]
        return entry


def _appended(doc: dict[str, Any], entry: dict[str, Any]) -> dict[str, Any]:
    doc["deliveries"] = [*(doc.get("deliveries") or []), entry]
    return doc
