"""The executor process: job after job in one child, killed and replaced only when it must be."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from worker.executor import Executor, ExecutorFailedError, ExecutorLostError, answer_now


def _work(job_id: str, attempt: int) -> dict:
    if job_id == "sleep":
        time.sleep(attempt)
    if job_id == "raise":
        raise OSError("no space left on device")
    out = {"job_id": job_id, "attempt": attempt, "pid": os.getpid()}
    if job_id.startswith("early"):  # answers, then goes on for ``attempt`` tenths of a second
        assert answer_now({**out, "answered_at": time.time()})
        assert not answer_now(out)  # once only
        time.sleep(attempt / 10)
        if job_id == "early-raise":
            raise OSError("fsync failed")
        with open(os.path.join(os.environ["EARLY_MARKS"], str(os.getpid())), "w") as f:
            f.write(str(time.time()))  # when it finished
    return out


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.fixture
def executor():
    ex = Executor(_work)
    yield ex
    ex.stop()


def test_jobs_run_one_after_another_in_the_same_child(executor):
    outs = [executor.run(f"job_{i}", 1) for i in range(20)]
    assert [o["job_id"] for o in outs] == [f"job_{i}" for i in range(20)]
    assert {o["pid"] for o in outs} == {executor.pid} and executor.pid != os.getpid()
    assert executor.forks == 1


def test_an_exception_of_the_job_function_is_raised_in_the_parent_and_the_child_lives_on(executor):
    with pytest.raises(ExecutorFailedError, match="no space left"):
        executor.run("raise", 1)
    assert executor.run("ok", 1)["pid"] == executor.pid and executor.forks == 1


def test_a_kill_from_another_thread_ends_the_wait_and_a_new_child_takes_the_next_job(executor):
    executor.start()
    first = executor.pid
    threading.Timer(0.3, executor.kill).start()  # what RQ's stop-job command does (pub/sub thread)
    t = time.monotonic()
    with pytest.raises(ExecutorLostError, match="SIGKILL"):
        executor.run("sleep", 30)
    assert time.monotonic() - t < 5 and not _alive(first)
    out = executor.run("next", 1)
    assert out["pid"] != first and executor.forks == 2


def test_an_exception_raised_into_the_wait_kills_the_child(executor):
    class Timeout(Exception):  # noqa: N818 - like RQ's JobTimeoutException
        pass

    def alarm(signum, frame):
        raise Timeout

    old = signal.signal(signal.SIGALRM, alarm)
    try:
        executor.start()
        child = executor.pid
        signal.setitimer(signal.ITIMER_REAL, 0.3)  # RQ's job timeout is such an alarm in the parent
        with pytest.raises(Timeout):
            executor.run("sleep", 30)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert not _alive(child) and executor.pid == 0


def test_the_wait_ticks_while_an_attempt_runs(executor):
    ticks = []
    executor.tick = lambda: ticks.append(time.monotonic())
    executor.tick_every = 0.1
    executor.run("sleep", 1)
    assert 5 <= len(ticks) <= 12


def test_an_early_answer_returns_at_once_and_the_next_attempt_waits_for_the_child(
    executor, caplog, tmp_path, monkeypatch
):
    """An attempt that answers early (answer_now) returns to the parent while the child finishes it; the
    next attempt is handed over once the child says it finished; a kill meanwhile (meant for the next
    attempt, not yet handed over) leaves the finishing child alone; an error after the answer is logged."""
    monkeypatch.setenv("EARLY_MARKS", str(tmp_path))  # the child is forked by the first run
    t = time.monotonic()
    out = executor.run("early", 5)
    assert time.monotonic() - t < 0.4 and out["job_id"] == "early" and "answered_at" in out
    executor.kill()  # RQ's stop for the next job, before it is handed over: not done
    nxt = executor.run("next", 1)
    assert time.monotonic() - t >= 0.5  # handed over once the child finished the early one
    finished = float((tmp_path / str(out["pid"])).read_text())
    assert nxt["pid"] == out["pid"] and executor.forks == 1 and finished > out["answered_at"] + 0.45
    with caplog.at_level("ERROR", logger="sysid.executor"):
        assert executor.run("early-raise", 1)["job_id"] == "early-raise"
        assert executor.run("after", 1)["pid"] == out["pid"]
    assert "an attempt failed after its answer: OSError: fsync failed" in caplog.text


def test_a_child_killed_while_it_finishes_an_early_answer_is_replaced(executor, tmp_path, monkeypatch):
    monkeypatch.setenv("EARLY_MARKS", str(tmp_path))
    first = executor.run("early", 50)["pid"]
    os.kill(first, signal.SIGKILL)  # from outside (OOM) while it finishes
    out = executor.run("next", 1)
    assert out["pid"] != first and executor.forks == 2


def test_messages_that_come_in_one_read_are_each_received():
    """An early answer and the attempt's end can reach the parent in one read: the second is kept."""
    from worker.executor import _Inbox, _send

    r, w = os.pipe()
    _send(w, b"a{}")
    _send(w, b"d")
    big = b"o" + b"x" * 200_000  # more than the pipe holds and than one read takes

    def rest() -> None:
        _send(w, big)
        os.close(w)

    writer = threading.Thread(target=rest)
    inbox = _Inbox(r)
    try:
        assert inbox.receive() == b"a{}" and inbox.has_message()
        assert inbox.receive() == b"d" and not inbox.has_message()
        writer.start()
        assert inbox.receive() == big and not inbox.has_message()
        with pytest.raises(EOFError):
            inbox.receive()
    finally:
        writer.join(5)
        os.close(r)


def test_early_answers_back_to_back(executor, tmp_path, monkeypatch):
    monkeypatch.setenv("EARLY_MARKS", str(tmp_path))
    outs = [executor.run("early", 0)["job_id"] for _ in range(50)]
    assert outs == ["early"] * 50 and executor.run("next", 1)["job_id"] == "next" and executor.forks == 1


def test_answer_now_outside_an_executor_sends_nothing():
    assert answer_now({"job_id": "inline"}) is False


def test_a_child_killed_between_jobs_is_replaced(executor):
    executor.start()
    first = executor.pid
    os.kill(first, signal.SIGKILL)
    time.sleep(0.2)
    assert executor.run("ok", 1)["pid"] != first


def test_the_child_dies_with_its_parent(tmp_path):
    script = textwrap.dedent(
        """
        import sys, time
        from worker.executor import Executor
        ex = Executor(lambda job_id, attempt: time.sleep(60) or {})
        ex.start()
        print(ex.pid, flush=True)
        ex.run("sleep", 1)
        """
    )
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.kill()
    parent.wait()
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)


def test_the_worker_packs_broker_commands_as_redis_py_does():
    """The broker clients' command packer (hiredis's C packer) gives redis-py's bytes for every argument type
    RQ sends, and redis-py's errors for what redis-py refuses."""
    import redis
    from redis.connection import Connection

    from service.queue import CommandPacker

    ours, theirs = CommandPacker().pack, Connection()._command_packer.pack
    cases = [
        ("HSET", "rq:job:j-a1", "status", "started", "ttl", 3600, "score", 1.5, "tiny", 1e-7, "big", 2**70),
        ("SET", "k\u00e9", "v\u00e9", "PX", -3), ("SET", b"k", b"\x00\xff"), ("SET", "k", bytearray(b"x")),
        ("SET", "k", memoryview(b"abc")), ("SET", "k", float("inf")), ("SET", "k", 0.1), ("SET", "k", -0.0),
        ("CLIENT SETNAME", "x"), (b"CLIENT SETNAME", "x"), ("EVAL", "return 1", 0), (b"PING",),
    ]
    for args in cases:
        assert b"".join(bytes(p) for p in ours(*args)) == b"".join(bytes(p) for p in theirs(*args)), args
    for bad in (True, None, object()):
        with pytest.raises(redis.DataError):
            ours("SET", "k", bad)
        with pytest.raises(redis.DataError):
            theirs("SET", "k", bad)


def test_unanswered_commands_replies_and_transaction_errors(tmp_path):
    """Commands sent without waiting (the running event, RQ's start of a job) get their replies read later,
    in order; a transaction's refused command raises as ``Pipeline.execute()`` would."""
    import redis

    from service.queue import UnansweredCommands, raise_transaction_error, transaction_commands
    from service.run import start_broker, stop

    proc, url = start_broker(tmp_path)
    try:
        client = redis.Redis.from_url(url)
        pending = UnansweredCommands()
        assert pending.settle() == []
        raise_transaction_error([])  # nothing was pending: nothing to raise
        with client.pipeline() as pipe:
            pipe.set("a", 1)
            pipe.incr("a")
            pending.send(client, transaction_commands(pipe))
        assert client.connection_pool._in_use_connections  # the reply is not read yet
        replies = pending.settle()
        assert replies == [b"OK", b"QUEUED", b"QUEUED", [b"OK", 2]]  # as sent: no redis-py callbacks
        raise_transaction_error(replies)
        assert client.get("a") == b"2" and not client.connection_pool._in_use_connections

        pending.send(client, [("SET", "b", "x")])
        pending.send(client, [("INCR", "b")])  # sending reads the replies of the commands before
        assert isinstance(pending.settle()[0], redis.ResponseError)
        with client.pipeline() as pipe:
            pipe.incr("b")  # refused when the transaction runs
            pending.send(client, transaction_commands(pipe))
        with pytest.raises(redis.ResponseError):
            raise_transaction_error(pending.settle())
    finally:
        stop(proc)


def test_an_outcome_larger_than_the_pipe_arrives_whole(executor):
    """Messages are framed: an outcome longer than a pipe's buffer (64 kB) is read to its end."""
    out = executor.run("x" * 300_000, 2)
    assert out["job_id"] == "x" * 300_000 and out["attempt"] == 2
    assert executor.run("ok", 1)["job_id"] == "ok" and executor.forks == 1

