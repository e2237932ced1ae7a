"""Issue 4 through the real API: GET /v1/signals/prbs and the order_sweep kind with estimator=fmls."""

from __future__ import annotations

import io

import httpx
import numpy as np
import scipy.signal

from api_tests.helpers import assert_problem, submit, wait_for
from sysid.signals import mls_bits


def test_prbs_json_is_a_record_shaped_m_sequence(api: httpx.Client):
    r = api.get(
        "/v1/signals/prbs", params={"bits": 7, "amplitude": 0.5, "clock": 3, "periods": 2, "dt": 0.01}
    )
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["dt"] == 0.01 and body["t0"] == 0.0
    u = np.array(body["channels"]["u"])
    assert u.size == 127 * 3 * 2
    sig = body["metadata"]["signal"]
    assert sig["bits"] == 7 and sig["period_samples"] == 381 and sig["n_samples"] == 762
    # chips held 3 samples, values +-0.5 following the register, periodic
    np.testing.assert_array_equal(u[:381], u[381:])
    chips = u[:381:3]
    np.testing.assert_array_equal(chips > 0, mls_bits(7).astype(bool))
    assert set(np.unique(u)) == {-0.5, 0.5}
    # the answer can be uploaded back unchanged as a record
    up = api.post("/v1/records", json=body)
    assert up.status_code == 201, up.text
    assert up.json()["n_samples"] == 762


def test_prbs_csv_has_a_time_column(api: httpx.Client):
    r = api.get("/v1/signals/prbs", params={"bits": 5, "dt": 0.25, "format": "csv"})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith("text/csv")
    data = np.loadtxt(io.StringIO(r.text), delimiter=",", skiprows=1)
    assert r.text.splitlines()[0] == "time,u"
    np.testing.assert_allclose(data[:, 0], 0.25 * np.arange(31))
    np.testing.assert_array_equal(data[:, 1] > 0, mls_bits(5).astype(bool))


def test_prbs_store_saves_a_record(api: httpx.Client):
    r = api.get(
        "/v1/signals/prbs", params={"bits": 6, "periods": 4, "dt": 0.002, "store": "true", "name": "rig-7"}
    )
    assert r.status_code == 201, r.text
    loc = r.headers["location"]
    rec = r.json()["record"]
    assert loc == f"/v1/records/{rec['id']}"
    assert rec["n_samples"] == 252 and rec["name"] == "rig-7" and rec["dt"] == 0.002
    assert rec["source_format"] == "generated"
    data = api.get(f"{loc}/data").json()
    np.testing.assert_array_equal(data["channels"]["u"], r.json()["channels"]["u"])
    assert data["metadata"]["signal"]["bits"] == 6
    # CSV with store: the same 201 and Location, CSV body
    r2 = api.get("/v1/signals/prbs", params={"bits": 4, "format": "csv", "store": "true"})
    assert r2.status_code == 201 and r2.headers["location"].startswith("/v1/records/rec_")
    assert api.get(r2.headers["location"]).json()["n_samples"] == 15


def test_prbs_bad_parameters_are_problems(api: httpx.Client):
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 2}), 422, "bits")
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 25}), 422, "bits")
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 5, "amplitude": 0}), 422, "amplitude")
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 5, "clock": 0}), 422, "clock")
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 5, "format": "xml"}), 422, "format")
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 5, "dt": -1}), 422, "dt")
    assert_problem(api.get("/v1/signals/prbs", params={"bits": 24, "periods": 2}), 422, "SYSID_MAX_SAMPLES")


def _paper_record(n: int, seed: int) -> dict:
    """Paper 001's example: m-sequence input, coloured output noise at std ratio 0.47."""
    rng = np.random.default_rng(seed)
    seq = np.tile(2.0 * mls_bits(7) - 1.0, n // 127 + 4)
    u = seq[rng.integers(127) :][: n + 300]
    x = scipy.signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], u)[300:]
    v = scipy.signal.lfilter([1.0], np.convolve([1.0, 0.5], [1.0, -1.5, 0.7]), rng.standard_normal(n + 300))[
        300:
    ]
    v *= 0.47 * x.std() / v.std()
    return {
        "name": f"fmls-paper-{seed}",
        "dt": 0.1,
        "channels": {"u": u[300:].tolist(), "y": (x + v).tolist()},
    }


def test_order_sweep_job_with_fmls_picks_order_2(api: httpx.Client):
    up = api.post("/v1/records", json=_paper_record(1500, 11))
    assert up.status_code == 201, up.text
    rid = up.json()["id"]
    job = submit(api, rid, params={"max_order": 6, "estimator": "fmls", "noise_order": 1})
    assert job["params"]["estimator"] == "fmls" and job["params"]["noise_order"] == 1
    done = wait_for(api, job["id"], timeout=120)
    assert done["status"] == "succeeded", done
    res = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert res["estimator"] == "fmls" and res["noise_order"] == 1
    assert res["selected_order"] == 2
    assert res["params"]["estimator"] == "fmls"
    # the same record under plain least squares over-fits (order 3 whitens the coloured noise)
    ls = submit(api, rid, params={"max_order": 6})
    assert wait_for(api, ls["id"], timeout=120)["status"] == "succeeded"
    res_ls = api.get(f"/v1/jobs/{ls['id']}/result").json()
    assert res_ls["estimator"] == "ls" and res_ls["noise_order"] is None
    assert res_ls["selected_order"] >= 3


def test_order_sweep_fmls_submission_checks(api: httpx.Client):
    up = api.post("/v1/records", json=_paper_record(40, 1))
    rid = up.json()["id"]
    # max_order 4 with noise_order 3 needs 7 + 28 + 1 = 36 samples... of 40: fine; noise_order 4 needs 41
    r = api.post(
        "/v1/jobs",
        json={
            "kind": "order_sweep",
            "record_id": rid,
            "inputs": ["u"],
            "outputs": ["y"],
            "params": {"max_order": 4, "estimator": "fmls", "noise_order": 4},
        },
    )
    assert_problem(r, 422, "noise_order", "41")
    r = api.post(
        "/v1/jobs",
        json={
            "kind": "order_sweep",
            "record_id": rid,
            "inputs": ["u"],
            "outputs": ["y"],
            "params": {"estimator": "pem"},
        },
    )
    assert_problem(r, 422, "estimator")
