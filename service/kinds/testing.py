"""Job kind ``sleep`` — for tests and demos only (registered when ``SYSID_TEST_KINDS=1``).

It sleeps in steps, reporting progress after each, so tests can watch a job run, cancel it mid-run or
kill its worker; ``fail_at`` makes it raise a numerical error part-way, as a failing fit would.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pydantic import Field

from service.kinds.base import Curve, JobContext, JobKind, KindParams


class SleepParams(KindParams):
    seconds: float = Field(1.0, ge=0, le=600, description="Total time to sleep.")
    steps: int = Field(10, ge=1, le=10_000, description="Progress reports (and cancel checks).")
    fail_at: float | None = Field(None, ge=0, le=1, description="Raise a numerical error at this fraction.")


def compute(ctx: JobContext) -> dict[str, Any]:
    p: SleepParams = ctx.params  # type: ignore[assignment]
    t_start = time.monotonic()
    for i in range(p.steps):
        if p.fail_at is not None and i / p.steps >= p.fail_at:
            raise np.linalg.LinAlgError("singular normal matrix (deliberate failure of the sleep kind)")
        time.sleep(p.seconds / p.steps)
        ctx.progress((i + 1) / p.steps, f"step {i + 1} of {p.steps}")
    return {
        "slept_s": time.monotonic() - t_start,
        "n_samples": int(ctx.y.shape[0]),
        "mean_output": float(np.mean(ctx.y[:, 0])),
    }


KIND = JobKind(
    name="sleep",
    summary="Test kind: sleeps in steps, reports progress, can fail on purpose.",
    params_model=SleepParams,
    inputs=(0, None),
    outputs=(1, None),
    compute=compute,
    document=lambda result: dict(result),
    curves=lambda result, ctx: [
        Curve(
            "output", "time", ctx.t0 + ctx.dt * np.arange(ctx.y.shape[0]), {"y": ctx.y[:, 0]}, {"time": "s"}
        )
    ],
    artifacts=lambda result, ctx: {"output.npz": _npz(ctx.y[:, 0])},
)


def _npz(y: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.savez(buf, y=y)
    return buf.getvalue()
