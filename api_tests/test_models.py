"""Estimation/validation, several inputs and outputs, and model export, through the live stack (issue 12).

The validation fit of the selected ARX model is checked against an independent computation: numpy's
lstsq on the same estimation rows, simulated with ``scipy.signal.lfilter`` with the offsets put back.
The records are read with numpy and uploaded as JSON.
"""

from __future__ import annotations

import io
from pathlib import Path

import httpx
import numpy as np
import pytest
import scipy.io
import scipy.signal

from api_tests.helpers import assert_problem, wait_for
from sysid.arx import ArxModel

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
MAX_ORDER = 10


def _daisy(name: str, iu: int, iy: int) -> tuple[np.ndarray, np.ndarray]:
    X = np.loadtxt(DATA / "daisy" / f"{name}.dat")
    return X[:, iu], X[:, iy]


def _cascaded_tanks() -> tuple[np.ndarray, ...]:
    X = np.genfromtxt(DATA / "benchmarks" / "dataBenchmark.csv", delimiter=",", skip_header=1)
    return X[:, 0], X[:, 2], X[:, 1], X[:, 3]  # uEst, yEst, uVal, yVal (Ts = 4 s)


def _upload(api: httpx.Client, name: str, dt: float, **channels: np.ndarray) -> str:
    r = api.post("/v1/records", json={"name": name, "dt": dt,
                                      "channels": {k: v.tolist() for k, v in channels.items()}})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _run(api: httpx.Client, spec: dict) -> dict:
    r = api.post("/v1/jobs", json=spec)
    assert r.status_code == 202, r.text
    job = wait_for(api, r.json()["id"], timeout=120)
    assert job["status"] == "succeeded", job
    return job


def _independent_fit(u_est, y_est, u_val, y_val, n: int, delay: int = 1) -> float:
    """lstsq of order n on the sweep's common rows t0..N-1 (t0 = max_order + delay - 1), detrended by the
    estimation means; simulated from rest on the validation input with lfilter, the means put back."""
    mu, my = u_est.mean(), y_est.mean()
    u, y = u_est - mu, y_est - my
    N = y.size
    t0 = MAX_ORDER + max(delay - 1, 0)
    Phi = np.column_stack([-y[t0 - i : N - i] for i in range(1, n + 1)]
                          + [u[t0 - delay - j : N - delay - j] for j in range(n)])
    theta = np.linalg.lstsq(Phi, y[t0:], rcond=None)[0]
    a = np.r_[1.0, theta[:n]]
    b = np.r_[np.zeros(delay), theta[n:]]
    y_sim = scipy.signal.lfilter(b, a, u_val - mu) + my
    return 100.0 * (1.0 - np.linalg.norm(y_val - y_sim) / np.linalg.norm(y_val - y_val.mean()))


CASES = {
    "dryer": lambda: (*_daisy("dryer", 0, 1), 1.0),
    "heating_system": lambda: (*_daisy("heating_system", 1, 2), 2.0),
    "robot_arm": lambda: (*_daisy("robot_arm", 0, 1), 1.0),
}


@pytest.mark.parametrize("name", list(CASES))
def test_validation_fit_of_a_split_record_equals_an_independent_computation(api: httpx.Client, name: str):
    u, y, dt = CASES[name]()
    rid = _upload(api, name, dt, u=u, y=y)
    job = _run(api, {"kind": "order_sweep", "record_id": rid, "inputs": ["u"], "outputs": ["y"],
                     "params": {"max_order": MAX_ORDER}, "validation": {"fraction": 0.3, "horizon": 5}})
    res = api.get(f"/v1/jobs/{job['id']}/result").json()
    split = int(round(u.size * 0.7))
    v = res["validation"]
    assert v["source"] == {"record_id": rid, "split_index": split, "start_time": split * dt}
    assert v["n_samples"] == u.size - split and v["prediction_horizon"] == 5
    assert res["n_samples"] == split  # fitted on the estimation part only
    ref = _independent_fit(u[:split], y[:split], u[split:], y[split:], res["selected_order"])
    if np.isfinite(ref) and ref > -1e3:
        assert v["fit_percent"] == pytest.approx(ref, abs=0.1), (res["selected_order"], ref)
    else:  # an unstable selection: the service reports no number
        assert v["fit_percent"] is None
    names = {c["name"] for c in api.get(f"/v1/jobs/{job['id']}/curves").json()["curves"]}
    assert {"compare", "validation_residuals", "step_response", "impulse_response"} <= names
    cmp = api.get(f"/v1/jobs/{job['id']}/curves/compare").json()
    np.testing.assert_allclose(cmp["series"]["measured"], y[split:])
    assert cmp["x"][0] == pytest.approx(split * dt)


def test_cascaded_tanks_validation_record_and_exported_model(api: httpx.Client):
    u_est, y_est, u_val, y_val = _cascaded_tanks()
    rid = _upload(api, "tanks-est", 4.0, u=u_est, y=y_est)
    vid = _upload(api, "tanks-val", 4.0, u=u_val, y=y_val)
    job = _run(api, {"kind": "order_sweep", "record_id": rid, "inputs": ["u"], "outputs": ["y"],
                     "params": {"max_order": MAX_ORDER}, "validation_record_id": vid})
    jid = job["id"]
    res = api.get(f"/v1/jobs/{jid}/result").json()
    ref = _independent_fit(u_est, y_est, u_val, y_val, res["selected_order"])
    assert res["validation"]["fit_percent"] == pytest.approx(ref, abs=0.1)
    assert res["validation"]["source"] == {"record_id": vid}
    assert res["model"]["u_offset"] == pytest.approx(u_est.mean())
    assert res["model"]["y_offset"] == pytest.approx(y_est.mean())

    # the model document: from_dict reproduces the service's simulated curve, dlsim its compare curve
    doc = api.get(f"/v1/jobs/{jid}/model").json()
    (entry,) = doc["models"]
    model = ArxModel.from_dict(entry)
    sim = api.get(f"/v1/jobs/{jid}/curves/simulated_output").json()["series"]["simulated"]
    np.testing.assert_allclose(model.simulate(u_est, y0=y_est[: model.na]), sim, rtol=1e-9, atol=1e-9)
    cmp = api.get(f"/v1/jobs/{jid}/curves/compare").json()["series"]
    ss = entry["state_space"]
    _, y_ss, _ = scipy.signal.dlsim((np.array(ss["A"]), np.array(ss["B"]), np.array(ss["C"]),
                                     np.array(ss["D"]), 4.0), u_val - entry["u_offset"])
    np.testing.assert_allclose(y_ss[:, 0] + entry["y_offset"], cmp["simulated"], rtol=1e-9, atol=1e-9)

    # the MATLAB file: idpoly-style A, B (delay zeros included), Ts, offsets
    r = api.get(f"/v1/jobs/{jid}/model", params={"format": "mat"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-matlab-data")
    mat = scipy.io.loadmat(io.BytesIO(r.content))
    assert mat["Ts"].item() == 4.0 and mat["nk"].ravel().tolist() == [1.0]
    y_mat = scipy.signal.lfilter(mat["B"][0], mat["A"][0], u_val - mat["u_offset"].item())
    np.testing.assert_allclose(y_mat + mat["y_offset"].item(), cmp["simulated"], rtol=1e-9, atol=1e-9)


def test_cd_player_arm_two_inputs_two_outputs(api: httpx.Client):
    X = np.loadtxt(DATA / "daisy" / "CD_player_arm.dat")
    rid = _upload(api, "cd-arm", 1.0, u1=X[:, 0], u2=X[:, 1], y1=X[:, 2], y2=X[:, 3])
    job = _run(api, {"kind": "order_sweep", "record_id": rid, "inputs": ["u1", "u2"],
                     "outputs": ["y1", "y2"], "params": {"max_order": 8}, "validation": {"fraction": 0.25}})
    res = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert set(res["outputs"]) == {"y1", "y2"}
    for name in ("y1", "y2"):
        m = res["outputs"][name]["model"]
        assert m["n_inputs"] == 2 and len(m["b"]) == 2
        assert len(m["b"][0]) == res["outputs"][name]["selected_order"]
        assert np.isfinite(res["validation"]["outputs"][name]["prediction_fit_percent"])
    doc = api.get(f"/v1/jobs/{job['id']}/model").json()
    assert [e["output"] for e in doc["models"]] == ["y1", "y2"]
    assert doc["models"][0]["inputs"] == ["u1", "u2"]
    names = {c["name"] for c in api.get(f"/v1/jobs/{job['id']}/curves").json()["curves"]}
    assert {"compare_out0", "compare_out1", "loss_out1"} <= names


def test_validation_requests_refused_with_a_reason(api: httpx.Client):
    rng = np.random.default_rng(3)
    u = rng.standard_normal(400)
    rid = _upload(api, "short", 0.1, u=u, y=scipy.signal.lfilter([0, 1.0], [1, -0.5], u))
    other = _upload(api, "other", 0.2, v=u, y=u)
    base = {"kind": "order_sweep", "record_id": rid, "inputs": ["u"], "outputs": ["y"], "params": {}}
    cases = [
        ({"validation": {"fraction": 0.3, "start_time": 1.0}}, ["exactly one of fraction and start_time"]),
        ({"validation": {"fraction": 0.999}}, ["too few samples"]),
        ({"validation": {"start_time": 39.5}}, ["validation part at least"]),
        ({"validation_record_id": "rec_nope"}, ["no record"]),
        ({"validation_record_id": other}, ["lacks channel", "'u'", "dt=0.2"]),
        ({"validation_record_id": other, "validation": {"fraction": 0.2}}, ["not both"]),
        ({"params": {"criterion": "validation"}}, ["needs validation data"]),
        ({"validation": {"fraction": 1.5}}, ["validation", "fraction"]),
    ]
    for extra, words in cases:
        assert_problem(api.post("/v1/jobs", json={**base, **extra}), 422, *words)
    no_model = {**base, "kind": "sleep", "inputs": [], "params": {"seconds": 0.01},
                "validation": {"fraction": 0.3}}
    assert_problem(api.post("/v1/jobs", json=no_model), 422, "takes no validation part", "'sleep'")


def test_criterion_validation_and_auto_delay(api: httpx.Client):
    rng = np.random.default_rng(5)
    u = rng.standard_normal(3000)
    a = [1, -1.5, 0.7]
    e = scipy.signal.lfilter([1.0], a, 0.05 * rng.standard_normal(3000))
    y = scipy.signal.lfilter(np.r_[np.zeros(5), 1.0, 0.5], a, u) + e
    rid = _upload(api, "dead-time", 0.01, u=u, y=y)
    job = _run(api, {"kind": "order_sweep", "record_id": rid, "inputs": ["u"], "outputs": ["y"],
                     "params": {"delay": "auto", "criterion": "validation"},
                     "validation": {"start_time": 20.0}})
    res = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert res["delay"] == 5 and res["delay_estimate"]["delays"] == [5]
    loss = api.get(f"/v1/jobs/{job['id']}/curves/loss").json()["series"]
    assert res["selected_order"] == int(np.argmin(loss["validation_loss"])) + 1
    assert res["selected_order"] in (2, 3)  # the validation loss of order 2 and 3 differ by noise only


def test_a_kind_without_a_model_has_no_model_document(api: httpx.Client, good_record: dict):
    r = api.post("/v1/jobs", json={"kind": "sleep", "record_id": good_record["id"], "inputs": [],
                                   "outputs": ["y"], "params": {"seconds": 0.01}})
    assert r.status_code == 202, r.text
    job = wait_for(api, r.json()["id"])
    assert job["status"] == "succeeded"
    assert_problem(api.get(f"/v1/jobs/{job['id']}/model"), 404, "no model document")
    assert_problem(api.get("/v1/jobs/job_nope/model"), 404, "no job")
