"""One RQ worker process (fork-per-job work horse) on the sysid queue: ``python -m worker.main``."""

from __future__ import annotations

import logging
import os
import socket
import sys

import worker  # noqa: F401  (one BLAS thread, before numpy)


def main() -> int:
    import numpy  # noqa: F401  preload so each forked work horse starts warm
    import redis
    import scipy.linalg  # noqa: F401
    import scipy.signal  # noqa: F401
    from rq import Worker
    from rq.serializers import JSONSerializer

    import sysid  # noqa: F401
    import worker.tasks  # noqa: F401
    from service import queue as q
    from service.kinds import registry
    from service.settings import get_settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    settings = get_settings()
    kinds = registry()  # import every kind module before forking
    if settings.worker_warmup:  # before registering: every forked horse inherits the compiled kernels
        from worker.warmup import warm_up

        try:
            warm_up(kinds)
        except Exception:  # the worker runs without it (each job then loads its kernels)
            logging.getLogger("sysid.warmup").exception("warm-up failed; the worker starts without it")
    conn = redis.Redis.from_url(q.redis_url(settings), socket_connect_timeout=5, health_check_interval=15)
    name = f"sysid-{socket.gethostname()}-{os.getpid()}"
    w = Worker(
        [q.queue(settings, conn)],
        connection=conn,
        serializer=JSONSerializer,
        name=name,
        worker_ttl=settings.worker_ttl_s,
        job_monitoring_interval=settings.heartbeat_interval_s,
        default_result_ttl=3600,
    )
    w.work(with_scheduler=False, logging_level="WARNING")
    return 0


if __name__ == "__main__":
    sys.exit(main())
