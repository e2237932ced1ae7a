"""Server-sent events: ``GET /v1/jobs/{id}/events`` (one job) and ``GET /v1/events`` (every job).

Both reuse the broker's job events (``service.notify``); an event only says "look again": what is sent
is read fresh from the job document (with the live progress from the broker). Without a broker the
streams poll the documents every 0.5 s.

Resume (``Last-Event-ID``): a job stream's event id is the job's state (``attempt:status:fraction:stage``),
so a client that reconnects with the id it saw last gets the current state only if it changed since, and
a finished job whose terminal state it already has ends the stream at once. The all-jobs stream's ids
are the events' times: a reconnect first replays the current state of every job updated after that time.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
from collections.abc import AsyncIterator
from typing import Annotated, Any

import redis
from fastapi import APIRouter, Header, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.sse import EventSourceResponse, ServerSentEvent

from service import notify
from service.dependencies import SettingsDep, StorageDep
from service.jobs import TERMINAL, now_iso, public_view
from service.routes.jobs import JobDoc
from service.storage import NotFound, Storage

router = APIRouter(tags=["events"])

POLL_S = 0.5  # without a broker: how often the documents are read
_STREAM = {200: {"content": {"text/event-stream": {"schema": {"type": "string"}}}}}


def _state_id(view: dict[str, Any]) -> str:
    """The event id of a job's state: it changes whenever the status, attempt or progress does."""
    p = view.get("progress") or {}
    stage = hashlib.sha1(str(p.get("stage", "")).encode()).hexdigest()[:8]
    return f"{view['attempt']}:{view['status']}:{p.get('fraction', 0.0)}:{stage}"


async def _view(storage: Storage, client: Any, job_id: str) -> dict[str, Any] | None:
    """The job as ``GET /v1/jobs/{id}`` shows it (live progress included); ``None`` once deleted."""
    try:
        doc = await run_in_threadpool(storage.load_job, job_id)
    except NotFound:
        return None
    if client is not None and doc["status"] == "running":
        with contextlib.suppress(redis.RedisError, OSError):
            doc = notify.with_live_progress(doc, await notify.async_live_progress(client, job_id))
    return public_view(doc)


@contextlib.asynccontextmanager
async def _subscribed(client: Any, **what: Any) -> AsyncIterator[notify.Subscription | None]:
    """A subscription to the broker's job events, or ``None`` (poll) if there is no reachable broker."""
    if client is None:
        yield None
        return
    try:
        async with notify.subscription(client, **what) as sub:
            yield sub
    except (redis.RedisError, OSError):
        yield None


async def _next(sub: notify.Subscription | None, timeout: float) -> notify.JobEvent | None:
    """The next event (``None`` after ``timeout``, or at once when polling)."""
    if sub is None:
        await asyncio.sleep(min(POLL_S, timeout))
        return None
    try:
        return await sub.next_event(timeout)
    except notify.BrokerLost:
        await asyncio.sleep(min(POLL_S, timeout))
        return None


@router.get(
    "/v1/jobs/{job_id}/events",
    response_class=EventSourceResponse,
    summary="A job's status and progress as server-sent events",
    responses={**_STREAM, 404: {}},
)
async def job_events(
    request: Request,
    storage: StorageDep,
    settings: SettingsDep,
    doc: JobDoc,
    last_event_id: Annotated[
        str | None,
        Header(max_length=200, description="Resume: the id of the last event received (its state)."),
    ] = None,
) -> AsyncIterator[ServerSentEvent]:
    """Event ``job`` (data: the job as ``GET /v1/jobs/{id}`` shows it) at once and on every change of its
    status or progress; the stream ends after the terminal state (``succeeded``, ``failed``,
    ``canceled``), and with an event ``deleted`` if the job is deleted meanwhile."""
    client = notify.async_client(settings.redis_url) if settings.redis_url else None
    job_id = doc["id"]
    last = last_event_id
    shown: tuple[int, float] = (0, -1.0)  # (attempt, fraction) last sent: a running job's never goes back
    async with _subscribed(client, jobs=[job_id]) as sub:
        while True:
            view = await _view(storage, client, job_id)
            if view is None:
                yield ServerSentEvent(event="deleted", data={"id": job_id})
                return
            state = _state_id(view)
            fraction = (view["attempt"], float(view["progress"]["fraction"]))
            stale = view["status"] == "running" and fraction < shown  # e.g. live progress not read this time
            if state != last and not stale:
                yield ServerSentEvent(event="job", id=state, data=view)
                last, shown = state, fraction
            if view["status"] in TERMINAL or await request.is_disconnected():
                return
            await _next(sub, 5.0)


@router.get(
    "/v1/events",
    response_class=EventSourceResponse,
    summary="Every job's status and progress changes as server-sent events",
    responses=_STREAM,
)
async def all_events(
    request: Request,
    storage: StorageDep,
    settings: SettingsDep,
    kind: Annotated[str | None, Query(max_length=200, description="Only jobs of this kind.")] = None,
    record_id: Annotated[str | None, Query(max_length=200, description="Only jobs on this record.")] = None,
    duration: Annotated[
        float,
        Query(gt=0, le=86400, description="End the stream after this many seconds (reconnect to go on)."),
    ] = 3600,
    last_event_id: Annotated[
        str | None,
        Header(max_length=200, description="Resume: jobs updated after this event's time are sent first."),
    ] = None,
) -> AsyncIterator[ServerSentEvent]:
    """Event ``job`` (data: ``{job_id, status, attempt, progress, at}``) for every change of every job
    (of ``kind``, on ``record_id``); the id is the change's time. With ``Last-Event-ID``, every job
    updated after that time is sent first (its current state)."""
    client = notify.async_client(settings.redis_url) if settings.redis_url else None
    loop = asyncio.get_running_loop()
    end = loop.time() + duration

    def wanted(d: dict[str, Any]) -> bool:
        return (kind is None or d.get("kind") == kind) and (
            record_id is None or d.get("record_id") == record_id
        )

    async def changed_since(since: str) -> list[dict[str, Any]]:
        docs = await run_in_threadpool(storage.list_jobs)
        return sorted(
            (d for d in docs if d.get("updated_at", "") > since and wanted(d)), key=lambda d: d["updated_at"]
        )

    def event_of(e: notify.JobEvent) -> ServerSentEvent:
        return ServerSentEvent(event="job", id=e.at, data=e.to_dict())

    async with _subscribed(client, everything=True) as sub:
        since = last_event_id or now_iso()
        if last_event_id:
            for d in await changed_since(since):
                yield event_of(notify.JobEvent.from_doc(d))
                since = d["updated_at"]
        visible: dict[str, bool] = {}
        while loop.time() < end and not await request.is_disconnected():
            if sub is None:  # no broker: the documents changed since the last look
                for d in await changed_since(since or ""):
                    yield event_of(notify.JobEvent.from_doc(d))
                    since = d["updated_at"]
                await asyncio.sleep(POLL_S)
                continue
            event = await _next(sub, min(5.0, max(end - loop.time(), 0.0)))
            if event is None:
                continue
            # only jobs this request's storage shows (its tenant's), of the kind and record asked for
            if event.job_id not in visible:
                try:
                    visible[event.job_id] = wanted(await run_in_threadpool(storage.load_job, event.job_id))
                except NotFound:
                    visible[event.job_id] = False
            if visible[event.job_id]:
                yield event_of(event)
