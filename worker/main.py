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


def make_worker_class() -> type:
    from rq.utils import now
    from rq.worker import BaseWorker, SimpleWorker, WorkerStatus

    from worker.executor import active

    class SysidWorker(SimpleWorker):
        """RQ ``SimpleWorker`` whose "horse" is the persistent executor process (see the module doc)."""

        def execute_job(self, job: Any, queue: Any) -> None:
            why = refusal(job)
            if why is not None:
                self._refuse(job, queue, why)
                return
            executor = active()
            if executor is not None:
                executor.tick = lambda: self.maintain_heartbeats(job)
            try:
                super().execute_job(job, queue)
            finally:
                if executor is not None:
                    executor.tick = None

        def _refuse(self, job: Any, queue: Any, why: str) -> None:
            log.error("refused RQ job %s from queue %s: %s; nothing was run", job.id, queue.name, why)
            self.prepare_execution(job)
            self.prepare_job_execution(job, remove_from_intermediate_queue=len(self.queues) == 1)
            job.started_at = job.ended_at = now()
            self.handle_job_failure(job, queue, exc_string=f"refused by the sysid worker: {why}")
            self.set_state(WorkerStatus.IDLE)

        # RQ talks to the broker several times around every job; the three methods below drop the
        # round trips that change nothing (52 broker commands per job before, 44 after).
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
            if pipeline is None and state == self.get_state():
                return
            super().set_state(state, pipeline=pipeline)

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
    conn = redis.Redis.from_url(q.redis_url(settings), socket_connect_timeout=5, health_check_interval=15)
    name = f"sysid-{socket.gethostname()}-{os.getpid()}"
    os.environ["RQ_WORKER_ID"] = name  # the executor's runner record names its RQ worker
    executor = Executor(worker.tasks.run_attempt, after_fork=q.forget_connections)
    executor.tick_every = settings.heartbeat_interval_s
    executor.start()  # before RQ starts its pub/sub thread: the first fork has no threads to copy
    set_active(executor)
    w = make_worker_class()(
        [q.queue(settings, conn)],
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
