"""The ``order_sweep`` job kind as the worker runs it: compute, result document and stored curves."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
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
        np.savez(reference, meta=np.array(json.dumps({"name": c.name, "x_label": c.x_label,
                                                        "labels": list(c.series), "units": c.units,
                                                        "description": c.description})),
                 x=np.asarray(c.x, dtype=np.float64),
                 **{f"s{i}": np.asarray(v, dtype=np.float64) for i, v in enumerate(c.series.values())})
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
        np.testing.assert_array_equal(back.x, c.x)
        for k, v in c.series.items():
            np.testing.assert_array_equal(back.series[k], v)
