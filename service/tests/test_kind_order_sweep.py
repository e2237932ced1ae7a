"""The ``order_sweep`` job kind as the worker runs it: compute, result document and stored curves."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest
import scipy.signal

from service.kinds.base import Curve, JobContext
from service.kinds.order_sweep import KIND, OrderSweepParams


def _record(N: int = 3000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(N)
    y = scipy.signal.lfilter([0.0, 1.0, 0.5], [1.0, -1.5, 0.7], u) + 0.05 * rng.standard_normal(N)
    return u, y


def _job(params: OrderSweepParams, u: np.ndarray, y: np.ndarray) -> tuple[object, JobContext]:
    ctx = JobContext("j1", "r1", 0.01, 0.0, {"u": u, "y": y}, ["u"], ["y"], [], params)
    return KIND.compute(ctx), ctx


def test_stored_curves_load_as_numpys_own_npz(tmp_path):
    u, y = _record()
    result, ctx = _job(OrderSweepParams(max_order=8), u, y)
    curves = KIND.curves(result, ctx)
    assert {c.name for c in curves} >= {"loss", "residuals", "frequency_response", "step_response"}
    for c in curves:
        data = c.to_npz_bytes()
        assert zipfile.ZipFile(io.BytesIO(data)).testzip() is None
        reference = io.BytesIO()  # what np.savez writes for the same arrays
        # the time curves' axis is the record's: stored as its grid (t0, dt, first sample, samples)
        on_grid = c.name in {"residuals", "simulated_output"}
        x = ({"x_grid": np.array([*c.x_grid, len(c.x)], dtype=np.float64)} if on_grid
             else {"x": np.asarray(c.x, dtype=np.float64)})
        np.savez(reference, meta=np.array(json.dumps({"name": c.name, "x_label": c.x_label,
                                                        "labels": list(c.series), "units": c.units,
                                                        "description": c.description})),
                 **x, **{f"s{i}": np.asarray(v, dtype=np.float64) for i, v in enumerate(c.series.values())})
        reference.seek(0)
        with np.load(io.BytesIO(data), allow_pickle=False) as got, np.load(reference) as want:
            assert list(got.keys()) == list(want.keys())
            for k in want:
                assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape
                np.testing.assert_array_equal(got[k], want[k])
        path = tmp_path / f"{c.name}.npz"
        path.write_bytes(data)
        back = Curve.load(path)
        assert back.name == c.name and back.units == c.units and list(back.series) == list(c.series)
        assert back.x.tobytes() == np.asarray(c.x, dtype=np.float64).tobytes()
        for k, v in c.series.items():
            np.testing.assert_array_equal(back.series[k], v)


def test_library_sweep_leaves_the_diagnostics_for_first_use_and_the_job_reads_them_all():
    # the library call computes the selected model's diagnostics only when read; the job's document and
    # curves show them all, so the kind reads them once (under its own progress stage), and what a caller
    # asks for later is the same value, not a recomputation
    import sysid
    from sysid.arx import fit_diagnostics

    u, y = _record()
    r = sysid.order_sweep(u, y, max_order=6, dt=0.01)
    lazy = ("tests", "simulated", "fit", "frequency_data", "residuals")
    assert not any(k in r.model._cache for k in lazy)
    fr = r.model.frequency_data  # asked for: computed now, on the selected model only
    assert "frequency_data" in r.model._cache and "tests" not in r.model._cache
    m = r.model
    ref = fit_diagnostics(m.arx_model, u, y, std_errors=m.std_errors, covariance=m.covariance, t0=0.0)
    np.testing.assert_allclose(fr.empirical, ref.frequency_data.empirical, rtol=1e-10)
    np.testing.assert_allclose(r.model.residuals, ref.residuals, rtol=1e-10, atol=1e-12 * np.std(y))
    assert r.model.whiteness["p_value"] == pytest.approx(ref.whiteness["p_value"], rel=1e-8, abs=1e-15)
    assert r.model.frequency_data is fr

    stages = []
    ctx = JobContext("j1", "r1", 0.01, 0.0, {"u": u, "y": y}, ["u"], ["y"], [], OrderSweepParams(max_order=6),
                     report=lambda f, s: stages.append(s))
    result = KIND.compute(ctx)
    sweep = result.result["y"]  # one sweep per output
    assert stages[-1] == f"diagnostics of order {sweep.selected_order}"
    cache = sweep.model._cache
    assert all(k in cache for k in lazy)  # the job computed every diagnostic inside compute ...
    computed = {k: cache[k] for k in lazy}
    doc = KIND.document(result)
    KIND.curves(result, ctx)
    assert all(cache[k] is computed[k] for k in lazy)  # ... and the document and curves reuse them
    assert doc["model"]["whiteness"] == json.loads(json.dumps(computed["tests"]["whiteness"]))
