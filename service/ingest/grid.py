"""One uniform time grid for channels sampled at different times (``resample=linear``)."""

from __future__ import annotations

import numpy as np

from service.ingest import IngestError, Limits

Series = tuple[np.ndarray, dict[str, np.ndarray]]  # (increasing times in s, channels sampled at them)


def on_common_grid(
    series: dict[str, Series], dt: float | None, limits: Limits
) -> tuple[float, float, dict[str, np.ndarray]]:
    """Every channel interpolated linearly onto one grid over the span that all groups cover.

    Parameters
    ----------
    series : dict
        Per group (topic, channel group): its increasing times (s) and channels sampled at them.
    dt : float, optional
        The grid step; default the fastest group's median step.
    limits : Limits
        The sample limit (413 beyond it).

    Returns
    -------
    start : float
        The grid's first time (s, on the groups' time axis).
    step : float
        The grid step (s).
    channels : dict
        Every channel on the grid.
    """
    start = max(float(t[0]) for t, _ in series.values())
    end = min(float(t[-1]) for t, _ in series.values())
    if not end > start:
        raise IngestError(
            "the channel groups do not overlap in time, so no grid covers them all; choose some of them"
        )
    steps = [float(np.median(np.diff(t))) for t, _ in series.values() if len(t) > 1]
    step = float(dt) if dt is not None else float(f"{min(steps):.12g}")  # 0.002, not 0.0020000000000000018
    m = int(np.floor((end - start) / step + 1e-9)) + 1
    if m > limits.max_samples:
        raise IngestError(
            f"resampling would give {m} samples (span {end - start!r} s at a step of {step!r} s); the limit "
            f"is {limits.max_samples} (SYSID_MAX_SAMPLES)",
            status=413,
            title="Record too large",
        )
    grid = start + step * np.arange(m)
    out = {c: np.interp(grid, t, v) for t, cols in series.values() for c, v in cols.items()}
    return start, step, out
