"""Min-max thinning keeps every bucket's extremes and never exceeds its budget."""

from __future__ import annotations

import numpy as np

from service.curves import thin


def test_thin_keeps_each_bucket_min_and_max_of_every_series():
    rng = np.random.default_rng(1)
    a = np.cumsum(rng.standard_normal(10_001))
    b = rng.standard_normal(10_001)
    b[5000] = 40.0
    idx = thin({"a": a, "b": b}, 400)
    assert len(idx) == 400 and np.all(np.diff(idx) > 0)
    edges = np.linspace(0, len(a), (400 - 2) // 4 + 1).round().astype(int)
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        for s in (a, b):
            kept = s[idx[(idx >= lo) & (idx < hi)]]
            assert kept.max() == s[lo:hi].max() and kept.min() == s[lo:hi].min()
    assert 5000 in idx


def test_thin_short_curves_untouched_and_nan_tolerated():
    assert thin({"a": np.arange(10.0)}, 10) is None
    x = np.sin(np.arange(1000.0))
    x[:300] = np.nan
    idx = thin({"a": x}, 50)
    assert len(idx) == 50 and np.nanmax(x[idx]) == np.nanmax(x)


def test_thin_keeps_the_end_points_and_returns_as_many_points_as_asked():
    x = np.sin(0.01 * np.arange(2000.0))  # smooth: most buckets' extremes are their own end points
    for max_points in (4, 7, 51, 100, 999, 1999):
        idx = thin({"a": x}, max_points)
        assert idx[0] == 0 and idx[-1] == 1999 and len(idx) == max_points, max_points
        assert np.all(np.diff(idx) > 0)
    idx = thin({"a": x, "b": -x, "c": x**2}, 4)  # fewer than 2 x series + 2: that many are allowed
    assert idx[0] == 0 and idx[-1] == 1999 and len(idx) <= 8


def test_a_curve_on_a_time_grid_is_stored_as_the_grid_and_loads_bit_for_bit():
    """A slice of a record's time axis (``t0 + dt * arange(N)``) is stored as (t0, dt, first, n); the
    loaded axis equals the array bit for bit. A grid that does not give ``x`` exactly stores ``x``."""
    import io

    from service.kinds.base import Curve

    for t0, dt, first in [(0.0, 0.01, 0), (3.7, 1e-3, 41), (1e4 + 0.1, 1 / 3, 7)]:
        x = (t0 + dt * np.arange(10_000))[first:]
        series = {"y": np.sin(x)}
        on_grid = Curve("c", "time", x, series, x_grid=(t0, dt, first))
        plain = Curve("c", "time", x, series)
        stored = on_grid.to_npz_bytes()
        assert len(stored) < len(plain.to_npz_bytes()) - 7 * x.size
        back = Curve.load(io.BytesIO(stored))
        assert back.x.dtype == np.float64 and back.x.tobytes() == x.tobytes()
        assert back.series["y"].tobytes() == series["y"].tobytes()
        wrong = Curve("c", "time", x, series, x_grid=(t0, dt, first + 1)).to_npz_bytes()
        assert wrong == plain.to_npz_bytes()
