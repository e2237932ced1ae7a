"""Job kind ``lp_check`` through the real API: upload, submit, run on an RQ worker, result and curves."""

from __future__ import annotations

import csv
import io

import httpx
import numpy as np
import pytest
from scipy import signal

from api_tests.helpers import assert_problem, submit, upload_json, wait_for

# Lightly damped second-order system with a zero (f_n = 1 Hz, zeta = 0.1, zero at -3 rad/s).
WN = 2 * np.pi
A_TRUE = np.array([1.0, 0.2 * WN, WN**2])
B_TRUE = np.array([WN**2, WN**2 / 3.0])  # b_0, b_1


def _ct_record(n: int = 2000, dt: float = 0.02, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    fine = 10
    tf = np.arange(n * fine) * dt / fine
    bb, aa = signal.butter(4, 3.0, fs=fine / dt)
    uf = signal.lfilter(bb, aa, rng.standard_normal(tf.size))
    uf /= uf.std()
    _, yf, _ = signal.lsim((B_TRUE[::-1], A_TRUE), uf, tf)
    u, y = uf[::fine], yf[::fine]
    y = y + 0.01 * y.std() * rng.standard_normal(n)
    return {"name": f"ct2-{seed}", "dt": dt, "channels": {"u": u.tolist(), "y": y.tolist()}}


@pytest.fixture(scope="module")
def ct_record(api: httpx.Client) -> dict:
    return upload_json(api, _ct_record())


def test_lp_check_job_result_and_curves(api: httpx.Client, ct_record: dict) -> None:
    job = submit(api, ct_record["id"], kind="lp_check", params={"p": 4, "q": 2, "b0": float(WN**2)})
    done = wait_for(api, job["id"], timeout=120)
    assert done["status"] == "succeeded", done

    r = api.get(f"/v1/jobs/{job['id']}/result")
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["kind"] == "lp_check" and doc["record_id"] == ct_record["id"]
    # effective params: the defaults filled in
    assert doc["params"]["p"] == 4 and doc["params"]["integration"] == "spline"
    assert doc["params"]["filter"] == "auto" and doc["params"]["zero_tol"] == 0.01
    assert doc["filter"] == "svf" and doc["bandwidth_hz"] > 0
    assert doc["detected_order"] == {"n": 2, "r": 1}
    assert doc["order_too_low"] is False
    assert len(doc["a"]) == 5 and len(doc["b"]) == 3
    refit = doc["refit"]
    np.testing.assert_allclose(refit["a"], A_TRUE, rtol=0.02)
    np.testing.assert_allclose(refit["b"], B_TRUE, rtol=0.02)
    assert refit["modes"][0]["natural_frequency_hz"] == pytest.approx(1.0, rel=0.01)
    assert refit["fit_percent"] > 95

    r = api.get(f"/v1/jobs/{job['id']}/curves")
    assert r.status_code == 200, r.text
    listed = {c["name"]: c for c in r.json()["curves"]}
    assert set(listed) == {"equation_error", "simulated_output", "coefficients"}
    assert listed["coefficients"]["x_label"] == "coefficient_index"
    assert listed["simulated_output"]["n_points"] == 2000

    eq = api.get(f"/v1/jobs/{job['id']}/curves/equation_error").json()
    assert eq["x_label"] == "time" and list(eq["series"]) == ["equation_error"]
    assert len(eq["x"]) == 2000 and eq["x"][1] == pytest.approx(0.02)

    sim = api.get(f"/v1/jobs/{job['id']}/curves/simulated_output").json()
    assert set(sim["series"]) == {"measured", "simulated"}
    measured, simulated = np.array(sim["series"]["measured"]), np.array(sim["series"]["simulated"])
    np.testing.assert_allclose(measured, ct_record_y(), rtol=1e-12, atol=1e-12)
    assert np.linalg.norm(measured - simulated) < 0.05 * np.linalg.norm(measured - measured.mean())

    co = api.get(f"/v1/jobs/{job['id']}/curves/coefficients").json()
    assert co["x"] == [0, 1, 2, 3, 4, 5, 6, 7]
    assert set(co["series"]) == {"overparameterised", "refit"}
    refit_coef = co["series"]["refit"]
    assert refit_coef[0] == 0 and refit_coef[1] == 0 and refit_coef[7] == 0  # a4, a3, b2 dropped
    assert refit_coef[2:5] == pytest.approx(list(A_TRUE), rel=0.02)

    # thinning and CSV on the long curve
    thin = api.get(f"/v1/jobs/{job['id']}/curves/equation_error", params={"max_points": 200}).json()
    assert len(thin["x"]) <= 200
    r = api.get(f"/v1/jobs/{job['id']}/curves/simulated_output", params={"format": "csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0][0] == "time" and len(rows) == 2001


def ct_record_y() -> np.ndarray:
    return np.array(_ct_record()["channels"]["y"])


def test_lp_check_discrete_domain(api: httpx.Client, good_record: dict) -> None:
    # good_record: the helpers' 2nd-order ARX system y = 1.5 y(-1) - 0.7 y(-2) + u(-1) + 0.5 u(-2) + e
    job = submit(api, good_record["id"], kind="lp_check", params={"p": 4, "q": 3, "domain": "discrete"})
    done = wait_for(api, job["id"], timeout=120)
    assert done["status"] == "succeeded", done
    doc = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert doc["domain"] == "discrete" and doc["detected_order"] == {"n": 2, "r": 2}
    np.testing.assert_allclose(doc["refit"]["a"], [1.0, -1.5, 0.7], atol=0.02)
    np.testing.assert_allclose(doc["refit"]["b"], [0.0, 1.0, 0.5], atol=0.02)


@pytest.mark.parametrize(
    ("params", "word"),
    [
        ({"p": 2, "q": 3}, "must not exceed"),
        ({"p": 2, "q": 1, "dt": 0.1}, "dt"),
        ({"q": 1}, "p"),
        ({"p": 2, "q": 1, "integration": "simpson"}, "integration"),
        ({"p": 2, "q": 1, "bandwidth_hz": 1000.0}, "nyquist"),
    ],
)
def test_lp_check_bad_params_are_422(api: httpx.Client, ct_record: dict, params: dict, word: str) -> None:
    spec = {
        "kind": "lp_check",
        "record_id": ct_record["id"],
        "inputs": ["u"],
        "outputs": ["y"],
        "params": params,
    }
    body = assert_problem(api.post("/v1/jobs", json=spec), 422, word)
    assert any("params" in e["loc"] for e in body.get("errors", [])), body


def test_lp_check_record_too_short_is_422(api: httpx.Client) -> None:
    rec = upload_json(api, _ct_record(n=20))
    spec = {
        "kind": "lp_check",
        "record_id": rec["id"],
        "inputs": ["u"],
        "outputs": ["y"],
        "params": {"p": 4, "q": 2},
    }
    assert_problem(api.post("/v1/jobs", json=spec), 422, "needs at least")


def test_lp_check_is_listed_with_its_params(api: httpx.Client) -> None:
    kinds = {k["name"]: k for k in api.get("/v1/kinds").json()}
    schema = kinds["lp_check"]["params_schema"]
    assert set(schema["required"]) == {"p", "q"}
    assert {"b0", "integration", "initial_conditions", "zero_tol", "domain", "filter"} <= set(
        schema["properties"]
    )
    assert "dt" not in schema["properties"]


def test_lp_check_two_inputs_through_http(api: httpx.Client) -> None:
    # y = G1 u + G2 u2 (common denominator A_TRUE): G1 = B_TRUE / A, G2 = (20 - 5 s) / A
    rec = _ct_record(seed=3)
    rng = np.random.default_rng(33)
    n, dt, fine = len(rec["channels"]["u"]), rec["dt"], 10
    tf = np.arange(n * fine) * dt / fine
    bb, aa = signal.butter(4, 3.0, fs=fine / dt)
    u2f = signal.lfilter(bb, aa, rng.standard_normal(tf.size))
    y2 = signal.lsim(([-5.0, 20.0], A_TRUE), u2f, tf)[1][::fine]
    rec["name"] = "ct2-two-inputs"
    rec["channels"]["u2"] = u2f[::fine].tolist()
    rec["channels"]["y"] = (np.array(rec["channels"]["y"]) + y2).tolist()
    up = upload_json(api, rec)
    params = {"p": 4, "q": [2, 2], "b0": float(WN**2)}
    job = submit(api, up["id"], kind="lp_check", params=params, inputs=["u", "u2"])
    done = wait_for(api, job["id"], timeout=180)
    assert done["status"] == "succeeded", done
    doc = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert doc["detected_order"] == {"n": 2, "r": [1, 1]} and doc["b0"] == [WN**2, None]
    np.testing.assert_allclose(doc["refit"]["a"], A_TRUE, rtol=0.02)
    np.testing.assert_allclose(doc["refit"]["b"][0], B_TRUE, rtol=0.02)
    np.testing.assert_allclose(doc["refit"]["b"][1], [20.0, -5.0], rtol=0.03)
    assert doc["warnings"] == [] and doc["detrend"] == "none"
    bad = {"kind": "lp_check", "record_id": up["id"], "inputs": ["u", "u2"], "outputs": ["y"],
           "params": {"p": 4, "q": [2, 2, 2]}}
    assert_problem(api.post("/v1/jobs", json=bad), 422, "q holds 3 values for 2 inputs")
