"""Job events and live progress through the broker: Redis pub/sub channels and one progress key per job.

Whoever changes a job (the worker running it, the API canceling it, the reaper re-queuing it) publishes a
:class:`JobEvent` *after* the change is stored; whoever waits for a job subscribes *before* it reads the
job, so no change falls between the read and the subscription. An event is a hint to look again, the
job document stays the truth: a subscriber that sees a terminal event re-reads the document.

Channels (an event goes to all that apply)::

    sysid:events:job:<job_id>        one job's events (``GET /v1/jobs/{id}?wait=S``, a job's SSE stream)
    sysid:events:tenant:<tenant>     every event of one tenant's jobs (a tenant's SSE stream)
    sysid:events:all                 every event (an admin's or the open API's stream)

Every event is also appended to the event log ``sysid:events:log``, a Redis stream of the latest
``EVENT_LOG_LEN`` events (about; trimmed as it grows), in the same atomic step as its publication: the
event carries its log id (``JobEvent.log_id``, ``<ms>-<seq>``), so a client of ``GET /v1/events`` that
reconnects with the last id it saw is replayed every event it missed (:func:`events_after`), progress
included.

Live progress is kept in the broker, not in the job document: ``sysid:progress:<job_id>`` holds the latest
``{"attempt", "fraction", "stage", "updated_at"}`` of the running attempt (expires after a day); the
outcome written with the job document carries the final progress.

Use from synchronous code (worker, API handlers in the threadpool)::

    notify.publish(conn, notify.JobEvent.from_doc(doc))
    notify.report_progress(conn, job_id, attempt, 0.5, "sweeping orders")
    notify.live_progress(conn, job_id)           # -> {"attempt", "fraction", "stage", ...} | None

and from ``async`` code (SSE, ``?wait=``), with a ``redis.asyncio`` client (:func:`async_client`)::

    async with notify.subscription(client, jobs=[job_id]) as sub:   # or tenants=[...], everything=True
        doc = load()                              # read after subscribing
        event = await sub.next_event(timeout=5)   # -> JobEvent | None (timeout); BrokerLost: re-read

    doc = await notify.wait_for_job(client, job_id, timeout=10, load=load)   # terminal or timed out

In a process, all subscriptions of one client share a single broker subscription (to
``sysid:events:all``) that fans events out to local queues: waiting costs no broker round trip.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
import weakref
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import orjson
import redis
import redis.asyncio as aioredis

from service import webhooks
from service.jobs import TERMINAL, now_iso

ALL_CHANNEL = "sysid:events:all"
EVENT_LOG = "sysid:events:log"
EVENT_LOG_LEN = 10_000  # events kept for resumes (a few minutes of a busy service)
PROGRESS_TTL_S = 86400
POLL_FALLBACK_S = 0.25  # when the broker cannot be subscribed to, waiting polls the document this often


def job_channel(job_id: str) -> str:
    """The channel of one job's events."""
    return f"sysid:events:job:{job_id}"


def tenant_channel(tenant: str) -> str:
    """The channel of every event of one tenant's jobs."""
    return f"sysid:events:tenant:{tenant}"


def progress_key(job_id: str) -> str:
    return f"sysid:progress:{job_id}"


@dataclass(frozen=True)
class JobEvent:
    """One change of a job: its status, attempt and progress as they are now.

    Attributes
    ----------
    job_id, status, attempt : the job, its status (``queued|running|succeeded|failed|canceled``) and the
        attempt the event is about.
    progress : ``{"fraction": 0..1, "stage": str}``.
    tenant : the job's tenant (``None`` in open mode).
    at : ISO 8601 time of the change.
    log_id : its id in the event log (``<ms>-<seq>``), set once it is published (``None`` before).
    """

    job_id: str
    status: str
    attempt: int
    progress: dict[str, Any] = field(default_factory=dict)
    tenant: str | None = None
    at: str = field(default_factory=now_iso)
    log_id: str | None = None

    @property
    def terminal(self) -> bool:
        return self.status in TERMINAL

    def to_dict(self) -> dict[str, Any]:
        """The event's fields (``log_id`` left out: it is the event's id, not its data)."""
        return {
            "job_id": self.job_id,
            "status": self.status,
            "attempt": self.attempt,
            "progress": dict(self.progress),
            "tenant": self.tenant,
            "at": self.at,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), separators=(",", ":"))

    @classmethod
    def from_json(cls, data: bytes | str) -> JobEvent:
        d = orjson.loads(data)
        return cls(
            job_id=d["job_id"],
            status=d["status"],
            attempt=int(d["attempt"]),
            progress=d.get("progress") or {},
            tenant=d.get("tenant"),
            at=d.get("at") or now_iso(),
            log_id=d.get("log_id"),
        )

    @classmethod
    def from_doc(cls, doc: dict[str, Any]) -> JobEvent:
        """The event announcing the job document ``doc`` as stored."""
        return cls(
            job_id=doc["id"],
            status=doc["status"],
            attempt=int(doc.get("attempt") or 1),
            progress=dict(doc.get("progress") or {}),
            tenant=doc.get("tenant"),
            at=doc.get("updated_at") or now_iso(),
        )

    def channels(self) -> list[str]:
        out = [job_channel(self.job_id), ALL_CHANNEL]
        if self.tenant:
            out.append(tenant_channel(self.tenant))
        return out


# ----------------------------------------------------------------------------- publishing (sync)
# KEYS: the event log, then the channels; ARGV: the event's JSON object, the log length.
# Appends the event to the log and publishes it, with its log id as "log_id", on every channel.
_PUBLISH = """
local id = redis.call('XADD', KEYS[1], 'MAXLEN', '~', ARGV[2], '*', 'e', ARGV[1])
local data = '{"log_id":"' .. id .. '",' .. string.sub(ARGV[1], 2)
for i = 2, #KEYS do redis.call('PUBLISH', KEYS[i], data) end
return id
"""


def publish(conn: redis.Redis, event: JobEvent, *, pipeline: Any = None) -> None:
    """Append ``event`` to the event log and publish it on its channels, in one atomic step (one round
    trip; or queued on ``pipeline`` if given).

    ``EVAL`` with the script's text, not ``EVALSHA``: no script-cache check before each pipeline (redis-py
    adds a round trip for that) and nothing to reload after a broker restart; the broker compiles it once.
    """
    if pipeline is None:
        conn.execute_command(*publish_command(event))
    else:
        pipeline.execute_command(*publish_command(event))


def publish_command(event: JobEvent) -> tuple[Any, ...]:
    """The broker command :func:`publish` sends for ``event`` (for a caller that sends it itself, e.g.
    without waiting for its reply: ``redis.Connection.send_command(*publish_command(event))``)."""
    keys = [EVENT_LOG, *event.channels()]
    return ("EVAL", _PUBLISH, len(keys), *keys, event.to_json(), EVENT_LOG_LEN)


def report_progress(
    conn: redis.Redis,
    job_id: str,
    attempt: int,
    fraction: float,
    stage: str,
    *,
    tenant: str | None = None,
) -> None:
    """Store the running attempt's progress in the broker and publish it (one round trip)."""
    progress = {"fraction": round(float(fraction), 4), "stage": stage}
    event = JobEvent(job_id, "running", attempt, progress, tenant)
    with conn.pipeline(transaction=False) as pipe:
        pipe.set(
            progress_key(job_id),
            json.dumps({"attempt": attempt, **progress, "updated_at": event.at}),
            ex=PROGRESS_TTL_S,
        )
        publish(conn, event, pipeline=pipe)
        pipe.execute()


def finish(conn: redis.Redis, doc: dict[str, Any], *, pipeline: Any = None) -> None:
    """After a job's outcome is stored: drop its live progress, publish the terminal event and queue the
    job's webhook delivery if it has a ``callback_url`` (``service/webhooks.py``).

    One round trip, or queued on ``pipeline`` if given.
    """
    pipe = pipeline if pipeline is not None else conn.pipeline(transaction=False)
    pipe.delete(progress_key(doc["id"]))
    webhooks.queue_delivery(pipe, doc)
    publish(conn, JobEvent.from_doc(doc), pipeline=pipe)
    if pipeline is None:
        pipe.execute()


def _parse_progress(raw: bytes | str | None) -> dict[str, Any] | None:
    if raw is None:
        return None
    try:
        value = json.loads(raw)
    except ValueError:
        return None
    return value if isinstance(value, dict) else None


def live_progress(conn: redis.Redis, job_id: str) -> dict[str, Any] | None:
    """The latest progress of the job's running attempt, ``None`` if there is none."""
    return _parse_progress(conn.get(progress_key(job_id)))


def with_live_progress(doc: dict[str, Any], live: dict[str, Any] | None) -> dict[str, Any]:
    """``doc`` with the broker's progress of its current attempt, if the job is running and there is one."""
    if live is None or doc.get("status") != "running" or live.get("attempt") != doc.get("attempt"):
        return doc
    out = dict(doc)
    out["progress"] = {"fraction": live["fraction"], "stage": live["stage"]}
    if live.get("updated_at") and live["updated_at"] > (doc.get("updated_at") or ""):
        out["updated_at"] = live["updated_at"]
    return out


# ----------------------------------------------------------------------------- the event log
def log_key(log_id: str) -> tuple[int, int] | None:
    """``"<ms>-<seq>"`` as a comparable pair, ``None`` if ``log_id`` is not an event-log id."""
    ms, sep, seq = log_id.partition("-")
    if not sep or not ms.isdigit() or not seq.isdigit() or len(log_id) > 40:
        return None
    return int(ms), int(seq)


def _entries(raw: list[Any]) -> list[JobEvent]:
    out = []
    for entry_id, fields in raw:
        data = fields.get(b"e") or fields.get("e")
        try:
            event = JobEvent.from_json(data)
        except (ValueError, KeyError, TypeError):
            continue
        lid = entry_id.decode() if isinstance(entry_id, bytes) else str(entry_id)
        out.append(JobEvent(**{**asdict(event), "log_id": lid}))
    return out


async def events_after(
    client: aioredis.Redis, log_id: str, count: int = 1000
) -> tuple[list[JobEvent], bool]:
    """Up to ``count`` logged events after ``log_id``, oldest first, and whether the log still held
    everything after it (``False``: it was trimmed past ``log_id``, events may be missing).

    Raises ``ValueError`` if ``log_id`` is not an event-log id.
    """
    key = log_key(log_id)
    if key is None:
        raise ValueError(f"not an event-log id: {log_id[:40]!r}")
    raw = await client.xrange(EVENT_LOG, min=f"({log_id}", max="+", count=count)
    events = _entries(raw)
    first = await client.xrange(EVENT_LOG, min="-", max="+", count=1)
    complete = key == (0, 0)  # no log at all (a broker that lost its data): only "0-0" misses nothing
    if first:
        first_key = log_key(first[0][0].decode() if isinstance(first[0][0], bytes) else str(first[0][0]))
        info = await client.xinfo_stream(EVENT_LOG)
        trimmed = int(info.get("entries-added", info.get("length", 0))) > int(info.get("length", 0))
        complete = not (trimmed and first_key is not None and first_key > key)
    return events, complete


async def last_log_id(client: aioredis.Redis) -> str:
    """The id of the latest logged event (``"0-0"`` if there is none)."""
    last = await client.xrevrange(EVENT_LOG, max="+", min="-", count=1)
    if not last:
        return "0-0"
    return last[0][0].decode() if isinstance(last[0][0], bytes) else str(last[0][0])


# ----------------------------------------------------------------------------- subscribing (async)
_clients: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, dict[str, aioredis.Redis]] = (
    weakref.WeakKeyDictionary()
)


def async_client(url: str) -> aioredis.Redis:
    """A ``redis.asyncio`` client for ``url``, shared by the coroutines of the running event loop."""
    loop = asyncio.get_running_loop()
    per_loop = _clients.setdefault(loop, {})
    if url not in per_loop:
        per_loop[url] = aioredis.Redis.from_url(
            url, socket_connect_timeout=2, socket_timeout=None, health_check_interval=30
        )
    return per_loop[url]


async def async_live_progress(client: aioredis.Redis, job_id: str) -> dict[str, Any] | None:
    """:func:`live_progress` for ``async`` code."""
    return _parse_progress(await client.get(progress_key(job_id)))


class BrokerLost(redis.ConnectionError):  # noqa: N818 - a redis.ConnectionError
    """The process lost its subscription; events may have been missed: re-read what you watch."""


class Subscription:
    """Events of the subscribed jobs / tenants / everything, in order (see :func:`subscription`)."""

    def __init__(self, queue: asyncio.Queue) -> None:
        self._queue = queue

    async def next_event(self, timeout: float) -> JobEvent | None:
        """The next event, or ``None`` if none came within ``timeout`` seconds.

        Raises :class:`BrokerLost` if the broker connection dropped meanwhile (events may be lost).
        """
        try:
            item = await asyncio.wait_for(self._queue.get(), max(timeout, 0.0))
        except TimeoutError:
            return None
        if item is _LOST:
            raise BrokerLost("the broker connection dropped; events may have been missed")
        return item

    async def events(self, timeout: float) -> AsyncIterator[JobEvent]:
        """Every event until none came for ``timeout`` seconds."""
        while (event := await self.next_event(timeout)) is not None:
            yield event


_LOST = object()
QUEUE_LIMIT = 10_000  # events kept for a subscriber that does not read (beyond: dropped)


class _Hub:
    """One subscription to every event per client (so per process and event loop), fanned out locally.

    A waiter registers a queue under the channels it watches; nothing goes to the broker per waiter.
    If the connection drops, every waiter gets ``BrokerLost`` and the hub reconnects.
    """

    def __init__(self, client: aioredis.Redis) -> None:
        self.client = client
        self.queues: dict[str, set[asyncio.Queue]] = {}
        self.terminal_only: set[asyncio.Queue] = set()  # queues that take only terminal events
        self.ready = asyncio.Event()
        self.task: asyncio.Task | None = None

    async def start(self, timeout: float = 2.0) -> None:
        if self.task is None or self.task.done():
            self.ready.clear()
            self.task = asyncio.get_running_loop().create_task(self._run())
        try:
            await asyncio.wait_for(self.ready.wait(), timeout)
        except TimeoutError:
            raise redis.ConnectionError("cannot subscribe to job events on the broker") from None

    async def _run(self) -> None:
        while True:
            pubsub = self.client.pubsub()
            try:
                await pubsub.subscribe(ALL_CHANNEL)
                self.ready.set()
                while True:
                    msg = await pubsub.get_message(ignore_subscribe_messages=True, timeout=30.0)
                    if msg is not None and msg.get("type") == "message":
                        self._dispatch(msg["data"])
            except (redis.RedisError, OSError):
                self.ready.clear()
                self._broadcast(_LOST)
                await asyncio.sleep(0.5)
            finally:
                with contextlib.suppress(Exception):
                    await pubsub.aclose()

    def _dispatch(self, data: bytes) -> None:
        try:
            event = JobEvent.from_json(data)
        except (ValueError, KeyError, TypeError):
            return
        for ch in event.channels():
            for q in self.queues.get(ch, ()):
                if not event.terminal and q in self.terminal_only:
                    continue
                with contextlib.suppress(asyncio.QueueFull):
                    q.put_nowait(event)

    def _broadcast(self, item: object) -> None:
        for qs in self.queues.values():
            for q in qs:
                with contextlib.suppress(asyncio.QueueFull):
                    q.put_nowait(item)


_hubs: weakref.WeakKeyDictionary[aioredis.Redis, _Hub] = weakref.WeakKeyDictionary()


@contextlib.asynccontextmanager
async def subscription(
    client: aioredis.Redis,
    *,
    jobs: Iterable[str] = (),
    tenants: Iterable[str] = (),
    everything: bool = False,
    terminal_only: bool = False,
) -> AsyncIterator[Subscription]:
    """Subscribe to the events of ``jobs``, of ``tenants``' jobs, and (``everything``) of all jobs.

    Once entered, every event published afterwards is delivered (``terminal_only``: only the events of
    jobs reaching a terminal state, and a lost broker; a waiter is then not woken by the others). All
    subscriptions of a client share one broker subscription (the first one starts it). Raises
    ``redis.RedisError`` if the broker cannot be reached.
    """
    channels = [job_channel(j) for j in jobs] + [tenant_channel(t) for t in tenants]
    if everything:
        channels.append(ALL_CHANNEL)
    if not channels:
        raise ValueError("subscription() needs at least one job, tenant or everything=True")
    hub = _hubs.get(client)
    if hub is None:
        hub = _hubs[client] = _Hub(client)
    await hub.start()
    queue: asyncio.Queue = asyncio.Queue(QUEUE_LIMIT)
    for ch in channels:
        hub.queues.setdefault(ch, set()).add(queue)
    if terminal_only:
        hub.terminal_only.add(queue)
    try:
        yield Subscription(queue)
    finally:
        hub.terminal_only.discard(queue)
        for ch in channels:
            qs = hub.queues.get(ch)
            if qs is not None:
                qs.discard(queue)
                if not qs:
                    del hub.queues[ch]


async def wait_for_job(
    client: aioredis.Redis | None,
    job_id: str,
    timeout: float,
    load: Callable[[], Awaitable[dict[str, Any]]],
) -> dict[str, Any]:
    """The job document once the job is terminal, or as it is after ``timeout`` seconds.

    ``load`` reads the document (it may raise, e.g. when the job is deleted meanwhile). Events only wake
    the waiter up; the answer is always a fresh ``load()``. Without a broker (``client`` ``None``, or
    unreachable) it polls ``load`` every 0.25 s instead.
    """
    deadline = time.monotonic() + timeout
    if client is not None:
        try:
            async with subscription(client, jobs=[job_id], terminal_only=True) as sub:
                doc = await load()
                while doc["status"] not in TERMINAL:
                    event = await sub.next_event(deadline - time.monotonic())
                    if event is None:
                        return await load()
                    doc = await load()  # a terminal event (terminal_only): the document says which
                return doc
        except (redis.RedisError, OSError):
            pass
    doc = await load()
    while doc["status"] not in TERMINAL and time.monotonic() < deadline:
        await asyncio.sleep(min(POLL_FALLBACK_S, max(deadline - time.monotonic(), 0.0)))
        doc = await load()
    return doc
