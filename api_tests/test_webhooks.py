"""Webhooks on the live stack: a finished job is POSTed to its ``callback_url`` (a receiver on loopback),
signed with the configured secret, retried after a failed try, and every try recorded in the job."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest

from api_tests.helpers import arx_record, assert_problem, upload_json, wait_for
from api_tests.stack import Stack
from sysid_client import Client

SECRET = "webhook-test-secret"


@pytest.fixture(scope="module")
def hook_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    with Stack(tmp_path_factory.mktemp("hooks"), workers=1, extra_env={"SYSID_WEBHOOK_SECRET": SECRET}) as s:
        yield s


class Receiver:
    """An HTTP server on 127.0.0.1 that answers 500 to the first ``fail_first`` posts, then 200."""

    def __init__(self, fail_first: int) -> None:
        self.posts: list[tuple[dict[str, str], bytes, float]] = []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:  # noqa: N802
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.posts.append(({k.lower(): v for k, v in self.headers.items()}, body, time.time()))
                self.send_response(500 if len(outer.posts) <= fail_first else 200)
                self.end_headers()

            def log_message(self, *args: object) -> None:
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}/hook"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()


def wait_deliveries(api: httpx.Client, job_id: str, n: int, timeout: float = 30) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        job = api.get(f"/v1/jobs/{job_id}").json()
        if len(job.get("deliveries") or []) >= n:
            return job
        time.sleep(0.1)
    raise AssertionError(f"{n} deliveries not recorded: {job}")


def test_succeeded_job_is_posted_signed_and_retried(hook_stack: Stack):
    receiver = Receiver(fail_first=1)
    try:
        with hook_stack.client() as api, Client(hook_stack.url) as c:
            rid = upload_json(api, arx_record(n=800, seed=3))["id"]
            job = c.submit(
                "order_sweep", rid, ["u"], ["y"], params={"max_order": 3}, callback_url=receiver.url
            )
            assert job["callback_url"] == receiver.url and job["deliveries"] == []
            done = wait_for(api, job["id"])
            assert done["status"] == "succeeded"
            after = wait_deliveries(api, job["id"], 2)
    finally:
        receiver.close()
    assert [(d["attempt"], d["status_code"], d["ok"]) for d in after["deliveries"]] == [
        (1, 500, False),
        (2, 200, True),
    ]
    assert len(receiver.posts) == 2
    (h1, b1, t1), (h2, b2, t2) = receiver.posts
    assert t2 - t1 >= 0.9  # backoff before the retry
    assert h1["x-sysid-delivery"] == h2["x-sysid-delivery"] and h1["x-sysid-event"] == "job.succeeded"
    for headers, body, _ in receiver.posts:
        ts, mac = (part.split("=", 1)[1] for part in headers["x-sysid-signature"].split(","))
        expected = hmac.new(SECRET.encode(), f"{ts}.".encode() + body, hashlib.sha256).hexdigest()
        assert hmac.compare_digest(mac, expected) and abs(time.time() - int(ts)) < 60
        doc = json.loads(body)
        assert doc["id"] == job["id"] and doc["status"] == "succeeded" and doc["links"]["result"]


def test_failed_job_is_posted_and_a_bad_callback_url_refused(hook_stack: Stack):
    receiver = Receiver(fail_first=0)
    try:
        with hook_stack.client() as api:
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
            assert_problem(
                api.post("/v1/jobs", json={**spec, "callback_url": "ftp://x"}), 422, "callback_url"
            )
    finally:
        receiver.close()
    headers, body, _ = receiver.posts[0]
    assert headers["x-sysid-event"] == "job.failed" and json.loads(body)["error"]["title"] == "Job failed"
