"""The reaper: re-runs jobs whose worker died, within seconds rather than RQ's 10-minute maintenance.

Every ``SYSID_REAPER_INTERVAL_S`` one reaper (a Redis lock elects it among supervisors on all hosts)
walks the set of active jobs and compares each job document with its RQ job:

- RQ job ``started`` but its worker gone (worker key expired, or same host and the pid is dead) or its
  heartbeat older than ``SYSID_STALE_AFTER_S`` -> re-queued as the next attempt;
- RQ job ``failed``/``stopped`` while the document is not terminal (executor killed, OOM) -> re-queued,
  or ``failed`` once ``SYSID_MAX_ATTEMPTS`` attempts were used or the time limit was exceeded;
- RQ job missing (broker lost it) -> re-queued.

Every minute it also reconciles storage with the broker (a non-terminal job missing from the active
set is added back) and runs the maintenance (worker/maintenance.py: retention, scratch cleanup).
"""

from __future__ import annotations

import logging
import os
import socket
import time
import uuid
from datetime import datetime
from typing import Any

import redis
from rq.job import JobStatus
from rq.serializers import JSONSerializer
from rq.worker import Worker

from service import notify
from service import queue as q
from service.jobs import is_current, is_terminal, job_problem, now_iso, timeout_problem, without_paths
from service.settings import Settings, get_settings
from service.storage import NotFound, Storage
from worker.maintenance import maintain

log = logging.getLogger("sysid.reaper")
LOCK_KEY = "sysid:reaper:lock"


def _age_s(iso: str | None) -> float:
    if not iso:
        return float("inf")
    return time.time() - datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Reaper:
    """One sweep = ``sweep()``; ``run_forever()`` loops (the supervisor calls ``sweep`` itself)."""

    def __init__(self, settings: Settings | None = None, storage: Storage | None = None) -> None:
        self.settings = settings or get_settings()
        self.storage = storage or Storage(self.settings.data_dir)
        self.conn = q.connection(self.settings)
        self.token = uuid.uuid4().hex
        self.host = socket.gethostname()
        self._last_reconcile = 0.0

    # ----------------------------------------------------------------- sweep
    def sweep(self) -> int:
        """Check every active job once; returns how many were re-queued or failed."""
        ttl = max(2, int(self.settings.reaper_interval_s * 3))
        owner = self.conn.get(LOCK_KEY)
        if owner is not None and owner.decode() != self.token:
            return 0
        if owner is None and not self.conn.set(LOCK_KEY, self.token, nx=True, ex=ttl):
            return 0
        self.conn.expire(LOCK_KEY, ttl)
        acted = 0
        if time.monotonic() - self._last_reconcile > 60 or self._last_reconcile == 0.0:
            self._last_reconcile = time.monotonic()
            acted += self.reconcile()
        for raw in self.conn.smembers(q.ACTIVE_SET):
            job_id = raw.decode()
            try:
                acted += self.check(job_id)
            except (NotFound, FileNotFoundError):
                q.deactivate(job_id, self.conn)
            except redis.RedisError:
                raise
            except Exception:
                log.exception("reaper: checking job %s failed", job_id)
        return acted

    def check(self, job_id: str) -> int:
        doc = self.storage.load_job(job_id)
        if is_terminal(doc):
            q.deactivate(job_id, self.conn)
            return 0
        attempt = doc["attempt"]
        rid = q.rq_id(job_id, attempt)
        job = q.fetch(rid, self.conn)
        if job is None:
            if _age_s(doc["updated_at"]) > 10:
                return self.requeue(job_id, attempt, "its queue entry was lost by the broker")
            return 0
        status = job.get_status(refresh=False)
        if status in (JobStatus.QUEUED, JobStatus.DEFERRED, JobStatus.SCHEDULED, JobStatus.CREATED):
            return 0
        if status == JobStatus.STARTED:
            why = self._dead(job)
            if why:
                return self.requeue(job_id, attempt, why)
            return 0
        if status in (JobStatus.FAILED, JobStatus.STOPPED, JobStatus.CANCELED):
            if doc.get("cancel_requested"):
                return 0
            if doc.get("started_at") and _age_s(doc["started_at"]) > self.settings.job_timeout_s:
                return self.fail(job_id, attempt, timeout_problem(self.settings.job_timeout_s))
            reason = "its executor ended abnormally"
            res = job.latest_result()
            if res is not None and res.exc_string:
                reason += f" ({without_paths(res.exc_string.strip().splitlines()[-1])[:200]})"
            return self.requeue(job_id, attempt, reason)
        if status == JobStatus.FINISHED and _age_s(doc["updated_at"]) > 10:
            return self.requeue(job_id, attempt, "its attempt ended without an outcome")
        return 0

    def _dead(self, job: Any) -> str | None:
        name = job.worker_name
        if name:
            w = Worker.find_by_key(
                Worker.redis_worker_namespace_prefix + name, connection=self.conn, serializer=JSONSerializer
            )
            if w is None:
                return f"its worker {name} is gone"
            if w.hostname == self.host and w.pid and not _pid_alive(int(w.pid)):
                return f"its worker {name} (pid {w.pid}) died"
        hb = job.last_heartbeat
        if hb is not None:
            age = time.time() - hb.timestamp()
            if age > self.settings.stale_after_s:
                return f"its worker stopped sending heartbeats {age:.0f} s ago"
        return None

    # ----------------------------------------------------------------- actions
    def requeue(self, job_id: str, attempt: int, reason: str) -> int:
        """Queue the next attempt (or fail the job when attempts are used up)."""
        max_attempts = self.settings.max_attempts
        outcome: dict[str, Any] = {}

        def change(doc: dict[str, Any]) -> dict[str, Any] | None:
            if not is_current(doc, attempt):
                return None
            ts = now_iso()
            if attempt >= max_attempts:
                doc.update(
                    status="failed",
                    finished_at=ts,
                    updated_at=ts,
                    error=job_problem(
                        "Worker lost",
                        f"attempt {attempt} of {max_attempts} did not finish: {reason}; giving up "
                        "(SYSID_MAX_ATTEMPTS)",
                        "worker-lost",
                        status=500,
                    ),
                )
                outcome["failed"] = True
                return doc
            doc.update(
                status="queued",
                attempt=attempt + 1,
                updated_at=ts,
                runner=None,
                progress={
                    "fraction": 0.0,
                    "stage": f"queued again: attempt {attempt} stopped because {reason}",
                },
            )
            outcome["requeued"] = True
            return doc

        doc = self.storage.update_job(job_id, change)
        if outcome.get("requeued"):
            q.enqueue(job_id, attempt + 1, self.settings, at_front=True)
            notify.publish(self.conn, notify.JobEvent.from_doc(doc))
            log.warning("reaper: job %s re-queued as attempt %d: %s", job_id, attempt + 1, reason)
            return 1
        if outcome.get("failed"):
            q.deactivate(job_id, self.conn)
            notify.finish(self.conn, doc)
            log.warning("reaper: job %s failed after %d attempts: %s", job_id, attempt, reason)
            return 1
        return 0

    def fail(self, job_id: str, attempt: int, error: dict[str, Any]) -> int:
        """End the job ``failed`` with ``error`` (unless ``attempt`` was superseded meanwhile)."""

        def change(doc: dict[str, Any]) -> dict[str, Any] | None:
            if not is_current(doc, attempt):
                return None
            ts = now_iso()
            doc.update(status="failed", finished_at=ts, updated_at=ts, error=error)
            return doc

        doc = self.storage.update_job(job_id, change)
        q.deactivate(job_id, self.conn)
        if is_terminal(doc):
            notify.finish(self.conn, doc)
        return 1

    def reconcile(self) -> int:
        """Storage is the truth: put every non-terminal job back on the worklist; run the maintenance."""
        acted = 0
        active = {m.decode() for m in self.conn.smembers(q.ACTIVE_SET)}
        for status in ("queued", "running"):
            after = None
            while True:  # every active job, from the listing index, a page at a time
                page, after = self.storage.page_jobs({"status": status}, after, 500)
                for doc in page:
                    if not is_terminal(doc) and doc["id"] not in active:
                        self.conn.sadd(q.ACTIVE_SET, doc["id"])
                        acted += 1
                if after is None:
                    break
        maintain(self.storage, self.settings)
        return acted
