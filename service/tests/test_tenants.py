"""Tenants (service/tenants.py): keys -> tenants, per-tenant records and jobs, admin, reload, open mode."""

from __future__ import annotations

import hashlib
import os
import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.jobs import new_job_doc
from service.settings import Settings
from service.storage import JobOutputs
from service.submission import _idempotent_id
from service.tenants import DEFAULT_TENANT, KeyRing, parse_entry

KA, KB, KADMIN = "key-acme-1f2e3d", "key-globex-9a8b7c", "key-admin-5d4c3b"
RECORD = {"dt": 0.1, "channels": {"u": [1.0, 2.0, 3.0, 4.0], "y": [0.0, 1.0, 2.0, 3.0]}}


def _h(key: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {key}"}


@pytest.fixture
def client(tmp_path) -> TestClient:
    settings = Settings(
        SYSID_DATA_DIR=str(tmp_path), REDIS_URL="redis://127.0.0.1:1/0",
        api_keys=f"acme:{KA},globex:{KB},admin:{KADMIN}",
    )
    return TestClient(create_app(settings))


def _job_for(client: TestClient, record_id: str, tenant: str) -> str:
    """A finished job document owned by ``tenant`` (written as the worker would; no broker here)."""
    storage = client.app.state.storage
    doc = new_job_doc("job_" + tenant + "0" * 12, "order_sweep", record_id, ["u"], ["y"], [], {}, None)
    doc["tenant"] = tenant
    assert storage.create_job(doc)
    outputs = JobOutputs(result=b'{"kind": "order_sweep"}', artifacts={"model.json": b"{}"})
    storage.update_job(doc["id"], lambda d: {**d, "status": "succeeded"}, outputs=outputs)
    return doc["id"]


def test_entries_name_tenants_and_hashes():
    assert parse_entry("plain-key") == (DEFAULT_TENANT, hashlib.sha256(b"plain-key").digest())
    assert parse_entry("acme:k:with:colons") == ("acme", hashlib.sha256(b"k:with:colons").digest())
    hexd = hashlib.sha256(b"secret").hexdigest()
    assert parse_entry(f"acme:sha256:{hexd}") == ("acme", bytes.fromhex(hexd))
    for bad in ("bad tenant:k", "acme:", "acme:sha256:abc"):
        with pytest.raises(ValueError):
            parse_entry(bad)


def test_another_tenants_record_is_404_and_not_listed(client):
    up = client.post("/v1/records", json=RECORD, headers=_h(KA))
    assert up.status_code == 201, up.text
    rid = up.json()["id"]
    assert "tenant" not in up.json()
    for path in (f"/v1/records/{rid}", f"/v1/records/{rid}/data"):
        assert client.get(path, headers=_h(KA)).status_code == 200
        r = client.get(path, headers=_h(KB))
        assert r.status_code == 404 and r.json()["type"].endswith("record-not-found"), r.text
    assert client.get("/v1/records", headers=_h(KB)).json()["items"] == []
    assert [x["id"] for x in client.get("/v1/records", headers=_h(KA)).json()["items"]] == [rid]
    assert client.delete(f"/v1/records/{rid}", headers=_h(KB)).status_code == 404
    # a job on another tenant's record is refused as if the record did not exist
    spec = {"kind": "order_sweep", "record_id": rid, "inputs": ["u"], "outputs": ["y"]}
    r = client.post("/v1/jobs", json=spec, headers=_h(KB))
    assert r.status_code == 422 and "no record" in r.json()["detail"], r.text
    # the admin sees and lists every tenant's records
    assert client.get(f"/v1/records/{rid}", headers=_h(KADMIN)).status_code == 200
    assert [x["id"] for x in client.get("/v1/records", headers=_h(KADMIN)).json()["items"]] == [rid]
    assert client.delete(f"/v1/records/{rid}", headers=_h(KA)).status_code == 204


def test_another_tenants_job_result_and_artifacts_are_404(client):
    rid = client.post("/v1/records", json=RECORD, headers=_h(KA)).json()["id"]
    jid = _job_for(client, rid, "acme")
    paths = [f"/v1/jobs/{jid}{tail}" for tail in
             ("", "/result", "/curves", "/curves/fit", "/artifacts", "/artifacts/model.json")]
    for path in paths:
        r = client.get(path, headers=_h(KB))
        assert r.status_code == 404, (path, r.status_code, r.text)
        assert jid not in r.text or "there is no job" in r.text
    assert client.get(f"/v1/jobs/{jid}/result", headers=_h(KA)).status_code == 200
    assert client.get(f"/v1/jobs/{jid}/artifacts/model.json", headers=_h(KA)).status_code == 200
    assert client.get(f"/v1/jobs/{jid}/result", headers=_h(KADMIN)).status_code == 200
    assert client.post(f"/v1/jobs/{jid}/cancel", headers=_h(KB)).status_code == 404
    assert client.delete(f"/v1/jobs/{jid}", headers=_h(KB)).status_code == 404
    assert client.get("/v1/jobs", headers=_h(KB)).json()["items"] == []
    assert [j["id"] for j in client.get("/v1/jobs", headers=_h(KA)).json()["items"]] == [jid]
    assert [j["id"] for j in client.get("/v1/jobs", headers=_h(KADMIN)).json()["items"]] == [jid]
    assert client.delete(f"/v1/jobs/{jid}", headers=_h(KA)).status_code == 204


def test_idempotency_keys_are_per_tenant():
    assert _idempotent_id("k1", "acme") != _idempotent_id("k1", "globex")
    assert _idempotent_id("k1", "acme") == _idempotent_id("k1", "acme")
    assert _idempotent_id("k1") == _idempotent_id("k1", None)  # open mode keeps its ids


def test_keys_file_with_hashes_is_reloaded_without_restart(tmp_path):
    keys = tmp_path / "keys.txt"
    keys.write_text(f"# tenants\nacme:sha256:{hashlib.sha256(KA.encode()).hexdigest()}\n")
    settings = Settings(SYSID_DATA_DIR=str(tmp_path / "d"), REDIS_URL="redis://127.0.0.1:1/0",
                        SYSID_API_KEYS_FILE=str(keys))
    client = TestClient(create_app(settings))
    client.app.state.keys.check_every_s = 0.0
    assert client.get("/v1/records", headers=_h(KA)).status_code == 200
    assert client.get("/v1/records", headers=_h(KB)).status_code == 401
    keys.write_text(f"globex:{KB}\n")  # acme revoked, globex added
    os.utime(keys, (time.time() + 5, time.time() + 5))
    assert client.get("/v1/records", headers=_h(KB)).status_code == 200
    assert client.get("/v1/records", headers=_h(KA)).status_code == 401
    keys.write_text("globex:sha256:not-hex\n")  # a broken file keeps the previous keys
    os.utime(keys, (time.time() + 10, time.time() + 10))
    assert client.get("/v1/records", headers=_h(KB)).status_code == 200


def test_key_ring_lookup():
    ring = KeyRing((f"acme:{KA}", KB), admin_tenants=frozenset({"acme"}))
    assert ring.lookup(KA) == "acme" and ring.lookup(KB) == DEFAULT_TENANT and ring.lookup("x") is None
    assert ring.principal("acme").admin and not ring.principal(DEFAULT_TENANT).admin


def test_open_api_refuses_a_non_loopback_address(tmp_path):
    base = {"SYSID_DATA_DIR": str(tmp_path), "REDIS_URL": "redis://127.0.0.1:1/0"}
    with pytest.raises(RuntimeError, match="SYSID_ALLOW_OPEN"):
        create_app(Settings(**base, SYSID_HOST="0.0.0.0"))
    create_app(Settings(**base, SYSID_HOST="0.0.0.0", SYSID_ALLOW_OPEN="1"))
    create_app(Settings(**base, SYSID_HOST="0.0.0.0", api_keys=f"acme:{KA}"))
    for loopback in ("127.0.0.1", "::1", "localhost"):
        create_app(Settings(**base, SYSID_HOST=loopback))
