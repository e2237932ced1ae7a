"""The ``lp_check`` job kind: params, submission check, compute/document/curves on a known system."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import signal

from service.kinds.base import Curve, JobContext, RecordInfo, SubmissionError
from service.kinds.lp_check import KIND, LpCheckParams
from sysid._jsonable import jsonable


def _record(N=600, dt=0.02):
    rng = np.random.default_rng(0)
    bb, aa = signal.butter(4, 3.0, fs=1 / dt)
    u = signal.lfilter(bb, aa, rng.standard_normal(N))
    a = [1.0, 2 * 0.1 * 2 * np.pi, (2 * np.pi) ** 2]
    _, y, _ = signal.lsim(([(2 * np.pi) ** 2 / 3.0, (2 * np.pi) ** 2], a), u, dt * np.arange(N))
    return u, y


def _ctx(params: LpCheckParams, u, y, dt=0.02) -> JobContext:
    return JobContext(
        job_id="j1",
        record_id="r1",
        dt=dt,
        t0=0.0,
        channels={"u": u, "y": y},
        inputs=["u"],
        outputs=["y"],
        references=[],
        params=params,
    )


def test_params_defaults_are_the_library_defaults():
    p = LpCheckParams(p=4, q=2)
    assert p.model_dump() == {
        "p": 4,
        "q": 2,
        "b0": 1.0,
        "nonnegative": False,
        "integration": "spline",
        "initial_conditions": "auto",
        "zero_tol": 0.01,
        "refit": True,
        "domain": "continuous",
        "filter": "auto",
        "bandwidth_hz": None,
        "detrend": "auto",
    }
    with pytest.raises(ValidationError, match="must not exceed p"):
        LpCheckParams(p=2, q=3)
    with pytest.raises(ValidationError):
        LpCheckParams(p=2, q=1, dt=0.1)  # dt comes from the record
    with pytest.raises(ValidationError):
        LpCheckParams(p=2, q=1, integration="simpson")


def test_order_bound_is_the_library_bound():
    from sysid.lp_check import MAX_ORDER

    LpCheckParams(p=MAX_ORDER, q=MAX_ORDER)
    with pytest.raises(ValidationError):
        LpCheckParams(p=MAX_ORDER + 1, q=0)


def test_check_refuses_short_records_and_bandwidth_above_nyquist():
    rec = RecordInfo(id="r1", n_samples=20, dt=0.02, channels=("u", "y"), summary={})
    with pytest.raises(SubmissionError, match="needs at least"):
        KIND.check(rec, ["u"], ["y"], [], LpCheckParams(p=4, q=2))
    rec = RecordInfo(id="r1", n_samples=2000, dt=0.02, channels=("u", "y"), summary={})
    with pytest.raises(SubmissionError, match="Nyquist"):
        KIND.check(rec, ["u"], ["y"], [], LpCheckParams(p=4, q=2, bandwidth_hz=30.0))
    KIND.check(rec, ["u"], ["y"], [], LpCheckParams(p=4, q=2))


def test_compute_document_curves():
    u, y = _record()
    params = LpCheckParams(p=4, q=2, b0=(2 * np.pi) ** 2)
    ctx = _ctx(params, u, y)
    result = KIND.compute(ctx)
    doc = KIND.document(result)
    json.dumps(jsonable(doc), allow_nan=False)
    assert doc["detected_order"] == {"n": 2, "r": 1}
    np.testing.assert_allclose(doc["refit"]["a"], [1.0, 0.4 * np.pi, (2 * np.pi) ** 2], rtol=0.01)
    curves = {c.name: c for c in KIND.curves(result, ctx)}
    assert set(curves) == {"equation_error", "simulated_output", "coefficients"}
    assert curves["equation_error"].x_label == "time" and list(curves["equation_error"].series) == [
        "equation_error"
    ]
    assert list(curves["simulated_output"].series) == ["measured", "simulated"]
    assert list(curves["coefficients"].series) == ["overparameterised", "refit"]
    assert curves["coefficients"].x.shape == (8,)  # a4..a0, b0..b2
    for c in curves.values():
        Curve.to_npz_bytes(c)  # shapes consistent


def test_two_inputs_compute_and_check():
    u, y = _record()
    rng = np.random.default_rng(1)
    bb, aa = signal.butter(4, 3.0, fs=50.0)
    u2 = signal.lfilter(bb, aa, rng.standard_normal(u.size))
    a = [1.0, 2 * 0.1 * 2 * np.pi, (2 * np.pi) ** 2]
    y = y + signal.lsim(([-5.0, 20.0], a), u2, 0.02 * np.arange(u.size))[1]
    params = LpCheckParams(p=3, q=[1, 1], b0=(2 * np.pi) ** 2)
    ctx = JobContext(
        job_id="j1", record_id="r1", dt=0.02, t0=0.0, channels={"u": u, "u2": u2, "y": y},
        inputs=["u", "u2"], outputs=["y"], references=[], params=params,
    )
    doc = KIND.document(KIND.compute(ctx))
    assert doc["detected_order"] == {"n": 2, "r": [1, 1]}
    np.testing.assert_allclose(doc["refit"]["b"][1], [20.0, -5.0], rtol=0.02)
    rec = RecordInfo(id="r1", n_samples=600, dt=0.02, channels=("u", "u2", "y"), summary={})
    with pytest.raises(SubmissionError, match="q holds 3 values for 2 inputs"):
        KIND.check(rec, ["u", "u2"], ["y"], [], LpCheckParams(p=3, q=[1, 1, 1]))
    with pytest.raises(SubmissionError, match="discrete domain takes one input"):
        KIND.check(rec, ["u", "u2"], ["y"], [], LpCheckParams(p=3, q=1, domain="discrete"))
    with pytest.raises(ValidationError, match="at least one input"):
        LpCheckParams(p=3, q=1, b0=[None, None])
