"""Job events and live progress against a real broker: publish/subscribe, progress keys, waiting."""

from __future__ import annotations

import asyncio
import shutil
import time

import pytest
import redis

from service import notify
from service.run import free_port, start_broker


@pytest.fixture(scope="module")
def broker(tmp_path_factory):
    proc, url = start_broker(tmp_path_factory.mktemp("b"), free_port(), binary=shutil.which("redis-server"))
    try:
        yield url
    finally:
        proc.kill()
        proc.wait()


def _doc(job_id: str, status: str, attempt: int = 1, tenant: str | None = "t1") -> dict:
    return {
        "id": job_id,
        "status": status,
        "attempt": attempt,
        "progress": {"fraction": 1.0 if status == "succeeded" else 0.0, "stage": status},
        "tenant": tenant,
        "updated_at": "2026-01-01T00:00:00.000Z",
    }


def test_events_reach_job_tenant_and_all_channels(broker):
    conn = redis.Redis.from_url(broker)

    async def scenario() -> list[list[notify.JobEvent]]:
        client = notify.async_client(broker)
        async with (
            notify.subscription(client, jobs=["job_a"]) as by_job,
            notify.subscription(client, tenants=["t1"]) as by_tenant,
            notify.subscription(client, everything=True) as everything,
        ):
            notify.report_progress(conn, "job_a", 1, 0.25, "sweeping", tenant="t1")
            notify.publish(conn, notify.JobEvent.from_doc(_doc("job_b", "running", tenant="t2")))
            notify.finish(conn, _doc("job_a", "succeeded"))
            got = []
            for sub in (by_job, by_tenant, everything):
                got.append([e async for e in sub.events(timeout=0.5)])
            return got

    by_job, by_tenant, everything = asyncio.run(scenario())
    assert [(e.job_id, e.status) for e in by_job] == [("job_a", "running"), ("job_a", "succeeded")]
    assert by_job[0].progress == {"fraction": 0.25, "stage": "sweeping"} and by_job[0].tenant == "t1"
    assert by_job[1].terminal and not by_job[0].terminal
    assert [e.job_id for e in by_tenant] == ["job_a", "job_a"]  # job_b is another tenant's
    assert [e.job_id for e in everything] == ["job_a", "job_b", "job_a"]


def test_live_progress_is_kept_for_the_running_attempt_and_dropped_at_the_outcome(broker):
    conn = redis.Redis.from_url(broker)
    notify.report_progress(conn, "job_p", 2, 0.123456, "fitting")
    live = notify.live_progress(conn, "job_p")
    assert live["attempt"] == 2 and live["fraction"] == 0.1235 and live["stage"] == "fitting"
    assert 0 < conn.ttl(notify.progress_key("job_p")) <= notify.PROGRESS_TTL_S
    running = _doc("job_p", "running", attempt=2)
    shown = notify.with_live_progress(running, live)
    assert shown["progress"] == {"fraction": 0.1235, "stage": "fitting"}
    assert shown["updated_at"] > running["updated_at"]
    # another attempt's progress, or a job no longer running, keeps the document's own progress
    for other in (_doc("job_p", "running", attempt=3), _doc("job_p", "queued", attempt=2)):
        assert notify.with_live_progress(other, live)["progress"] == other["progress"]
    notify.finish(conn, _doc("job_p", "succeeded", attempt=2))
    assert notify.live_progress(conn, "job_p") is None


def test_wait_for_job_answers_at_the_terminal_event_not_at_the_timeout(broker):
    conn = redis.Redis.from_url(broker)
    stored = {"doc": _doc("job_w", "running")}
    loads = []

    async def load() -> dict:
        loads.append(time.monotonic())
        return dict(stored["doc"])

    async def scenario() -> tuple[dict, float]:
        client = notify.async_client(broker)

        async def finish_later() -> None:
            await asyncio.sleep(0.3)
            stored["doc"] = _doc("job_w", "succeeded")
            await asyncio.to_thread(notify.finish, conn, stored["doc"])

        t = time.monotonic()
        task = asyncio.create_task(finish_later())
        doc = await notify.wait_for_job(client, "job_w", 10.0, load)
        await task
        return doc, time.monotonic() - t

    doc, took = asyncio.run(scenario())
    assert doc["status"] == "succeeded"
    assert 0.25 < took < 2.0
    assert len(loads) == 2  # once after subscribing, once at the terminal event: no polling


def test_a_terminal_only_subscription_is_not_woken_by_the_other_events(broker):
    """A waiter (``terminal_only``) gets the terminal event alone; a plain subscription gets every one."""
    conn = redis.Redis.from_url(broker)

    async def scenario() -> tuple[list[str], list[str]]:
        client = notify.async_client(broker)
        async with (
            notify.subscription(client, jobs=["job_o"]) as every,
            notify.subscription(client, jobs=["job_o"], terminal_only=True) as waiter,
        ):
            for status in ("running", "succeeded"):
                await asyncio.to_thread(notify.publish, conn, notify.JobEvent.from_doc(_doc("job_o", status)))
            seen_every = [(await every.next_event(2.0)).status for _ in range(2)]
            seen_waiter = [(await waiter.next_event(2.0)).status]
            assert await waiter.next_event(0.2) is None
        return seen_every, seen_waiter

    seen_every, seen_waiter = asyncio.run(scenario())
    assert seen_every == ["running", "succeeded"]
    assert seen_waiter == ["succeeded"]


def test_wait_for_job_times_out_with_the_current_document_and_polls_without_a_broker(broker):
    async def load() -> dict:
        return _doc("job_t", "queued")

    async def scenario(client) -> tuple[dict, float]:
        t = time.monotonic()
        doc = await notify.wait_for_job(client, "job_t", 0.4, load)
        return doc, time.monotonic() - t

    doc, took = asyncio.run(scenario(None))
    assert doc["status"] == "queued" and 0.35 < took < 1.5

    async def with_broker() -> tuple[dict, float]:
        return await scenario(notify.async_client(broker))

    doc, took = asyncio.run(with_broker())
    assert doc["status"] == "queued" and 0.35 < took < 1.5


def test_the_event_log_replays_what_came_after_an_id_and_says_when_it_was_trimmed(broker):
    conn = redis.Redis.from_url(broker)
    conn.delete(notify.EVENT_LOG)

    async def scenario():
        client = notify.async_client(broker)
        async with notify.subscription(client, jobs=["job_l"]) as sub:
            for i in range(5):
                notify.report_progress(conn, "job_l", 1, i / 10, f"step {i}")
            live = [e async for e in sub.events(timeout=0.5)]
        after, complete = await notify.events_after(client, live[1].log_id)
        last = await notify.last_log_id(client)
        conn.xtrim(notify.EVENT_LOG, maxlen=2, approximate=False)  # as the log does past EVENT_LOG_LEN events
        trimmed_after, trimmed_complete = await notify.events_after(client, live[0].log_id)
        kept_after, kept_complete = await notify.events_after(client, live[3].log_id)
        return live, after, complete, last, trimmed_complete, kept_after, kept_complete

    live, after, complete, last, trimmed_complete, kept_after, kept_complete = asyncio.run(scenario())
    keys = [notify.log_key(e.log_id) for e in live]
    assert len(live) == 5 and keys == sorted(keys) and len(set(keys)) == 5  # published with their log ids
    assert [(e.log_id, e.progress) for e in after] == [(e.log_id, e.progress) for e in live[2:]] and complete
    assert last == live[-1].log_id
    assert not trimmed_complete  # events after that id were dropped from the log
    assert [e.log_id for e in kept_after] == [live[4].log_id] and kept_complete
    assert notify.log_key("2026-01-01T00:00:00.000Z") is None and notify.log_key("12-3") == (12, 3)
