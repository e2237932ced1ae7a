"""One RQ worker process on the sysid queue: ``python -m worker.main``.

The RQ worker does not fork per job: :class:`SysidWorker` (an RQ ``SimpleWorker``) runs the job function
in this process, and the job function hands the attempt to the worker's executor, a child process forked
once after the warm-up (``worker/executor.py``). RQ's stop-job command and cold shutdown kill that child
(``kill_horse``), RQ's timeout interrupts the wait for it, and the wait sends RQ's heartbeats.

Only the service's own task function runs: an RQ job naming any other callable (or arguments that are
not ``(job_id, attempt)``) is refused, logged and marked failed, without importing or calling anything.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import sys
import time
from typing import Any

import worker  # noqa: F401  (one BLAS thread, before numpy)

log = logging.getLogger("sysid.worker")


def refusal(job: Any) -> str | None:
    """Why the RQ job ``job`` may not run here (``None``: it is the service's task with valid arguments).

    Reads only the job's stored data (JSON): nothing is imported or called.
    """
    from rq.exceptions import DeserializationError

    from service.queue import TASK

    try:
        func_name, instance, args, kwargs = job.func_name, job.instance, job.args, job.kwargs
    except (DeserializationError, ValueError, TypeError) as exc:
        return f"its data cannot be read ({type(exc).__name__})"
    if func_name != TASK or instance is not None:
        return f"it names the callable {str(func_name)[:200]!r}; this worker runs only {TASK}"
    if (
        kwargs
        or len(args) != 2
        or not isinstance(args[0], str)
        or not isinstance(args[1], int)
        or isinstance(args[1], bool)
    ):
        return f"its arguments {str(args)[:200]!r} are not (job_id, attempt)"
    return None


def merged_hsets(commands: list[tuple[Any, ...]]) -> list[tuple[Any, ...]]:
    """``commands`` (each a command's arguments, name first) with every ``HSET`` of a key merged into the
    key's previous ``HSET`` when no command between the two names that key.

    For the commands of one ``MULTI``/``EXEC`` transaction, which nobody sees half done, the result leaves
    the broker's data as the commands did (the fields of each key set in the same order, a field set
    twice keeping the later value); only the ``HSET`` replies (counts of new fields) differ, and a
    transaction's replies are read here for its errors alone. RQ starts a job with six ``HSET`` commands
    on two keys (the worker's state, current job, working time and heartbeat; the job's heartbeat and
    start), which become two.
    """
    out: list[list[Any]] = []
    last_hset: dict[Any, int] = {}  # key -> index in out of its HSET that later fields may join
    for args in commands:
        name = args[0]
        if isinstance(name, str) and name.upper() == "HSET" and len(args) >= 4 and len(args) % 2 == 0:
            at = last_hset.get(args[1])
            if at is not None:
                out[at].extend(args[2:])
                continue
            last_hset[args[1]] = len(out)
        elif last_hset:
            for arg in args[1:]:
                last_hset.pop(arg, None)  # a command naming the key: later fields stay after it
        out.append(list(args))
    return [tuple(args) for args in out]


def make_worker_class() -> type:
    import _signal

    import redis
    import rq.timeouts
    from rq import Queue
    from rq.exceptions import NoSuchJobError
    from rq.executions import Execution
    from rq.job import Job, JobStatus
    from rq.serializers import resolve_serializer
    from rq.suspension import is_suspended
    from rq.utils import as_text, now
    from rq.worker import BaseWorker, SimpleWorker, WorkerStatus

    import worker.tasks
    from service import queue as q
    from worker.executor import active

    class SysidJob(Job):
        """RQ's job, whose ``perform`` leaves out RQ's ``PERSIST`` of the job key (the worker sends it in
        the round trip that starts the job, :meth:`SysidWorker.prepare_job_execution`)."""

        def perform(self) -> Any:
            """RQ's ``perform`` without its job stack: the stack answers ``rq.get_current_job()``, which
            nothing in this process asks (the job function hands the attempt to the executor)."""
            self._result = self._execute()
            return self._result

        _serializers: dict[Any, Any] = {}  # a serializer as given -> as RQ resolves it

        def __init__(self, id: str | None = None, connection: Any = None, serializer: Any = None) -> None:
            """RQ's, its serializer resolved once per serializer given (RQ checks the serializer against
            its runtime protocol for every job it fetches, about 10 us)."""
            super().__init__(id, connection=connection)  # (no serializer: RQ's quick default, replaced)
            try:
                resolved = SysidJob._serializers.get(serializer)
                if resolved is None:
                    resolved = SysidJob._serializers[serializer] = resolve_serializer(serializer)
            except TypeError:  # a serializer that cannot be a key: resolved each time, as RQ does
                resolved = resolve_serializer(serializer)
            self.serializer = resolved

        # RQ makes a new registry object (with its serializer check, ~10 us) each time a job's started
        # or finished registry is asked for, three times a job here; they are kept per queue instead
        # (a registry object holds its name, connection, serializer and job class, nothing else).
        _registries: dict[tuple[str, str, Any], Any] = {}

        @property
        def started_job_registry(self) -> Any:
            return self._registry("started", Job.started_job_registry)

        @property
        def finished_job_registry(self) -> Any:
            return self._registry("finished", Job.finished_job_registry)

        def _registry(self, which: str, made_by: property) -> Any:
            key = (which, self.origin, self.connection)
            registry = SysidJob._registries.get(key)
            if registry is None or registry.serializer is not self.serializer:
                registry = SysidJob._registries[key] = made_by.fget(self)
            return registry

        def _execute(self) -> Any:
            """The service's task, called directly: :func:`refusal` has checked that the job names it,
            with ``(job_id, attempt)`` as its arguments, before RQ's ``perform_job`` runs (RQ looks the
            function up by its name again for every job)."""
            return worker.tasks.run_job(*self.args)

    class JobAlarm(rq.timeouts.UnixSignalDeathPenalty):
        """RQ's job timeout (its SIGALRM death penalty: the alarm raises ``JobTimeoutException`` into the
        wait) with its handler installed when a job starts and left there, instead of installed and
        removed around every job (``signal.signal`` twice, each converting the old handler to an enum
        member, which fails, slowly, for a bound method). The handler in place is read from the C module
        under ``signal`` (``_signal.getsignal``, without that conversion), so a handler someone else set
        meanwhile (RQ's own death penalty resets SIGALRM to the default) is replaced. Between jobs no
        alarm is set and no penalty is armed: an alarm then does nothing (RQ's default would end the
        process)."""

        _armed: JobAlarm | None = None

        @staticmethod
        def _on_alarm(signum: int, frame: Any) -> None:
            armed = JobAlarm._armed
            if armed is not None:
                armed.handle_death_penalty(signum, frame)

        def setup_death_penalty(self) -> None:
            if _signal.getsignal(signal.SIGALRM) is not JobAlarm._on_alarm:
                signal.signal(signal.SIGALRM, JobAlarm._on_alarm)
            JobAlarm._armed = self
            signal.alarm(self._timeout)

        def cancel_death_penalty(self) -> None:
            signal.alarm(0)
            JobAlarm._armed = None

    class SysidQueue(Queue):
        """RQ's queue, whose ``dequeue_any`` answers with the worker's own queue object (RQ builds a new
        one from the queue key for every job it dequeues, the serializer check included)."""

        @classmethod
        def dequeue_any(
            cls,
            queues: Any,
            timeout: int | None,
            connection: Any,
            job_class: Any = None,
            serializer: Any = None,
            death_penalty_class: Any = None,
        ) -> tuple[Any, Any] | None:
            """RQ's ``Queue.dequeue_any`` (``BLMOVE`` for one queue on Redis >= 6.2, else ``BLPOP``; a job
            that no longer exists is passed over) with the queue object taken from ``queues``."""
            from rq.utils import backend_class, get_version

            job_cls = backend_class(cls, "job_class", override=job_class)
            queues = list(queues)
            by_key = {queue.key: queue for queue in queues}
            while True:
                if len(queues) == 1 and get_version(connection) >= (6, 2, 0):
                    result = cls.lmove(connection, queues[0].key, timeout)
                else:
                    result = cls.lpop(list(by_key), timeout, connection=connection)
                if result is None:
                    return None
                queue_key, job_id = map(as_text, result)
                queue = by_key.get(queue_key) or cls.from_queue_key(
                    queue_key,
                    connection=connection,
                    job_class=job_cls,
                    serializer=serializer,
                    death_penalty_class=death_penalty_class,
                )
                try:
                    job = job_cls.fetch(job_id, connection=connection, serializer=serializer)
                except NoSuchJobError:
                    continue
                except Exception as e:
                    e.job_id = job_id  # type: ignore[attr-defined]
                    e.queue = queue  # type: ignore[attr-defined]
                    raise
                return job, queue

    class SysidWorker(SimpleWorker):
        """RQ ``SimpleWorker`` whose "horse" is the persistent executor process (see the module doc)."""

        job_class = SysidJob
        queue_class = SysidQueue
        death_penalty_class = JobAlarm

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            # a job's start (prepare_job_execution) and its success bookkeeping (handle_job_success), on
            # a connection of their own
            self._transactions = q.UnansweredCommands(keep_connection=True)
            self._idle_written = False  # the success transaction wrote the idle state (set_state)

        def execute_job(self, job: Any, queue: Any) -> None:
            why = refusal(job)
            if why is not None:
                self._refuse(job, queue, why)
                return
            executor = active()
            if executor is not None:
                executor.tick = lambda: self.maintain_heartbeats(job)
                executor.dispatched = self._started
            try:
                super().execute_job(job, queue)
            finally:
                if executor is not None:
                    executor.tick = executor.dispatched = None

        def handle_job_failure(
            self, job: Any, queue: Any, started_job_registry: Any = None, exc_string: str = ""
        ) -> None:
            try:
                self._started()  # the start's reply first (its error may be the failure handled here)
            except (redis.RedisError, OSError) as exc:
                log.warning("job %s: the broker did not record its start: %s", job.id, exc)
            super().handle_job_failure(job, queue, started_job_registry, exc_string)

        def maintain_heartbeats(self, job: Any) -> None:
            self._started()
            super().maintain_heartbeats(job)

        def _refuse(self, job: Any, queue: Any, why: str) -> None:
            log.error("refused RQ job %s from queue %s: %s; nothing was run", job.id, queue.name, why)
            self.prepare_execution(job)
            self.prepare_job_execution(job, remove_from_intermediate_queue=len(self.queues) == 1)
            job.started_at = job.ended_at = now()
            self.handle_job_failure(job, queue, exc_string=f"refused by the sysid worker: {why}")
            self.set_state(WorkerStatus.IDLE)

        # RQ talks to the broker many times around every job (52 commands in about 12 round trips). The
        # methods below send the same state in fewer round trips and drop what changes nothing: a job
        # costs the dequeue (2 round trips), one to start it and one to end it (RQ's own data as RQ
        # writes it: execution, registries, job status, result, worker fields).
        def heartbeat(self, timeout: int | None = None, pipeline: Any = None) -> None:
            """RQ's worker heartbeat, at most once a second unless it sets a TTL; one round trip."""
            if pipeline is not None:
                super().heartbeat(timeout, pipeline=pipeline)
                return
            if timeout is None and self.last_heartbeat and (now() - self.last_heartbeat).total_seconds() < 1:
                return  # the worker key was refreshed less than a second ago (its TTL is SYSID_WORKER_TTL_S)
            with self.connection.pipeline(transaction=False) as pipe:
                super().heartbeat(timeout, pipeline=pipe)
                pipe.execute()

        def set_state(self, state: str, pipeline: Any = None) -> None:
            """RQ's, without a broker write that changes nothing: the state it has, or the idle state
            the success transaction already wrote (:meth:`handle_job_success`)."""
            if pipeline is None:
                if state == WorkerStatus.IDLE and self._idle_written:
                    self._idle_written = False
                    self._state = state
                    return
                if state == self.get_state():
                    return
            super().set_state(state, pipeline=pipeline)

        def check_for_suspension(self, burst: bool) -> None:
            """``rq suspend`` is looked for at most once a second (RQ: before every job; one round trip)."""
            t = time.monotonic()
            if t - getattr(self, "_suspension_checked", float("-inf")) < 1.0:
                return
            self._suspension_checked = t
            if is_suspended(self.connection, self):
                super().check_for_suspension(burst)

        def prepare_execution(self, job: Any) -> Any:
            """RQ writes the execution here in a round trip of its own: it is written with the rest of
            the job's start in :meth:`prepare_job_execution`, which follows at once."""
            self._execution_pending = True
            return None

        def prepare_job_execution(self, job: Any, remove_from_intermediate_queue: bool = False) -> None:
            """RQ's ``prepare_execution`` and ``prepare_job_execution`` (and the job's ``PERSIST``) in one
            transaction, sent without waiting for its reply: the reply is read (:meth:`_started`) once
            the attempt is handed to the executor, or before this worker's next broker command, so the
            round trip overlaps the executor's start."""
            self._idle_written = False
            with self.connection.pipeline() as pipeline:
                heartbeat_ttl = self.get_heartbeat_ttl(job)
                if getattr(self, "_execution_pending", True):
                    self.execution = Execution.create(
                        job, heartbeat_ttl, pipeline=pipeline, worker_name=self.name
                    )
                    self._execution_pending = False
                self.set_state(WorkerStatus.BUSY, pipeline=pipeline)
                self.set_current_job_id(job.id, pipeline=pipeline)
                self.set_current_job_working_time(0, pipeline=pipeline)
                self.heartbeat(heartbeat_ttl, pipeline=pipeline)
                job.heartbeat(now(), heartbeat_ttl, pipeline=pipeline)
                job.prepare_for_execution(self.name, pipeline=pipeline)
                if remove_from_intermediate_queue:
                    pipeline.lrem(queue_intermediate_key(job.origin), 1, job.id)
                pipeline.persist(job.key)
                self._transactions.send(self.connection, merged_hsets(q.transaction_commands(pipeline)))

        def _started(self) -> None:
            """Read the reply of the job's start (:meth:`prepare_job_execution`); raise what RQ's
            ``pipeline.execute()`` would have raised."""
            q.raise_transaction_error(self._transactions.settle())

        def handle_job_success(self, job: Any, queue: Any, started_job_registry: Any) -> None:
            """RQ's success bookkeeping in one transaction, with the worker back to idle.

            RQ watches the job's dependents key and reads it first (two more round trips): the service
            never enqueues a job that depends on another (``service.queue.enqueue``), so there are none.
            The transaction is RQ's commands (:func:`merged_hsets`) sent and its replies read as the
            start's are, for their errors (RQ ignores the replies otherwise), without redis-py's
            per-reply callbacks; a lost connection falls back to redis-py's ``execute`` and its retries.
            """
            self._started()
            with self.connection.pipeline() as pipeline:
                self.increment_successful_job_count(pipeline=pipeline)
                self.increment_total_working_time(job.ended_at - job.started_at, pipeline)
                result_ttl = job.get_result_ttl(self.default_result_ttl)
                if result_ttl != 0:
                    execution = self.execution
                    job._handle_success(
                        result_ttl,
                        pipeline=pipeline,
                        worker_name=self.name,
                        execution_id=execution.id if execution else None,
                        execution_started_at=execution.created_at if execution else None,
                        execution_ended_at=job.ended_at,
                    )
                job.cleanup(result_ttl, pipeline=pipeline, remove_from_queue=False)
                self.cleanup_execution(job, pipeline=pipeline)
                self.set_state(WorkerStatus.IDLE, pipeline=pipeline)
                # The broker has the worker idle once the transaction runs; this process stays busy until
                # RQ is done with the job (SimpleWorker.execute_job sets it idle then): a warm shutdown
                # asked for meanwhile waits for the job's end instead of raising StopRequested into
                # RQ's perform_job, which would take it for the job's failure and drop the shutdown.
                self._state = WorkerStatus.BUSY
                try:
                    self._transactions.send(self.connection, merged_hsets(q.transaction_commands(pipeline)))
                    replies = self._transactions.settle()
                except (redis.ConnectionError, redis.TimeoutError):
                    pipeline.execute()  # redis-py's retries (reconnect, send again), as RQ's own call
                else:
                    q.raise_transaction_error(replies)
                self._idle_written = True
            job._status = JobStatus.FINISHED

        # RQ's SimpleWorker keeps a busy worker's key for the job's whole timeout (it cannot heartbeat
        # mid-job); this one heartbeats while it waits for its executor, so a worker killed mid-job
        # vanishes from the broker as soon as one of RQ's forking workers would.
        get_heartbeat_ttl = BaseWorker.get_heartbeat_ttl

        def handle_execution_ended(self, job: Any, queue: Any, heartbeat_ttl: int) -> None:
            job.ended_at = now()  # (RQ also stamps a last heartbeat here: the job ends now anyway)

        @property
        def horse_pid(self) -> int:
            executor = active()
            return executor.pid if executor is not None and executor.busy else 0

        def kill_horse(self, sig: signal.Signals = signal.SIGKILL) -> None:
            executor = active()
            if executor is not None:
                executor.kill()

        def wait_for_horse(self) -> tuple[None, None, None]:
            executor = active()
            if executor is not None and not executor.busy:
                executor.reap()
            return None, None, None

    return SysidWorker


def queue_intermediate_key(queue_name: str) -> str:
    """RQ's intermediate list of a queue (where ``BLMOVE`` puts a job while a worker picks it up)."""
    from rq import Queue
    from rq.intermediate_queue import IntermediateQueue

    return IntermediateQueue.get_intermediate_queue_key(Queue.redis_queue_namespace_prefix + queue_name)


def main() -> int:
    import numpy  # noqa: F401  preload: the executor process starts warm
    import redis
    import scipy.linalg  # noqa: F401
    import scipy.signal  # noqa: F401
    from rq.serializers import JSONSerializer

    import sysid  # noqa: F401
    import worker.tasks
    from service import queue as q
    from service.kinds import registry
    from service.settings import get_settings
    from worker.executor import Executor, set_active

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = get_settings()
    kinds = registry()  # import every kind module before forking
    if settings.worker_warmup:  # before the executor is forked: it inherits the compiled kernels
        from worker.warmup import warm_up

        try:
            warm_up(kinds)
        except Exception:  # the worker runs without it (each job then loads its kernels)
            logging.getLogger("sysid.warmup").exception("warm-up failed; the worker starts without it")
    conn = redis.Redis.from_url(
        q.redis_url(settings),
        socket_connect_timeout=5,
        health_check_interval=15,
        command_packer=q.CommandPacker(),
    )
    name = f"sysid-{socket.gethostname()}-{os.getpid()}"
    os.environ["RQ_WORKER_ID"] = name  # the executor's runner record names its RQ worker
    executor = Executor(worker.tasks.run_attempt, after_fork=q.forget_connections)
    executor.tick_every = settings.heartbeat_interval_s
    executor.start()  # before RQ starts its pub/sub thread: the first fork has no threads to copy
    set_active(executor)
    worker_class = make_worker_class()
    w = worker_class(
        [  # service.queue.queue's queue, of the worker's queue class
            worker_class.queue_class(
                settings.queue_name,
                connection=conn,
                serializer=JSONSerializer,
                default_timeout=settings.job_timeout_s,
            )
        ],
        connection=conn,
        serializer=JSONSerializer,
        name=name,
        worker_ttl=settings.worker_ttl_s,
        job_monitoring_interval=settings.heartbeat_interval_s,
        default_result_ttl=3600,
    )
    try:
        w.work(with_scheduler=False, logging_level="WARNING")
    finally:
        set_active(None)
        executor.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
