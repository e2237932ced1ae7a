"""The ``closed_loop_subspace`` job kind: params, submission check, compute/document/curves/artifacts."""

from __future__ import annotations

import dataclasses
import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from service.kinds.base import COMPUTE_SHARE, COMPUTE_START, Curve, JobContext, RecordInfo, SubmissionError
from service.kinds.closed_loop_subspace import KIND, ClosedLoopSubspaceParams, store_step
from sysid._jsonable import jsonable
from sysid.subspace.examples import two_link_arm

DATA = Path(__file__).resolve().parents[2] / ".." / "shared" / "data"


def _ctx(params, with_u=True, n=3000):
    rec = two_link_arm(0, snr=50, n_samples=n)
    ch = {f"r{i}": rec.r[:, i] for i in range(2)} | {f"y{i}": rec.y[:, i] for i in range(4)}
    ch |= {f"u{i}": rec.u[:, i] for i in range(2)}
    return rec, JobContext(job_id="j1", record_id="r1", dt=rec.dt, t0=0.0, channels=ch,
                           inputs=["u0", "u1"] if with_u else [], outputs=[f"y{i}" for i in range(4)],
                           references=["r0", "r1"], params=params)


def test_params_defaults_are_the_library_defaults():
    p = ClosedLoopSubspaceParams(order=4, hankel_rows=20)
    assert p.model_dump() == {"order": 4, "hankel_rows": 20, "forgetting": 0.98, "tracker": "api",
                              "feedback": None, "projection_forgetting": None, "b_route": "auto",
                              "horizon": 0.0, "mode": "recursive", "weighting": "cva", "mode_check": True,
                              "refine": False, "feedthrough": True,
                              "validation_start": None, "store_every": None, "store_precision": "float32",
                              "forget_at": None}
    with pytest.raises(ValidationError):
        ClosedLoopSubspaceParams(order=4, hankel_rows=20, dt=0.1)
    assert ClosedLoopSubspaceParams(order=4, hankel_rows=20, forget_at=[1, 2.5]).forget_at == [1.0, 2.5]
    for bad in ([-1.0], [float("nan")], ["1"], 1.0):
        with pytest.raises(ValidationError, match="forget_at"):
            ClosedLoopSubspaceParams(order=4, hankel_rows=20, forget_at=bad)
    with pytest.raises(ValidationError):
        ClosedLoopSubspaceParams(order=4, hankel_rows=20, tracker="svd")
    with pytest.raises(ValidationError):
        ClosedLoopSubspaceParams(hankel_rows=20)


def test_check_refuses_what_the_record_cannot_support():
    rec = RecordInfo(id="r1", n_samples=150, dt=0.01, channels=("r", "y"), summary={})
    with pytest.raises(SubmissionError, match="need at least"):
        KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20))
    rec = RecordInfo(id="r1", n_samples=5000, dt=0.01, channels=("r", "y"), summary={})
    with pytest.raises(SubmissionError, match="after the end of record"):
        KIND.check(rec, [], ["y"], ["r"],
                   ClosedLoopSubspaceParams(order=4, hankel_rows=20, forget_at=[10, 50]))
    with pytest.raises(SubmissionError, match="at least order"):
        KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=8, hankel_rows=5))
    with pytest.raises(SubmissionError, match="feedback"):
        KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20,
                                                                   feedback=[[1.0, 2.0]]))
    with pytest.raises(SubmissionError, match="horizon needs tracker 'trend'"):
        KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20, horizon=20))
    KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20))
    KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20, tracker="trend",
                                                               horizon=20))


def test_compute_document_curves_artifacts():
    rec, ctx = _ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=10))
    result = KIND.compute(ctx)
    doc = KIND.document(result)
    text = json.dumps(jsonable(doc), allow_nan=False)
    assert "frequency_hz" not in doc and len(text) < 10_000
    assert "params" not in doc and doc["resolved_params"]["b_route"] == "direct"
    assert doc["warnings"] == list(result.warnings) == []  # a well-posed record: nothing to warn about
    fd, _ = rec.true_modes()
    s = doc["settled_index"]
    assert doc["modes"][1]["mean_frequency_hz"] == pytest.approx(fd[s:, 1].mean(), rel=0.01)
    assert np.allclose(doc["feedback"], rec.feedback, atol=5e-3 * np.abs(rec.feedback).max())  # SNR 50 in y
    curves = {c.name: c for c in KIND.curves(result, ctx)}
    assert set(curves) == {"frequency", "damping", "open_loop_frequency", "open_loop_damping",
                           "simulated_output", "residuals"}
    assert list(curves["frequency"].series) == ["mode_1", "mode_2"]
    assert curves["frequency"].units["mode_1"] == "Hz"
    assert set(curves["residuals"].series) == {"y0", "y1", "y2", "y3"}
    for c in curves.values():  # the time axis is the record's: stored as its grid, loaded bit for bit
        stored = c.to_npz_bytes()
        with np.load(io.BytesIO(stored)) as z:
            assert "x_grid" in z.files and "x" not in z.files
        assert Curve.load(io.BytesIO(stored)).x.tobytes() == np.asarray(c.x, dtype=float).tobytes()
    files = KIND.artifacts(result, ctx)
    with np.load(io.BytesIO(files["state_space.npz"])) as z:
        assert z["A"].shape == (3000, 4, 4) and z["B"].shape == (3000, 4, 2) and z["C"].shape == (3000, 4, 4)


def test_without_inputs_no_open_loop_curves():
    _, ctx = _ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=10), with_u=False)
    result = KIND.compute(ctx)
    names = {c.name for c in KIND.curves(result, ctx)}
    assert "open_loop_frequency" not in names and "frequency" in names
    assert KIND.document(result)["open_loop"] is None


def test_compute_reports_progress_while_tracking(monkeypatch):
    # no clock involved: the per-sample loop reports after each chunk of samples, so the sequence of
    # (fraction, stage) is exact; chunks of 4000 samples on 12 000 (the loop starts at sample M - 1)
    subspace = sys.modules["sysid.subspace"]
    monkeypatch.setattr(subspace, "PROGRESS_CHUNK", 4000)
    N, M = 12_000, 10
    _, ctx = _ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=M), with_u=False, n=N)
    seen: list[tuple[float, str]] = []
    KIND.compute(dataclasses.replace(ctx, report=lambda fraction, stage: seen.append((fraction, stage))))
    stops = [min(N, start + 4000) for start in range(M - 1, N, 4000)]  # 4009, 8009, 12000
    computed = [0.0] + [0.9 * stop / N for stop in stops] + [1.0]  # the kind's fractions (COMPUTE_END 0.9)
    expected = [(COMPUTE_START + COMPUTE_SHARE * f, "tracking") for f in computed[:-1]]
    expected.append((COMPUTE_START + COMPUTE_SHARE, "modes and validation"))
    assert [stage for _, stage in seen] == [stage for _, stage in expected], seen
    np.testing.assert_allclose([f for f, _ in seen], [f for f, _ in expected], rtol=1e-12)
    # never backwards, and at most the worker's own "building curves" (0.8) that follows
    assert np.all(np.diff([f for f, _ in seen]) > 0) and seen[-1][0] <= 0.8


def _silverbox_ctx(params, n=12_000):
    """A Silverbox stretch (multisine part) as a job context; None when the data are not there."""
    path = DATA / "benchmarks" / "SNLS80mV.csv"
    if not path.exists():
        return None
    a = np.genfromtxt(path, delimiter=",", skip_header=1, max_rows=40_000 + n)[40_000:, :2]
    return JobContext(job_id="j1", record_id="r1", dt=2**14 / 1e7, t0=0.0,
                      channels={"V1": a[:, 0], "V2": a[:, 1]}, inputs=[], outputs=["V2"],
                      references=["V1"], params=params)


def test_batch_mode_on_silverbox_drops_the_unsupported_mode_and_reports_stages():
    ctx = _silverbox_ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=20, mode="batch",
                                                  validation_start=10_000 * 2**14 / 1e7))
    if ctx is None:
        pytest.skip("Silverbox data not available")
    seen: list[tuple[float, str]] = []
    result = KIND.compute(dataclasses.replace(ctx, report=lambda f, stage: seen.append((f, stage))))
    assert np.all(np.diff([f for f, _ in seen]) > 0) and max(f for f, _ in seen) <= 0.8
    assert [s for _, s in seen][:3] == ["batch projection", "batch projection", "mode check"]
    doc = KIND.document(result)
    json.dumps(jsonable(doc), allow_nan=False)
    # one resonance near 69.6 Hz (SIPPY N4SID/MOESP/CVA and nfoursid on 10 000 estimation samples:
    # 69.69 Hz, damping 0.049, fit 85.7 %, bench/subspace_peers.py); the second pair of n = 4 moves with
    # the Hankel rows and is dropped
    assert len(doc["modes"]) == 1 and doc["modes"][0]["mean_frequency_hz"] == pytest.approx(69.6, abs=0.3)
    assert doc["modes"][0]["mean_damping_ratio"] == pytest.approx(0.049, abs=0.005)
    assert len(doc["dropped_modes"]) == 1
    assert "moves with the Hankel rows" in doc["dropped_modes"][0]["reason"]
    assert doc["info"]["order_after_check"] == 2 and doc["fit_percent"][0] > 80.0
    assert any("dropped 1 mode" in w for w in doc["warnings"])
    curves = {c.name: c for c in KIND.curves(result, ctx)}
    assert set(curves) == {"simulated_output", "residuals", "singular_values"}
    with np.load(io.BytesIO(KIND.artifacts(result, ctx)["state_space.npz"])) as z:
        assert z["A"].shape == (2, 2) and z["C"].shape == (1, 2)
        np.testing.assert_allclose(np.sort(np.abs(np.linalg.eigvals(z["A"]))),
                                   np.sort(np.abs(np.linalg.eigvals(result.A))))


def test_batch_check_refuses_a_short_estimation_part():
    rec = RecordInfo(id="r1", n_samples=5000, dt=0.01, channels=("r", "y"), summary={})
    with pytest.raises(SubmissionError, match="needs at least 120 estimation samples"):
        KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20, mode="batch",
                                                                   validation_start=0.5))
    with pytest.raises(SubmissionError, match="after the end of record"):
        KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20, mode="batch",
                                                                   validation_start=60.0))
    KIND.check(rec, [], ["y"], ["r"], ClosedLoopSubspaceParams(order=4, hankel_rows=20, mode="batch"))


def test_stored_realisation_is_compact_and_runs():
    # float32, every sample: <= 200 bytes a sample for n = 4, 2 outputs, 2 references; the float32
    # realisation reproduces the float64 simulation; store_every thins and composes the basis changes
    import sysid.subspace._kernel as kernel

    rec, ctx = _ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=20), with_u=False, n=10_000)
    ctx = dataclasses.replace(ctx, outputs=["y0", "y1"])
    result = KIND.compute(ctx)
    raw = KIND.artifacts(result, ctx)["state_space.npz"]
    assert len(raw) / 10_000 <= 200, len(raw) / 10_000
    with np.load(io.BytesIO(raw)) as z:
        A, B, C, T = (z[k].astype(float) for k in ("A", "B", "C", "basis_change"))
        assert z["A"].dtype == np.float32 and len(z["sample_index"]) == 10_000
    v0 = result.settled_index
    r = np.ascontiguousarray(rec.r)
    x0 = np.linalg.lstsq(result.C[v0], result.measured_output[v0] - result.measured_output[v0:].mean(0),
                         rcond=None)[0]
    full = kernel.simulate(result.A, result.B, result.C, result.basis_change, r, x0, v0, 10_000, True)
    f32 = kernel.simulate(A, B, C, T, r, x0, v0, 10_000, True)
    assert np.abs(f32 - full)[v0:].max() <= 1e-3 * np.abs(full[v0:]).max()
    thin = KIND.artifacts(result, dataclasses.replace(ctx, params=ClosedLoopSubspaceParams(
        order=4, hankel_rows=20, store_every=10, store_precision="float64")))["state_space.npz"]
    with np.load(io.BytesIO(thin)) as z:
        idx, Tk = z["sample_index"], z["basis_change"]
        assert list(idx[:3]) == [0, 10, 20] and z["A"].dtype == np.float64
        expect = np.eye(4)
        for k in range(11, 21):
            expect = result.basis_change[k] @ expect
        np.testing.assert_allclose(Tk[2], expect, rtol=1e-10, atol=1e-12)
    assert store_step(188_000, None) == 4 and store_step(50_000, None) == 1 and store_step(10, 3) == 3


def test_forgetting_auto_on_silverbox_is_the_batch_estimate():
    # a time-invariant record: the stationarity test (4 windows of 3000 samples, modes within 1 %) picks
    # the batch estimate; stages "stationarity test" then "estimation", never backwards
    ctx = _silverbox_ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=20, forgetting="auto",
                                                  validation_start=10_000 * 2**14 / 1e7))
    if ctx is None:
        pytest.skip("Silverbox data not available")
    seen: list[tuple[float, str]] = []
    result = KIND.compute(dataclasses.replace(ctx, report=lambda f, stage: seen.append((f, stage))))
    stages = [s for _, s in seen]
    assert stages[0] == "stationarity test" and set(stages[1:-1]) == {"estimation"}, stages
    assert stages[-1] == "modes and validation" and np.all(np.diff([f for f, _ in seen]) > 0)
    doc = KIND.document(result)
    json.dumps(jsonable(doc), allow_nan=False)
    st = doc["info"]["stationarity"]
    assert st["stationary"] is True and st["windows"] == 4 and st["max_move"] < 0.02
    assert doc["mode"] == "batch" and doc["resolved_params"]["forgetting"] == "auto"
    assert doc["fit_percent"][0] > 80.0 and len(doc["modes"]) == 1
    assert {c.name for c in KIND.curves(result, ctx)} == {"simulated_output", "residuals", "singular_values"}
    with pytest.raises(ValidationError):
        ClosedLoopSubspaceParams(order=4, hankel_rows=20, forgetting="fast")
    with pytest.raises(ValidationError):
        ClosedLoopSubspaceParams(order=4, hankel_rows=20, forgetting=1.5)
