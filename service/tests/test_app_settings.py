"""Two apps in one process, each configured only by the Settings given to create_app (app.state.settings).

The process settings (environment, ``get_settings()``) are set to contradict both apps: any code path
that still read them instead of the app's settings would make one of the assertions fail.
"""

from __future__ import annotations

import json
import shutil

import pytest
import redis
from fastapi.testclient import TestClient

from service.app import create_app
from service.run import free_port, start_broker
from service.settings import Settings, get_settings


@pytest.fixture
def broker(tmp_path):
    proc, url = start_broker(tmp_path / "broker", free_port(), binary=shutil.which("redis-server"))
    try:
        yield url
    finally:
        proc.kill()
        proc.wait()


@pytest.fixture
def two_apps(tmp_path, broker, monkeypatch):
    """App ``small``: tight limits, the test kinds, the live broker and queue ``q-small``; app ``big``:
    roomy limits, no test kinds, a broker nobody listens on."""
    small = Settings(
        SYSID_DATA_DIR=str(tmp_path / "small"),
        REDIS_URL=broker,
        SYSID_QUEUE="q-small",
        SYSID_MAX_UPLOAD_BYTES=2000,
        SYSID_MAX_SAMPLES=150,
        SYSID_MAX_ORDER=5,
        SYSID_MAX_BATCH=1,
        SYSID_TEST_KINDS=True,
    )
    big = Settings(
        SYSID_DATA_DIR=str(tmp_path / "big"),
        REDIS_URL=f"redis://127.0.0.1:{free_port()}/0",
        SYSID_QUEUE="q-big",
        SYSID_MAX_UPLOAD_BYTES=10**6,
        SYSID_MAX_SAMPLES=10**6,
        SYSID_MAX_ORDER=100,
        SYSID_MAX_BATCH=1000,
        SYSID_TEST_KINDS=False,
    )
    for var, value in {
        "SYSID_DATA_DIR": str(tmp_path / "process"),
        "REDIS_URL": f"redis://127.0.0.1:{free_port()}/0",
        "SYSID_QUEUE": "q-process",
        "SYSID_MAX_UPLOAD_BYTES": "10",
        "SYSID_MAX_SAMPLES": "10",
        "SYSID_MAX_ORDER": "1",
        "SYSID_MAX_BATCH": "0",
        "SYSID_TEST_KINDS": "1",
    }.items():
        monkeypatch.setenv(var, value)
    get_settings.cache_clear()
    with TestClient(create_app(small)) as a, TestClient(create_app(big)) as b:
        yield a, b
    get_settings.cache_clear()


def _record(n: int, scale: float = 1.0) -> dict:
    """``n`` samples of u and y; ``scale=1/7`` makes the numbers long (a bigger body)."""
    return {"dt": 0.01, "channels": {"u": [k % 7 * scale for k in range(n)], "y": [k % 5 for k in range(n)]}}


def test_upload_and_ingest_limits_are_the_apps_own(two_apps):
    small, big = two_apps
    body = json.dumps(_record(140, scale=1 / 7)).encode()
    assert 2000 < len(body) < 10**6
    json_type = {"content-type": "application/json"}
    r = small.post("/v1/records", content=body, headers=json_type)
    assert r.status_code == 413 and "the limit is 2000 (SYSID_MAX_UPLOAD_BYTES)" in r.json()["detail"]
    assert big.post("/v1/records", content=body, headers=json_type).status_code == 201
    csv = "time,u\n" + "".join(f"{k * 0.1:.1f},{k}\n" for k in range(200))  # 200 samples, < 2000 bytes
    r = small.post("/v1/records", content=csv, headers={"content-type": "text/csv"})
    assert r.status_code == 413 and "150" in r.json()["detail"]
    assert big.post("/v1/records", content=csv, headers={"content-type": "text/csv"}).status_code == 201
    r = small.get("/v1/signals/prbs", params={"bits": 8})  # 255 samples
    assert r.status_code == 422 and "SYSID_MAX_SAMPLES" in r.json()["detail"]
    assert big.get("/v1/signals/prbs", params={"bits": 8}).status_code == 200
    # and each has its own data directory
    assert len(small.get("/v1/records").json()["items"]) == 0
    assert len(big.get("/v1/records").json()["items"]) == 2


def test_kinds_order_limit_batch_limit_broker_and_queue_are_the_apps_own(two_apps, broker):
    small, big = two_apps
    assert "sleep" in {k["name"] for k in small.get("/v1/kinds").json()}
    assert "sleep" not in {k["name"] for k in big.get("/v1/kinds").json()}
    assert small.get("/readyz").status_code == 200
    r = big.get("/readyz")
    assert r.status_code == 503 and "broker" in r.json()["checks"] and r.json()["checks"]["storage"] == "ok"

    ids = {}
    for name, client in (("small", small), ("big", big)):
        rec = client.post("/v1/records", json=_record(120))
        assert rec.status_code == 201, rec.text
        ids[name] = rec.json()["id"]

    def spec(name: str, **params) -> dict:
        return {"kind": "order_sweep", "record_id": ids[name], "inputs": ["u"], "outputs": ["y"]} | {
            "params": params
        }

    r = small.post("/v1/jobs", json=spec("small", max_order=6))
    assert r.status_code == 422 and "limit of 5 (SYSID_MAX_ORDER)" in r.json()["detail"]
    assert r.json()["errors"][0]["loc"] == ["body", "params", "max_order"]
    r = small.post("/v1/jobs", json=spec("small", max_order=5))
    assert r.status_code == 202, r.text
    conn = redis.Redis.from_url(broker)
    assert conn.llen("rq:queue:q-small") == 1 and conn.llen("rq:queue:q-process") == 0
    r = small.post("/v1/jobs/batch", json={"jobs": [spec("small"), spec("small")]})
    assert r.status_code == 413 and "SYSID_MAX_BATCH" in r.json()["detail"]

    # big: max_order 6 and a batch of 2 pass validation, then meet big's (unreachable) broker
    batch = {"jobs": [spec("big")] * 2}
    for path, body in (("/v1/jobs", spec("big", max_order=6)), ("/v1/jobs/batch", batch)):
        r = big.post(path, json=body)
        assert r.status_code == 503 and r.json()["type"].endswith("broker-unavailable"), r.text
    assert big.get("/v1/jobs").json()["items"] == []  # withdrawn
    r = big.post("/v1/jobs", json=spec("big") | {"kind": "sleep"})
    assert r.status_code == 422 and "unknown job kind 'sleep'" in r.json()["detail"]

    job_id = small.get("/v1/jobs").json()["items"][0]["id"]
    assert small.post(f"/v1/jobs/{job_id}/cancel").status_code == 202  # dequeued from small's queue
    assert conn.llen("rq:queue:q-small") == 0
