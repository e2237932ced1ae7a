"""What a new user hit first: filters, plain-English details, channel names in failures, progress
stages, multipart names, and the README documenting every query parameter of the upload and PRBS."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
import numpy as np

from api_tests.helpers import arx_record, assert_problem, submit, upload_json, wait_for

ROOT = Path(__file__).resolve().parents[1]


def test_unknown_filter_values_are_422_alike(api: httpx.Client):
    body = assert_problem(api.get("/v1/jobs", params={"kind": "nope"}), 422, "nope", "order_sweep")
    assert body["errors"][0]["loc"] == ["query", "kind"]
    assert_problem(api.get("/v1/jobs", params={"status": "bogus"}), 422, "status")
    assert api.get("/v1/jobs", params={"kind": "order_sweep"}).status_code == 200


def test_details_in_plain_english(api: httpx.Client, good_record: dict):
    job = wait_for(api, submit(api, good_record["id"], params={"max_order": 3})["id"])
    assert_problem(api.post(f"/v1/jobs/{job['id']}/cancel"), 409, f"job {job['id']} has succeeded;")
    failed = submit(api, good_record["id"], kind="sleep", params={"seconds": 0.1, "steps": 2, "fail_at": 0.5})
    wait_for(api, failed["id"])
    assert_problem(api.get(f"/v1/jobs/{failed['id']}/result"), 409, f"job {failed['id']} has failed:")


def test_failed_job_names_the_record_channels(api: httpx.Client):
    rec = arx_record(n=500)
    rec["channels"] = {"voltage": [2.0] * 500, "speed": rec["channels"]["y"][:500]}
    rid = upload_json(api, rec)["id"]
    job = wait_for(
        api, submit(api, rid, inputs=["voltage"], outputs=["speed"], params={"max_order": 2})["id"]
    )
    assert job["status"] == "failed", job
    detail = job["error"]["detail"]
    assert "input channel 'voltage'" in detail and "u must" not in detail and "input u " not in detail


def test_multipart_upload_is_named_after_its_file(api: httpx.Client):
    csv = "time,u,y\n" + "".join(f"{k * 0.1:.1f},{np.sin(k)},{np.cos(k)}\n" for k in range(50))
    r = api.post("/v1/records", files={"file": ("bench/rig-42.csv", csv, "text/csv")})
    assert r.status_code == 201, r.text
    assert r.json()["name"] == "rig-42"
    r = api.post("/v1/records", params={"name": "given"}, files={"file": ("rig-42.csv", csv, "text/csv")})
    assert r.json()["name"] == "given"


def test_order_sweep_and_lp_check_report_named_stages(api: httpx.Client):
    # the stages of a job long enough to show them (~5 s of LPs); the order sweep's stages, quicker than
    # the 0.2 s in which a job publishes nothing, are tested in sysid/tests (its progress callback)
    rec = upload_json(api, arx_record(n=20_000, seed=9))["id"]
    for rid, kind, params in ((rec, "lp_check", {"p": 6, "q": 5}),):
        job = submit(api, rid, kind=kind, params=params)
        stages, deadline = [], time.monotonic() + 120
        while time.monotonic() < deadline:
            j = api.get(f"/v1/jobs/{job['id']}").json()
            stage = (j["progress"]["stage"], j["progress"]["fraction"])
            if not stages or stages[-1] != stage:
                stages.append(stage)
            if j["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.01)
        assert j["status"] == "succeeded", j
        names = [s for s, _ in stages]
        assert "computing" not in names[-2:], stages  # the long steps are named, not "computing"
        fractions = [f for _, f in stages]
        assert fractions == sorted(fractions) and len(set(fractions)) >= 3, stages


def test_readme_documents_the_query_parameters_of_upload_and_prbs(api: httpx.Client):
    spec = api.get("/openapi.json").json()
    readme = (ROOT / "README.md").read_text()
    for path, method in (("/v1/records", "post"), ("/v1/signals/prbs", "get")):
        for p in spec["paths"][path][method].get("parameters", []):
            if p["in"] == "query":
                assert f"{p['name']}=" in readme, (path, p["name"])
