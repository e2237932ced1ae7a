"""The stored result document of each kind is the same whichever way ``jsonable`` checks its arrays.

``sysid._jsonable.jsonable`` has fast paths (a real array whose values are all finite goes through
``tolist()`` without a per-leaf walk); here a reference walk that converts every leaf one by one replaces
it in every module that uses it, and the stored bytes (``worker.tasks._result_bytes`` of the enveloped
document) and the model document of each kind must parse to the same values.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np
import orjson
import pytest
import scipy.signal

from service.kinds.base import JobContext, model_document
from service.kinds.closed_loop_subspace import KIND as SUBSPACE
from service.kinds.closed_loop_subspace import ClosedLoopSubspaceParams
from service.kinds.lp_check import KIND as LP_CHECK
from service.kinds.lp_check import LpCheckParams
from service.kinds.order_sweep import KIND as ORDER_SWEEP
from service.kinds.order_sweep import OrderSweepParams
from sysid import _jsonable
from sysid.subspace.examples import two_link_arm
from worker.tasks import _result_bytes, _result_document


def _reference(value: Any) -> Any:
    """Every leaf converted on its own: no fast path for arrays (the behaviour ``jsonable`` promises)."""
    if value is None or isinstance(value, (bool, np.bool_, str)):
        return bool(value) if isinstance(value, np.bool_) else value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, (complex, np.complexfloating)):
        return {"real": _reference(float(value.real)), "imag": _reference(float(value.imag))}
    if isinstance(value, np.ndarray):
        return [_reference(v) for v in value] if value.ndim else _reference(value[()])
    if isinstance(value, dict):
        return {str(k): _reference(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_reference(v) for v in value]
    if hasattr(value, "to_dict"):
        return _reference(value.to_dict())
    raise TypeError(type(value).__name__)


def _use_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    fast = _jsonable.jsonable
    for module in list(sys.modules.values()):
        if getattr(module, "jsonable", None) is fast:
            monkeypatch.setattr(module, "jsonable", _reference)


def _strict(data: bytes) -> Any:
    """Parse the stored JSON, refusing NaN/Infinity (the document must be valid JSON)."""
    def refuse(token: str) -> None:
        raise ValueError(f"non-JSON constant {token}")

    return json.loads(data, parse_constant=refuse)


def _sweep_record(unstable: bool) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    u = rng.standard_normal(2000)
    den = [1.0, -2.05, 1.1] if unstable else [1.0, -1.5, 0.7]  # the unstable one: a diverging fit
    y = scipy.signal.lfilter([0.0, 1.0, 0.5], den, u) + 0.05 * rng.standard_normal(u.size)
    return {"u": u, "y": y / np.max(np.abs(y))}


def _lp_record() -> dict[str, np.ndarray]:
    dt, n = 0.02, 800
    rng = np.random.default_rng(0)
    bb, aa = scipy.signal.butter(4, 3.0, fs=1 / dt)
    u = scipy.signal.lfilter(bb, aa, rng.standard_normal(n))
    a = [1.0, 2 * 0.1 * 2 * np.pi, (2 * np.pi) ** 2]
    _, y, _ = scipy.signal.lsim(([(2 * np.pi) ** 2 / 3.0, (2 * np.pi) ** 2], a), u, dt * np.arange(n))
    return {"u": u, "y": y}


def _arm() -> dict[str, np.ndarray]:
    rec = two_link_arm(0, snr=50, n_samples=1500)
    return ({f"r{i}": rec.r[:, i] for i in range(2)} | {f"y{i}": rec.y[:, i] for i in range(4)}
            | {f"u{i}": rec.u[:, i] for i in range(2)}), rec.dt


def _cases() -> list[tuple[str, Any, JobContext]]:
    arm, arm_dt = _arm()
    arm_roles = {"inputs": ["u0", "u1"], "outputs": [f"y{i}" for i in range(4)], "references": ["r0", "r1"]}
    cases = []
    for unstable in (False, True):
        cases.append((f"order_sweep{'_unstable' if unstable else ''}", ORDER_SWEEP,
                      JobContext("j1", "r1", 0.01, 0.0, _sweep_record(unstable), ["u"], ["y"], [],
                                 OrderSweepParams(max_order=6))))
    sweep = _sweep_record(False)
    validated = JobContext("j1", "r1", 0.01, 0.0, sweep, ["u"], ["y"], [], OrderSweepParams(max_order=4))
    cases.append(("order_sweep_validated", ORDER_SWEEP, validated.with_validation(
        {"record_id": "r1", "split_index": 1500, "horizon": 1}, lambda rid: (sweep, {"t0": 0.0}))))
    cases.append(("lp_check", LP_CHECK,
                  JobContext("j1", "r1", 0.02, 0.0, _lp_record(), ["u"], ["y"], [], LpCheckParams(p=2, q=0))))
    for mode in ("recursive", "batch"):
        cases.append((f"closed_loop_subspace_{mode}", SUBSPACE,
                      JobContext("j1", "r1", arm_dt, 0.0, arm, **arm_roles,
                                 params=ClosedLoopSubspaceParams(order=4, hankel_rows=10, mode=mode))))
    return cases


def _stored(kind: Any, ctx: JobContext) -> tuple[bytes, dict[str, Any] | None]:
    result = kind.compute(ctx)
    job = {"kind": kind.name, "id": ctx.job_id, "record_id": ctx.record_id, "inputs": ctx.inputs,
           "outputs": ctx.outputs, "references": ctx.references, "params": ctx.params.model_dump()}
    stored = _result_bytes(_result_document(job, kind.document(result), 0.25))
    models = getattr(result, "models", None)
    return stored, (model_document(models, ctx) if models else None)


@pytest.mark.parametrize("name,kind,ctx", _cases(), ids=lambda v: v if isinstance(v, str) else "")
def test_stored_result_document_equals_the_reference_walk(name, kind, ctx, monkeypatch):
    fast_bytes, fast_model = _stored(kind, ctx)
    _use_reference(monkeypatch)
    ref_bytes, ref_model = _stored(kind, ctx)
    fast, ref = _strict(fast_bytes), _strict(ref_bytes)
    assert fast == ref
    assert fast_model == ref_model
    if fast_model is not None:
        _strict(json.dumps(fast_model, allow_nan=False).encode())
    if name == "order_sweep_unstable":  # the diverging simulation's NaN fit is stored as null
        assert fast["model"]["fit_percent"] is None and b'"fit_percent":null' in fast_bytes


@pytest.mark.parametrize("value", [
    np.array([1.5, np.nan, -np.inf]), np.array([[1.0, 2.0], [np.inf, 4.0]]), np.array([1e308, 1e308]),
    np.array([-1e308, -1e308, 1e308]), np.array(np.nan), np.array(2.5), np.array([]), np.zeros((0, 3)),
    np.arange(6, dtype=np.float32).reshape(2, 3) / 7, np.r_[np.ones(300), np.nan], np.linspace(0, 1, 300),
    np.array([1, 2], dtype=np.int16), np.array([True, False]), np.array([1 + 2j, np.nan]),
    {"a": np.array([0.1, np.nan]), 3: [np.float64(np.inf), np.int64(7), (np.float32(0.5),)]},
])
def test_jsonable_matches_the_reference_walk(value):
    out = _jsonable.jsonable(value)
    assert out == _reference(value)
    assert orjson.loads(orjson.dumps(out)) == out  # plain Python values only
