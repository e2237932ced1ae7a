"""Server-sent events: ``GET /v1/jobs/{id}/events`` (one job) and ``GET /v1/events`` (every job).

Both reuse the broker's job events (``service.notify``); an event only says "look again": what is sent
is read fresh from the job document (with the live progress from the broker). Without a broker the
streams poll the documents every 0.5 s.

Resume (``Last-Event-ID``): a job stream's event id is the job's state (``attempt:status:fraction:stage``),
so a client that reconnects with the id it saw last gets the current state only if it changed since, and
a finished job whose terminal state it already has ends the stream at once. The all-jobs stream's ids
are the events' ids in the broker's event log (``<ms>-<seq>``, ``service.notify``): a reconnect is first
replayed every event it missed, in order, progress included. Only if the log no longer holds that id
(it keeps about ``notify.EVENT_LOG_LEN`` events), or the id is a time (a stream served without a broker
gives the events' times), it is sent the current state of every job updated since instead.
"""

from __future__ import annotations

import asyncio
import contextlib
import hashlib
from collections.abc import AsyncIterator
from datetime import UTC, datetime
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
        Header(max_length=200, description="Resume: the id of the last event received; the events "
               "missed since are sent first."),
    ] = None,
) -> AsyncIterator[ServerSentEvent]:
    """Event ``job`` (data: ``{job_id, status, attempt, progress, at}``) for every change of every job
    (of ``kind``, on ``record_id``); the id is the event's id in the broker's event log. With
    ``Last-Event-ID``, every event missed since that id is sent first, in order, progress included (if
    the log no longer holds it: the current state of every job updated since)."""
    client = notify.async_client(settings.redis_url) if settings.redis_url else None
    loop = asyncio.get_running_loop()
    end = loop.time() + duration
    visible: dict[str, bool] = {}

    def wanted(d: dict[str, Any]) -> bool:
        return (kind is None or d.get("kind") == kind) and (
            record_id is None or d.get("record_id") == record_id
        )

    async def shown(job_id: str) -> bool:
        """Whether this request's storage shows the job (its tenant's) and it is of the kind and record."""
        if job_id not in visible:
            try:
                visible[job_id] = wanted(await run_in_threadpool(storage.load_job, job_id))
            except NotFound:
                visible[job_id] = False
        return visible[job_id]

    async def changed_since(since: str) -> list[dict[str, Any]]:
        docs = await run_in_threadpool(storage.list_jobs)
        return sorted(
            (d for d in docs if d.get("updated_at", "") > since and wanted(d)), key=lambda d: d["updated_at"]
        )

    async with _subscribed(client, everything=True) as sub:
        if sub is None:  # no broker: the documents changed since the last look, ids are their times
            since = last_event_id or now_iso()
            while loop.time() < end and not await request.is_disconnected():
                for d in await changed_since(since):
                    data = notify.JobEvent.from_doc(d).to_dict()
                    yield ServerSentEvent(event="job", id=d["updated_at"], data=data)
                    since = d["updated_at"]
                await asyncio.sleep(POLL_S)
            return
        # subscribed first, so that nothing logged after the replay's last read is missed
        cursor = await notify.last_log_id(client)
        last_key = notify.log_key(cursor)
        if last_event_id:
            resume_key = notify.log_key(last_event_id)
            complete = False
            if resume_key is not None:
                with contextlib.suppress(redis.RedisError, OSError):
                    _, complete = await notify.events_after(client, last_event_id, count=1)
            if complete:
                last_key = resume_key
                catch_up = True
            else:  # the log does not reach back that far: the current state of the jobs updated since
                for d in await changed_since(_since_time(last_event_id)):
                    yield ServerSentEvent(event="job", id=cursor, data=notify.JobEvent.from_doc(d).to_dict())
                catch_up = False
        else:
            catch_up = False
        while loop.time() < end and not await request.is_disconnected():
            if catch_up:  # read the log after the last event sent (a resume, or a lost subscription)
                after = "{}-{}".format(*last_key) if last_key else "0-0"
                try:
                    missed, _ = await notify.events_after(client, after)
                except (redis.RedisError, OSError):
                    await asyncio.sleep(POLL_S)
                    continue
                for event in missed:
                    if await shown(event.job_id):
                        yield ServerSentEvent(event="job", id=event.log_id, data=event.to_dict())
                    last_key = notify.log_key(event.log_id or "")
                catch_up = len(missed) >= 1000
                continue
            try:
                event = await sub.next_event(min(5.0, max(end - loop.time(), 0.0)))
            except notify.BrokerLost:
                await asyncio.sleep(POLL_S)
                catch_up = True
                continue
            if event is None or event.log_id is None:
                continue
            key = notify.log_key(event.log_id)
            if key is None or (last_key is not None and key <= last_key):
                continue  # sent already (by the replay)
            last_key = key
            if await shown(event.job_id):
                yield ServerSentEvent(event="job", id=event.log_id, data=event.to_dict())


def _since_time(last_event_id: str) -> str:
    """The time (ISO 8601, as documents store it) from which a resume that the log cannot serve replays
    the jobs' current states: a log id's milliseconds, or the id itself (a time)."""
    key = notify.log_key(last_event_id)
    if key is None:
        return last_event_id
    try:
        at = datetime.fromtimestamp(key[0] / 1000, UTC)
    except (OverflowError, ValueError, OSError):  # an id beyond any time: nothing was updated after it
        return "9999"
    return at.isoformat(timespec="milliseconds").replace("+00:00", "Z")
