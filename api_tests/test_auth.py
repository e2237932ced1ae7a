"""API keys and tenants through the real stack: a stack of its own with ``SYSID_API_KEYS`` set for the API
only (tenants ``acme`` and ``globex``, and the admin tenant).

The workers are started without the variable: they take jobs from the broker and never call the HTTP
API, so a job submitted with a key must still run to the end on them.
"""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest

from api_tests.helpers import arx_record, assert_problem, submit, upload_json, wait_for
from api_tests.stack import Stack
from service.run import start_workers

KEY = "api-test-key-5b0e61c2d9"
OTHER = "second-key-0a7f"
ADMIN = "admin-key-77c1e0"


class KeyedStack(Stack):
    """A stack whose API requires keys; its workers run without ``SYSID_API_KEYS`` in their environment."""

    def start_workers(self) -> None:
        env = {k: v for k, v in self.env.items() if k != "SYSID_API_KEYS"}
        self.workers = start_workers(env, log_file=self.data_dir / "workers.log")


@pytest.fixture(scope="module")
def keyed_stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    env = {"SYSID_API_KEYS": f"acme:{KEY},globex:{OTHER},admin:{ADMIN}"}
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


def _as(s: Stack, key: str) -> httpx.Client:
    return httpx.Client(base_url=s.url, timeout=60, headers={"Authorization": f"Bearer {key}"})


def test_tenants_see_only_their_own_records_jobs_and_idempotency_keys(keyed_stack: Stack) -> None:
    s = keyed_stack
    with _as(s, KEY) as acme, _as(s, OTHER) as globex, _as(s, ADMIN) as admin:
        rec = upload_json(acme, arx_record(n=600, seed=3))
        job = submit(acme, rec["id"], params={"max_order": 2}, headers={"Idempotency-Key": "nightly-1"})
        assert wait_for(acme, job["id"], timeout=60)["status"] == "succeeded"
        jid = job["id"]
        paths = [f"/v1/jobs/{jid}{t}" for t in ("", "/result", "/curves", "/artifacts")]
        for path in [*paths, f"/v1/records/{rec['id']}", f"/v1/records/{rec['id']}/data"]:
            assert_problem(globex.get(path), 404)
            assert acme.get(path).status_code == 200, path
            assert admin.get(path).status_code == 200, path
        assert_problem(globex.post(f"/v1/jobs/{jid}/cancel"), 404)
        assert_problem(globex.delete(f"/v1/jobs/{jid}"), 404)
        assert_problem(globex.delete(f"/v1/records/{rec['id']}"), 404)
        assert jid not in {j["id"] for j in globex.get("/v1/jobs").json()["items"]}
        assert rec["id"] not in {r["id"] for r in globex.get("/v1/records").json()["items"]}
        # the same Idempotency-Key in another tenant is another job (not a 422 naming acme's job)
        grec = upload_json(globex, arx_record(n=600, seed=4))
        gjob = submit(globex, grec["id"], params={"max_order": 3}, headers={"Idempotency-Key": "nightly-1"})
        assert gjob["id"] != jid and jid not in str(gjob)
        listed = {j["id"] for j in admin.get("/v1/jobs", params={"page_size": 200}).json()["items"]}
        assert {jid, gjob["id"]} <= listed
        assert {j["id"] for j in globex.get("/v1/jobs").json()["items"]} == {gjob["id"]}
        r = acme.get("/v1/jobs")
        assert "server" not in r.headers and r.headers["x-content-type-options"] == "nosniff"
        assert r.headers["cache-control"] == "no-store"
        assert wait_for(globex, gjob["id"], timeout=60)["status"] == "succeeded"


def test_parallel_identical_idempotent_submissions_make_one_job(keyed_stack: Stack) -> None:
    s = keyed_stack
    with _as(s, KEY) as acme:
        rec = upload_json(acme, arx_record(n=400, seed=5))
        spec = {"kind": "order_sweep", "record_id": rec["id"], "inputs": ["u"], "outputs": ["y"],
                "params": {"max_order": 2}}

        def post(_: int) -> httpx.Response:
            with _as(s, KEY) as c:
                return c.post("/v1/jobs", json=spec, headers={"Idempotency-Key": "parallel-20"})

        with ThreadPoolExecutor(20) as pool:
            answers = list(pool.map(post, range(20)))
        assert [r.status_code for r in answers] == [202] * 20, [r.text for r in answers if r.is_error]
        ids = {r.json()["id"] for r in answers}
        assert len(ids) == 1
        (jid,) = ids
        done = wait_for(acme, jid, timeout=60)
        assert done["status"] == "succeeded" and done["attempt"] == 1
        same = acme.get("/v1/jobs", params={"record_id": rec["id"]}).json()["items"]
        assert [j["id"] for j in same] == [jid]
