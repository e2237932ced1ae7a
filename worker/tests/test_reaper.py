"""The reaper against a real broker (no workers): lost jobs re-queued, attempts capped, retention."""

from __future__ import annotations

import os
import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
import redis

from service import queue as q
from service.jobs import new_job_doc
from service.run import free_port, start_broker
from service.settings import Settings
from service.storage import Storage
from worker.maintenance import maintain, purge_expired
from worker.reaper import Reaper


@pytest.fixture
def env(tmp_path, monkeypatch):
    import shutil

    binary = shutil.which("redis-server")
    proc, url = start_broker(tmp_path / "b", free_port(), binary=binary)
    monkeypatch.setenv("REDIS_URL", url)
    settings = Settings(
        SYSID_DATA_DIR=str(tmp_path / "data"), REDIS_URL=url, SYSID_MAX_ATTEMPTS=2, SYSID_JOB_RETENTION_DAYS=1
    )
    monkeypatch.setattr("service.queue.get_settings", lambda: settings)
    storage = Storage(settings.data_dir)
    try:
        yield settings, storage, redis.Redis.from_url(url)
    finally:
        proc.kill()
        proc.wait()


def _ago(seconds: float) -> str:
    return (
        (datetime.now(UTC) - timedelta(seconds=seconds))
        .isoformat(timespec="milliseconds")
        .replace("+00:00", "Z")
    )


def _job(storage: Storage, job_id: str, **fields) -> None:
    doc = new_job_doc(job_id, "order_sweep", "rec_1", ["u"], ["y"], [], {}, None)
    doc.update(fields)
    storage.create_job(doc)


def test_job_lost_by_the_broker_is_requeued_then_failed_after_max_attempts(env):
    settings, storage, conn = env
    _job(storage, "job_lost", updated_at=_ago(30))  # stored, but the broker never got it (or lost it)
    reaper = Reaper(settings, storage)
    assert reaper.sweep() >= 1  # reconcile puts it on the worklist and re-queues it
    doc = storage.load_job("job_lost")
    assert (
        doc["status"] == "queued" and doc["attempt"] == 2 and "lost by the broker" in doc["progress"]["stage"]
    )
    rq_job = q.fetch("job_lost-a2", conn)
    assert rq_job is not None and rq_job.args == ["job_lost", 2]
    # attempt 2 is lost too: with SYSID_MAX_ATTEMPTS=2 the job now fails with a problem document
    rq_job.delete()
    storage.update_job("job_lost", lambda d: {**d, "updated_at": _ago(30)})
    reaper.sweep()
    doc = storage.load_job("job_lost")
    assert doc["status"] == "failed" and doc["error"]["type"].endswith("worker-lost")
    assert b"job_lost" not in conn.smembers(q.ACTIVE_SET)


def test_fresh_jobs_are_left_alone(env):
    settings, storage, conn = env
    _job(storage, "job_new")
    q.enqueue("job_new", 1, settings)
    assert Reaper(settings, storage).sweep() == 0
    assert storage.load_job("job_new")["attempt"] == 1


def test_retention_deletes_old_finished_jobs_only(env):
    settings, storage, conn = env
    _job(storage, "job_old", status="succeeded", finished_at=_ago(2 * 86400))
    _job(storage, "job_recent", status="succeeded", finished_at=_ago(3600))
    _job(storage, "job_running_old", status="running", started_at=_ago(2 * 86400), updated_at=_ago(1))
    Reaper(settings, storage).reconcile()
    ids = {d["id"] for d in storage.list_jobs()}
    assert ids == {"job_recent", "job_running_old"}


def test_only_one_reaper_sweeps_at_a_time(env):
    settings, storage, conn = env
    a, b = Reaper(settings, storage), Reaper(settings, storage)
    _job(storage, "job_x", updated_at=_ago(30))
    assert a.sweep() >= 1
    storage.update_job("job_x", lambda d: {**d, "updated_at": _ago(30)})
    q.fetch("job_x-a2", conn).delete()
    assert b.sweep() == 0  # a holds the lock
    time.sleep(0.01)
    assert storage.load_job("job_x")["attempt"] == 2


def test_retention_deletes_old_records_not_needed_by_active_jobs(env):
    settings, storage, conn = env
    settings = settings.model_copy(update={"record_retention_days": 1.0})
    now = time.time()
    for rid, age_days in (("rec_old", 3), ("rec_busy", 3), ("rec_new", 0.5)):
        summary = {"id": rid, "created_ts": now - age_days * 86400, "channels": []}
        storage.save_record(rid, summary, [np.zeros(3)])
    _job(storage, "job_on_busy", record_id="rec_busy", status="running")
    assert purge_expired(storage, settings) == (0, 1)
    assert {r["id"] for r in storage.list_records()} == {"rec_busy", "rec_new"}
    storage.update_job("job_on_busy", lambda d: {**d, "status": "succeeded", "finished_at": _ago(60)})
    leftover = storage.root / "tmp" / "crashed-upload"
    leftover.mkdir()
    old = now - 10 * 86400
    os.utime(leftover, (old, old))
    report = maintain(storage, settings)
    assert report.records_deleted == 1 and report.scratch_removed == 1 and not leftover.exists()
    assert {r["id"] for r in storage.list_records()} == {"rec_new"}
