"""The broker side: Redis connection, the RQ queue (JSON serializer), enqueue and stop.

RQ only carries work: ``worker.tasks.run_job(job_id, attempt)``. The job document in storage is the
source of truth for status, progress and results; each attempt is a separate RQ job
``<job_id>-a<attempt>`` so a re-run never collides with the remains of a dead one.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import redis
from rq import Queue
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job
from rq.serializers import JSONSerializer

from service.settings import Settings, get_settings

log = logging.getLogger("sysid.queue")

TASK = "worker.tasks.run_job"
ACTIVE_SET = "sysid:active"  # ids of jobs not yet terminal (the reaper's worklist)


def redis_url(settings: Settings | None = None) -> str:
    settings = settings or get_settings()
    if not settings.redis_url:
        raise RuntimeError("REDIS_URL is not set (make run / service.run starts a broker and sets it)")
    return settings.redis_url


class CommandPacker:
    """Packs broker commands with hiredis's C packer directly (redis-py's ``command_packer``).

    redis-py's own packer for hiredis walks every argument in Python first (a check for memoryviews,
    then its encoder): about 24 us for one of RQ's ``HSET`` commands against 3 us for
    ``hiredis.pack_command`` alone; an RQ job is 33 commands of its worker, a submission's enqueue 7.
    The bytes are the same (UTF-8 strings, ``repr`` of numbers); what hiredis does not take (bytearrays,
    ``None``, booleans: a ``TypeError``) and a command name of several words (``"CLIENT SETNAME"``, which
    redis-py splits) go to redis-py's packer, which packs or raises as before.
    """

    def __init__(self) -> None:
        import hiredis
        from redis.connection import Encoder, PythonRespSerializer

        self._pack = hiredis.pack_command
        # redis-py's packer with the client's default encoding (UTF-8, strict)
        self._fallback = PythonRespSerializer(6000, Encoder("utf-8", "strict", False).encode).pack

    def pack(self, *args: Any) -> list[bytes]:
        """The command ``args`` (name first) in the broker's protocol, as redis-py packs it."""
        name = args[0]
        if (" " not in name) if isinstance(name, str) else (b" " not in name):
            try:
                return [self._pack(args)]
            except TypeError:
                pass
        return self._fallback(*args)


class UnansweredCommands:
    """Broker commands sent without waiting for their replies; the replies are read (:meth:`settle`)
    before the process sends its next command.

    The round trip (about 1 ms of wall clock here) then overlaps the work that follows instead of
    delaying it, and reading the replies before anything else goes to the broker keeps the process's
    commands in the order they were sent. One batch is pending at a time (sending settles the one
    before).

    With ``keep_connection``, the connection taken from the client's pool for the first batch is kept
    for the next ones instead of going back to the pool after each (redis-py's checkout and return cost
    about as much as reading a batch's replies); it reconnects by itself after an error.
    """

    def __init__(self, *, keep_connection: bool = False) -> None:
        self._pending: tuple[Any, Any, int] | None = None  # (connection pool, connection, replies due)
        self._keep = keep_connection
        self._kept: tuple[Any, Any] | None = None  # (connection pool, its connection kept here)

    def send(self, client: redis.Redis, commands: Sequence[tuple[Any, ...]]) -> None:
        """Send ``commands`` (each a command's arguments, name first) on one of ``client``'s connections."""
        self.settle()
        pool = client.connection_pool
        if self._kept is not None and self._kept[0] is pool:
            conn = self._kept[1]
        else:
            self.release()
            conn = pool.get_connection()
            if self._keep:
                self._kept = (pool, conn)
        try:
            conn.send_packed_command(conn.pack_commands(commands))
        except BaseException:
            conn.disconnect()
            self._return(pool, conn)
            raise
        self._pending = (pool, conn, len(commands))

    def release(self) -> None:
        """Give a kept connection back to its pool (after reading what is pending)."""
        self.settle()
        if self._kept is not None:
            (pool, conn), self._kept = self._kept, None
            pool.release(conn)

    def _return(self, pool: Any, conn: Any) -> None:
        if self._kept is None or self._kept[1] is not conn:
            pool.release(conn)

    def settle(self) -> list[Any]:
        """The replies of the commands sent, as the broker sent them (no redis-py response callbacks;
        ``[]`` if none are pending); a command the broker refused has its ``redis.ResponseError`` as its
        reply. A lost connection raises (and the connection is dropped)."""
        if self._pending is None:
            return []
        (pool, conn, due), self._pending = self._pending, None
        replies: list[Any] = []
        try:
            for _ in range(due):
                try:
                    replies.append(conn.read_response())
                except redis.ResponseError as exc:
                    replies.append(exc)
        except BaseException:
            conn.disconnect()
            raise
        finally:
            self._return(pool, conn)
        return replies


def transaction_commands(pipeline: Any) -> list[tuple[Any, ...]]:
    """A transactional pipeline's queued commands as the broker receives them (``MULTI`` ... ``EXEC``)."""
    return [("MULTI",), *(args for args, _options in pipeline.command_stack), ("EXEC",)]


def raise_transaction_error(replies: list[Any]) -> None:
    """Raise what ``Pipeline.execute()`` would have raised for the replies of
    :func:`transaction_commands` (a refused command, an aborted transaction); nothing for ``[]`` (no
    transaction was pending)."""
    if not replies:
        return
    for reply in replies[:-1]:
        if isinstance(reply, Exception):
            raise reply
    result = replies[-1]
    if isinstance(result, Exception):
        raise result
    if result is None:
        raise redis.WatchError("the transaction was aborted")
    for reply in result:
        if isinstance(reply, Exception):
            raise reply


@lru_cache(maxsize=8)
def _connection(url: str) -> redis.Redis:
    return redis.Redis.from_url(
        url,
        socket_timeout=5,
        socket_connect_timeout=2,
        health_check_interval=30,
        command_packer=CommandPacker(),
    )


def connection(settings: Settings | None = None) -> redis.Redis:
    """A shared Redis client for ``REDIS_URL``."""
    return _connection(redis_url(settings))


def forget_connections() -> None:
    """Drop the shared clients (in a forked child, so it never uses its parent's sockets)."""
    _connection.cache_clear()
    _shared_queue.cache_clear()


def queue(settings: Settings | None = None, conn: redis.Redis | None = None) -> Queue:
    settings = settings or get_settings()
    if conn is None:  # on the shared client: one Queue object per broker and queue (made once)
        return _shared_queue(redis_url(settings), settings.queue_name, settings.job_timeout_s)
    return Queue(
        settings.queue_name,
        connection=conn,
        serializer=JSONSerializer,
        default_timeout=settings.job_timeout_s,
    )


class _JSON(JSONSerializer):
    """RQ's JSON serializer, passed as an instance: RQ checks the serializer of every job it creates
    against its ``Serializer`` protocol, and that check costs 26 us for the class and 13 us for an
    instance of it (the same ``dumps`` and ``loads``, so the same bytes in the broker)."""


_JSON_SERIALIZER = _JSON()


@lru_cache(maxsize=8)
def _shared_queue(url: str, name: str, timeout_s: int) -> Queue:
    return Queue(name, connection=_connection(url), serializer=_JSON_SERIALIZER, default_timeout=timeout_s)


def rq_id(job_id: str, attempt: int) -> str:
    return f"{job_id}-a{attempt}"


def _stage(q: Queue, pipe: Any, job_id: str, attempt: int, settings: Settings, *, at_front: bool) -> str:
    """Add attempt ``attempt`` of job ``job_id`` to ``pipe`` (RQ's job and queue commands, then the
    reaper's worklist); returns the RQ job id."""
    rid = rq_id(job_id, attempt)
    q.enqueue(
        TASK,
        job_id,
        attempt,
        job_id=rid,
        job_timeout=settings.job_timeout_s,
        result_ttl=3600,
        failure_ttl=7 * 86400,
        description=f"sysid job {job_id} attempt {attempt}",
        at_front=at_front,
        pipeline=pipe,
    )
    pipe.sadd(ACTIVE_SET, job_id)
    return rid


def enqueue(job_id: str, attempt: int, settings: Settings | None = None, *, at_front: bool = False) -> str:
    """Put attempt ``attempt`` of job ``job_id`` on the queue; returns the RQ job id."""
    settings = settings or get_settings()
    q = queue(settings)
    with q.connection.pipeline() as pipe:
        rid = _stage(q, pipe, job_id, attempt, settings, at_front=at_front)
        pipe.execute()
    return rid


def send_first_attempts(job_ids: Sequence[str], settings: Settings) -> UnansweredCommands:
    """Send the first attempt of each job to the queue (one transaction, the same commands as
    :func:`enqueue`'s) without waiting for the broker's reply.

    The broker runs the transaction while the caller goes on (a submission makes its documents durable
    meanwhile); :func:`confirm_sent` then reads the reply. A broker that cannot be reached raises
    ``redis.RedisError`` here, before anything was sent.

    Parameters
    ----------
    job_ids : sequence of str
        The jobs (their documents stored already).
    settings : Settings
        The broker and queue.

    Returns
    -------
    UnansweredCommands
        The transaction sent, for :func:`confirm_sent`.
    """
    q = queue(settings)
    with q.connection.pipeline() as pipe:
        for job_id in job_ids:
            _stage(q, pipe, job_id, 1, settings, at_front=False)
        sent = UnansweredCommands()
        sent.send(q.connection, transaction_commands(pipe))
    return sent


def confirm_sent(sent: UnansweredCommands) -> None:
    """Read the reply of :func:`send_first_attempts`'s transaction; raise ``redis.RedisError`` as
    ``Pipeline.execute()`` would if the broker refused it or the connection was lost."""
    raise_transaction_error(sent.settle())


def deactivate(job_id: str, conn: redis.Redis | None = None) -> None:
    """Drop a job from the reaper's worklist (it is terminal, or its document is gone)."""
    (conn or connection()).srem(ACTIVE_SET, job_id)


def fetch(rid: str, conn: redis.Redis | None = None) -> Job | None:
    try:
        return Job.fetch(rid, connection=conn or connection(), serializer=JSONSerializer)
    except NoSuchJobError:
        return None


def stop(rid: str, conn: redis.Redis | None = None) -> str:
    """Stop an RQ job: cancel it if waiting, kill its executor process if running. Returns what was done."""
    conn = conn or connection()
    job = fetch(rid, conn)
    if job is None:
        return "missing"
    status = job.get_status(refresh=True)
    if status is not None and status.value in ("queued", "deferred", "scheduled"):
        with contextlib.suppress(InvalidJobOperation):
            job.cancel()
        return "canceled"
    if status is not None and status.value == "started":
        try:
            send_stop_job_command(conn, rid, serializer=JSONSerializer)
            return "stopped"
        except InvalidJobOperation:
            return "not-executing"
    return status.value if status is not None else "unknown"


def cancel(job_id: str, attempt: int, settings: Settings | None = None) -> None:
    """Stop a canceled job's attempt (dequeue it or kill its executor process); drop it from the worklist."""
    conn = connection(settings)
    stop(rq_id(job_id, attempt), conn)
    deactivate(job_id, conn)


def ping(settings: Settings | None = None) -> bool:
    return bool(connection(settings).ping())
