"""API keys through the real stack: a stack of its own with ``SYSID_API_KEYS`` set for the API only.

The workers are started without the variable: they take jobs from the broker and never call the HTTP
API, so a job submitted with a key must still run to the end on them.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from api_tests.helpers import arx_record, assert_problem, submit, upload_json, wait_for
from api_tests.stack import Stack
from service.run import start_workers

KEY = "api-test-key-5b0e61c2d9"
OTHER = "second-key-0a7f"


class KeyedStack(Stack):
    """A stack whose API requires keys; its workers run without ``SYSID_API_KEYS`` in their environment."""

    def start_workers(self) -> None:
        env = {k: v for k, v in self.env.items() if k != "SYSID_API_KEYS"}
        self.workers = start_workers(env, log_file=self.data_dir / "workers.log")


@pytest.fixture(scope="module")
def keyed_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    env = {"SYSID_API_KEYS": f"{KEY},{OTHER}"}
    with KeyedStack(tmp_path_factory.mktemp("sysid-auth"), workers=1, extra_env=env) as s:
        yield s


def test_without_a_key_401_with_a_key_the_whole_flow(keyed_stack: Stack) -> None:
    s = keyed_stack
    with s.client() as anon:
        assert anon.get("/healthz").status_code == 200
        assert anon.get("/readyz").status_code == 200
        assert anon.get("/openapi.json").json()["components"]["securitySchemes"]["HTTPBearer"]
        for r in (
            anon.get("/v1/records"),
            anon.post("/v1/records", json=arx_record(n=200)),
            anon.get("/v1/jobs", headers={"Authorization": "Bearer not-a-key"}),
        ):
            assert_problem(r, 401, "Authorization: Bearer <key>")
            assert r.headers["www-authenticate"] == "Bearer"
        assert anon.get("/v1/records", headers={"X-API-Key": OTHER}).status_code == 200

    with httpx.Client(base_url=s.url, timeout=60, headers={"Authorization": f"Bearer {KEY}"}) as api:
        rec = upload_json(api, arx_record(n=1000))
        job = submit(api, rec["id"], params={"max_order": 3})
        done = wait_for(api, job["id"], timeout=60)
        assert done["status"] == "succeeded", done
        res = api.get(f"/v1/jobs/{job['id']}/result")
        assert res.status_code == 200, res.text
        assert res.json()["kind"] == "order_sweep" and res.json()["record_id"] == rec["id"]
        assert res.json()["selected_order"] == 2  # the simulated system is second order
        with s.client() as anon:  # the result is not readable without the key
            assert_problem(anon.get(f"/v1/jobs/{job['id']}/result"), 401)

    logs = "".join((s.data_dir / f).read_text(errors="replace") for f in ("api.log", "workers.log"))
    assert KEY not in logs and OTHER not in logs and "not-a-key" not in logs
