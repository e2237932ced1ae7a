"""FMLS on measured records through the live stack (issue 14): the CascadedTanks benchmark with a separate
validation record, and DaISy flutter to max order 10.

The records are read with numpy and uploaded as JSON. The checks are independent computations: numpy's
lstsq on the sweep's rows (the white loss of every order must not exceed it) and the selected model
simulated with ``scipy.signal.lfilter`` on the validation input, the estimation means put back.
"""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest
import scipy.signal

from api_tests.helpers import wait_for

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def _upload(api: httpx.Client, name: str, dt: float, u: np.ndarray, y: np.ndarray) -> str:
    r = api.post("/v1/records", json={"name": name, "dt": dt, "channels": {"u": u.tolist(), "y": y.tolist()}})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _result(api: httpx.Client, spec: dict) -> dict:
    r = api.post("/v1/jobs", json={"kind": "order_sweep", "inputs": ["u"], "outputs": ["y"], **spec})
    assert r.status_code == 202, r.text
    job = wait_for(api, r.json()["id"], timeout=180)
    assert job["status"] == "succeeded", job
    return api.get(f"/v1/jobs/{job['id']}/result").json()


def _ls_losses_on_rows(u: np.ndarray, y: np.ndarray, orders, t0: int) -> np.ndarray:
    u, y = u - u.mean(), y - y.mean()
    out = []
    for n in orders:
        Phi = np.column_stack([-y[t0 - i : y.size - i] for i in range(1, n + 1)]
                              + [u[t0 - 1 - j : y.size - 1 - j] for j in range(n)])
        theta = np.linalg.lstsq(Phi, y[t0:], rcond=None)[0]
        out.append(np.mean((y[t0:] - Phi @ theta) ** 2))
    return np.array(out)


def test_cascaded_tanks_fmls_validates_and_agrees_with_least_squares(api: httpx.Client):
    X = np.genfromtxt(DATA / "benchmarks" / "dataBenchmark.csv", delimiter=",", skip_header=1)
    u_est, y_est, u_val, y_val = X[:, 0], X[:, 2], X[:, 1], X[:, 3]
    rid = _upload(api, "tanks-est", 4.0, u_est, y_est)
    vid = _upload(api, "tanks-val", 4.0, u_val, y_val)
    base = {"record_id": rid, "validation_record_id": vid}
    res = _result(api, {**base, "params": {"max_order": 10, "estimator": "fmls", "noise_order": 1}})
    ls = _result(api, {**base, "params": {"max_order": 10}})
    assert res["estimator"] == "fmls"

    # the selected model on the validation record: >= 60 %, and the service's number is lfilter's
    m = res["model"]
    y_sim = scipy.signal.lfilter(np.r_[0.0, m["b"]], m["a"], u_val - u_est.mean()) + y_est.mean()
    ref = 100 * (1 - np.linalg.norm(y_val - y_sim) / np.linalg.norm(y_val - y_val.mean()))
    assert res["validation"]["fit_percent"] == pytest.approx(ref, abs=0.1)
    assert ref >= 60.0, (res["selected_order"], ref)
    # DC gain within 20 % of the least-squares sweep's selected model
    dc, dc_ls = sum(m["b"]) / sum(m["a"]), sum(ls["model"]["b"]) / sum(ls["model"]["a"])
    assert abs(dc - dc_ls) <= 0.2 * abs(dc_ls), (dc, dc_ls)

    # every order's white loss is at most that of least squares (C = 1) on the same rows
    t0 = res["sample_range"][0]
    bound = _ls_losses_on_rows(u_est, y_est, res["orders"], t0)
    assert np.all(np.array(res["loss"]) <= bound * (1 + 1e-9)), (res["loss"], bound)
    # the paper's one-pass estimate and the LS model of each order are reported beside the minimiser
    for entry, b in zip(res["models"], bound, strict=True):
        assert entry["refinement"] == "pem" and entry["start"] in ("fmls", "ls", "grid")
        assert entry["one_pass"]["loss"] >= entry["loss"] * (1 - 1e-9)
        assert entry["least_squares"]["loss"] == pytest.approx(b, rel=1e-6)


def test_flutter_fmls_sweeps_to_order_10(api: httpx.Client):
    X = np.loadtxt(DATA / "daisy" / "flutter.dat")
    rid = _upload(api, "flutter", 1.0, X[:, 0], X[:, 1])
    res = _result(api, {"record_id": rid, "params": {"max_order": 10, "estimator": "fmls", "noise_order": 1}})
    assert res["orders"] == list(range(1, 11))
    bound = _ls_losses_on_rows(X[:, 0], X[:, 1], res["orders"], res["sample_range"][0])
    assert np.all(np.array(res["loss"]) <= bound * (1 + 1e-9))
    # where the one-pass normal equations are singular, the result says so (and still has every order)
    singular = [e["order"] for e in res["models"] if e["one_pass"] is None]
    assert singular and any("one-pass normal equations" in w for w in res["warnings"])


def test_cd_player_arm_two_inputs_under_fmls(api: httpx.Client):
    X = np.loadtxt(DATA / "daisy" / "CD_player_arm.dat")
    r = api.post("/v1/records", json={"name": "cd-arm", "dt": 1.0, "channels": {
        "u1": X[:, 0].tolist(), "u2": X[:, 1].tolist(), "y1": X[:, 2].tolist()}})
    assert r.status_code == 201, r.text
    res = _result(api, {"record_id": r.json()["id"], "inputs": ["u1", "u2"], "outputs": ["y1"],
                        "params": {"max_order": 6, "estimator": "fmls", "noise_order": 1}})
    assert res["estimator"] == "fmls"
    n = res["selected_order"]
    assert np.shape(res["model"]["b"]) == (2, n)
    entry = res["models"][n - 1]
    assert entry["least_squares"]["loss"] >= entry["loss"] * (1 - 1e-9)
