"""Quotas and rates (service/quotas.py): 429 with Retry-After per tenant, 503 at the queue ceiling."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.jobs import new_job_doc
from service.quotas import TokenBucket
from service.settings import Settings

KA, KB = "key-acme-1f2e3d", "key-globex-9a8b7c"
RECORD = {"dt": 0.1, "channels": {"u": [1.0, 2.0, 3.0, 4.0], "y": [0.0, 1.0, 2.0, 3.0]}}


def _client(tmp_path, **kw) -> TestClient:
    settings = Settings(SYSID_DATA_DIR=str(tmp_path), REDIS_URL="redis://127.0.0.1:1/0",
                        api_keys=f"acme:{KA},globex:{KB}", **kw)
    return TestClient(create_app(settings))


def _h(key: str) -> dict[str, str]:
    return {"X-API-Key": key}


def _assert_429(r, words: str) -> None:
    assert r.status_code == 429, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert int(r.headers["retry-after"]) >= 1
    assert words in r.json()["detail"], r.json()["detail"]


def test_records_quota_per_tenant(tmp_path):
    c = _client(tmp_path, SYSID_QUOTA_RECORDS=2)
    for _ in range(2):
        assert c.post("/v1/records", json=RECORD, headers=_h(KA)).status_code == 201
    _assert_429(c.post("/v1/records", json=RECORD, headers=_h(KA)), "SYSID_QUOTA_RECORDS")
    _assert_429(c.get("/v1/signals/prbs", params={"store": "true", "bits": 4}, headers=_h(KA)), "records")
    assert c.get("/v1/signals/prbs", params={"bits": 4}, headers=_h(KA)).status_code == 200  # not stored
    assert c.post("/v1/records", json=RECORD, headers=_h(KB)).status_code == 201  # another tenant's quota
    rid = c.get("/v1/records", headers=_h(KA)).json()["items"][0]["id"]
    assert c.delete(f"/v1/records/{rid}", headers=_h(KA)).status_code == 204
    assert c.post("/v1/records", json=RECORD, headers=_h(KA)).status_code == 201  # room again


def test_stored_bytes_quota(tmp_path):
    c = _client(tmp_path, SYSID_QUOTA_STORED_BYTES=100)
    assert c.post("/v1/records", json=RECORD, headers=_h(KA)).status_code == 201  # now over 100 bytes
    _assert_429(c.post("/v1/records", json=RECORD, headers=_h(KA)), "SYSID_QUOTA_STORED_BYTES")


def _active(c: TestClient, tenant: str, n: int) -> None:
    for i in range(n):
        doc = new_job_doc(f"job_{tenant}{i:04d}", "sleep", "rec_x", [], [], [], {}, None)
        doc["tenant"] = tenant
        assert c.app.state.storage.create_job(doc)


def test_active_jobs_quota_and_queue_ceiling(tmp_path):
    c = _client(tmp_path, SYSID_QUOTA_ACTIVE_JOBS=3, SYSID_MAX_QUEUE_LENGTH=5)
    _active(c, "acme", 3)
    spec = {"kind": "order_sweep", "record_id": "rec_nope", "inputs": ["u"], "outputs": ["y"]}
    for path, body in (("/v1/jobs", spec), ("/v1/jobs/batch", {"jobs": [spec]})):
        _assert_429(c.post(path, json=body, headers=_h(KA)), "SYSID_QUOTA_ACTIVE_JOBS")
    assert c.post("/v1/jobs", json=spec, headers=_h(KB)).status_code == 422  # globex is under its quota
    _active(c, "globex", 2)  # 5 queued in all: the service's ceiling
    r = c.post("/v1/jobs", json=spec, headers=_h(KB))
    assert r.status_code == 503 and r.headers["retry-after"], r.text
    assert r.json()["type"].endswith("queue-full") and "SYSID_MAX_QUEUE_LENGTH" in r.json()["detail"]
    assert c.get("/v1/jobs", headers=_h(KB)).status_code == 200  # reads are not refused


def test_rate_limit_per_key(tmp_path):
    c = _client(tmp_path, SYSID_RATE_LIMIT_RPS=0.5, SYSID_RATE_LIMIT_BURST=3)
    for _ in range(3):
        assert c.get("/v1/records", headers=_h(KA)).status_code == 200
    r = c.get("/v1/records", headers=_h(KA))
    _assert_429(r, "SYSID_RATE_LIMIT_RPS")
    assert int(r.headers["retry-after"]) == 2  # one token every 2 s
    assert c.get("/v1/records", headers=_h(KB)).status_code == 200  # another key has its own bucket
    assert c.get("/healthz").status_code == 200


@pytest.mark.parametrize("rate,burst", [(10.0, 2), (1.0, 1)])
def test_token_bucket(rate, burst):
    b = TokenBucket(rate, burst)
    assert all(b.take() == 0.0 for _ in range(burst))
    wait = b.take()
    assert 0 < wait <= 1 / rate + 1e-6


def test_active_jobs_quota_frees_as_jobs_end_or_go(tmp_path):
    c = _client(tmp_path, SYSID_QUOTA_ACTIVE_JOBS=2)
    _active(c, "acme", 2)
    spec = {"kind": "order_sweep", "record_id": "rec_nope", "inputs": ["u"], "outputs": ["y"]}
    _assert_429(c.post("/v1/jobs", json=spec, headers=_h(KA)), "2 jobs queued or running")
    st = c.app.state.storage
    st.update_job("job_acme0000", lambda d: {**d, "status": "running"})
    _assert_429(c.post("/v1/jobs", json=spec, headers=_h(KA)), "2 jobs queued or running")  # still active
    st.update_job("job_acme0000", lambda d: {**d, "status": "succeeded"})
    assert c.post("/v1/jobs", json=spec, headers=_h(KA)).status_code == 422  # under the quota: checked
    doc = new_job_doc("job_acme_again", "sleep", "rec_x", [], [], [], {}, None)
    assert st.create_job({**doc, "tenant": "acme"})  # active: 2 again
    _assert_429(c.post("/v1/jobs", json=spec, headers=_h(KA)), "2 jobs queued or running")
    st.delete_job("job_acme0001")
    assert c.post("/v1/jobs", json=spec, headers=_h(KA)).status_code == 422
