"""Server-sent events over the live stack: a job's stream, the all-jobs stream, Last-Event-ID resume,
and the client's wait riding on the stream."""

from __future__ import annotations

import json
import threading

import httpx

from api_tests.helpers import assert_problem, submit, wait_for
from api_tests.stack import Stack
from sysid_client import Client
from sysid_client.events import parse_lines


def read_events(stack: Stack, path: str, headers: dict | None = None, params: dict | None = None) -> list:
    with (
        httpx.Client(base_url=stack.url, timeout=60) as c,
        c.stream("GET", path, headers=headers or {}, params=params) as r,
    ):
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        return list(parse_lines(r.iter_lines()))


def test_job_stream_follows_a_job_to_its_end_and_resumes(stack: Stack, api: httpx.Client, good_record: dict):
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 1.5, "steps": 15})
    events = read_events(stack, f"/v1/jobs/{job['id']}/events")  # ends by itself after the terminal state
    docs = [e.json() for e in events]
    assert all(e.event == "job" for e in events)
    assert all(a.id != b.id for a, b in zip(events, events[1:], strict=False))  # each event a change
    assert docs[-1]["status"] == "succeeded" and docs[-1]["progress"] == {"fraction": 1.0, "stage": "done"}
    running = [d["progress"]["fraction"] for d in docs if d["status"] == "running"]
    assert len(running) >= 3 and running == sorted(running), docs  # progress moved, never back
    assert docs[-1]["id"] == job["id"] and docs[-1]["links"]["result"]
    # resume: with the last id nothing is missed, so the finished stream ends at once without events
    assert read_events(stack, f"/v1/jobs/{job['id']}/events", {"Last-Event-ID": events[-1].id}) == []
    again = read_events(stack, f"/v1/jobs/{job['id']}/events", {"Last-Event-ID": events[0].id})
    assert [e.json()["status"] for e in again] == ["succeeded"]


def test_job_stream_of_an_unknown_job_is_a_404_at_once(api: httpx.Client):
    assert_problem(api.get("/v1/jobs/job_nope/events"), 404, "job_nope")


def test_all_jobs_stream_and_its_resume(stack: Stack, api: httpx.Client, good_record: dict):
    seen: list = []
    ready = threading.Event()

    def listen() -> None:
        with (
            httpx.Client(base_url=stack.url, timeout=60) as c,
            c.stream("GET", "/v1/events", params={"kind": "sleep", "duration": 20}) as r,
        ):
            ready.set()
            for e in parse_lines(r.iter_lines()):
                seen.append(e)
                if e.json()["status"] == "succeeded" and e.json()["job_id"] == job_ids[0]:
                    return

    job_ids: list[str] = []
    t = threading.Thread(target=listen, daemon=True)
    t.start()
    ready.wait(10)
    other = submit(api, good_record["id"], params={"max_order": 2})  # another kind: filtered out
    job_ids.append(submit(api, good_record["id"], kind="sleep", params={"seconds": 0.6, "steps": 6})["id"])
    t.join(60)
    assert not t.is_alive(), seen
    mine = [e.json() for e in seen if e.json()["job_id"] == job_ids[0]]
    assert [d["status"] for d in mine][-1] == "succeeded" and "running" in [d["status"] for d in mine]
    assert all(e.json()["job_id"] != other["id"] for e in seen)
    # resume from the first event: every event after it is replayed, in order, with the same ids and data
    wait_for(api, other["id"])
    replay = read_events(stack, "/v1/events", {"Last-Event-ID": seen[0].id}, {"kind": "sleep", "duration": 1})
    assert [(e.id, e.json()) for e in replay[: len(seen) - 1]] == [(e.id, e.json()) for e in seen[1:]]
    assert all(e.json()["job_id"] != other["id"] for e in replay)
    # an id that is a time (a stream served without a broker): the current state of the jobs updated since
    params = {"kind": "sleep", "duration": 1}
    by_time = read_events(stack, "/v1/events", {"Last-Event-ID": mine[0]["at"]}, params)
    assert [(e.json()["job_id"], e.json()["status"]) for e in by_time] == [(job_ids[0], "succeeded")]
    # an id past anything logged (or not an id the broker takes): nothing to replay, the stream goes on
    assert read_events(stack, "/v1/events", {"Last-Event-ID": "9" * 30 + "-0"}, params) == []


def test_all_jobs_resume_replays_the_progress_missed(stack: Stack, api: httpx.Client, good_record: dict):
    job_id = submit(api, good_record["id"], kind="sleep", params={"seconds": 2.0, "steps": 10})["id"]
    first = None
    with (
        httpx.Client(base_url=stack.url, timeout=60) as c,
        c.stream("GET", "/v1/events", params={"kind": "sleep", "duration": 30}) as r,
    ):
        for e in parse_lines(r.iter_lines()):
            d = e.json()
            if d["job_id"] == job_id and d["status"] == "running" and d["progress"]["fraction"] > 0:
                first = e
                break  # the client goes away mid-run
    assert first is not None
    assert wait_for(api, job_id)["status"] == "succeeded"
    replay = read_events(stack, "/v1/events", {"Last-Event-ID": first.id}, {"kind": "sleep", "duration": 1})
    mine = [e.json() for e in replay if e.json()["job_id"] == job_id]
    fractions = [d["progress"]["fraction"] for d in mine if d["status"] == "running"]
    assert mine[-1]["status"] == "succeeded" and len(fractions) >= 3, mine  # the missed progress, too
    assert fractions == sorted(fractions) and fractions[0] > first.json()["progress"]["fraction"]
    assert len({e.id for e in replay}) == len(replay)


class CountingTransport(httpx.HTTPTransport):
    def __init__(self) -> None:
        super().__init__()
        self.paths: list[str] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        self.paths.append(request.url.path)
        return super().handle_request(request)


def test_client_wait_listens_to_the_stream_instead_of_polling(stack: Stack, api: httpx.Client, good_record):
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 1.0, "steps": 10})
    transport = CountingTransport()
    updates: list = []
    with Client(stack.url, transport=transport) as c:
        done = c.wait(job["id"], timeout=60, progress=updates.append, poll=0.01)
    assert done["status"] == "succeeded" and len(updates) >= 3
    assert transport.paths == [f"/v1/jobs/{job['id']}/events"], transport.paths  # one request, no polls
    assert json.dumps(done["progress"]) == json.dumps({"fraction": 1.0, "stage": "done"})
