"""JSON request bodies are read within SYSID_MAX_JSON_BODY_BYTES (413 problem beyond); uploads keep theirs."""

from __future__ import annotations

import asyncio
import json

import pytest
from fastapi.routing import APIRoute
from fastapi.testclient import TestClient

from service.app import create_app
from service.routes import routers
from service.routes.body import JSONBodyRoute
from service.settings import Settings

LIMIT = 2000


def _app(tmp_path, name: str, limit: int = LIMIT):
    return create_app(
        Settings(
            SYSID_DATA_DIR=str(tmp_path / name),
            SYSID_MAX_JSON_BODY_BYTES=limit,
            SYSID_MAX_UPLOAD_BYTES=10**6,
        )
    )


@pytest.fixture
def client(tmp_path):
    with TestClient(_app(tmp_path, "a")) as c:
        yield c


def _spec_of_size(size: int) -> bytes:
    """A job spec (on a record that does not exist) of exactly ``size`` bytes."""
    head = '{"kind": "order_sweep", "record_id": "rec_none", "inputs": ["'
    tail = '"], "outputs": ["y"]}'
    body = (head + "u" * (size - len(head) - len(tail)) + tail).encode()
    assert len(body) == size and json.loads(body)
    return body


def _post(client, path: str, body, **headers):
    return client.post(path, content=body, headers={"content-type": "application/json", **headers})


def _assert_413(r, *words: str) -> dict:
    assert r.status_code == 413, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    p = r.json()
    assert p["type"].endswith("/too-large") and p["limit_bytes"] == LIMIT
    for w in ("SYSID_MAX_JSON_BODY_BYTES", str(LIMIT), *words):
        assert w in p["detail"], (w, p)
    return p


def test_a_body_over_the_limit_is_413_naming_the_limit(client):
    r = _post(client, "/v1/jobs", _spec_of_size(LIMIT + 1))
    _assert_413(r, f"the body is {LIMIT + 1} bytes")
    batch = b'{"jobs": [' + b", ".join([_spec_of_size(300)] * 7) + b"]}"
    _assert_413(_post(client, "/v1/jobs/batch", batch))
    # without a Content-Length (chunked): counted while reading
    _assert_413(_post(client, "/v1/jobs", iter([_spec_of_size(LIMIT + 1)])), "exceeds the limit")
    assert client.get("/v1/jobs").json()["items"] == []


def test_a_body_at_the_limit_is_read_and_validated(client):
    for body in (_spec_of_size(LIMIT), iter([_spec_of_size(LIMIT)])):
        r = _post(client, "/v1/jobs", body)
        assert r.status_code == 422 and "there is no record 'rec_none'" in r.json()["detail"], r.text
    # what FastAPI says about the body itself is unchanged
    r = _post(client, "/v1/jobs", b'{"kind": ')
    assert r.status_code == 422 and "not valid JSON" in r.json()["detail"]
    r = client.post("/v1/jobs", content=_spec_of_size(100), headers={"content-type": "text/plain"})
    assert r.status_code == 415


def test_record_uploads_have_their_own_limit_and_other_apps_theirs(client, tmp_path):
    n = 400
    record = json.dumps({"dt": 0.1, "channels": {"u": [k / 7 for k in range(n)]}}).encode()
    assert len(record) > 2 * LIMIT
    assert _post(client, "/v1/records", record).status_code == 201
    with TestClient(_app(tmp_path, "b", limit=10 * LIMIT)) as roomy:
        r = _post(roomy, "/v1/jobs", _spec_of_size(LIMIT + 1))
        assert r.status_code == 422 and "rec_none" in r.json()["detail"]


def test_an_endless_body_is_refused_after_reading_about_the_limit(tmp_path):
    """Raw ASGI: the client keeps sending 64 KiB chunks; the app stops reading just past the limit."""
    app = _app(tmp_path, "c")
    chunk = b" " * 65536
    pulled = 0
    messages = []

    async def receive():
        nonlocal pulled
        if pulled > 100 * len(chunk):
            raise AssertionError("the app kept reading")
        pulled += len(chunk)
        return {"type": "http.request", "body": chunk, "more_body": True}

    async def send(message):
        messages.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": "POST",
        "scheme": "http",
        "path": "/v1/jobs",
        "raw_path": b"/v1/jobs",
        "root_path": "",
        "query_string": b"",
        "headers": [(b"content-type", b"application/json"), (b"transfer-encoding", b"chunked")],
        "server": ("127.0.0.1", 8000),
        "client": ("127.0.0.1", 50000),
        "state": {},
    }
    asyncio.run(app(scope, receive, send))
    assert messages[0]["type"] == "http.response.start" and messages[0]["status"] == 413
    assert pulled <= LIMIT + len(chunk)
    body = json.loads(b"".join(m.get("body", b"") for m in messages[1:]))
    assert body["limit_bytes"] == LIMIT


def test_every_route_with_a_json_body_reads_it_within_the_limit():
    body_routes = [
        route
        for router in routers()
        for route in router.routes
        if isinstance(route, APIRoute) and route.body_field is not None
    ]
    assert {r.path for r in body_routes} >= {"/v1/jobs", "/v1/jobs/batch"}
    assert all(isinstance(r, JSONBodyRoute) for r in body_routes), [r.path for r in body_routes]
