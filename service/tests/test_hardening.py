"""Leaks, headers, a full disk, scratch cleanup and the broker password (README "Security and limits")."""

from __future__ import annotations

import errno
import logging
import os
import shutil
import stat
import time

import numpy as np
import pytest
import redis
from fastapi.testclient import TestClient

from service import diskspace, queue
from service.app import create_app
from service.run import broker_password, free_port, start_broker, stop
from service.settings import Settings
from service.storage import Storage

RECORD = {"dt": 0.1, "channels": {"u": [1.0, 2.0, 3.0, 4.0], "y": [0.0, 1.0, 2.0, 3.0]}}
SECRET_URL = "redis://:hunter2-pw@10.11.12.13:6390/0"


def _client(tmp_path, **kw) -> TestClient:
    settings = Settings(SYSID_DATA_DIR=str(tmp_path), REDIS_URL=SECRET_URL, **kw)
    return TestClient(create_app(settings), raise_server_exceptions=False)


def test_api_answers_carry_nosniff_and_no_store(tmp_path):
    c = _client(tmp_path)
    for r in (c.get("/v1/records"), c.get("/v1/records/nope"), c.get("/healthz"), c.post("/v1/records")):
        assert r.headers["x-content-type-options"] == "nosniff", r.request.url
        assert r.headers["cache-control"] == "no-store", r.request.url
        assert "server" not in r.headers


def test_location_is_relative_and_ignores_the_host_header(tmp_path):
    c = _client(tmp_path)
    r = c.post("/v1/records", json=RECORD, headers={"Host": "evil.example"})
    assert r.status_code == 201 and r.headers["location"] == f"/v1/records/{r.json()['id']}"
    c = _client(tmp_path / "b", SYSID_PUBLIC_BASE_URL="https://sysid.example.org/")
    r = c.post("/v1/records", json=RECORD, headers={"Host": "evil.example"})
    assert r.headers["location"] == f"https://sysid.example.org/v1/records/{r.json()['id']}"


def test_a_crash_answers_an_error_id_and_logs_the_traceback(tmp_path, monkeypatch, caplog):
    def boom(self, *a, **kw):
        raise ValueError(f"secret detail in {__file__}")

    monkeypatch.setattr(Storage, "page_records", boom)
    caplog.set_level(logging.ERROR)
    r = _client(tmp_path).get("/v1/records")
    assert r.status_code == 500
    body = r.json()
    assert body["error_id"].startswith("err_") and body["error_id"] in body["detail"]
    assert "secret detail" not in r.text and "Traceback" not in r.text and __file__ not in r.text
    assert body["error_id"] in caplog.text and "secret detail" in caplog.text and "Traceback" in caplog.text


def test_readyz_does_not_name_the_broker(tmp_path, caplog):
    caplog.set_level(logging.WARNING)
    r = _client(tmp_path).get("/readyz")
    assert r.status_code == 503 and r.headers["retry-after"]
    assert r.json()["checks"]["broker"].startswith("unreachable")
    for leak in ("10.11.12.13", "6390", "hunter2"):
        assert leak not in r.text
    assert "readyz: broker unreachable" in caplog.text


def test_disk_full_is_507_and_leaves_nothing_behind(tmp_path, monkeypatch):
    c = _client(tmp_path)

    def full(self, *a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Storage, "save_record", full)
    r = c.post("/v1/records", json=RECORD)
    assert r.status_code == 507, r.text
    assert r.headers["content-type"].startswith("application/problem+json")
    assert r.json()["type"].endswith("insufficient-storage") and r.json()["error_id"]
    assert r.headers["retry-after"]
    assert list((tmp_path / "tmp").iterdir()) == [] and list((tmp_path / "records").iterdir()) == []


def test_below_the_free_space_reserve_writes_are_507_and_not_ready(tmp_path, monkeypatch):
    monkeypatch.setattr(diskspace, "_cache", {})
    monkeypatch.setattr(shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 1000, 1000))
    c = _client(tmp_path, SYSID_MIN_FREE_BYTES=10**6)
    r = c.post("/v1/records", json=RECORD)
    assert r.status_code == 507 and "SYSID_MIN_FREE_BYTES" in r.json()["detail"], r.text
    assert c.get("/v1/records").status_code == 200  # reads still work
    ready = c.get("/readyz")
    assert ready.status_code == 503 and "nearly full" in ready.json()["checks"]["storage"]


def test_scratch_leftovers_are_removed_at_start(tmp_path):
    Storage(tmp_path)
    old_tmp = tmp_path / "tmp" / "deadbeef"
    old_tmp.mkdir()
    (old_tmp / "data.npz").write_bytes(b"x" * 1000)  # a crash mid-save
    old_trash = tmp_path / "trash" / "cafe"
    old_trash.mkdir()
    young = tmp_path / "tmp" / "in-progress"
    young.mkdir()
    past = time.time() - 10 * 86400
    for p in (old_tmp, old_trash):
        os.utime(p, (past, past))
    _client(tmp_path)
    assert not old_tmp.exists() and not old_trash.exists()
    assert young.exists()  # another process may be assembling it
    assert diskspace.clean_scratch(tmp_path, 0.0) == 1 and not young.exists()


@pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server")
def test_broker_requires_its_password(tmp_path):
    pw = broker_password(tmp_path / "b")
    assert broker_password(tmp_path / "b") == pw and len(pw) >= 32  # kept per directory
    assert stat.S_IMODE((tmp_path / "b" / "password").stat().st_mode) == 0o600
    port = free_port()
    proc, url = start_broker(tmp_path / "b", port, password=pw, binary=shutil.which("redis-server"))
    try:
        with pytest.raises(redis.AuthenticationError):
            redis.Redis(port=port).rpush("rq:queue:sysid", "x")
        with pytest.raises(redis.AuthenticationError):
            redis.Redis(port=port, password="wrong").ping()
        assert redis.Redis.from_url(url).ping()
        assert pw not in " ".join(proc.args)  # not in the process list
    finally:
        redis.Redis.from_url(url).shutdown(save=False)
        stop(proc)


def _submittable(c: TestClient) -> dict:
    rng = np.random.default_rng(0)
    rec = c.post("/v1/records", json={"dt": 0.1, "channels": {"u": rng.standard_normal(200).tolist(),
                                                             "y": rng.standard_normal(200).tolist()}})
    assert rec.status_code == 201, rec.text
    return {"kind": "order_sweep", "record_id": rec.json()["id"], "inputs": ["u"], "outputs": ["y"],
            "params": {"max_order": 2}}


class _Sent:
    """What ``queue.send_first_attempts`` returns, for tests that stand in for the broker."""

    def __init__(self, job_ids: list[str], steps: list[str]) -> None:
        self.job_ids, self.steps = job_ids, steps


def _stand_in_broker(monkeypatch, steps: list[str], refuse: bool = False) -> list[str]:
    """Replace the broker's part of a submission; returns the job ids sent to it."""
    queued: list[str] = []

    def send(job_ids, settings):
        steps.append("sent")
        queued.extend(job_ids)
        return _Sent(list(job_ids), steps)

    def confirm(sent: _Sent) -> None:
        steps.append("confirmed")
        if refuse:
            raise redis.ResponseError("OOM command not allowed when used memory > 'maxmemory'")

    monkeypatch.setattr(queue, "send_first_attempts", send)
    monkeypatch.setattr(queue, "confirm_sent", confirm)
    return queued


def test_a_submission_is_queued_before_its_fsync_and_answered_after_both(tmp_path, monkeypatch):
    c = _client(tmp_path)
    spec = _submittable(c)
    steps: list[str] = []
    real_fsync = os.fsync
    _stand_in_broker(monkeypatch, steps)

    def fsync(fd: int) -> None:
        steps.append("fsync " + os.path.basename(os.readlink(f"/proc/self/fd/{fd}")))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    r = c.post("/v1/jobs", json=spec)
    assert r.status_code == 202, r.text
    # the worker may start while the document's fsync runs; the broker's reply is read after it
    assert steps == ["sent", "fsync job.json", "confirmed"]


def test_a_failed_fsync_withdraws_the_queued_job(tmp_path, monkeypatch):
    c = _client(tmp_path)
    spec = _submittable(c)
    steps: list[str] = []
    queued = _stand_in_broker(monkeypatch, steps)

    def failing_fsync(fd: int) -> None:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", failing_fsync)
    r = c.post("/v1/jobs", json=spec)
    assert r.status_code == 507, r.text
    assert len(queued) == 1  # the queued attempt finds no document and does nothing (worker/tasks.py)
    assert steps == ["sent", "confirmed"]  # the reply was read all the same (the connection is free)
    assert not (tmp_path / "jobs" / queued[0]).exists()
    monkeypatch.setattr(os, "fsync", lambda fd: None)
    assert c.get("/v1/jobs").json()["items"] == []


def test_a_transaction_the_broker_refuses_withdraws_the_job(tmp_path, monkeypatch):
    c = _client(tmp_path)
    spec = _submittable(c)
    steps: list[str] = []
    queued = _stand_in_broker(monkeypatch, steps, refuse=True)
    for path, body in (("/v1/jobs", spec), ("/v1/jobs/batch", {"jobs": [spec, spec]})):
        r = c.post(path, json=body)
        assert r.status_code == 503 and r.json()["type"].endswith("broker-unavailable"), r.text
        assert "ResponseError" in r.json()["detail"] and r.headers["retry-after"]
    assert len(queued) == 3 and steps == ["sent", "confirmed"] * 2
    assert not any((tmp_path / "jobs" / job_id).exists() for job_id in queued)
    assert c.get("/v1/jobs").json()["items"] == []
