"""``make run``'s supervision (service/run.py): kill -9 each child in turn; the stack serves again within
10 s, with every record and job it had, and a job submitted before the kill still runs to the end."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from api_tests.helpers import arx_record, submit, upload_json, wait_for
from api_tests.stack import pick_broker_binary
from service.run import ROOT, child_env, free_port, stop

RECOVERY_S = 10.0


def _children(pid: int) -> dict[str, int]:
    """The supervised children of ``service.run`` (pid ``pid``): broker, api, workers -> pid."""
    out = subprocess.run(["pgrep", "-a", "-P", str(pid)], capture_output=True, text=True).stdout
    found = {}
    for line in out.splitlines():
        cpid, _, cmd = line.partition(" ")
        if "uvicorn" in cmd:
            found["api"] = int(cpid)
        elif "-m worker" in cmd:
            found["workers"] = int(cpid)
        elif "server" in cmd:
            found["broker"] = int(cpid)
    return found


@pytest.fixture(scope="module")
def run_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[subprocess.Popen, str, Path]]:
    data = tmp_path_factory.mktemp("sysid-run") / "data"
    port = free_port()
    bin_dir = str(Path(pick_broker_binary()).parent)
    env = child_env({
        "SYSID_DATA_DIR": str(data), "SYSID_PORT": str(port), "SYSID_BROKER_PORT": str(free_port()),
        "SYSID_WORKERS": "1", "SYSID_TEST_KINDS": "1", "SYSID_WORKER_WARMUP": "0",
        "SYSID_REAPER_INTERVAL_S": "1", "SYSID_STALE_AFTER_S": "5", "SYSID_WORKER_TTL_S": "15",
        "PATH": bin_dir + os.pathsep + os.environ.get("PATH", ""),
    })
    env.pop("REDIS_URL", None)
    log = open(data.parent / "run.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen([sys.executable, "-m", "service.run"], env=env, cwd=ROOT, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_ready(url, 120)
        yield proc, url, data
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C stops everything
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            stop(proc)
        log.close()


def _wait_ready(url: str, timeout: float) -> float:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            if httpx.get(url + "/readyz", timeout=1).status_code == 200:
                return time.monotonic() - t0
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise TimeoutError(f"{url} not ready after {timeout} s")


def _restarted(pid: int, victim: str, old_pid: int, timeout: float) -> None:
    """Wait until ``victim`` runs again under a new pid (the API can be ready before a worker is)."""
    deadline = time.monotonic() + max(timeout, 0.0)
    while True:
        after = _children(pid)
        if after.get(victim, old_pid) != old_pid:
            return
        assert time.monotonic() < deadline, f"{victim} not restarted within {RECOVERY_S} s: {after}"
        time.sleep(0.1)


@pytest.mark.parametrize("victim", ["broker", "api", "workers"])
def test_a_killed_child_is_restarted_and_nothing_is_lost(run_stack, victim: str) -> None:
    proc, url, data = run_stack
    with httpx.Client(base_url=url, timeout=30) as api:
        rec = upload_json(api, arx_record(n=300, seed=11))
        job = submit(api, rec["id"], kind="sleep", params={"seconds": 2, "steps": 4})
        time.sleep(1.5)  # the broker's AOF is fsynced every second
        before = _children(proc.pid)
        assert set(before) == {"broker", "api", "workers"}, before
        os.kill(before[victim], signal.SIGKILL)
        time.sleep(0.5)
        took = _wait_ready(url, RECOVERY_S)
        _restarted(proc.pid, victim, before[victim], RECOVERY_S - took)
        assert proc.poll() is None  # the supervisor itself did not stop
        assert api.get(f"/v1/records/{rec['id']}").status_code == 200
        done = wait_for(api, job["id"], timeout=90)
        assert done["status"] == "succeeded", done
        new = submit(api, rec["id"], kind="sleep", params={"seconds": 0.2, "steps": 2})
        assert wait_for(api, new["id"], timeout=60)["status"] == "succeeded"
    log = (data.parent / "run.log").read_text(errors="replace")
    assert f"{victim}: exited with" in log and f"{victim}: restarted" in log
    print(f"{victim}: ready again {took + 0.5:.1f} s after kill -9")
