"""The validation part common to every kind (``JobKind.model_of``): a split record, the model document."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import signal

from service.kinds.base import JobContext, Validated
from service.kinds.lp_check import KIND as LP_CHECK
from service.kinds.lp_check import LpCheckParams
from service.kinds.order_sweep import KIND as ORDER_SWEEP
from service.kinds.order_sweep import OrderSweepParams


def _ctx(params, channels, inputs, outputs, dt, plan) -> JobContext:
    ctx = JobContext(
        job_id="j1",
        record_id="r1",
        dt=dt,
        t0=0.0,
        channels=channels,
        inputs=inputs,
        outputs=outputs,
        references=[],
        params=params,
    )
    return ctx.with_validation(
        plan, lambda rid: ({k: v[::-1].copy() for k, v in channels.items()}, {"t0": 5.0})
    )


def test_lp_check_validation_fit_is_an_independent_lsim_of_its_model():
    dt, N = 0.02, 1500
    rng = np.random.default_rng(0)
    bb, aa = signal.butter(4, 3.0, fs=1 / dt)
    u = signal.lfilter(bb, aa, rng.standard_normal(N)) + 1.0
    a = [1.0, 2 * 0.1 * 2 * np.pi, (2 * np.pi) ** 2]
    _, y, _ = signal.lsim(([(2 * np.pi) ** 2 / 3.0, (2 * np.pi) ** 2], a), u - 1.0, dt * np.arange(N))
    y = y + 2.0 + 0.002 * rng.standard_normal(N)
    ctx = _ctx(
        LpCheckParams(p=4, q=2),
        {"u": u, "y": y},
        ["u"],
        ["y"],
        dt,
        {"record_id": "r1", "split_index": 1000, "horizon": 1},
    )
    assert ctx.channels["u"].size == 1000 and ctx.validation.t0 == pytest.approx(20.0)
    r = LP_CHECK.compute(ctx)
    assert isinstance(r, Validated) and r.domain == "continuous"  # the kind's result shows through
    doc = LP_CHECK.document(r)
    v = doc["validation"]
    fit = r.refit
    _, ys, _ = signal.lsim((fit.b[::-1], fit.a), u[1000:] - r.offsets["u"], dt * np.arange(500))
    ys = ys + r.offsets["y"]
    ref = 100 * (1 - np.linalg.norm(y[1000:] - ys) / np.linalg.norm(y[1000:] - y[1000:].mean()))
    assert v["fit_percent"] == pytest.approx(ref, abs=1e-6) and ref > 80
    assert v["source"] == {"record_id": "r1", "split_index": 1000, "start_time": pytest.approx(20.0)}
    names = {c.name for c in LP_CHECK.curves(r, ctx)}
    assert {"compare", "validation_residuals", "simulated_output"} <= names
    model = json.loads(LP_CHECK.artifacts(r, ctx)["model.json"])["models"][0]
    assert model["type"] == "transfer_function" and model["domain"] == "continuous"
    np.testing.assert_allclose(model["den"], np.asarray(fit.a) / fit.a[0], rtol=1e-12)


def test_validation_record_is_loaded_and_a_job_without_validation_is_unchanged():
    rng = np.random.default_rng(1)
    u = rng.standard_normal(1200)
    y = signal.lfilter([0, 1.0, 0.5], [1, -1.5, 0.7], u) + signal.lfilter(
        [1.0], [1, -1.5, 0.7], 0.01 * rng.standard_normal(1200)
    )
    ch = {"u": u, "y": y}
    ctx = _ctx(
        OrderSweepParams(max_order=4),
        ch,
        ["u"],
        ["y"],
        0.1,
        {"record_id": "r2", "split_index": None, "horizon": 3},
    )
    r = ORDER_SWEEP.compute(ctx)
    d = ORDER_SWEEP.document(r)
    assert d["validation"]["source"] == {"record_id": "r2"} and d["validation"]["n_samples"] == 1200
    assert d["validation"]["prediction_horizon"] == 3
    plain = _ctx(OrderSweepParams(max_order=4), ch, ["u"], ["y"], 0.1, None)
    assert plain.validation is None
    d0 = ORDER_SWEEP.document(ORDER_SWEEP.compute(plain))
    assert "validation" not in d0 and d0["selected_order"] == 2
