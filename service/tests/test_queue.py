"""The submission's enqueue (service/queue.py): what the transaction sent without waiting for its reply
leaves in the broker, and a refused transaction."""

from __future__ import annotations

import shutil

import pytest
import redis

from service import queue
from service.run import free_port, start_broker
from service.settings import Settings

# what RQ stores per job and differs between two enqueues of the same attempt (times, its id)
_PER_ENQUEUE = {"created_at", "enqueued_at", "last_heartbeat", "data", "description"}


@pytest.fixture
def settings(tmp_path):
    proc, url = start_broker(tmp_path / "broker", free_port(), binary=shutil.which("redis-server"))
    try:
        yield Settings(SYSID_DATA_DIR=str(tmp_path / "data"), REDIS_URL=url, SYSID_QUEUE="q-test")
    finally:
        queue.forget_connections()
        proc.kill()
        proc.wait()


def _stored(conn: redis.Redis, job_id: str) -> dict[bytes, bytes]:
    return {k: v for k, v in conn.hgetall(f"rq:job:{queue.rq_id(job_id, 1)}").items()
            if k.decode() not in _PER_ENQUEUE}


def test_first_attempts_sent_unanswered_are_stored_as_enqueue_stores_them(settings):
    conn = queue.connection(settings)
    queue.enqueue("job_reference", 1, settings)
    sent = queue.send_first_attempts(["job_a", "job_b"], settings)
    queue.confirm_sent(sent)
    reference = _stored(conn, "job_reference")
    assert reference and _stored(conn, "job_a") == reference == _stored(conn, "job_b")
    assert conn.lrange("rq:queue:q-test", 0, -1) == [b"job_reference-a1", b"job_a-a1", b"job_b-a1"]
    assert conn.smembers(queue.ACTIVE_SET) == {b"job_reference", b"job_a", b"job_b"}
    for job_id in ("job_a", "job_b"):  # RQ reads them back as its own
        job = queue.fetch(queue.rq_id(job_id, 1), conn)
        assert job is not None and job.func_name == queue.TASK and job.args == [job_id, 1]
        assert job.get_status() == "queued" and job.description == f"sysid job {job_id} attempt 1"
        assert job.timeout == settings.job_timeout_s and job.result_ttl == 3600
    queue.confirm_sent(sent)  # nothing left to read: a second confirmation does nothing


def test_a_refused_transaction_raises_when_confirmed_and_queues_nothing(settings):
    conn = queue.connection(settings)
    conn.config_set("maxmemory", 1)  # noeviction: every write is refused
    sent = queue.send_first_attempts(["job_a"], settings)
    with pytest.raises(redis.ResponseError):
        queue.confirm_sent(sent)
    conn.config_set("maxmemory", 0)
    assert conn.llen("rq:queue:q-test") == 0 and not conn.exists("rq:job:job_a-a1")
    queue.confirm_sent(queue.send_first_attempts(["job_b"], settings))  # the connection still works
    assert conn.lrange("rq:queue:q-test", 0, -1) == [b"job_b-a1"]


def test_an_unreachable_broker_raises_before_anything_is_sent(tmp_path):
    settings = Settings(SYSID_DATA_DIR=str(tmp_path), REDIS_URL=f"redis://127.0.0.1:{free_port()}/0")
    try:
        with pytest.raises(redis.ConnectionError):
            queue.send_first_attempts(["job_a"], settings)
    finally:
        queue.forget_connections()
