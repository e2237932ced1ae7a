"""The job lifecycle through the real API, RQ workers and broker."""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import redis

from api_tests.helpers import arx_record, assert_problem, still_healthy, submit, upload_json, wait_for

ORDER_SWEEP_CURVES = {
    "residuals",
    "loss",
    "simulated_output",
    "residual_autocorrelation",
    "frequency_response",
    "step_response",
    "impulse_response",
}


def test_order_sweep_end_to_end(api, good_record):
    job = submit(api, good_record["id"], params={"max_order": 6, "method": "exact"})
    assert job["status"] == "queued" and job["kind"] == "order_sweep"
    defaults = {
        "min_order": 1,
        "max_order": 6,
        "delay": 1,
        "method": "exact",
        "criterion": "bic",
        "alpha": 0.01,
        "detrend": "mean",
    }
    assert job["params"].items() >= defaults.items()  # defaults filled in
    done = wait_for(api, job["id"])
    assert done["status"] == "succeeded", done
    assert done["progress"] == {"fraction": 1.0, "stage": "done"}
    assert done["started_at"] and done["finished_at"] and done["attempt"] == 1 and done["error"] is None
    res = api.get(f"/v1/jobs/{job['id']}/result").json()
    for key in ("kind", "params", "record_id", "channels", "elapsed_s", "version"):
        assert key in res
    assert res["kind"] == "order_sweep" and res["record_id"] == good_record["id"]
    assert res["channels"] == {"inputs": ["u"], "outputs": ["y"], "references": []}
    assert res["params"] == job["params"]
    assert res["selected_order"] == 2  # the simulated system is second order
    assert res["orders"] == [1, 2, 3, 4, 5, 6]
    curves = api.get(f"/v1/jobs/{job['id']}/curves").json()["curves"]
    assert {c["name"] for c in curves} == ORDER_SWEEP_CURVES
    loss = api.get(f"/v1/jobs/{job['id']}/curves/loss").json()
    assert loss["x"] == [1, 2, 3, 4, 5, 6] and set(loss["series"]) == {"loss", "aic", "fpe", "bic"}
    assert loss["series"]["loss"] == res["loss"]
    fr = api.get(f"/v1/jobs/{job['id']}/curves/frequency_response").json()
    assert fr["x_label"] == "frequency_hz" and fr["units"]["model_magnitude_db"] == "dB"
    assert set(fr["series"]) == {
        "model_magnitude_db",
        "model_phase_deg",
        "empirical_magnitude_db",
        "empirical_phase_deg",
        "model_magnitude_db_upper",
        "model_magnitude_db_lower",
        "model_phase_deg_upper",
        "model_phase_deg_lower",
    }
    # DC gain of the true system: (1 + 0.5) / (1 - 1.5 + 0.7) = 7.5 -> 17.5 dB at the lowest frequency
    assert abs(fr["series"]["model_magnitude_db"][0] - 20 * np.log10(7.5)) < 0.5
    acf = api.get(f"/v1/jobs/{job['id']}/curves/residual_autocorrelation").json()
    assert set(acf["series"]) == {"acf", "upper", "lower"}
    assert acf["series"]["upper"][0] == -acf["series"]["lower"][0] > 0
    sim = api.get(f"/v1/jobs/{job['id']}/curves/simulated_output").json()
    assert set(sim["series"]) == {"measured", "simulated"}
    csv = api.get(f"/v1/jobs/{job['id']}/curves/residuals", params={"format": "csv"})
    assert csv.headers["content-type"].startswith("text/csv")
    assert csv.text.splitlines()[0] == "time,residual"
    resid = api.get(f"/v1/jobs/{job['id']}/curves/residuals").json()
    np.testing.assert_allclose(
        np.loadtxt(io.StringIO(csv.text), delimiter=",", skiprows=1)[:, 1], resid["series"]["residual"]
    )
    assert np.std(resid["series"]["residual"]) < 0.03  # noise std 0.02
    assert_problem(api.get(f"/v1/jobs/{job['id']}/curves/nope"), 404, "nope")


def test_progress_result_409_and_artifacts(api, good_record):
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 2.0, "steps": 10})
    assert_problem(api.get(f"/v1/jobs/{job['id']}/result"), 409, "poll")
    seen = set()
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        j = api.get(f"/v1/jobs/{job['id']}").json()
        if j["status"] == "running":
            seen.add((j["progress"]["fraction"], j["progress"]["stage"]))
        if j["status"] == "succeeded":
            break
        time.sleep(0.1)
    fractions = sorted(f for f, _ in seen)
    assert any(0 < f < 1 for f in fractions), seen
    assert any(stage.startswith("step ") for _, stage in seen), seen
    arts = api.get(f"/v1/jobs/{job['id']}/artifacts").json()["artifacts"]
    assert [a["name"] for a in arts] == ["output.npz"]
    r = api.get(f"/v1/jobs/{job['id']}/artifacts/output.npz")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    y = np.load(io.BytesIO(r.content))["y"]
    np.testing.assert_array_equal(y, arx_record()["channels"]["y"])
    assert_problem(api.get(f"/v1/jobs/{job['id']}/artifacts/missing.npz"), 404)


def test_idempotency_key(api, good_record):
    key = f"retry-{time.time_ns()}"
    a = submit(api, good_record["id"], params={"max_order": 3}, headers={"Idempotency-Key": key})
    b = submit(api, good_record["id"], params={"max_order": 3}, headers={"Idempotency-Key": key})
    assert a["id"] == b["id"]
    jobs = api.get("/v1/jobs", params={"record_id": good_record["id"], "page_size": 200}).json()["items"]
    assert sum(j["id"] == a["id"] for j in jobs) == 1
    r = api.post(
        "/v1/jobs",
        headers={"Idempotency-Key": key},
        json={
            "kind": "order_sweep",
            "record_id": good_record["id"],
            "inputs": ["u"],
            "outputs": ["y"],
            "params": {"max_order": 4},
        },
    )
    assert_problem(r, 422, "Idempotency-Key")
    assert wait_for(api, a["id"])["status"] == "succeeded"
    c = submit(api, good_record["id"], params={"max_order": 3}, headers={"Idempotency-Key": key})
    assert c["id"] == a["id"] and c["status"] == "succeeded"


def test_batch_submission_all_or_nothing(api, good_record):
    spec = {"kind": "order_sweep", "record_id": good_record["id"], "inputs": ["u"], "outputs": ["y"]}
    r = api.post("/v1/jobs/batch", json={"jobs": [spec | {"params": {"max_order": k}} for k in (2, 3, 4)]})
    assert r.status_code == 202, r.text
    jobs = r.json()["jobs"]
    assert len(jobs) == 3
    for j in jobs:
        assert wait_for(api, j["id"])["status"] == "succeeded"
    n_before = len(api.get("/v1/jobs", params={"page_size": 200}).json()["items"])
    r = api.post("/v1/jobs/batch", json={"jobs": [spec, spec | {"outputs": ["nope"]}]})
    p = assert_problem(r, 422, "nope")
    assert p["errors"][0]["loc"][:3] == ["body", "jobs", 1]
    assert len(api.get("/v1/jobs", params={"page_size": 200}).json()["items"]) == n_before


def test_list_filters_and_pagination(api, good_record):
    rec = upload_json(api, arx_record(n=400, seed=9))
    ids = [submit(api, rec["id"], params={"max_order": 2})["id"] for _ in range(3)]
    failed = submit(api, rec["id"], kind="sleep", params={"seconds": 0.1, "steps": 2, "fail_at": 0.5})
    for j in [*ids, failed["id"]]:
        wait_for(api, j)
    items = api.get("/v1/jobs", params={"record_id": rec["id"]}).json()["items"]
    assert {j["id"] for j in items} == {*ids, failed["id"]}
    ok = api.get(
        "/v1/jobs", params={"record_id": rec["id"], "status": "succeeded", "kind": "order_sweep"}
    ).json()
    assert {j["id"] for j in ok["items"]} == set(ids)
    assert [
        j["id"]
        for j in api.get("/v1/jobs", params={"record_id": rec["id"], "status": "failed"}).json()["items"]
    ] == [failed["id"]]
    seen, token = [], None
    while True:
        page = api.get(
            "/v1/jobs",
            params={"record_id": rec["id"], "page_size": 1} | ({"page_token": token} if token else {}),
        ).json()
        seen += [j["id"] for j in page["items"]]
        token = page.get("next_page_token")
        if not token:
            break
    assert sorted(seen) == sorted([*ids, failed["id"]])
    # a token from one filter is refused by another
    first = api.get("/v1/jobs", params={"record_id": rec["id"], "page_size": 1}).json()["next_page_token"]
    assert_problem(api.get("/v1/jobs", params={"status": "failed", "page_token": first}), 400)
    assert_problem(api.get("/v1/jobs", params={"status": "bogus"}), 422, "status")


def test_failure_inside_worker_is_a_failed_job_and_the_worker_lives_on(api, good_record):
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 0.2, "steps": 4, "fail_at": 0.5})
    done = wait_for(api, job["id"])
    assert done["status"] == "failed"
    err = done["error"]
    assert err["title"] == "Job failed" and "singular" in err["detail"] and err["type"].endswith("job-failed")
    assert_problem(api.get(f"/v1/jobs/{job['id']}/result"), 409, "singular")
    still_healthy(api, good_record["id"])
    # a numerical failure of the library itself: a constant input cannot be identified
    rec = upload_json(api, {"dt": 1.0, "channels": {"u": [1.0] * 200, "y": list(np.sin(np.arange(200.0)))}})
    bad = wait_for(api, submit(api, rec["id"], params={"max_order": 3})["id"])
    assert bad["status"] == "failed" and "constant" in bad["error"]["detail"]
    still_healthy(api, good_record["id"])


REFUSED = {
    "unknown kind": ({"kind": "magic"}, ["unknown job kind", "order_sweep"]),
    "unknown record": ({"record_id": "rec_doesnotexist"}, ["rec_doesnotexist"]),
    "unknown input channel": ({"inputs": ["volts"]}, ["'volts'", "not in record"]),
    "unknown output channel": ({"outputs": ["speed"]}, ["'speed'"]),
    "output also an input": ({"outputs": ["y", "u"]}, ["listed as outputs and as inputs"]),
    "no input": ({"inputs": []}, ["at least 1 inputs"]),
    "unknown param": ({"params": {"max_order": 3, "order": 2}}, ["order", "extra"]),
    "bad param type": ({"params": {"max_order": "ten"}}, ["max_order"]),
    "boolean or whole float for an integer param": (
        {"params": {"max_order": True, "min_order": 1.0}},
        ["max_order", "min_order", "valid integer"],
    ),
    "numeric string for a number param": ({"params": {"alpha": "0.05"}}, ["alpha", "valid number"]),
    "min above max": ({"params": {"min_order": 5, "max_order": 3}}, ["must not exceed"]),
    "bad method": ({"params": {"method": "magic"}}, ["method"]),
    "order too large for the record": ({"params": {"max_order": 90}}, ["needs at least", "samples"]),
    "order above the service limit": ({"params": {"max_order": 500}}, ["max_order", "100"]),
    "extra top-level field": ({"priority": 1}, ["priority"]),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_refused_at_submission(api, good_record, case):
    short = getattr(test_refused_at_submission, "short", None)
    if short is None:
        short = test_refused_at_submission.short = upload_json(api, arx_record(n=300, seed=4))
    change, words = REFUSED[case]
    spec = {"kind": "order_sweep", "record_id": short["id"], "inputs": ["u"], "outputs": ["y"], "params": {}}
    spec.update(change)
    n_before = len(api.get("/v1/jobs", params={"page_size": 200}).json()["items"])
    p = assert_problem(api.post("/v1/jobs", json=spec), 422, *words)
    assert p["errors"]
    assert len(api.get("/v1/jobs", params={"page_size": 200}).json()["items"]) == n_before
    still_healthy(api, good_record["id"])


def test_malformed_job_bodies(api, good_record):
    assert_problem(
        api.post("/v1/jobs", content=b"{not json", headers={"content-type": "application/json"}), 422
    )
    assert_problem(api.post("/v1/jobs", json=[1, 2]), 422)
    assert_problem(api.get("/v1/jobs/job_unknown"), 404, "job_unknown")
    assert_problem(api.post("/v1/jobs/job_unknown/cancel"), 404)
    assert_problem(api.get("/v1/nothing-here"), 404)
    assert_problem(api.put("/v1/jobs"), 405)
    still_healthy(api, good_record["id"])


def _wait_running(api, job_id: str, timeout: float = 30) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        j = api.get(f"/v1/jobs/{job_id}").json()
        if j["status"] == "running" and j["progress"]["fraction"] > 0:
            return j
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not start: {j}")


def _runner(stack, job_id: str) -> dict:
    return json.loads(Path(stack.data_dir, "jobs", job_id, "job.json").read_text())["runner"]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except FileNotFoundError:
        return False


def _still_running(stack, job_id: str, runner: dict) -> bool:
    """Whether the job's attempt still runs: its executor process is alive and its RQ worker is on it.

    A cancel ends the attempt in one of two ways, whichever comes first: RQ's stop command kills the
    executor process, or the executor sees the canceled document at the job's next progress step and
    stops the attempt itself (the executor then stays for the next job).
    """
    if not _alive(runner["pid"]):
        return False
    with redis.Redis.from_url(stack.redis_url) as broker:
        current = broker.hget(f"rq:worker:{runner['rq_worker']}", "current_job")
    return current is not None and current.decode().startswith(job_id + "-a")


def _wait_stopped(stack, job_id: str, runner: dict, within: float) -> float:
    """Seconds until the job's attempt stopped running; fails after ``within`` seconds."""
    t0 = time.monotonic()
    while _still_running(stack, job_id, runner):
        assert time.monotonic() - t0 < within, f"job {job_id} still runs {within} s after its cancel"
        time.sleep(0.02)
    return time.monotonic() - t0


def test_cancel_running_and_queued(api, stack, good_record):
    a = submit(api, good_record["id"], kind="sleep", params={"seconds": 60, "steps": 600})
    b = submit(api, good_record["id"], kind="sleep", params={"seconds": 60, "steps": 600})
    _wait_running(api, a["id"])
    _wait_running(api, b["id"])
    queued = submit(api, good_record["id"], kind="sleep", params={"seconds": 60, "steps": 600})
    time.sleep(0.3)
    assert api.get(f"/v1/jobs/{queued['id']}").json()["status"] == "queued"  # both workers are busy
    r = api.post(f"/v1/jobs/{queued['id']}/cancel")
    assert r.status_code == 202 and r.json()["status"] == "canceled"
    runner = _runner(stack, a["id"])
    assert _still_running(stack, a["id"], runner)
    r = api.post(f"/v1/jobs/{a['id']}/cancel")
    assert r.status_code == 202, r.text
    assert r.json()["status"] == "canceled"
    assert r.json()["progress"]["fraction"] > 0  # the progress it had reached (kept in the broker)
    _wait_stopped(stack, a["id"], runner, within=10)  # at once: killed, or stopped at its next step
    assert api.post(f"/v1/jobs/{b['id']}/cancel").status_code == 202
    assert_problem(api.post(f"/v1/jobs/{a['id']}/cancel"), 409, "canceled")  # already terminal
    # the workers take the next jobs; the canceled ones stay canceled
    still_healthy(api, good_record["id"])
    for j in (a, b, queued):
        assert api.get(f"/v1/jobs/{j['id']}").json()["status"] == "canceled"
    assert_problem(api.get(f"/v1/jobs/{a['id']}/result"), 409, "canceled")


def test_cancel_kills_a_job_that_cannot_notice_it(api, stack, good_record):
    """A job inside one long call (here a 60 s sleep without progress steps) never sees its cancel:
    RQ's stop command kills its executor process, and the worker forks a new one for the next job."""
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 60, "steps": 1})
    wait_for(api, job["id"], "running", timeout=30)
    runner = _runner(stack, job["id"])
    time.sleep(1.0)  # past the check before the computation: the job is inside its one call
    assert _still_running(stack, job["id"], runner)
    assert api.post(f"/v1/jobs/{job['id']}/cancel").status_code == 202
    _wait_stopped(stack, job["id"], runner, within=10)
    deadline = time.monotonic() + 10
    while _alive(runner["pid"]):  # the stop command killed it (no step ever checked the document)
        assert time.monotonic() < deadline, "the executor of the canceled job is still alive"
        time.sleep(0.05)
    still_healthy(api, good_record["id"])
    assert api.get(f"/v1/jobs/{job['id']}").json()["status"] == "canceled"


def test_curve_thinning_keeps_bucket_extremes(api, good_record):
    n = 10_000
    rng = np.random.default_rng(8)
    y = np.cumsum(rng.standard_normal(n))
    y[1234] += 500.0  # a narrow spike that plain decimation would miss
    y[7777] -= 500.0
    rec = upload_json(api, {"dt": 0.001, "channels": {"y": y.tolist()}})
    job = wait_for(
        api, submit(api, rec["id"], kind="sleep", inputs=[], params={"seconds": 0, "steps": 1})["id"]
    )
    assert job["status"] == "succeeded"
    full = api.get(f"/v1/jobs/{job['id']}/curves/output").json()
    assert full["n_points"] == n
    thin = api.get(f"/v1/jobs/{job['id']}/curves/output", params={"max_points": 200}).json()
    assert thin["n_points"] == 200 and thin["n_points_total"] == n
    assert thin["x"][0] == full["x"][0] and thin["x"][-1] == full["x"][-1]  # the end points stay
    ty = np.array(thin["series"]["y"])
    assert ty.max() == y.max() and ty.min() == y.min()
    tx = np.array(thin["x"])
    assert np.all(np.diff(tx) > 0)
    # every bucket's min and max survive (99 buckets: the end points take two of the 200)
    edges = np.linspace(0, n, 100).round().astype(int)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        seg = y[lo:hi]
        assert seg.max() in ty and seg.min() in ty
    csv = api.get(f"/v1/jobs/{job['id']}/curves/output", params={"max_points": 200, "format": "csv"})
    assert len(csv.text.strip().splitlines()) == thin["n_points"] + 1
    assert_problem(
        api.get(f"/v1/jobs/{job['id']}/curves/output", params={"max_points": 1}), 422, "max_points"
    )


def test_delete_job(api, good_record):
    job = wait_for(api, submit(api, good_record["id"], params={"max_order": 2})["id"])
    assert api.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert_problem(api.get(f"/v1/jobs/{job['id']}"), 404)
    assert_problem(api.get(f"/v1/jobs/{job['id']}/result"), 404)


def test_kinds_listing(api):
    kinds = {k["name"]: k for k in api.get("/v1/kinds").json()}
    assert "order_sweep" in kinds
    props = kinds["order_sweep"]["params_schema"]["properties"]
    assert {"min_order", "max_order", "delay", "method", "criterion", "alpha", "detrend"} <= set(props)


DAISY = Path(__file__).resolve().parents[2] / "shared" / "data" / "daisy" / "flutter.dat"


@pytest.mark.skipif(not DAISY.exists(), reason="DaISy flutter record not present")
def test_daisy_flutter_record(api):
    data = np.loadtxt(DAISY)
    body = "u,y\n" + "\n".join(f"{float(a)!r},{float(b)!r}" for a, b in data)
    r = api.post(
        "/v1/records",
        params={"dt": 1.0, "name": "daisy-flutter"},
        content=body,
        headers={"content-type": "text/csv"},
    )
    assert r.status_code == 201, r.text
    assert r.json()["n_samples"] == 1024
    job = wait_for(api, submit(api, r.json()["id"], params={"max_order": 12})["id"])
    assert job["status"] == "succeeded", job
    res = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert 1 <= res["selected_order"] <= 12
    # levinson's losses are its parameters scored on the data: non-increasing up to small rises (< 1 %)
    loss = np.asarray(res["loss"])
    assert loss.size == 12 and np.all(loss[1:] <= 1.01 * loss[:-1])
    assert {c["name"] for c in api.get(f"/v1/jobs/{job['id']}/curves").json()["curves"]} == ORDER_SWEEP_CURVES


def test_wait_answers_when_the_job_ends_or_the_time_is_up(api, stack, good_record):
    from concurrent.futures import ThreadPoolExecutor

    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 1.0, "steps": 5})
    t = time.monotonic()
    r = api.get(f"/v1/jobs/{job['id']}", params={"wait": 30})
    assert r.status_code == 200 and r.json()["status"] == "succeeded", r.text
    assert time.monotonic() - t < 15  # answered when the job ended, not when the 30 s were up
    slow = submit(api, good_record["id"], kind="sleep", params={"seconds": 30, "steps": 300})
    t = time.monotonic()
    r = api.get(f"/v1/jobs/{slow['id']}", params={"wait": 0.5})
    assert r.json()["status"] in ("queued", "running") and 0.4 < time.monotonic() - t < 10
    # a cancel wakes a waiter at once
    with stack.client() as other, ThreadPoolExecutor(1) as pool:
        t = time.monotonic()
        waiting = pool.submit(lambda: other.get(f"/v1/jobs/{slow['id']}", params={"wait": 30}))
        time.sleep(0.5)
        assert api.post(f"/v1/jobs/{slow['id']}/cancel").status_code == 202
        r = waiting.result(timeout=30)
        assert r.json()["status"] == "canceled" and time.monotonic() - t < 10
    done = api.get(f"/v1/jobs/{job['id']}", params={"wait": 5}).json()  # terminal: answered at once
    assert done["status"] == "succeeded"
    assert_problem(api.get(f"/v1/jobs/{job['id']}", params={"wait": -1}), 422, "wait")
    assert_problem(api.get(f"/v1/jobs/{job['id']}", params={"wait": 61}), 422, "wait")
    assert_problem(api.get("/v1/jobs/job_nothere", params={"wait": 1}), 404)


def test_a_submission_can_wait_for_its_job(api, good_record):
    """``POST /v1/jobs?wait=S``: submit and wait in one request (answered when the job ends or S passed)."""
    spec = {"kind": "order_sweep", "record_id": good_record["id"], "inputs": ["u"], "outputs": ["y"],
            "params": {"max_order": 4}}
    r = api.post("/v1/jobs", params={"wait": 30}, json=spec)
    assert r.status_code == 202 and r.headers["location"] == f"/v1/jobs/{r.json()['id']}", r.text
    done = r.json()
    assert done["status"] == "succeeded" and done["links"]["result"] == f"/v1/jobs/{done['id']}/result"
    assert api.get(f"/v1/jobs/{done['id']}").json()["status"] == "succeeded"
    sleep = {"kind": "sleep", "record_id": good_record["id"], "inputs": ["u"], "outputs": ["y"],
             "params": {"seconds": 30, "steps": 300}}
    t = time.monotonic()
    r = api.post("/v1/jobs", params={"wait": 0.5}, json=sleep)
    assert r.status_code == 202 and r.json()["status"] in ("queued", "running"), r.text
    assert 0.4 < time.monotonic() - t < 10  # the time was up: the job as it is then
    assert api.post(f"/v1/jobs/{r.json()['id']}/cancel").status_code == 202
    assert_problem(api.post("/v1/jobs", params={"wait": 61}, json=spec), 422, "wait")


def test_the_worker_runs_only_the_service_task(api, stack, good_record, tmp_path):
    """A job put on the queue directly through RQ naming another callable is refused; nothing runs."""
    import redis
    from rq import Queue
    from rq.job import Job
    from rq.serializers import JSONSerializer

    marker = tmp_path / "pwned"
    conn = redis.Redis.from_url(stack.redis_url)
    rq_queue = Queue("sysid", connection=conn, serializer=JSONSerializer)
    evil = rq_queue.enqueue("os.system", f"touch {marker}")
    wrong_args = rq_queue.enqueue("worker.tasks.run_job", "job_x", "1; rm -rf /")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        jobs = [Job.fetch(j.id, connection=conn, serializer=JSONSerializer) for j in (evil, wrong_args)]
        if all(j.get_status().value == "failed" for j in jobs):
            break
        time.sleep(0.1)
    for j in (evil, wrong_args):
        job = Job.fetch(j.id, connection=conn, serializer=JSONSerializer)
        assert job.get_status().value == "failed"
        assert "refused by the sysid worker" in job.latest_result().exc_string
    time.sleep(0.5)
    assert not marker.exists()
    log = (stack.data_dir / "workers.log").read_text()
    assert f"refused RQ job {evil.id}" in log and "os.system" in log
    still_healthy(api, good_record["id"])


def test_a_failed_job_shows_an_error_id_not_a_traceback(api, stack, good_record):
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 0.1, "steps": 2, "fail_at": 0.5})
    done = wait_for(api, job["id"])
    assert done["progress"]["stage"] == "failed" and 0.05 < done["progress"]["fraction"] < 0.8
    err = done["error"]
    assert err["error_id"] and "traceback" not in err and "Traceback" not in json.dumps(err)
    assert "/" not in err["detail"]  # no install paths
    deadline = time.monotonic() + 10
    while err["error_id"] not in (log := (stack.data_dir / "workers.log").read_text()):
        assert time.monotonic() < deadline, "the error_id is not in the worker log"
        time.sleep(0.1)
    after = log[log.index(err["error_id"]) :]
    assert "Traceback" in after and "LinAlgError" in after


def test_rq_records_each_attempt_as_its_own_workers_do(api, stack, good_record):
    """The worker sends RQ's start of a job without waiting for the reply (worker/main.py); RQ's own
    view of every attempt is still complete: finished with a successful result, out of the started
    registry, and the workers idle again."""
    from rq import Queue, Worker
    from rq.job import Job
    from rq.serializers import JSONSerializer

    from service.queue import rq_id

    jobs = [submit(api, good_record["id"], params={"max_order": 3}) for _ in range(4)]
    for job in jobs:
        assert wait_for(api, job["id"])["status"] == "succeeded"
    conn = redis.Redis.from_url(stack.redis_url)
    rq_queue = Queue("sysid", connection=conn, serializer=JSONSerializer)
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:  # RQ's bookkeeping follows the job document's outcome
        rq_jobs = [Job.fetch(rq_id(j["id"], 1), connection=conn, serializer=JSONSerializer) for j in jobs]
        if all(j.get_status(refresh=True).value == "finished" for j in rq_jobs):
            break
        time.sleep(0.05)
    for rq_job in rq_jobs:
        assert rq_job.get_status().value == "finished"
        assert rq_job.latest_result().type.name == "SUCCESSFUL"
        assert rq_job.started_at is not None and rq_job.ended_at is not None
        assert rq_job.id not in rq_queue.started_job_registry.get_job_ids()
        assert rq_job.id in rq_queue.finished_job_registry.get_job_ids()
    while time.monotonic() < deadline and any(w.get_state() != "idle" for w in Worker.all(connection=conn)):
        time.sleep(0.05)
    assert {w.get_state() for w in Worker.all(connection=conn)} == {"idle"}
