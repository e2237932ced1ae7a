"""Job kind ``closed_loop_subspace``: closed-loop subspace identification (sysid.closed_loop_subspace).

Channels: ``references`` = r (the closed loop's input), ``outputs`` = y, optional ``inputs`` = u (the plant
input; with it the feedback F of ``u = r - F y`` is estimated and the open-loop modes reported).

``mode="recursive"`` (default, the per-sample tracker). Result: ``SubspaceResult.to_dict()`` without the
per-sample arrays (with its ``warnings``). Curves ``frequency``, ``damping`` (x = time in s; series
``mode_1``, ``mode_2``, ...), ``open_loop_frequency`` / ``open_loop_damping`` when F is known,
``simulated_output``, ``residuals``. Artifact ``state_space.npz``: the per-sample realisation ``A, B, C``
and ``basis_change`` (from the previous *stored* sample to this one, to run the time-varying model),
``sample_index`` of the stored samples, ``t0``, ``dt``. Stored compactly by default: float32
(``store_precision``) and every ``store_every``-th sample (default: every sample up to
``STORE_MAX_SAMPLES`` samples, then thinned to at most that many; ``store_every=1`` for the full set).

``mode="batch"`` (one time-invariant estimate from the samples before ``validation_start``, or from the
whole record). Result: ``BatchSubspaceResult.to_dict()`` (``A``, ``B``, ``C``, ``D``, ``modes`` with their
share of the output and the mode check, ``dropped_modes``, ``singular_values``). Curves ``simulated_output``,
``residuals``, ``singular_values``. Artifact ``state_space.npz``: ``A``, ``B``, ``C``, ``D`` (float64;
``D`` zero with ``feedthrough`` false).

``forgetting="auto"``: a stationarity test chooses between the two (the result is then either); its
figures are in ``info.stationarity``.

Progress stages: ``tracking`` (recursive), ``batch projection`` / ``mode check`` (batch) or
``stationarity test`` / ``estimation`` (forgetting ``auto``), then ``modes and validation``; fractions
of the computation, increasing (``JobContext.progress`` places them before the worker's own ``building
curves``), so progress never goes back.
"""

from __future__ import annotations

import io
import math
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, model_validator

from service.kinds.base import Curve, JobContext, JobKind, KindParams, RecordInfo, SubmissionError


class ClosedLoopSubspaceParams(KindParams):
    """Parameters of ``sysid.closed_loop_subspace`` (its keyword arguments but ``dt``; same defaults)."""

    order: int = Field(..., ge=1, le=64, description="State dimension n (twice the number of modes).")
    hankel_rows: int = Field(..., ge=2, le=500, description="Block rows M of the Hankel columns.")
    forgetting: Annotated[float, Field(gt=0, le=1)] | Literal["auto"] = Field(
        0.98, description="Forgetting factor beta of the tracker, or 'auto': a stationarity test on the "
                          "estimation samples (batch modes of up to 4 windows against the whole part's) "
                          "gives a stationary record the batch estimate (as mode 'batch', with weighting, "
                          "mode_check, refine) and a time-varying one the tracker with 0.98; the test is "
                          "in info.stationarity.")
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
    mode: Literal["recursive", "batch"] = Field(
        "recursive", description="recursive: per-sample tracking; batch: one time-invariant estimate from "
                                 "the whole record (or the samples before validation_start), the "
                                 "batch-quality answer for time-invariant data; tracking params do not "
                                 "apply.")
    weighting: Literal["cva", "n4sid"] = Field("cva", description="batch only: weighting of the SVD.")
    mode_check: bool = Field(
        True, description="batch only: drop the modes the data do not support (not found again with 1.5x "
                          "the Hankel rows, or under 2 % of the simulated output) and refit.")
    refine: bool = Field(
        False, description="batch only: finish with an output-error refinement of the poles and C, kept "
                           "only if it lowers every output's simulation error on the last 20 % of the "
                           "estimation samples (held out).")
    feedthrough: bool = Field(
        True, description="batch only: fit a direct term D of y = C x + D r with B (the result's D).")
    validation_start: float | None = Field(
        None, ge=0, description="s from the first sample where the validation simulation starts; batch: "
                                "the samples before it estimate the model (default: the whole record, "
                                "and the fit is measured on it); recursive: default the settled time.")
    store_every: int | None = Field(
        None, ge=1, description="recursive only: keep every k-th sample of the realisation in "
                                "state_space.npz; default 1 up to 50 000 samples, then the smallest k "
                                "that keeps at most 50 000.")
    store_precision: Literal["float32", "float64"] = Field(
        "float32", description="recursive only: precision of the stored realisation.")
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
    if params.validation_start is not None and params.validation_start >= duration:
        raise SubmissionError(
            f"validation_start {params.validation_start:g} s is after the end of record {record.id} "
            f"({duration:g} s)",
            [{"loc": ["params", "validation_start"], "msg": "after the end of the record",
              "type": "value_error"}])
    if params.mode == "batch":
        stop = record.n_samples if params.validation_start is None else int(round(params.validation_start
                                                                                  / record.dt))
        need = 2 * M + 2 * (len(references) + m) * M
        if stop < need:
            raise SubmissionError(
                f"mode 'batch' with hankel_rows={M} needs at least {need} estimation samples; record "
                f"{record.id} has {stop}" + ("" if params.validation_start is None else
                                              " before validation_start"),
                [{"loc": ["params", "hankel_rows"], "msg": "too large for this record",
                  "type": "record_too_short"}])
        return
    if params.forget_at and max(params.forget_at) >= duration:
        raise SubmissionError(
            f"forget_at has {max(params.forget_at):g} s, after the end of record {record.id} "
            f"({duration:g} s)",
            [{"loc": ["params", "forget_at"], "msg": "after the end of the record", "type": "value_error"}])
    # forgetting 'auto' tracks only a record long enough to cut into windows, with AUTO_FORGETTING
    beta = 0.98 if params.forgetting == "auto" else params.forgetting
    lam = beta if params.projection_forgetting is None else params.projection_forgetting
    memory = max(1 / (1 - beta) if beta < 1 else record.n_samples / 10,
                 1 / (1 - lam) if lam < 1 else record.n_samples / 10)
    need = int(M - 1 + math.ceil(3 * memory)) + 2 * M
    if record.n_samples < need and params.forgetting != "auto":
        raise SubmissionError(
            f"record {record.id} has {record.n_samples} samples; hankel_rows={M} and forgetting="
            f"{params.forgetting} need at least {need}",
            [{"loc": ["params", "hankel_rows"], "msg": "too large for this record",
              "type": "record_too_short"}])


# the stored per-sample realisation holds at most this many samples unless store_every says otherwise
STORE_MAX_SAMPLES = 50_000
# progress (JobContext.progress maps 0..1 of the computation into the job's share): the library's part
# runs up to COMPUTE_END, then the modes, the validation simulation and the outputs
COMPUTE_END = 0.9
_STORAGE_PARAMS = ("store_every", "store_precision")
_RECURSIVE_ONLY = ("forgetting", "tracker", "projection_forgetting", "b_route", "horizon", "forget_at")


def compute(ctx: JobContext) -> Any:
    from sysid.subspace import closed_loop_subspace

    p: ClosedLoopSubspaceParams = ctx.params  # type: ignore[assignment]
    kwargs = p.model_dump(exclude=set(_STORAGE_PARAMS))
    if kwargs["feedback"] is not None:
        kwargs["feedback"] = np.asarray(kwargs["feedback"], dtype=float)
    u = ctx.u if ctx.inputs else None
    if p.mode == "batch":
        for name in _RECURSIVE_ONLY:
            kwargs.pop(name)
        stage = "batch projection"

        def step(done: float) -> None:
            nonlocal stage
            ctx.progress(COMPUTE_END * done, stage)
            stage = "mode check" if p.mode_check else "modes and validation"
        first = "batch projection"
    elif p.forgetting == "auto":  # the stationarity test decides between the batch estimate and tracking
        first = "stationarity test"

        def step(done: float) -> None:
            ctx.progress(COMPUTE_END * done, "estimation")
    else:
        for name in ("weighting", "mode_check", "refine", "feedthrough"):
            kwargs.pop(name)
        first = "tracking"

        def step(done: float) -> None:  # between chunks of the per-sample loop; also notices a cancel
            ctx.progress(COMPUTE_END * done, "tracking")

    ctx.progress(0.0, first)
    result = closed_loop_subspace(ctx.r, ctx.y, dt=ctx.dt, u=u, progress=step, **kwargs)
    ctx.progress(1.0, "modes and validation")
    return result


def _is_batch(result: Any) -> bool:
    return result.A.ndim == 2


def document(result: Any) -> dict[str, Any]:
    doc = result.to_dict(include_arrays=False)
    # the envelope carries the submitted params; the library's resolved ones (projection_forgetting,
    # b_route, validation_start filled in) go under their own key
    doc["resolved_params"] = doc.pop("params")
    return doc


def _curve_time(result: Any, ctx: JobContext) -> tuple[np.ndarray, tuple[float, float, int]]:
    """The curves' time axis (the record's: ``t0 + k dt``) and its grid (stored as those numbers)."""
    return np.asarray(result.time) + ctx.t0, (ctx.t0, ctx.dt, 0)


def _modes_curve(name: str, t: np.ndarray, grid: tuple[float, float, int], values: np.ndarray, unit: str,
                 description: str) -> Curve:
    series = {f"mode_{j + 1}": values[:, j] for j in range(values.shape[1])}
    return Curve(name, "time", t, series, {"time": "s"} | {k: unit for k in series}, description, x_grid=grid)


def _output_curves(
    result: Any, ctx: JobContext, t: np.ndarray, grid: tuple[float, float, int]
) -> list[Curve]:
    sim = {}
    for j, name in enumerate(ctx.outputs):
        sim[f"{name}_measured"] = result.measured_output[:, j]
        sim[f"{name}_simulated"] = result.simulated_output[:, j]
    return [Curve("simulated_output", "time", t, sim, {"time": "s"},
                  "Measured output and the identified model's simulation (same reference).", x_grid=grid),
            Curve("residuals", "time", t,
                  {name: result.residuals[:, j] for j, name in enumerate(ctx.outputs)}, {"time": "s"},
                  "Measured minus simulated output.", x_grid=grid)]


def curves(result: Any, ctx: JobContext) -> list[Curve]:
    t, grid = _curve_time(result, ctx)
    if _is_batch(result):
        sv = np.asarray(result.singular_values)
        return _output_curves(result, ctx, t, grid) + [
            Curve("singular_values", "index", np.arange(1, len(sv) + 1, dtype=float), {"singular_value": sv},
                  {}, "Singular values of the weighted projection (cva: canonical correlations); a gap "
                      "after the n-th says the order.")]
    out = [
        _modes_curve("frequency", t, grid, result.frequency_hz, "Hz",
                     "Closed-loop pseudo-modal damped frequencies."),
        _modes_curve("damping", t, grid, result.damping_ratio, "",
                     "Closed-loop pseudo-modal damping ratios."),
    ]
    if result.open_loop is not None:
        out.append(_modes_curve("open_loop_frequency", t, grid, result.open_loop["frequency_hz"], "Hz",
                                "Open-loop (plant) damped frequencies from A = A_cl + B F C."))
        out.append(_modes_curve("open_loop_damping", t, grid, result.open_loop["damping_ratio"], "",
                                "Open-loop (plant) damping ratios."))
    return out + _output_curves(result, ctx, t, grid)


def store_step(n_samples: int, store_every: int | None) -> int:
    """Every how many samples the realisation is stored: ``store_every``, or by default 1 up to
    ``STORE_MAX_SAMPLES`` samples and then the smallest step that keeps at most that many.

    Parameters
    ----------
    n_samples : int
        Samples of the record.
    store_every : int or None
        The job's parameter.

    Returns
    -------
    int
    """
    return store_every if store_every is not None else max(1, -(-n_samples // STORE_MAX_SAMPLES))


def thinned_realisation(result: Any, every: int) -> dict[str, np.ndarray]:
    """The realisation at samples ``0, every, 2 every, ...`` (float64) with the basis changes composed
    over the skipped samples, so ``basis_change[i]`` carries a state from the stored sample ``i - 1`` into
    the basis of sample ``i``.

    Parameters
    ----------
    result : SubspaceResult
    every : int
        Keep every ``every``-th sample.

    Returns
    -------
    dict
        ``sample_index``, ``A``, ``B``, ``C``, ``basis_change``.
    """
    N = result.A.shape[0]
    idx = np.arange(0, N, every)
    T = result.basis_change
    comp = T[idx].copy()
    for back in range(1, every):  # T(k) T(k-1) ... T(k-every+1)
        prev = idx - back
        ok = prev >= 1
        comp[ok] = comp[ok] @ T[prev[ok]]
    return {"sample_index": idx, "A": result.A[idx], "B": result.B[idx], "C": result.C[idx],
            "basis_change": comp}


def artifacts(result: Any, ctx: JobContext) -> dict[str, bytes]:
    buf = io.BytesIO()
    if _is_batch(result):
        np.savez_compressed(buf, A=result.A, B=result.B, C=result.C, D=result.D, t0=np.array(ctx.t0),
                            dt=np.array(result.dt))
        return {"state_space.npz": buf.getvalue()}
    p: ClosedLoopSubspaceParams = ctx.params  # type: ignore[assignment]
    stored = thinned_realisation(result, store_step(result.A.shape[0], p.store_every))
    dtype = np.float32 if p.store_precision == "float32" else np.float64
    np.savez_compressed(buf, sample_index=stored["sample_index"].astype(np.int64),
                        **{k: stored[k].astype(dtype) for k in ("A", "B", "C", "basis_change")},
                        t0=np.array(ctx.t0), dt=np.array(result.dt),
                        settled_index=np.array(result.settled_index))
    return {"state_space.npz": buf.getvalue()}


KIND = JobKind(
    name="closed_loop_subspace",
    summary="Closed-loop subspace identification: recursive tracking of a time-varying system (A(k), B(k), "
    "C(k) and pseudo-modal frequencies/damping per sample; API/PAST/FAPI/trend) or one batch estimate with "
    "a mode check (mode='batch').",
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
