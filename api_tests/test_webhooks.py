"""Webhooks on the live stack: a finished job (succeeded, failed or canceled) is POSTed to its
``callback_url`` (a receiver on loopback), signed with its tenant's secret, retried after a failed try
by the supervisor's dispatcher (never a job slot, and across a restart), every try recorded in the job."""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import signal
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from api_tests.helpers import arx_record, assert_problem, upload_json, wait_for
from api_tests.stack import Stack
from service.webhooks import verify
from sysid_client import Client

SECRET = "webhook-test-secret"  # SYSID_WEBHOOK_SECRET: the default tenant's
KEYS = {"default": "hook-default-key-0123", "alpha": "hook-alpha-key-0123", "beta": "hook-beta-key-0123"}


@pytest.fixture(scope="module")
def hook_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    env = {
        "SYSID_WEBHOOK_SECRET": SECRET,
        "SYSID_API_KEYS": f"{KEYS['default']},alpha:{KEYS['alpha']},beta:{KEYS['beta']}",
    }
    with Stack(tmp_path_factory.mktemp("hooks"), workers=1, extra_env=env) as s:
        yield s


def as_tenant(stack: Stack, tenant: str = "default") -> httpx.Client:
    return httpx.Client(base_url=stack.url, timeout=60, headers={"Authorization": f"Bearer {KEYS[tenant]}"})


class Receiver:
    """An HTTP server on 127.0.0.1: answers 500 to the first ``fail_first`` posts, then 200; each answer
    after ``hold_s`` seconds. ``posts``: (headers, body, time received, time answered)."""

    def __init__(self, fail_first: int = 0, hold_s: float = 0.0) -> None:
        self.posts: list[tuple[dict[str, str], bytes, float, float]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                t = time.time()
                body = self.rfile.read(int(self.headers["Content-Length"]))
                n = len(outer.posts) + 1
                time.sleep(hold_s)
                outer.posts.append(({k.lower(): v for k, v in self.headers.items()}, body, t, time.time()))
                self.send_response(500 if n <= fail_first else 200)
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def bodies(self) -> list[dict]:
        return [json.loads(b) for _, b, _, _ in self.posts]

    def __enter__(self) -> Receiver:
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()


def wait_deliveries(api: httpx.Client, job_id: str, n: int, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = api.get(f"/v1/jobs/{job_id}").json()
        if len(job.get("deliveries") or []) >= n:
            return job
        time.sleep(0.1)
    raise AssertionError(f"{n} deliveries not recorded: {job}")


def signed_with(headers: dict[str, str], body: bytes, secret: str) -> bool:
    return verify(body, headers["x-sysid-signature"], secret)


def test_succeeded_job_is_posted_signed_and_retried(hook_stack: Stack):
    with Receiver(fail_first=1) as receiver, as_tenant(hook_stack) as api:
        with Client(hook_stack.url, api_key=KEYS["default"]) as c:
            rid = upload_json(api, arx_record(n=800, seed=3))["id"]
            job = c.submit(
                "order_sweep", rid, ["u"], ["y"], params={"max_order": 3}, callback_url=receiver.url
            )
        assert job["callback_url"] == receiver.url and job["deliveries"] == []
        done = wait_for(api, job["id"])
        assert done["status"] == "succeeded"
        after = wait_deliveries(api, job["id"], 2)
    assert [(d["attempt"], d["status_code"], d["ok"], d["event"]) for d in after["deliveries"]] == [
        (1, 500, False, "job.succeeded"),
        (2, 200, True, "job.succeeded"),
    ]
    assert len(receiver.posts) == 2
    (h1, b1, t1, _), (h2, b2, t2, _) = receiver.posts
    assert t2 - t1 >= 0.9  # backoff before the retry
    assert h1["x-sysid-delivery"] == h2["x-sysid-delivery"] == after["deliveries"][0]["delivery"]
    assert h1["x-sysid-event"] == "job.succeeded" and b1 == b2  # every try sends the same body
    for headers, body, _, _ in receiver.posts:
        # the receiver's check, written out: HMAC-SHA256 of "<t>." + body with the default tenant's secret
        ts, mac = (part.split("=", 1)[1] for part in headers["x-sysid-signature"].split(","))
        expected = hmac.new(SECRET.encode(), f"{ts}.".encode() + body, hashlib.sha256).hexdigest()
        assert hmac.compare_digest(mac, expected) and abs(time.time() - int(ts)) < 60
        doc = json.loads(body)
        assert doc["id"] == job["id"] and doc["status"] == "succeeded" and doc["links"]["result"]
        assert "deliveries" not in doc


def test_failed_job_is_posted_and_a_bad_callback_url_refused(hook_stack: Stack):
    with Receiver() as receiver, as_tenant(hook_stack) as api:
        rid = upload_json(api, {"dt": 0.1, "channels": {"y": [float(i % 7) for i in range(200)]}})["id"]
        spec = {
            "kind": "sleep",
            "record_id": rid,
            "outputs": ["y"],
            "callback_url": receiver.url,
            "params": {"seconds": 0.1, "steps": 2, "fail_at": 0.5},
        }
        r = api.post("/v1/jobs", json=spec)
        assert r.status_code == 202, r.text
        assert wait_for(api, r.json()["id"])["status"] == "failed"
        after = wait_deliveries(api, r.json()["id"], 1)
        assert after["deliveries"][0]["ok"] is True
        assert_problem(api.post("/v1/jobs", json={**spec, "callback_url": "ftp://x"}), 422, "callback_url")
    headers, body, _, _ = receiver.posts[0]
    assert headers["x-sysid-event"] == "job.failed" and json.loads(body)["error"]["title"] == "Job failed"


def test_each_tenant_signs_with_its_own_secret_and_can_rotate_it(hook_stack: Stack):
    secrets: dict[str, str] = {}
    with as_tenant(hook_stack, "default") as api:
        assert api.get("/v1/webhooks/secret").json() == {
            "tenant": "default", "secret": SECRET, "created_at": None, "source": "configured"
        }
    for tenant in ("alpha", "beta"):
        with as_tenant(hook_stack, tenant) as api:
            first = api.get("/v1/webhooks/secret").json()
            assert first["tenant"] == tenant and first["source"] == "generated" and first["created_at"]
            assert api.get("/v1/webhooks/secret").json() == first  # generated once, then kept
            secrets[tenant] = first["secret"]
    assert len({SECRET, *secrets.values()}) == 3
    assert_problem(httpx.get(hook_stack.url + "/v1/webhooks/secret"), 401)

    def run(tenant: str, url: str) -> str:
        with as_tenant(hook_stack, tenant) as api:
            rid = upload_json(api, arx_record(n=400, seed=5))["id"]
            spec = {"kind": "sleep", "record_id": rid, "outputs": ["y"], "callback_url": url,
                    "params": {"seconds": 0.05, "steps": 1}}
            job_id = api.post("/v1/jobs", json=spec).json()["id"]
            wait_deliveries(api, job_id, 1)
            return job_id

    with Receiver() as receiver:
        jobs = {tenant: run(tenant, receiver.url) for tenant in ("alpha", "beta")}
        with as_tenant(hook_stack, "alpha") as api:
            rotated = api.post("/v1/webhooks/secret/rotate").json()
            assert rotated["tenant"] == "alpha" and rotated["secret"] not in (secrets["alpha"], SECRET)
            assert api.get("/v1/webhooks/secret").json() == rotated
        jobs["alpha-rotated"] = run("alpha", receiver.url)
    by_job = {json.loads(b)["id"]: (h, b) for h, b, _, _ in receiver.posts}
    keys = {"alpha": secrets["alpha"], "beta": secrets["beta"], "alpha-rotated": rotated["secret"],
            "default": SECRET}
    for name, job_id in jobs.items():
        headers, body = by_job[job_id]
        assert [k for k, s in keys.items() if signed_with(headers, body, s)] == [name], name


def test_canceled_jobs_are_posted_queued_or_running(hook_stack: Stack):
    with Receiver() as receiver, as_tenant(hook_stack) as api:
        rid = upload_json(api, arx_record(n=400, seed=6))["id"]
        spec = {"kind": "sleep", "record_id": rid, "outputs": ["y"], "callback_url": receiver.url,
                "params": {"seconds": 20, "steps": 200}}
        running = api.post("/v1/jobs", json=spec).json()["id"]
        queued = api.post("/v1/jobs", json=spec).json()["id"]  # one worker: it waits behind the first
        deadline = time.monotonic() + 60
        while api.get(f"/v1/jobs/{running}").json()["status"] != "running":
            assert time.monotonic() < deadline
            time.sleep(0.1)
        assert api.get(f"/v1/jobs/{queued}").json()["status"] == "queued"
        for job_id in (queued, running):
            assert api.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
        for job_id in (queued, running):
            after = wait_deliveries(api, job_id, 1)
            assert [(d["event"], d["ok"]) for d in after["deliveries"]] == [("job.canceled", True)]
    posted = {d["id"]: d["status"] for d in receiver.bodies()}
    assert posted == {queued: "canceled", running: "canceled"}
    assert {h["x-sysid-event"] for h, _, _, _ in receiver.posts} == {"job.canceled"}


def test_a_slow_failing_receiver_does_not_hold_up_the_next_jobs(hook_stack: Stack):
    hold = 6.0
    with Receiver(fail_first=100, hold_s=hold) as receiver, as_tenant(hook_stack) as api:
        rid = upload_json(api, arx_record(n=400, seed=7))["id"]
        spec = {"kind": "sleep", "record_id": rid, "outputs": ["y"], "params": {"seconds": 0.1, "steps": 1}}
        hooked = api.post("/v1/jobs", json={**spec, "callback_url": receiver.url}).json()["id"]
        assert wait_for(api, hooked)["status"] == "succeeded"
        t0 = time.time()
        others = [api.post("/v1/jobs", json=spec).json()["id"] for _ in range(4)]
        assert all(wait_for(api, j)["status"] == "succeeded" for j in others)
        t_done = time.time()
        first_answer = receiver.posts[0][3] if receiver.posts else None
        # the one worker ran four jobs while the receiver still held the first try
        assert first_answer is None or first_answer > t_done, (t_done - t0, first_answer)
        assert t_done - t0 < hold, t_done - t0
        after = wait_deliveries(api, hooked, 2, timeout=60)  # and the retry came after the backoff
        assert [(d["attempt"], d["status_code"]) for d in after["deliveries"][:2]] == [(1, 500), (2, 500)]


def test_a_retry_survives_a_restart_of_the_worker_supervisor(hook_stack: Stack):
    with Receiver(fail_first=2) as receiver, as_tenant(hook_stack) as api:
        rid = upload_json(api, arx_record(n=400, seed=8))["id"]
        spec = {"kind": "sleep", "record_id": rid, "outputs": ["y"], "callback_url": receiver.url,
                "params": {"seconds": 0.05, "steps": 1}}
        job_id = api.post("/v1/jobs", json=spec).json()["id"]
        wait_deliveries(api, job_id, 1)
        assert hook_stack.workers is not None
        os.kill(hook_stack.workers.pid, signal.SIGKILL)  # the dispatcher dies with it, between two tries
        hook_stack.workers.wait()
        restarted = time.time()
        hook_stack.start_workers()
        hook_stack.wait_workers()
        after = wait_deliveries(api, job_id, 3, timeout=90)
    assert [(d["attempt"], d["ok"]) for d in after["deliveries"]] == [(1, False), (2, False), (3, True)]
    assert receiver.posts[-1][2] > restarted  # the last try came from the new supervisor


def test_a_batch_callback_url_goes_to_each_job_without_its_own(hook_stack: Stack):
    with Receiver() as batch_hook, Receiver() as own_hook, as_tenant(hook_stack) as api:
        rid = upload_json(api, arx_record(n=400, seed=9))["id"]
        spec = {"kind": "sleep", "record_id": rid, "outputs": ["y"], "params": {"seconds": 0.05, "steps": 1}}
        with Client(hook_stack.url, api_key=KEYS["default"]) as c:
            jobs = c.submit_batch([spec, spec, {**spec, "callback_url": own_hook.url}],
                                  callback_url=batch_hook.url)
        assert [j["callback_url"] for j in jobs] == [batch_hook.url, batch_hook.url, own_hook.url]
        for j in jobs:
            wait_deliveries(api, j["id"], 1)
        assert_problem(api.post("/v1/jobs/batch", json={"jobs": [spec], "callback_url": "ftp://x"}), 422,
                       "callback_url")
    assert sorted(d["id"] for d in batch_hook.bodies()) == sorted(j["id"] for j in jobs[:2])
    assert [d["id"] for d in own_hook.bodies()] == [jobs[2]["id"]]


def test_the_client_and_the_cli_read_and_rotate_the_secret(hook_stack: Stack):
    import subprocess
    import sys

    def cli(*args: str) -> str:
        out = subprocess.run(
            [sys.executable, "-m", "sysid_client.cli", "--url", hook_stack.url, "--api-key", KEYS["beta"],
             *args],
            capture_output=True, text=True, timeout=60, check=True,
        )
        return out.stdout.strip()

    with Client(hook_stack.url, api_key=KEYS["beta"]) as c:
        current = c.webhook_secret()
        assert current["tenant"] == "beta" and cli("webhook-secret") == current["secret"]
        rotated = json.loads(cli("--json", "webhook-secret", "--rotate"))
        assert rotated["tenant"] == "beta" and rotated["secret"] != current["secret"]
        assert c.webhook_secret() == rotated
        again = c.webhook_secret(rotate=True)
        assert again["secret"] not in (current["secret"], rotated["secret"])
        assert cli("webhook-secret") == again["secret"]
