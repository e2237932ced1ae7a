"""Restart, crash (kill -9), broker loss and timeout — each on its own stack, since they stop parts of it."""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from rq.job import Job
from rq.serializers import JSONSerializer

from api_tests.helpers import assert_problem, submit, upload_json, wait_for
from api_tests.stack import Stack


@pytest.fixture(scope="module")
def own_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with Stack(tmp_path_factory.mktemp("durable"), workers=2, extra_env={"SYSID_JOB_TIMEOUT_S": "10"}) as s:
        yield s


def _doc(stack: Stack, job_id: str) -> dict:
    return json.loads(Path(stack.data_dir, "jobs", job_id, "job.json").read_text())


def _wait_runner(stack: Stack, api, job_id: str, timeout: float = 30) -> dict:
    """The runner (pids) of the job once it is running and has reported progress (kept in the broker)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        j = api.get(f"/v1/jobs/{job_id}").json()
        d = _doc(stack, job_id)
        if j["status"] == "running" and d["runner"] and j["progress"]["fraction"] > 0:
            return d["runner"]
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} never ran: {_doc(stack, job_id)}")


def test_restart_of_api_workers_and_broker_keeps_everything(own_stack):
    s = own_stack
    with s.client() as api:
        rec = upload_json(api)
        done = wait_for(api, submit(api, rec["id"], params={"max_order": 4})["id"])
        assert done["status"] == "succeeded"
        result_before = api.get(f"/v1/jobs/{done['id']}/result").json()
        s.stop_workers()  # a job submitted now stays queued
        pending = submit(api, rec["id"], params={"max_order": 3})
        time.sleep(0.5)
        assert api.get(f"/v1/jobs/{pending['id']}").json()["status"] == "queued"
    s.stop_api()
    s.stop_broker()  # the broker restarts from its AOF
    s.start_broker()
    s.start_api()
    s.start_workers()
    s.wait_ready()
    with s.client() as api:
        assert api.get(f"/v1/records/{rec['id']}").json()["n_samples"] == rec["n_samples"]
        assert api.get(f"/v1/jobs/{done['id']}").json()["status"] == "succeeded"
        assert api.get(f"/v1/jobs/{done['id']}/result").json() == result_before
        assert {c["name"] for c in api.get(f"/v1/jobs/{done['id']}/curves").json()["curves"]} >= {
            "loss",
            "residuals",
        }
        assert wait_for(api, pending["id"], timeout=60)["status"] == "succeeded"


def test_kill_9_worker_mid_job_is_rerun_within_60s(own_stack):
    s = own_stack
    with s.client() as api:
        rec = upload_json(api)
        job = submit(api, rec["id"], kind="sleep", params={"seconds": 4, "steps": 40})
        runner = _wait_runner(s, api, job["id"])
        t_kill = time.monotonic()
        os.kill(runner["worker_pid"], signal.SIGKILL)  # the RQ worker process ...
        os.kill(runner["pid"], signal.SIGKILL)  # ... and its executor process
        done = wait_for(api, job["id"], timeout=60)
        assert done["status"] == "succeeded", done
        assert time.monotonic() - t_kill < 60
        assert done["attempt"] == 2
        assert _doc(s, job["id"])["runner"]["worker_pid"] != runner["worker_pid"]
        # the supervisor replaced the dead worker: two jobs run side by side again
        a = submit(api, rec["id"], kind="sleep", params={"seconds": 1.5, "steps": 15})
        b = submit(api, rec["id"], kind="sleep", params={"seconds": 1.5, "steps": 15})
        _wait_runner(s, api, a["id"])
        _wait_runner(s, api, b["id"])
        assert wait_for(api, a["id"])["status"] == wait_for(api, b["id"])["status"] == "succeeded"


def test_killed_executor_alone_is_rerun(own_stack):
    s = own_stack
    with s.client() as api:
        rec = upload_json(api)
        job = submit(api, rec["id"], kind="sleep", params={"seconds": 3, "steps": 30})
        runner = _wait_runner(s, api, job["id"])
        os.kill(runner["pid"], signal.SIGKILL)  # OOM-killer style: only the executor dies
        done = wait_for(api, job["id"], timeout=60)
        assert done["status"] == "succeeded" and done["attempt"] == 2


def test_timeout_is_not_swallowed(own_stack):
    s = own_stack  # SYSID_JOB_TIMEOUT_S=10 on this stack
    with s.client() as api:
        rec = upload_json(api)
        job = submit(api, rec["id"], kind="sleep", params={"seconds": 120, "steps": 1200})
        done = wait_for(api, job["id"], timeout=60)
        assert done["status"] == "failed" and done["attempt"] == 1
        assert done["error"]["type"].endswith("job-timeout") and "10 s" in done["error"]["detail"]
        assert_problem(api.get(f"/v1/jobs/{job['id']}/result"), 409)
    conn = redis.Redis.from_url(s.redis_url)
    rq_job = Job.fetch(f"{job['id']}-a1", connection=conn, serializer=JSONSerializer)
    assert rq_job.get_status().value == "failed"  # RQ saw the timeout: the job function re-raised it
    assert "JobTimeoutException" in (rq_job.latest_result().exc_string or "")


def test_workers_come_back_after_broker_loss(own_stack):
    s = own_stack
    with s.client() as api:
        rec = upload_json(api)
        s.stop_broker()
        assert_problem(api.get("/readyz"), 503, "broker")
        assert_problem(
            api.post(
                "/v1/jobs",
                json={"kind": "order_sweep", "record_id": rec["id"], "inputs": ["u"], "outputs": ["y"]},
            ),
            503,
            "queue",
        )
        time.sleep(3)  # workers lose the broker (and exit / get restarted by the supervisor)
        s.start_broker()
        s.wait_ready()
        job = submit(api, rec["id"], params={"max_order": 3})
        assert wait_for(api, job["id"], timeout=60)["status"] == "succeeded"
