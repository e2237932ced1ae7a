"""Curves as the API serves them: min-max thinning for dashboards (every bucket's extremes kept), the
listing entry, and the JSON and CSV bodies."""

from __future__ import annotations

import io
import json
from dataclasses import replace
from typing import Any

import numpy as np

from service.csv_export import csv_header
from service.kinds.base import Curve


def thin(series: dict[str, np.ndarray], max_points: int) -> np.ndarray | None:
    """Indices of the points to keep so that a curve has ``max_points`` points.

    The first and last samples are always kept (the curve spans the same range). The samples are split
    into ``max(1, (max_points - 2) // (2 * n_series))`` contiguous buckets; from each bucket the index of
    the minimum and of the maximum of every series is kept (NaNs ignored), so peaks and troughs survive
    thinning. The budget left over (buckets whose extremes coincide) is filled with evenly spaced samples,
    so exactly ``max_points`` points come back. Returns ``None`` when no thinning is needed.

    Parameters
    ----------
    series : dict of str -> ndarray
        The curve's series (same length).
    max_points : int
        Number of points wanted (at least ``2 * n_series + 2`` are always allowed).

    Returns
    -------
    ndarray of int or None
        Increasing indices, ``max(max_points, 2 * n_series + 2)`` of them at most.
    """
    arrays = [np.asarray(v, dtype=np.float64) for v in series.values()]
    if not arrays:
        return None
    n = len(arrays[0])
    if n <= max_points:
        return None
    n_buckets = max(1, (max_points - 2) // (2 * len(arrays)))
    edges = np.linspace(0, n, n_buckets + 1).round().astype(np.int64)
    keep = [0, n - 1]
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        if hi <= lo:
            continue
        for a in arrays:
            seg = a[lo:hi]
            finite = np.isfinite(seg)
            if not finite.any():
                keep.append(lo)
                continue
            keep.append(lo + int(np.nanargmin(np.where(finite, seg, np.nan))))
            keep.append(lo + int(np.nanargmax(np.where(finite, seg, np.nan))))
    kept = np.unique(np.asarray(keep, dtype=np.int64))
    room = max_points - len(kept)
    if room > 0:  # fill the budget with evenly spaced samples of those not kept yet
        rest = np.setdiff1d(np.arange(n, dtype=np.int64), kept, assume_unique=True)
        kept = np.union1d(kept, rest[np.linspace(0, len(rest) - 1, room).round().astype(np.int64)])
    return kept


def thinned(curve: Curve, max_points: int | None) -> Curve:
    """``curve`` with at most ``max_points`` points (see ``thin``); unchanged if ``max_points`` is None."""
    idx = thin(curve.series, max_points) if max_points else None
    if idx is None:
        return curve
    return replace(curve, x=curve.x[idx], series={k: v[idx] for k, v in curve.series.items()})


def listing_entry(curve: Curve, name: str, href: str) -> dict[str, Any]:
    """What ``GET /v1/jobs/{id}/curves`` says about one curve (no samples)."""
    return {
        "name": name,
        "x_label": curve.x_label,
        "series": list(curve.series),
        "n_points": int(len(curve.x)),
        "units": curve.units,
        "description": curve.description,
        "href": href,
    }


def _json_list(a: np.ndarray) -> list[float | None]:
    a = np.asarray(a, dtype=np.float64)
    if np.isfinite(a).all():
        return a.tolist()
    return [float(v) if np.isfinite(v) else None for v in a]


def to_json(curve: Curve, n_points_total: int) -> str:
    """The curve as JSON (NaN/Inf as ``null``); ``n_points_total`` is the stored length before thinning."""
    doc = {
        "name": curve.name,
        "x_label": curve.x_label,
        "x": _json_list(curve.x),
        "series": {k: _json_list(v) for k, v in curve.series.items()},
        "units": curve.units,
        "n_points": int(len(curve.x)),
        "n_points_total": int(n_points_total),
        "description": curve.description,
    }
    return json.dumps(doc, allow_nan=False)


def to_csv(curve: Curve) -> str:
    """The curve as CSV: a header row (x label, series labels), then one row per point."""
    buf = io.StringIO()
    np.savetxt(buf, np.column_stack([curve.x, *curve.series.values()]), delimiter=",", fmt="%.17g")
    # missing values (NaN) as empty cells; only in the numbers, not in the (client-named) header
    return csv_header([curve.x_label, *curve.series]) + buf.getvalue().replace("nan", "")
