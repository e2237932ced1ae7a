"""Job kind ``closed_loop_subspace`` through the real API: the simulated two-link arm and
spring-mass (recursive) and real records (batch)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from api_tests.helpers import assert_problem, upload_json, wait_for
from sysid.subspace.examples import SPRING_MASS_JUMPS, spring_mass, two_link_arm

N = 3000


@pytest.fixture(scope="module")
def arm_record(api: httpx.Client) -> dict:
    rec = two_link_arm(0, snr=50, n_samples=N)
    channels = {f"r{i}": rec.r[:, i].tolist() for i in range(2)}
    channels |= {f"y{i}": rec.y[:, i].tolist() for i in range(4)}
    channels |= {f"u{i}": rec.u[:, i].tolist() for i in range(2)}
    return upload_json(api, {"name": "arm-closed-loop", "dt": rec.dt, "channels": channels})


def _spec(record_id: str, params: dict, inputs: list[str] | None = None) -> dict:
    return {"kind": "closed_loop_subspace", "record_id": record_id, "inputs": inputs or [],
            "outputs": ["y0", "y1", "y2", "y3"], "references": ["r0", "r1"], "params": params}


def test_closed_loop_subspace_job(api: httpx.Client, arm_record: dict) -> None:
    r = api.post("/v1/jobs", json=_spec(arm_record["id"], {"order": 4, "hankel_rows": 10}, ["u0", "u1"]))
    assert r.status_code == 202, r.text
    job = r.json()
    done = wait_for(api, job["id"], timeout=120)
    assert done["status"] == "succeeded", done.get("error")

    doc = api.get(f"/v1/jobs/{job['id']}/result").json()
    assert doc["kind"] == "closed_loop_subspace" and doc["record_id"] == arm_record["id"]
    assert doc["params"]["forgetting"] == 0.98 and doc["params"]["tracker"] == "api"
    assert "frequency_hz" not in doc and "A" not in doc  # no per-sample arrays in the document
    assert doc["warnings"] == []
    rec = two_link_arm(0, snr=50, n_samples=N)
    fd, z = rec.true_modes()
    s = doc["settled_index"]
    for j in range(2):
        assert doc["modes"][j]["mean_frequency_hz"] == pytest.approx(fd[s:, j].mean(), rel=0.01)
        assert doc["modes"][j]["mean_damping_ratio"] == pytest.approx(z[s:, j].mean(), rel=0.1)
    np.testing.assert_allclose(doc["feedback"], rec.feedback, atol=5e-3 * np.abs(rec.feedback).max())
    assert len(doc["open_loop"]["modes"]) == 2

    names = {c["name"] for c in api.get(f"/v1/jobs/{job['id']}/curves").json()["curves"]}
    assert names == {"frequency", "damping", "open_loop_frequency", "open_loop_damping",
                     "simulated_output", "residuals"}
    freq = api.get(f"/v1/jobs/{job['id']}/curves/frequency").json()
    assert freq["x_label"] == "time" and list(freq["series"]) == ["mode_1", "mode_2"]
    f2 = np.array([np.nan if v is None else v for v in freq["series"]["mode_2"]])
    assert np.all(np.isnan(f2[:s])) and np.nanmax(np.abs(f2[s:] - fd[s:, 1]) / fd[s:, 1]) < 0.05
    thin = api.get(f"/v1/jobs/{job['id']}/curves/damping", params={"max_points": 100}).json()
    assert len(thin["x"]) <= 100

    r = api.get(f"/v1/jobs/{job['id']}/artifacts/state_space.npz")
    assert r.status_code == 200, r.text
    with np.load(io.BytesIO(r.content)) as npz:
        A = npz["A"]
        assert A.shape == (N, 4, 4) and npz["B"].shape == (N, 4, 2) and npz["C"].shape == (N, 4, 4)
        assert npz["basis_change"].shape == (N, 4, 4)
        lam = np.sort_complex(np.linalg.eigvals(A[-1]))
    assert np.allclose(lam, np.sort_complex(rec.poles[-1]), atol=0.01)


def test_closed_loop_subspace_bad_params(api: httpx.Client, arm_record: dict) -> None:
    r = api.post("/v1/jobs", json=_spec(arm_record["id"], {"order": 4, "hankel_rows": 10, "dt": 0.1}))
    assert_problem(r, 422, "dt")
    r = api.post("/v1/jobs", json=_spec(arm_record["id"], {"order": 4, "hankel_rows": 2000}))
    assert_problem(r, 422, "hankel_rows")
    r = api.post("/v1/jobs", json=_spec(arm_record["id"], {"order": 4, "hankel_rows": 10}, ["u0"]))
    assert_problem(r, 422, "inputs")
    r = api.post("/v1/jobs", json=_spec(arm_record["id"], {"order": 4, "hankel_rows": 10, "horizon": 10}))
    assert_problem(r, 422, "horizon needs tracker 'trend'")


def test_trend_tracker_with_a_horizon_follows_the_drift_closer(api: httpx.Client, arm_record: dict) -> None:
    # the tuned trend setting (sysid/tests/test_subspace.py ARM_SETTINGS) against the paper's API setting,
    # on the same record through the API: the mode-1 frequency is closer to the truth
    errors = {}
    fd, _ = two_link_arm(0, snr=50, n_samples=N).true_modes()
    for params in ({"order": 4, "hankel_rows": 20},
                   {"order": 4, "hankel_rows": 20, "tracker": "trend", "forgetting": 0.9875,
                    "projection_forgetting": 0.97, "horizon": 21}):
        r = api.post("/v1/jobs", json=_spec(arm_record["id"], params))
        assert r.status_code == 202, r.text
        job = wait_for(api, r.json()["id"], timeout=120)
        assert job["status"] == "succeeded", job.get("error")
        doc = api.get(f"/v1/jobs/{job['id']}/result").json()
        assert doc["resolved_params"]["horizon"] == params.get("horizon", 0)
        freq = api.get(f"/v1/jobs/{job['id']}/curves/frequency").json()
        f1 = np.array([np.nan if v is None else v for v in freq["series"]["mode_1"]])
        s = doc["settled_index"]
        errors[params.get("tracker", "api")] = np.nanmean(np.abs(f1[s:] - fd[s:, 0]) / fd[s:, 0])
    assert errors["trend"] < 0.7 * errors["api"], errors


def test_known_change_points_through_the_api(api: httpx.Client) -> None:
    # the spring-mass (stiffness jumps at 0.3, 0.8 and 1.6 s): with the jumps given as forget_at the slow
    # mode is followed closer than with the memory straddling them
    rec = spring_mass(0)
    channels = {f"r{i}": rec.r[:, i].tolist() for i in range(2)}
    channels |= {f"y{i}": rec.y[:, i].tolist() for i in range(2)}
    record = upload_json(api, {"name": "spring-mass", "dt": rec.dt, "channels": channels})
    fd, _ = rec.true_modes()
    errors = {}
    for forget_at in (None, list(SPRING_MASS_JUMPS)):
        spec = {"kind": "closed_loop_subspace", "record_id": record["id"], "outputs": ["y0", "y1"],
                "references": ["r0", "r1"],
                "params": {"order": 4, "hankel_rows": 10, "forget_at": forget_at}}
        r = api.post("/v1/jobs", json=spec)
        assert r.status_code == 202, r.text
        job = wait_for(api, r.json()["id"], timeout=120)
        assert job["status"] == "succeeded", job.get("error")
        doc = api.get(f"/v1/jobs/{job['id']}/result").json()
        assert doc["resolved_params"]["forget_at"] == forget_at
        assert any("of the slowest mode's period" in w for w in doc["warnings"]), doc["warnings"]
        freq = api.get(f"/v1/jobs/{job['id']}/curves/frequency").json()
        f1 = np.array([np.nan if v is None else v for v in freq["series"]["mode_1"]])
        errors[forget_at is not None] = np.nanmean(np.abs(f1[500:] - fd[500:, 0]) / fd[500:, 0])
    assert errors[True] < 0.75 * errors[False], errors
    spec["params"]["forget_at"] = [0.3, 2.0]
    assert_problem(api.post("/v1/jobs", json=spec), 422, "forget_at")
    spec["params"]["forget_at"] = [-1]
    assert_problem(api.post("/v1/jobs", json=spec), 422, "forget_at")


# ---- real records, mode="batch" (bench/subspace_peers.py has the peers' figures on the same splits) ----

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


def _real_records() -> dict[str, dict]:
    """name -> (upload body, channels of the job, params) for Silverbox, robot_arm and the cart-pole MCAP."""
    out = {}
    sb = np.genfromtxt(DATA / "benchmarks" / "SNLS80mV.csv", delimiter=",", skip_header=1, max_rows=60_000)
    sb = sb[40_000:, :2]  # the multisine part: 10 000 samples estimate, 10 000 validate
    dt = 2**14 / 1e7
    out["silverbox"] = ({"name": "silverbox", "dt": dt, "channels": {"V1": sb[:, 0].tolist(),
                                                                    "V2": sb[:, 1].tolist()}},
                        ["V1"], ["V2"], {"order": 4, "hankel_rows": 20, "validation_start": 10_000 * dt})
    ra = np.loadtxt(DATA / "daisy" / "robot_arm.dat")
    out["robot_arm"] = ({"name": "robot_arm", "dt": 1.0, "channels": {"u": ra[:, 0].tolist(),
                                                                     "y": ra[:, 1].tolist()}},
                        ["u"], ["y"], {"order": 6, "hankel_rows": 20, "validation_start": 600.0})
    from mcap.reader import make_reader

    rows = []
    with open(DATA / "mcap" / "cartpole_simulation_example.mcap", "rb") as fh:
        for _, _, message in make_reader(fh).iter_messages(topics=["/cartpole/state"]):
            rows.append(json.loads(message.data))
    ch = {k: [row[k] for row in rows] for k in ("cart_acceleration", "pole_angle", "pole_angular_velocity")}
    out["cartpole"] = ({"name": "cartpole", "dt": 0.1, "channels": ch}, ["cart_acceleration"],
                       ["pole_angle", "pole_angular_velocity"],
                       {"order": 4, "hankel_rows": 10, "validation_start": 26.0})
    return out


@pytest.mark.skipif(not (DATA / "daisy" / "robot_arm.dat").exists(), reason="shared data not available")
def test_batch_mode_on_real_records_through_the_api(api: httpx.Client) -> None:
    # measured (bench/subspace_peers.py, same splits): Silverbox 85.9 % (peers 85.7 %), robot_arm 92.6 %
    # (SIPPY N4SID 94.7, MOESP 87.2, CVA 90.0, nfoursid 94.8), cart-pole (pole angle, angular velocity
    # from the cart acceleration) 97.0 / 95.8 %
    jobs = {}
    for name, (body, refs, outs, params) in _real_records().items():
        record = upload_json(api, body)
        spec = {"kind": "closed_loop_subspace", "record_id": record["id"], "references": refs,
                "outputs": outs, "params": params | {"mode": "batch"}}
        r = api.post("/v1/jobs", json=spec)
        assert r.status_code == 202, r.text
        jobs[name] = r.json()["id"]
        if name == "robot_arm":  # forgetting 'auto' without a mode: the stationarity test picks batch
            spec["params"] = params | {"forgetting": "auto"}
            r = api.post("/v1/jobs", json=spec)
            assert r.status_code == 202, r.text
            auto_id = r.json()["id"]
    job = wait_for(api, auto_id, timeout=180)
    assert job["status"] == "succeeded", job.get("error")
    doc = api.get(f"/v1/jobs/{auto_id}/result").json()
    assert doc["mode"] == "batch" and doc["info"]["stationarity"]["stationary"] is True
    assert doc["info"]["stationarity"]["windows"] == 2 and doc["fit_percent"][0] >= 90.0
    for name, job_id in jobs.items():
        job = wait_for(api, job_id, timeout=180)
        assert job["status"] == "succeeded", (name, job.get("error"))
        doc = api.get(f"/v1/jobs/{job_id}/result").json()
        assert doc["mode"] == "batch" and min(doc["fit_percent"]) > 0, (name, doc["fit_percent"])
        if name == "robot_arm":
            assert doc["fit_percent"][0] >= 90.0, doc["fit_percent"]
        if name == "silverbox":  # n = 4 but one resonance: the other pair is dropped, no low-damping mode
            assert len(doc["modes"]) == 1 and len(doc["dropped_modes"]) == 1
            assert doc["modes"][0]["mean_frequency_hz"] == pytest.approx(69.6, abs=0.3)
            assert all(m["mean_damping_ratio"] > 0.01 for m in doc["modes"])
        names = {c["name"] for c in api.get(f"/v1/jobs/{job_id}/curves").json()["curves"]}
        assert names == {"simulated_output", "residuals", "singular_values"}
        r = api.get(f"/v1/jobs/{job_id}/artifacts/state_space.npz")
        with np.load(io.BytesIO(r.content)) as npz:
            assert npz["A"].shape == (doc["info"]["order_after_check"],) * 2
    # a record too short for the batch estimate before validation_start: 422 naming the parameter
    spec["params"] = {"order": 4, "hankel_rows": 20, "mode": "batch", "validation_start": 5.0}
    assert_problem(api.post("/v1/jobs", json=spec), 422, "hankel_rows", "estimation samples")
