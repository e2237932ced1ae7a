"""Webhook deliveries, the part shared by every process: the delivery queue in the broker and the signature.

A job (or batch) may carry a ``callback_url``. When the job reaches a terminal state (``succeeded``,
``failed`` or ``canceled``), whoever stored that state (the worker, the API canceling it, the reaper
failing it) queues a delivery with the terminal event (``service.notify.finish``): the job's id goes into
the broker's sorted set ``sysid:webhooks:due``, scored by the time the next try is due. The dispatcher
(``worker/webhooks.py``, run by every worker supervisor) claims due deliveries, POSTs them and records each
try in the job document, so no job slot ever waits for a receiver, and a delivery outlives the process
that queued or tried it.

The body is the job as ``GET /v1/jobs/{id}`` shows it, without its ``deliveries`` (so every try of a
delivery sends the same body). Headers:

- ``X-Sysid-Signature: t=<unix seconds>,v1=<hex>``: HMAC-SHA256 of ``"<t>." + body`` with the job's
  tenant's webhook secret (``service.tenants.WebhookSecrets``); a receiver recomputes it and refuses old
  timestamps (replays);
- ``X-Sysid-Event: job.succeeded`` / ``job.failed`` / ``job.canceled``;
- ``X-Sysid-Delivery: <id>``: the same on every try of one delivery (a receiver can drop repeats).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import time
from typing import Any

from service.jobs import TERMINAL, public_view

DUE_KEY = "sysid:webhooks:due"
RETRY_DELAYS_S = (1.0, 2.0, 4.0, 8.0)  # before the 2nd, 3rd, 4th and 5th try
MAX_TRIES = len(RETRY_DELAYS_S) + 1


def delivery_id(job_id: str, status: str) -> str:
    """The id of the delivery of job ``job_id``'s terminal state ``status`` (the same in every process)."""
    return hashlib.sha256(f"{job_id}:{status}".encode()).hexdigest()[:32]


def wants_delivery(doc: dict[str, Any]) -> bool:
    """Whether the stored job ``doc`` is terminal and has a ``callback_url``."""
    return bool(doc.get("callback_url")) and doc.get("status") in TERMINAL


def queue_delivery(pipe: Any, doc: dict[str, Any], *, now: float | None = None) -> None:
    """Queue the delivery of the terminal job ``doc`` on the broker pipeline ``pipe`` (no-op without a
    ``callback_url``; a delivery already queued for the job keeps its due time)."""
    if wants_delivery(doc):
        pipe.zadd(DUE_KEY, {doc["id"]: time.time() if now is None else now}, nx=True)


def body(doc: dict[str, Any]) -> bytes:
    """The body posted for the job document ``doc`` (its public view without ``deliveries``)."""
    view = public_view(doc)
    view.pop("deliveries", None)
    return json.dumps(view, separators=(",", ":"), allow_nan=False).encode()


def signature(payload: bytes, secret: str, timestamp: int) -> str:
    """The ``X-Sysid-Signature`` value of ``payload`` sent at ``timestamp`` (unix seconds).

    Parameters
    ----------
    payload : bytes
        The request body.
    secret : str
        The tenant's webhook secret.
    timestamp : int
        Unix seconds, also sent in the header.

    Returns
    -------
    str
        ``t=<timestamp>,v1=<hex HMAC-SHA256 of "<timestamp>." + payload>``.
    """
    mac = hmac.new(secret.encode(), f"{timestamp}.".encode() + payload, hashlib.sha256).hexdigest()
    return f"t={timestamp},v1={mac}"


def verify(payload: bytes, header: str, secret: str, *, tolerance_s: float = 300.0,
           now: float | None = None) -> bool:
    """Whether ``header`` (an ``X-Sysid-Signature`` value) signs ``payload`` with ``secret`` within
    ``tolerance_s`` of ``now``: what a receiver checks.

    Parameters
    ----------
    payload : bytes
        The request body as received.
    header : str
        The ``X-Sysid-Signature`` header.
    secret : str
        The tenant's webhook secret.
    tolerance_s : float
        The largest accepted age (either way) of the signature's timestamp.
    now : float, optional
        The current unix time.

    Returns
    -------
    bool
        True if the signature is valid and recent.
    """
    try:
        parts = dict(p.split("=", 1) for p in header.split(","))
        ts = int(parts["t"])
    except (KeyError, ValueError):
        return False
    now = time.time() if now is None else now
    if abs(now - ts) > tolerance_s:
        return False
    expected = signature(payload, secret, ts).split("v1=", 1)[1]
    return hmac.compare_digest(expected, parts.get("v1", ""))
