"""The Python client (``sysid_client``) and the ``sysid`` CLI against the live stack."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from api_tests.helpers import arx_record, upload_json, wait_for
from api_tests.stack import Stack
from sysid_client import ApiError, Client


@pytest.fixture(scope="module")
def client(stack: Stack):
    with Client(stack.url, retries=3, backoff=0.05) as c:
        yield c


def sysid(stack: Stack, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run the ``sysid`` command line against the stack."""
    env = {**os.environ, "SYSID_URL": stack.url}
    env.pop("SYSID_API_KEY", None)
    return subprocess.run(
        [sys.executable, "-m", "sysid_client.cli", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def write_csv(path: Path, seed: int = 0) -> Path:
    rec = arx_record(n=1500, seed=seed)
    rows = ["time,u,y"] + [
        f"{k * rec['dt']:.2f},{u!r},{y!r}"
        for k, (u, y) in enumerate(zip(rec["channels"]["u"], rec["channels"]["y"], strict=True))
    ]
    path.write_text("\n".join(rows) + "\n")
    return path


def test_client_upload_submit_wait_result_curves_delete(client: Client):
    rec = client.upload(arx_record()["channels"], dt=0.01, name="arrays")
    assert rec["n_samples"] == 2000 and rec["name"] == "arrays"
    job = client.submit("order_sweep", rec["id"], ["u"], ["y"], params={"max_order": 6})
    assert client.wait(job["id"], timeout=60)["status"] == "succeeded"
    # a job long enough to be seen running (a short one may have ended before the submission's answer)
    slow = client.submit("sleep", rec["id"], ["u"], ["y"], params={"seconds": 1.0, "steps": 5})
    seen = []
    done = client.wait(slow["id"], timeout=60, progress=lambda j: seen.append(j["progress"]["fraction"]))
    assert done["status"] == "succeeded", done
    assert seen[-1] == 1.0 and seen == sorted(seen) and len(seen) >= 2
    result = client.result(job["id"])
    assert result["selected_order"] == 2
    names = {c["name"] for c in client.curves(job["id"])}
    assert {"residuals", "loss"} <= names
    res = client.curve(job["id"], "residuals")
    assert isinstance(res.x, np.ndarray) and res.x.dtype == np.float64
    assert len(res.x) == res.n_points_total and all(len(v) == len(res.x) for v in res.series.values())
    thin = client.curve(job["id"], "residuals", max_points=100)
    assert len(thin.x) == 100 and thin.x[0] == res.x[0] and thin.x[-1] == res.x[-1]
    for a in client.artifacts(job["id"]):
        assert len(client.artifact(job["id"], a["name"])) == a["size"]
    assert any(j["id"] == job["id"] for j in client.jobs(record_id=rec["id"]))
    waited = client.submit("order_sweep", rec["id"], ["u"], ["y"], params={"max_order": 6}, wait=30)
    assert waited["status"] == "succeeded" and client.result(waited["id"])["selected_order"] == 2
    client.delete_job(job["id"])
    with pytest.raises(ApiError) as err:
        client.job(job["id"])
    assert err.value.status == 404 and err.value.title == "Job not found" and job["id"] in err.value.detail
    client.delete_record(rec["id"])


def test_client_uploads_a_file_by_its_stem_and_a_dataframe_like(client: Client, tmp_path: Path):
    rec = client.upload(write_csv(tmp_path / "bench-rig-7.csv"))
    assert rec["name"] == "bench-rig-7" and rec["n_samples"] == 1500 and rec["dt"] == pytest.approx(0.01)

    class Frame:  # what the client needs of a pandas.DataFrame
        def __init__(self, cols: dict[str, np.ndarray]) -> None:
            self.cols = cols
            self.columns = list(cols)

        def __getitem__(self, key: str) -> np.ndarray:
            return self.cols[key]

    t = 0.5 + 0.02 * np.arange(300)
    frame = Frame({"t": t, "u": np.sin(t), "y": np.cos(t)})
    rec2 = client.upload(frame, time_column="t", name="frame")
    assert rec2["dt"] == pytest.approx(0.02) and rec2["t0"] == pytest.approx(0.5)
    assert [c["name"] for c in rec2["channels"]] == ["u", "y"]


def test_client_raises_one_error_type_with_the_problem_fields(client: Client, good_record: dict):
    with pytest.raises(ApiError) as err:
        client.submit("order_sweep", good_record["id"], ["nope"], ["y"])
    e = err.value
    assert e.status == 422 and e.title == "Invalid job" and "nope" in e.detail
    assert e.errors and e.errors[0]["loc"][-2:] == ["inputs", 0]
    with pytest.raises(ApiError) as err:
        Client("http://127.0.0.1:9", retries=1, backoff=0.01).kinds()
    assert err.value.status is None and err.value.title == "Service unreachable"


class LoseFirstAnswer(httpx.BaseTransport):
    """Forwards every request to the live server, but drops the answer to the first job submission
    (the job is created, the client sees a read timeout), as a flaky network would."""

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.keys: list[str | None] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        response = self.inner.handle_request(request)
        if request.method == "POST" and request.url.path == "/v1/jobs":
            self.keys.append(request.headers.get("idempotency-key"))
            if len(self.keys) == 1:
                response.read()
                raise httpx.ReadTimeout("answer lost", request=request)
        return response


def test_client_retry_reuses_the_idempotency_key(stack: Stack, api: httpx.Client):
    rid = upload_json(api, arx_record(n=500, seed=11))["id"]
    transport = LoseFirstAnswer()
    with Client(stack.url, retries=3, backoff=0.01, transport=transport) as c:
        job = c.submit("order_sweep", rid, ["u"], ["y"], params={"max_order": 3})
    assert len(transport.keys) == 2 and transport.keys[0] == transport.keys[1] and transport.keys[0]
    jobs = api.get("/v1/jobs", params={"record_id": rid}).json()["items"]
    assert [j["id"] for j in jobs] == [job["id"]]  # one job, not two


def test_cli_upload_run_wait_result_curves(stack: Stack, tmp_path: Path):
    up = sysid(stack, "--json", "upload", str(write_csv(tmp_path / "rig.csv", seed=3)))
    assert up.returncode == 0, up.stderr
    rid = json.loads(up.stdout)["id"]
    run = sysid(
        stack,
        "--json",
        "run",
        "order_sweep",
        "--record",
        rid,
        "-u",
        "u",
        "-y",
        "y",
        "--param",
        "max_order=6",
        "--param",
        "criterion=bic",
        "--wait",
    )
    assert run.returncode == 0, run.stderr
    job = json.loads(run.stdout)
    assert job["status"] == "succeeded" and job["params"]["max_order"] == 6
    assert "100.0% succeeded: done" in run.stderr  # the progress bar's last line
    result = sysid(stack, "result", job["id"])
    assert result.returncode == 0 and json.loads(result.stdout)["selected_order"] == 2
    csv = sysid(stack, "curves", job["id"], "residuals", "--format", "csv", "--max-points", "50")
    assert csv.returncode == 0, csv.stderr
    lines = csv.stdout.splitlines()
    assert lines[0].startswith("time") and len(lines) == 51
    listing = sysid(stack, "curves", job["id"])
    assert "residuals" in listing.stdout and listing.returncode == 0


def test_cli_exit_codes(stack: Stack, good_record: dict):
    bad = sysid(stack, "run", "order_sweep", "--record", good_record["id"], "-u", "nope", "-y", "y")
    assert bad.returncode == 3 and "nope" in bad.stderr
    failed = sysid(
        stack,
        "run",
        "sleep",
        "--record",
        good_record["id"],
        "-y",
        "y",
        "-p",
        "seconds=0.2",
        "-p",
        "fail_at=0.5",
        "--wait",
        "-q",
    )
    assert failed.returncode == 1 and "failed" in failed.stdout
    slow = sysid(
        stack,
        "run",
        "sleep",
        "--record",
        good_record["id"],
        "-y",
        "y",
        "-p",
        "seconds=30",
        "--wait",
        "--timeout",
        "1",
        "-q",
    )
    assert slow.returncode == 5, slow.stderr
    sysid(stack, "cancel", slow.stdout.split()[0])
    down = subprocess.run(
        [sys.executable, "-m", "sysid_client.cli", "--url", "http://127.0.0.1:9", "--retries", "0", "kinds"],
        capture_output=True,
        text=True,
    )
    assert down.returncode == 4 and "unreachable" in down.stderr
    usage = sysid(stack, "run", "order_sweep")
    assert usage.returncode == 2


def test_cli_batch_manifest_is_idempotent(stack: Stack, tmp_path: Path):
    write_csv(tmp_path / "a.csv", seed=5)
    manifest = tmp_path / "runs.yaml"
    manifest.write_text(
        "records:\n"
        "  - {name: rig-a, file: a.csv}\n"
        "jobs:\n"
        "  - {kind: order_sweep, record: rig-a, inputs: [u], outputs: [y], params: {max_order: 5}}\n"
        "  - {kind: lp_check, record: rig-a, inputs: [u], outputs: [y],"
        " params: {p: 3, q: 2, domain: discrete}}\n"
    )
    first = sysid(stack, "--json", "batch", str(manifest), "--wait", "-q")
    assert first.returncode == 0, first.stderr + first.stdout
    a = json.loads(first.stdout)
    assert [r["reused"] for r in a["records"]] == [False]
    assert [j["status"] for j in a["jobs"]] == ["succeeded", "succeeded"]
    again = sysid(stack, "--json", "batch", str(manifest))
    b = json.loads(again.stdout)
    assert again.returncode == 0 and [r["reused"] for r in b["records"]] == [True]
    assert [j["id"] for j in b["jobs"]] == [j["id"] for j in a["jobs"]]
    assert b["records"][0]["id"] == a["records"][0]["id"]


def test_cli_wait_survives_a_worker_kill(stack: Stack, good_record: dict, api: httpx.Client):
    env = {**os.environ, "SYSID_URL": stack.url}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sysid_client.cli",
            "--json",
            "run",
            "sleep",
            "--record",
            good_record["id"],
            "-y",
            "y",
            "-p",
            "seconds=4",
            "-p",
            "steps=40",
            "--wait",
        ],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            jobs = api.get("/v1/jobs", params={"kind": "sleep", "status": "running"}).json()["items"]
            live = [api.get(f"/v1/jobs/{j['id']}").json() for j in jobs]  # with the live progress
            doc = next((j for j in live if j["progress"]["fraction"] > 0.1), None)
            if doc:
                break
            assert time.monotonic() < deadline, "the job never ran"
            time.sleep(0.05)
        runner = json.loads((stack.data_dir / "jobs" / doc["id"] / "job.json").read_text())["runner"]
        os.kill(runner["worker_pid"], signal.SIGKILL)
        os.kill(runner["pid"], signal.SIGKILL)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    job = json.loads(out)
    assert job["id"] == doc["id"] and job["status"] == "succeeded" and job["attempt"] == 2
    assert "(attempt 2)" in err  # the bar showed the re-run
    wait_for(api, job["id"])
