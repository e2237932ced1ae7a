"""The RQ worker's overrides of RQ (worker/main.py): the same broker data and guarantees, less work."""

from __future__ import annotations

import os
import signal
import time

import pytest


def test_rq_job_starts_merge_hsets_into_the_same_broker_data(tmp_path):
    """``merged_hsets`` joins a key's HSET commands unless a command between them names the key; run as one
    transaction, the merged commands leave the broker's data exactly as RQ's own commands do."""
    import redis

    from service.queue import raise_transaction_error, transaction_commands
    from service.run import start_broker, stop
    from worker.main import merged_hsets

    commands = [
        ("HSET", "rq:worker:w", "state", "busy"),
        ("HSET", "rq:execution:e", "worker_name", "rq:worker:w"),  # names the key as a value: not a change
        ("HSET", "rq:worker:w", "current_job", "j", "state", "busy2"),
        ("EXPIRE", "rq:worker:w", 65),
        ("HSET", "rq:job:j", "last_heartbeat", "t1"),
        ("HSET", "rq:worker:w", "last_heartbeat", "t0"),  # after the EXPIRE: a new HSET
        ("HDEL", "rq:job:j", "status"),  # names the job key: the next HSET stays after it
        ("HSET", "rq:job:j", "status", "started", "last_heartbeat", "t2"),
        ("HSET", "rq:job:j", "worker_name", "w"),
        ("PERSIST", "rq:job:j"),
    ]
    merged = merged_hsets(commands)
    assert merged == [
        ("HSET", "rq:worker:w", "state", "busy", "current_job", "j", "state", "busy2"),
        ("HSET", "rq:execution:e", "worker_name", "rq:worker:w"),
        ("EXPIRE", "rq:worker:w", 65),
        ("HSET", "rq:job:j", "last_heartbeat", "t1"),
        ("HSET", "rq:worker:w", "last_heartbeat", "t0"),
        ("HDEL", "rq:job:j", "status"),
        ("HSET", "rq:job:j", "status", "started", "last_heartbeat", "t2", "worker_name", "w"),
        ("PERSIST", "rq:job:j"),
    ]
    proc, url = start_broker(tmp_path)
    try:
        client = redis.Redis.from_url(url)
        states = []
        for batch in (commands, merged):
            client.flushdb()
            client.hset("rq:job:j", mapping={"status": "queued", "data": "x"})
            client.expire("rq:job:j", 500)
            with client.pipeline() as pipe:
                for args in batch:
                    pipe.execute_command(*args)
                raise_transaction_error(_sent(client, transaction_commands(pipe)))
            states.append({k: (client.hgetall(k), client.ttl(k)) for k in client.keys("*")})
        assert states[0] == states[1]
        assert states[1][b"rq:job:j"][0] == {b"status": b"started", b"last_heartbeat": b"t2", b"data": b"x",
                                             b"worker_name": b"w"}
    finally:
        stop(proc)


def _sent(client, commands):
    from service.queue import UnansweredCommands

    pending = UnansweredCommands()
    pending.send(client, commands)
    return pending.settle()


def test_the_job_alarm_raises_into_the_job_and_is_disarmed_after_it():
    """RQ's job timeout with the worker's death penalty: the alarm raises JobTimeoutException into the job
    (here a sleep); once the job is over an alarm does nothing, and the next job's alarm works again."""
    from rq.timeouts import JobTimeoutException

    from worker.main import make_worker_class

    alarm = make_worker_class().death_penalty_class
    old = signal.getsignal(signal.SIGALRM)
    try:
        t = time.monotonic()
        with pytest.raises(JobTimeoutException, match="1 seconds"), alarm(1, JobTimeoutException, job_id="j"):
            time.sleep(5)
        assert 0.9 < time.monotonic() - t < 3
        with alarm(5, JobTimeoutException, job_id="k"):
            pass
        os.kill(os.getpid(), signal.SIGALRM)  # no job runs: nothing happens
        time.sleep(0.05)
        with pytest.raises(JobTimeoutException), alarm(1, JobTimeoutException, job_id="l"):
            time.sleep(5)
        signal.signal(signal.SIGALRM, signal.SIG_DFL)  # as RQ's own death penalty leaves it
        with pytest.raises(JobTimeoutException), alarm(1, JobTimeoutException, job_id="m"):
            time.sleep(5)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def test_the_worker_dequeues_with_its_own_queue_object_and_passes_over_missing_jobs(tmp_path):
    import redis
    from rq.serializers import JSONSerializer

    from service.run import start_broker, stop
    from worker.main import make_worker_class

    worker_class = make_worker_class()
    proc, url = start_broker(tmp_path)
    try:
        client = redis.Redis.from_url(url)
        queue = worker_class.queue_class("sysid", connection=client, serializer=JSONSerializer)
        gone = queue.enqueue("worker.tasks.run_job", "job_gone", 1, job_id="job_gone-a1")
        queue.enqueue("worker.tasks.run_job", "job_here", 1, job_id="job_here-a1")
        gone.delete(remove_from_queue=False)  # its id stays on the queue
        job, got = worker_class.queue_class.dequeue_any(
            [queue], 1, connection=client, job_class=worker_class.job_class, serializer=JSONSerializer
        )
        assert got is queue and type(job) is worker_class.job_class and job.serializer is JSONSerializer
        assert job.id == "job_here-a1" and job.args == ["job_here", 1] and job.origin == "sysid"
        assert client.lrange(queue.intermediate_queue_key, 0, -1) == [b"job_gone-a1", b"job_here-a1"]
        assert worker_class.queue_class.dequeue_any([queue], None, connection=client) is None
        again = worker_class.job_class.fetch("job_here-a1", connection=client, serializer=JSONSerializer)
        registries = {"started_job_registry": "rq:wip:sysid", "finished_job_registry": "rq:finished:sysid"}
        for name, key in registries.items():
            registry = getattr(job, name)
            assert registry is getattr(again, name) and registry.key == key  # one registry object per queue
            assert registry.job_class is worker_class.job_class and registry.serializer is JSONSerializer
    finally:
        stop(proc)


def test_unanswered_commands_can_keep_their_connection(tmp_path):
    """With ``keep_connection`` the batches go out on one connection, kept out of the pool, and a lost
    connection is replaced at the next batch (the one in flight raises)."""
    import redis

    from service.queue import UnansweredCommands
    from service.run import start_broker, stop

    proc, url = start_broker(tmp_path)
    try:
        client = redis.Redis.from_url(url)
        pending = UnansweredCommands(keep_connection=True)
        ids = []
        for i in range(3):
            pending.send(client, [("CLIENT", "ID"), ("SET", "n", i)])
            ids.append(pending.settle()[0])
            assert len(client.connection_pool._in_use_connections) == 1  # kept, not returned
        assert len(set(ids)) == 1 and client.get("n") == b"2"
        client.client_kill_filter(_id=ids[0])
        with pytest.raises(redis.ConnectionError):
            pending.send(client, [("CLIENT", "ID")])
            pending.settle()
        pending.send(client, [("CLIENT", "ID")])
        assert pending.settle()[0] != ids[0]
        pending.release()
        assert not client.connection_pool._in_use_connections
    finally:
        stop(proc)


def test_a_warm_shutdown_during_the_success_bookkeeping_waits_for_the_job(tmp_path):
    """The success transaction writes the worker idle in the broker, but the process stays busy until RQ is
    done with the job: SIGTERM then asks for a warm shutdown after it (RQ raises StopRequested into an idle
    worker, which inside RQ's perform_job would fail the job and lose the shutdown)."""
    import redis
    from rq.serializers import JSONSerializer
    from rq.utils import now

    from service.run import start_broker, stop
    from worker.main import make_worker_class

    worker_class = make_worker_class()
    proc, url = start_broker(tmp_path)
    try:
        client = redis.Redis.from_url(url)
        queue = worker_class.queue_class("sysid", connection=client, serializer=JSONSerializer)
        queue.enqueue("worker.tasks.run_job", "job_w", 1, job_id="job_w-a1")
        w = worker_class([queue], connection=client, serializer=JSONSerializer, name="w1")
        job, _ = worker_class.queue_class.dequeue_any(
            [queue], 1, connection=client, job_class=worker_class.job_class, serializer=JSONSerializer
        )
        w.prepare_execution(job)
        w.prepare_job_execution(job, remove_from_intermediate_queue=True)
        job.started_at = job.ended_at = now()
        job._result = {"job_id": "job_w", "attempt": 1, "outcome": "succeeded"}
        w.handle_job_success(job, queue, queue.started_job_registry)
        assert client.hget(w.key, "state") == b"idle" and w.get_state() == "busy"
        handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
        try:
            w.request_stop(signal.SIGTERM, None)  # SIGTERM's handler: no StopRequested while the job is RQ's
        finally:
            signal.signal(signal.SIGINT, handlers[0])
            signal.signal(signal.SIGTERM, handlers[1])
        assert w._stop_requested
        w.set_state("idle")  # SimpleWorker.execute_job, once perform_job returns
        assert w.get_state() == "idle" and client.hget(w.key, "state") == b"idle"
        assert job.get_status(refresh=True).value == "finished"
        assert job.id in queue.finished_job_registry.get_job_ids()
        assert job.id not in queue.started_job_registry.get_job_ids()
    finally:
        stop(proc)
