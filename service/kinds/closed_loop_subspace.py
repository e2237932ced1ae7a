"""Job kind ``closed_loop_subspace``: recursive closed-loop subspace tracking (sysid.closed_loop_subspace).

Channels: ``references`` = r (the closed loop's input), ``outputs`` = y, optional ``inputs`` = u (the plant
input; with it the feedback F of ``u = r - F y`` is estimated and the open-loop modes reported).
Result: ``SubspaceResult.to_dict()`` without the per-sample arrays (with its ``warnings``). Curves
``frequency``, ``damping`` (x = time in s; series ``mode_1``, ``mode_2``, ...), ``open_loop_frequency`` /
``open_loop_damping`` when F is known, ``simulated_output``, ``residuals``. Artifact ``state_space.npz``:
per-sample A, B, C and ``basis_change`` (the state's change of basis from sample k-1 to k, to run the
time-varying model).
"""

from __future__ import annotations

import io
import math
from typing import Any, Literal

import numpy as np
from pydantic import Field, model_validator

from service.kinds.base import Curve, JobContext, JobKind, KindParams, RecordInfo, SubmissionError


class ClosedLoopSubspaceParams(KindParams):
    """Parameters of ``sysid.closed_loop_subspace`` (its keyword arguments but ``dt``; same defaults)."""

    order: int = Field(..., ge=1, le=64, description="State dimension n (twice the number of modes).")
    hankel_rows: int = Field(..., ge=2, le=500, description="Block rows M of the Hankel columns.")
    forgetting: float = Field(0.98, gt=0, le=1, description="Forgetting factor beta of the tracker.")
    tracker: Literal["api", "past", "fapi", "trend"] = Field(
        "api", description="Subspace tracker (trend: PAST with a drifting basis, less lag; sysid docs)."
    )
    feedback: list[list[float]] | None = Field(
        None, description="Known gain F (references x outputs) of u = r - F y; else estimated from inputs."
    )
    projection_forgetting: float | None = Field(
        None, gt=0, le=1, description="Forgetting of the recursive projection; default = forgetting."
    )
    b_route: Literal["auto", "markov", "direct"] = Field("auto", description="How B(k) is found.")
    horizon: float = Field(
        0.0, ge=0, le=1_000_000,
        description="trend tracker only: samples ahead its basis is extrapolated along the fitted drift, to "
                    "compensate the lag after the tracker (about hankel_rows on the arm; sysid docs).",
    )
    forget_at: list[float] | None = Field(
        None, max_length=1000,
        description="Known change points, s from the first sample: at the first Hankel column ending at "
                    "or after each, every recursion (projection, tracker, direct-B fit) discounts its past "
                    "to 1 % and restarts from the current basis; times before the first column change "
                    "nothing.",
    )

    @model_validator(mode="after")
    def _feedback_finite(self) -> ClosedLoopSubspaceParams:
        if self.feedback is not None:
            widths = {len(row) for row in self.feedback}
            if len(widths) != 1 or not all(math.isfinite(v) for row in self.feedback for v in row):
                raise ValueError("feedback must be a rectangular matrix of finite numbers")
        if self.forget_at is not None and not all(math.isfinite(t) and t >= 0 for t in self.forget_at):
            raise ValueError("forget_at must hold finite times >= 0 (s from the first sample)")
        return self


def check(record: RecordInfo, inputs: list[str], outputs: list[str], references: list[str],
          params: ClosedLoopSubspaceParams) -> None:
    M, n, m = params.hankel_rows, params.order, len(outputs)
    if m * (M - 1) < n:
        raise SubmissionError(
            f"outputs x (hankel_rows - 1) = {m * (M - 1)} must be at least order = {n}",
            [{"loc": ["params", "hankel_rows"], "msg": "too small for this order and number of outputs",
              "type": "value_error"}])
    if inputs and len(inputs) != len(references):
        raise SubmissionError(
            f"inputs (u) must have as many channels as references (r): {len(inputs)} != {len(references)}",
            [{"loc": ["inputs"], "msg": "one input per reference", "type": "value_error"}])
    if params.feedback is not None and (len(params.feedback) != len(references)
                                        or len(params.feedback[0]) != m):
        raise SubmissionError(
            f"feedback must be {len(references)} x {m} (references x outputs)",
            [{"loc": ["params", "feedback"], "msg": "wrong shape", "type": "value_error"}])
    if params.horizon and params.tracker != "trend":
        raise SubmissionError(
            f"horizon needs tracker 'trend' (the only tracker that fits a drift); got {params.tracker!r}",
            [{"loc": ["params", "horizon"], "msg": "only with tracker 'trend'", "type": "value_error"}])
    duration = record.n_samples * record.dt
    if params.forget_at and max(params.forget_at) >= duration:
        raise SubmissionError(
            f"forget_at has {max(params.forget_at):g} s, after the end of record {record.id} "
            f"({duration:g} s)",
            [{"loc": ["params", "forget_at"], "msg": "after the end of the record", "type": "value_error"}])
    lam = params.forgetting if params.projection_forgetting is None else params.projection_forgetting
    memory = max(1 / (1 - params.forgetting) if params.forgetting < 1 else record.n_samples / 10,
                 1 / (1 - lam) if lam < 1 else record.n_samples / 10)
    need = int(M - 1 + math.ceil(3 * memory)) + 2 * M
    if record.n_samples < need:
        raise SubmissionError(
            f"record {record.id} has {record.n_samples} samples; hankel_rows={M} and forgetting="
            f"{params.forgetting} need at least {need}",
            [{"loc": ["params", "hankel_rows"], "msg": "too large for this record",
              "type": "record_too_short"}])


def compute(ctx: JobContext) -> Any:
    from sysid.subspace import closed_loop_subspace

    p: ClosedLoopSubspaceParams = ctx.params  # type: ignore[assignment]
    ctx.progress(0.05, "tracking")
    kwargs = p.model_dump()
    if kwargs["feedback"] is not None:
        kwargs["feedback"] = np.asarray(kwargs["feedback"], dtype=float)
    u = ctx.u if ctx.inputs else None

    def tracked(done: float) -> None:  # between chunks of the per-sample loop; also notices a cancel
        ctx.progress(0.05 + 0.85 * done, "tracking")

    result = closed_loop_subspace(ctx.r, ctx.y, dt=ctx.dt, u=u, progress=tracked, **kwargs)
    ctx.progress(0.95, "writing results")
    return result


def document(result: Any) -> dict[str, Any]:
    doc = result.to_dict(include_arrays=False)
    # the envelope carries the submitted params; the library's resolved ones (projection_forgetting,
    # b_route, validation_start filled in) go under their own key
    doc["resolved_params"] = doc.pop("params")
    return doc


def _modes_curve(name: str, t: np.ndarray, values: np.ndarray, unit: str, description: str) -> Curve:
    series = {f"mode_{j + 1}": values[:, j] for j in range(values.shape[1])}
    return Curve(name, "time", t, series, {"time": "s"} | {k: unit for k in series}, description)


def curves(result: Any, ctx: JobContext) -> list[Curve]:
    t = np.asarray(result.time) + ctx.t0
    out = [
        _modes_curve("frequency", t, result.frequency_hz, "Hz",
                     "Closed-loop pseudo-modal damped frequencies."),
        _modes_curve("damping", t, result.damping_ratio, "", "Closed-loop pseudo-modal damping ratios."),
    ]
    if result.open_loop is not None:
        out.append(_modes_curve("open_loop_frequency", t, result.open_loop["frequency_hz"], "Hz",
                                "Open-loop (plant) damped frequencies from A = A_cl + B F C."))
        out.append(_modes_curve("open_loop_damping", t, result.open_loop["damping_ratio"], "",
                                "Open-loop (plant) damping ratios."))
    sim = {}
    for j, name in enumerate(ctx.outputs):
        sim[f"{name}_measured"] = result.measured_output[:, j]
        sim[f"{name}_simulated"] = result.simulated_output[:, j]
    out.append(Curve("simulated_output", "time", t, sim, {"time": "s"},
                     "Measured output and the identified time-varying model's simulation (same reference)."))
    out.append(Curve("residuals", "time", t,
                     {name: result.residuals[:, j] for j, name in enumerate(ctx.outputs)}, {"time": "s"},
                     "Measured minus simulated output."))
    return out


def artifacts(result: Any, ctx: JobContext) -> dict[str, bytes]:
    buf = io.BytesIO()
    np.savez_compressed(buf, time=np.asarray(result.time) + ctx.t0, A=result.A, B=result.B, C=result.C,
                        basis_change=result.basis_change, frequency_hz=result.frequency_hz,
                        damping_ratio=result.damping_ratio, settled_index=np.array(result.settled_index))
    return {"state_space.npz": buf.getvalue()}


KIND = JobKind(
    name="closed_loop_subspace",
    summary="Recursive closed-loop subspace tracking of a time-varying system: A(k), B(k), C(k) and "
    "pseudo-modal frequencies/damping per sample (API/PAST/FAPI).",
    params_model=ClosedLoopSubspaceParams,
    inputs=(0, None),
    outputs=(1, None),
    references=(1, None),
    check=check,
    compute=compute,
    document=document,
    curves=curves,
    artifacts=artifacts,
)
