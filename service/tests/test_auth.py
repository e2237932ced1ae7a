"""Optional API keys (``SYSID_API_KEYS``, service/auth.py): open when unset, ``401`` problems when set."""

from __future__ import annotations

import logging
import re

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import key_is_valid
from service.problems import TYPE_BASE
from service.settings import Settings

KEY_A = "k-alpha-3f9c2e"
KEY_B = "k-bravo-77d1a0"


def _client(tmp_path, api_keys: str | None) -> TestClient:
    settings = Settings(SYSID_DATA_DIR=str(tmp_path), REDIS_URL="redis://127.0.0.1:1/0", api_keys=api_keys)
    return TestClient(create_app(settings))


@pytest.fixture
def locked(tmp_path) -> TestClient:
    return _client(tmp_path, f" {KEY_A} , {KEY_B},")


def _assert_unauthorized(r, *words: str) -> dict:
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"] == "Bearer"
    assert r.headers["content-type"].startswith("application/problem+json")
    body = r.json()
    assert body["type"] == TYPE_BASE + "unauthorized"
    assert body["title"] == "Unauthorized"
    assert body["status"] == 401
    assert "Authorization: Bearer <key>" in body["detail"] and "X-API-Key" in body["detail"]
    for w in words:
        assert w in body["detail"]
    return body


@pytest.mark.parametrize("api_keys", [None, "", " , "])
def test_open_without_keys(tmp_path, api_keys):
    c = _client(tmp_path, api_keys)
    assert c.app.state.settings.api_keys == ()
    assert c.get("/v1/records").status_code == 200
    assert c.get("/v1/kinds").status_code == 200
    # a key sent to an open server is ignored, not refused
    assert c.get("/v1/records", headers={"Authorization": "Bearer anything"}).status_code == 200


def test_setting_is_comma_separated_and_stripped(monkeypatch):
    monkeypatch.setenv("SYSID_API_KEYS", f"{KEY_A}, {KEY_B} ,,")
    assert Settings().api_keys == (KEY_A, KEY_B)
    assert Settings(api_keys=[KEY_B, " "]).api_keys == (KEY_B,)


def test_missing_key_is_401_problem(locked):
    _assert_unauthorized(locked.get("/v1/records"), "requires an API key")
    # another scheme, or a bearer without a token, is no key either
    _assert_unauthorized(locked.get("/v1/records", headers={"Authorization": f"Basic {KEY_A}"}))
    _assert_unauthorized(locked.get("/v1/records", headers={"Authorization": "Bearer"}))
    _assert_unauthorized(locked.get("/v1/records", headers={"X-API-Key": ""}))


@pytest.mark.parametrize(
    "headers",
    [
        {"Authorization": "Bearer wrong"},
        {"Authorization": f"Bearer {KEY_A[:-1]}"},  # a prefix of a key
        {"Authorization": f"Bearer {KEY_A}x"},  # a key with more after it
        {"Authorization": f"Bearer {KEY_A},{KEY_B}"},  # the setting's spelling is not a key
        {"X-API-Key": "wrong"},
    ],
)
def test_wrong_key_is_the_same_401(locked, headers):
    wrong = _assert_unauthorized(locked.get("/v1/records", headers=headers), "not valid")
    missing = locked.get("/v1/records").json()
    wrong.pop("detail")
    missing.pop("detail")
    assert wrong == missing


@pytest.mark.parametrize(
    "headers",
    [
        {"Authorization": f"Bearer {KEY_A}"},
        {"Authorization": f"bearer {KEY_B}"},  # the scheme is case-insensitive (RFC 9110)
        {"X-API-Key": KEY_B},
        {"Authorization": "Bearer wrong", "X-API-Key": KEY_A},  # one valid credential is enough
    ],
)
def test_valid_key_passes(locked, headers):
    r = locked.get("/v1/records", headers=headers)
    assert r.status_code == 200, r.text
    assert r.json()["items"] == []
    record = {"dt": 0.1, "channels": {"u": [1, 2, 3], "y": [0, 1, 2]}}
    up = locked.post("/v1/records", json=record, headers=headers)
    assert up.status_code == 201, up.text
    assert locked.get(up.headers["location"], headers=headers).json()["n_samples"] == 3


def test_health_and_docs_stay_open(locked):
    assert locked.get("/healthz").status_code == 200
    assert locked.get("/readyz").status_code == 503  # no broker here: not ready, but not 401
    assert locked.get("/openapi.json").status_code == 200
    assert locked.get("/docs").status_code == 200


def test_every_v1_operation_requires_a_key(locked):
    """Every operation in the contract under /v1 refuses a request without a key, before anything else
    (a body that is missing, a record that does not exist); health stays open."""
    spec = locked.get("/openapi.json").json()
    assert set(spec["components"]["securitySchemes"]) == {"HTTPBearer", "APIKeyHeader"}
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"
    n = 0
    for path, item in spec["paths"].items():
        for method, op in item.items():
            if not path.startswith("/v1/"):
                assert "security" not in op, (path, method)
                continue
            assert op["security"] == [{"HTTPBearer": []}, {"APIKeyHeader": []}], (path, method)
            assert "application/problem+json" in op["responses"]["401"]["content"], (path, method)
            url = re.sub(r"\{[^}]+\}", "x", path)
            _assert_unauthorized(locked.request(method.upper(), url))
            n += 1
    assert n >= 15


def test_key_is_checked_before_a_json_body_is_read(locked):
    # too large (413), not JSON (422), schema-invalid (422) for a client with the key; 401 without one
    big = b'{"jobs": [' + b" " * (2 * 1024 * 1024) + b"]}"
    for body in (big, b"{not json", b'{"kind": 3}'):
        for path in ("/v1/jobs", "/v1/jobs/batch"):
            r = locked.post(path, content=body, headers={"content-type": "application/json"})
            _assert_unauthorized(r, "requires an API key")
            r = locked.post(path, content=body, headers={"content-type": "application/json",
                                                         "Authorization": f"Bearer {KEY_A}"})
            assert r.status_code in (413, 422), (path, r.status_code, r.text)
    r = locked.post("/v1/jobs", content=b"{}", headers={"Authorization": "Bearer nope"})
    _assert_unauthorized(r, "not valid")



def test_key_is_checked_before_a_record_upload_is_read(tmp_path):
    # the upload reads its own body (SYSID_MAX_UPLOAD_BYTES) inside the handler, after the dependency
    settings = Settings(SYSID_DATA_DIR=str(tmp_path), REDIS_URL="redis://127.0.0.1:1/0", api_keys=KEY_A,
                        SYSID_MAX_UPLOAD_BYTES=1000)
    client = TestClient(create_app(settings))
    big = b"time,u,y\n" + b"0,1,2\n" * 1000
    for ctype in ("text/csv", "application/json"):
        _assert_unauthorized(client.post("/v1/records", content=big, headers={"content-type": ctype}))
        r = client.post("/v1/records", content=big, headers={"content-type": ctype, "X-API-Key": KEY_A})
        assert r.status_code == 413, r.text


@pytest.mark.parametrize("bad", ["clé-1", "two words", "tab\tkey"])
def test_keys_that_cannot_travel_in_a_header_are_refused(bad):
    with pytest.raises(ValueError, match="printable ASCII"):
        Settings(api_keys=f"good-key,{bad}")


def test_key_comparison():
    keys = (KEY_A, KEY_B)
    assert key_is_valid(KEY_A, keys) and key_is_valid(KEY_B, keys)
    for wrong in ("", KEY_A[:-1], KEY_A + " ", KEY_A.upper(), "é" + KEY_A, "\udcff"):
        assert not key_is_valid(wrong, keys), wrong
    assert not key_is_valid(KEY_A, ())


def test_keys_are_never_logged_or_shown(tmp_path, caplog):
    caplog.set_level(logging.DEBUG)
    c = _client(tmp_path, f"{KEY_A},{KEY_B}")
    c.get("/v1/records", headers={"Authorization": "Bearer wrong-guess"})
    c.get("/v1/records", headers={"X-API-Key": KEY_A})
    settings = c.app.state.settings
    for text in (caplog.text, repr(settings), str(settings), c.get("/openapi.json").text):
        assert KEY_A not in text and KEY_B not in text
    assert "wrong-guess" not in caplog.text
    assert "2 keys" in caplog.text


def test_a_request_checks_its_key_once(locked, monkeypatch):
    """The guard's principal is the one the storage and the routes use: one key check a request, with or
    without a JSON body (the body route checks it first, the guard takes that one)."""
    import service.auth

    calls = []
    original = service.auth.check_key
    monkeypatch.setattr(service.auth, "check_key", lambda *a: calls.append(a) or original(*a))
    headers = {"Authorization": f"Bearer {KEY_A}"}
    up = locked.post("/v1/records", json={"dt": 0.1, "channels": {"u": [1, 2, 3], "y": [0, 1, 2]}},
                     headers=headers)
    assert up.status_code == 201 and len(calls) == 1
    calls.clear()
    assert locked.get(up.headers["location"], headers=headers).status_code == 200
    assert len(calls) == 1
    calls.clear()
    spec = {"kind": "order_sweep", "record_id": up.json()["id"], "inputs": ["nope"], "outputs": ["y"]}
    assert locked.post("/v1/jobs", json=spec, headers=headers).status_code == 422
    assert len(calls) == 1
    calls.clear()
    assert locked.post("/v1/webhooks/secret/rotate", headers=headers).status_code == 200
    assert len(calls) == 1
