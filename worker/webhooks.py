"""Webhooks: when a job with a ``callback_url`` has succeeded or failed, POST its job document there.

The body is the job as ``GET /v1/jobs/{id}`` shows it (JSON). Headers:

- ``X-Sysid-Signature: t=<unix seconds>,v1=<hex>``: HMAC-SHA256 with ``SYSID_WEBHOOK_SECRET`` of
  ``"<t>." + body`` (a receiver recomputes it and refuses old timestamps to stop replays); absent when no
  secret is configured;
- ``X-Sysid-Event: job.succeeded`` / ``job.failed``, ``X-Sysid-Delivery: <id>`` (the same on every retry).

A delivery is retried on a connection error or a non-2xx answer after 1, 2, 4 and 8 s (five tries);
each try is appended to the job document's ``deliveries`` (``attempt``, ``at``, ``status_code``, ``ok``,
``error``). It runs on a thread of the worker process, so the worker goes on with the next job.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import threading
import time
import uuid
from typing import Any

import httpx

from service.jobs import now_iso, public_view
from service.storage import NotFound, Storage

log = logging.getLogger("sysid.webhooks")
RETRY_DELAYS_S = (0.0, 1.0, 2.0, 4.0, 8.0)
TIMEOUT_S = 10.0


def signature(body: bytes, secret: str, timestamp: int) -> str:
    """The ``X-Sysid-Signature`` value of ``body`` sent at ``timestamp`` (unix seconds)."""
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={timestamp},v1={mac}"


def _record(st: Storage, job_id: str, entry: dict[str, Any]) -> None:
    def change(doc: dict[str, Any]) -> dict[str, Any]:
        doc["deliveries"] = [*(doc.get("deliveries") or []), entry]
        return doc

    st.update_job(job_id, change)


def deliver(
    st: Storage, doc: dict[str, Any], secret: str, delays: tuple[float, ...] = RETRY_DELAYS_S
) -> bool:
    """POST the finished job ``doc`` to its ``callback_url`` until a 2xx answer or the tries run out.

    Returns whether it was delivered; every try is recorded in the job document.
    """
    url = doc["callback_url"]
    body = json.dumps(public_view(doc), separators=(",", ":")).encode()
    delivery = uuid.uuid4().hex
    for attempt, delay in enumerate(delays, start=1):
        time.sleep(delay)
        headers = {
            "Content-Type": "application/json",
            "X-Sysid-Event": f"job.{doc['status']}",
            "X-Sysid-Delivery": delivery,
        }
        if secret:
            headers["X-Sysid-Signature"] = signature(body, secret, int(time.time()))
        entry: dict[str, Any] = {
            "attempt": attempt,
            "at": now_iso(),
            "status_code": None,
            "ok": False,
            "error": None,
        }
        try:
            r = httpx.post(url, content=body, headers=headers, timeout=TIMEOUT_S, follow_redirects=False)
            entry.update(status_code=r.status_code, ok=200 <= r.status_code < 300)
        except httpx.HTTPError as exc:
            entry["error"] = f"{type(exc).__name__}: {exc}"[:500]
        try:
            _record(st, doc["id"], entry)
        except NotFound:  # the job was deleted meanwhile: nobody to tell
            return False
        if entry["ok"]:
            return True
        log.info(
            "webhook of %s to %s: try %d failed (%s)",
            doc["id"],
            url,
            attempt,
            entry["error"] or entry["status_code"],
        )
    return False


def deliver_later(st: Storage, doc: dict[str, Any], secret: str) -> None:
    """:func:`deliver` on a thread (the worker does not wait for the receiver)."""
    threading.Thread(target=deliver, args=(st, doc, secret), name=f"webhook-{doc['id']}", daemon=True).start()
