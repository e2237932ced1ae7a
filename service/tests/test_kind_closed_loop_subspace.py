"""The ``closed_loop_subspace`` job kind: params, submission check, compute/document/curves/artifacts."""

from __future__ import annotations

import dataclasses
import io
import json

import numpy as np
import pytest
from pydantic import ValidationError

from service.kinds.base import JobContext, RecordInfo, SubmissionError
from service.kinds.closed_loop_subspace import KIND, ClosedLoopSubspaceParams
from sysid._jsonable import jsonable
from sysid.subspace.examples import two_link_arm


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
                              "horizon": 0.0, "forget_at": None}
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
    for c in curves.values():
        c.to_npz_bytes()  # shapes consistent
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
    import sysid.subspace

    monkeypatch.setattr(sysid.subspace, "PROGRESS_CHUNK", 4000)
    _, ctx = _ctx(ClosedLoopSubspaceParams(order=4, hankel_rows=10), with_u=False, n=12_000)
    seen: list[tuple[float, str]] = []
    KIND.compute(dataclasses.replace(ctx, report=lambda fraction, stage: seen.append((fraction, stage))))
    tracking = [f for f, stage in seen if stage == "tracking"]
    assert len(tracking) == 4 and tracking[0] == 0.05 and tracking[-1] == pytest.approx(0.9)  # 3 chunks
    assert np.all(np.diff([f for f, _ in seen]) > 0) and seen[-1] == (0.95, "writing results")
