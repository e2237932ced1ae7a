"""``GET /metrics`` on the live stack: a scrape parses, and the counters move with requests and jobs."""

from __future__ import annotations

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from api_tests.helpers import submit, wait_for


def scrape(api: httpx.Client) -> dict[tuple[str, tuple], float]:
    r = api.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    out = {}
    for family in text_string_to_metric_families(r.text):
        for s in family.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def value(samples: dict, name: str, **labels: str) -> float:
    return samples.get((name, tuple(sorted(labels.items()))), 0.0)


def test_metrics_move_with_requests_and_jobs(api: httpx.Client, good_record: dict):
    before = scrape(api)
    for _ in range(3):
        assert api.get("/v1/jobs/job_nope").status_code == 404
    job = wait_for(api, submit(api, good_record["id"], params={"max_order": 4})["id"])
    assert job["status"] == "succeeded"
    after = scrape(api)
    key = {"method": "GET", "route": "/v1/jobs/{job_id}", "status": "404"}
    assert (
        value(after, "sysid_http_requests_total", **key)
        == value(before, "sysid_http_requests_total", **key) + 3
    )
    posted = {"method": "POST", "route": "/v1/jobs", "status": "202"}
    assert (
        value(after, "sysid_http_requests_total", **posted)
        >= value(before, "sysid_http_requests_total", **posted) + 1
    )
    lat = {"method": "GET", "route": "/v1/jobs/{job_id}"}
    assert value(after, "sysid_http_request_duration_seconds_count", **lat) >= 3
    done = {"kind": "order_sweep", "status": "succeeded"}
    assert value(after, "sysid_jobs", **done) == value(before, "sysid_jobs", **done) + 1
    n = value(after, "sysid_job_duration_seconds_count", kind="order_sweep")
    assert n == value(before, "sysid_job_duration_seconds_count", kind="order_sweep") + 1
    assert (
        value(after, "sysid_job_duration_seconds_sum", kind="order_sweep")
        - value(before, "sysid_job_duration_seconds_sum", kind="order_sweep")
    ) == pytest.approx(job["elapsed_s"])
    assert value(after, "sysid_job_duration_seconds_bucket", kind="order_sweep", le="+Inf") == n
    assert value(after, "sysid_broker_up") == 1 and value(after, "sysid_workers") >= 1
    assert value(after, "sysid_queue_depth") >= 0
    assert (
        value(after, "sysid_stored_bytes", what="records") > 0
        and value(after, "sysid_stored_bytes", what="jobs") > 0
    )
    # no ids in labels: every route label is a template
    assert not [k for k in after if any(v.startswith(("job_", "/v1/jobs/job_")) for _, v in k[1])]
