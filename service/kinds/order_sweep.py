"""Job kind ``order_sweep``: ARX order sweep with AIC/FPE/BIC/F-test selection (``sysid.order_sweep``)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import numpy as np
from pydantic import Field, ValidationInfo, field_validator, model_validator
from pydantic_core import PydanticCustomError

from service.kinds.base import Curve, JobContext, JobKind, KindParams, RecordInfo, SubmissionError


class OrderSweepParams(KindParams):
    """Parameters of ``sysid.order_sweep`` (the library's arguments and defaults)."""

    min_order: int = Field(1, ge=1, description="Smallest ARX order n tried.")
    max_order: int = Field(10, ge=1, description="Largest ARX order n tried.")
    delay: int | list[int] | Literal["auto"] = Field(
        1,
        description="Input delay nk in samples: one for every input, one per input, or \"auto\" (estimated "
        "as MATLAB's delayest does: the smallest ARX(2,2,nk) least-squares loss over nk = 0..30; the "
        "result's delay_estimate says what was found).",
    )
    method: Literal["exact", "levinson"] = Field(
        "exact",
        description="exact: exact least squares of every order on a common range (the loss per order is "
        "lstsq's to rounding); levinson: windowed correlations and the block-Levinson order recursion "
        "(paper 000; for long records).",
    )
    criterion: Literal["aic", "fpe", "bic", "ftest", "validation"] = Field(
        "bic",
        description="Order-selection criterion; validation: the smallest one-step loss on the job's "
        "validation data (validation or validation_record_id).",
    )
    alpha: float = Field(0.01, gt=0, lt=1, description="Significance level of the F-test.")
    detrend: Literal["mean", "linear", "none"] = Field(
        "mean", description="Removed from u and y before fitting."
    )
    lags: int = Field(
        25, ge=1, le=10_000, description="Lags of the residual whiteness and cross-correlation tests."
    )
    estimator: Literal["ls", "fmls"] = Field(
        "ls",
        description="ls: least squares (method); fmls: fast multi-step least squares (paper 001), "
        "consistent under coloured noise: each order gets an AR noise model C of order noise_order and "
        "its loss is the white one-step error C (A y - B u), so the criteria compare like with like "
        "(method is then not used).",
    )
    noise_order: int = Field(
        1, ge=0, le=50, description="Order m of the AR noise model C under estimator=fmls (ignored for ls)."
    )

    @field_validator("max_order")
    @classmethod
    def _service_limit(cls, max_order: int, info: ValidationInfo) -> int:
        """At submission (validation context ``settings``): at most SYSID_MAX_ORDER and the library limit."""
        settings = (info.context or {}).get("settings")
        if settings is None:  # the worker, a notebook: the library checks its own limit
            return max_order
        from sysid.order_sweep import MAX_ORDER_LIMIT

        limit = min(settings.max_order, MAX_ORDER_LIMIT)
        if max_order > limit:
            raise PydanticCustomError(
                "less_than_equal",
                "max_order {max_order} exceeds this service's limit of {le} (SYSID_MAX_ORDER)",
                {"max_order": max_order, "le": limit},
            )
        return max_order

    @field_validator("delay")
    @classmethod
    def _delays(cls, delay: int | list[int] | str) -> int | list[int] | str:
        for d in [delay] if not isinstance(delay, list) else delay:
            if isinstance(d, int) and d < 0:
                raise ValueError(f"a delay must be >= 0 samples; got {d}")
        if isinstance(delay, list) and not delay:
            raise ValueError("delay must list one delay per input; got an empty list")
        return delay

    @model_validator(mode="after")
    def _orders(self) -> OrderSweepParams:
        if self.min_order > self.max_order:
            raise ValueError(f"min_order ({self.min_order}) must not exceed max_order ({self.max_order})")
        return self


def check(
    record: RecordInfo, inputs: list[str], outputs: list[str], references: list[str], params: OrderSweepParams
) -> None:
    from sysid.order_sweep import required_samples

    k = len(inputs)
    if isinstance(params.delay, list) and len(params.delay) != k:
        raise SubmissionError(
            f"delay lists {len(params.delay)} delays for {k} input(s)",
            [{"loc": ["params", "delay"], "msg": f"give one delay per input ({k})", "type": "delay_count"}],
        )
    if params.criterion == "validation" and record.validation is None:
        raise SubmissionError(
            "criterion=validation needs validation data: give validation (a fraction or start_time of the "
            "record) or validation_record_id",
            [{"loc": ["params", "criterion"], "msg": "no validation data", "type": "validation_missing"}],
        )
    m = params.noise_order if params.estimator == "fmls" else 0
    need = required_samples(params.max_order, params.delay, m, k)
    if record.n_samples < need:
        with_m = f" and estimator=fmls with noise_order={m}" if params.estimator == "fmls" else ""
        raise SubmissionError(
            f"record {record.id} has {record.n_samples} samples; an order sweep up to max_order="
            f"{params.max_order} with delay={params.delay}{with_m} needs at least {need}",
            [
                {
                    "loc": ["params", "max_order"],
                    "msg": f"too large for a record of {record.n_samples} samples",
                    "type": "record_too_short",
                }
            ],
        )


def compute(ctx: JobContext) -> dict[str, Any]:
    """One (multi-input) sweep per output: ``{output name: OrderSweepResult}``."""
    from sysid.order_sweep import order_sweep

    p: OrderSweepParams = ctx.params  # type: ignore[assignment]
    u = ctx.channels[ctx.inputs[0]] if len(ctx.inputs) == 1 else ctx.u  # one input: its channel, not a copy
    v = ctx.validation
    u_val = None if v is None else v.matrix(ctx.inputs)
    if u_val is not None and len(ctx.inputs) == 1:
        u_val = u_val[:, 0]
    out = {}
    k = len(ctx.outputs)
    for j, name in enumerate(ctx.outputs):
        def progress(fraction: float, stage: str, j: int = j, name: str = name) -> None:  # [j/k, (j+1)/k]
            ctx.progress((j + fraction) / k, stage if k == 1 else f"{name}: {stage}")

        validation = None if v is None else (u_val, v.channels[name])
        r = order_sweep(
            u, ctx.channels[name], dt=ctx.dt, validation=validation, progress=progress, **p.model_dump()
        )
        # the library computes the diagnostics on first use; the job shows them all, so compute them
        # here, under their own stage (residual tests, simulation fit, Welch estimate)
        progress(0.8, f"diagnostics of order {r.selected_order}")
        _ = r.warnings, r.model.frequency_data
        out[name] = r
    return out


def document(results: dict[str, Any]) -> dict[str, Any]:
    """One output: the sweep's ``to_dict()``; several: ``{"outputs": {name: to_dict()}}``."""
    docs = {name: r.to_dict() for name, r in results.items()}
    return next(iter(docs.values())) if len(docs) == 1 else {"outputs": docs}


def _sweep_curves(result: Any) -> list[Curve]:
    m = result.model
    crit = result.criteria
    orders = np.asarray(result.orders, dtype=float)
    bound = float(m.acf_confidence)
    lags = np.asarray(m.acf_lags, dtype=float)
    fr = m.frequency_data
    loss_series = {"loss": np.asarray(result.loss), "aic": np.asarray(crit["aic"]),
                   "fpe": np.asarray(crit["fpe"]), "bic": np.asarray(crit["bic"])}
    if "validation" in crit:
        loss_series["validation_loss"] = np.asarray(crit["validation"])
    lib = m.curves()  # step/impulse responses and the Bode band from the library
    freq = lib["frequency_response"]
    step, imp = lib["step_response"], lib["impulse_response"]
    t0, dt, n = m.record.t0, m.dt, m.time.size  # m.time: time_grid(t0, dt, 0, n)
    return [
        Curve("residuals", "time", np.asarray(m.residual_time), {"residual": np.asarray(m.residuals)},
              {"time": "s"}, "One-step prediction residuals of the selected model.",
              x_grid=(t0, dt, n - m.residuals.size)),
        Curve("loss", "order", orders, loss_series, {},
              "Loss and order-selection criteria against model order (validation_loss: one-step loss on "
              "the validation data)."),
        Curve("simulated_output", "time", np.asarray(m.time),
              {"measured": np.asarray(m.measured_output), "simulated": np.asarray(m.simulated_output)},
              {"time": "s"}, "Measured output and the selected model's free-run simulation.",
              x_grid=(t0, dt, 0)),
        Curve("residual_autocorrelation", "lag", lags,
              {"acf": np.asarray(m.residual_acf), "upper": np.full(lags.shape, bound),
               "lower": np.full(lags.shape, -bound)},
              {"lag": "samples"}, "Normalised residual autocorrelation with its confidence bounds."),
        Curve("frequency_response", "frequency_hz", np.asarray(fr.frequency_hz),
              {k: np.asarray(x) for k, x in freq["series"].items() if not k.startswith("coherence")},
              {k: u for k, u in freq["units"].items() if not k.startswith("coherence")},
              "Selected model's frequency response with its 2-sigma band from the parameter covariance "
              "(_upper/_lower), and the empirical (Welch H1) response."),
        Curve("step_response", "time", np.asarray(step["x"]),
              {k: np.asarray(x) for k, x in step["series"].items()}, {"time": "s"},
              "Selected model's response to a unit step of each input (deviations)."),
        Curve("impulse_response", "time", np.asarray(imp["x"]),
              {k: np.asarray(x) for k, x in imp["series"].items()}, {"time": "s"},
              "Selected model's response to a unit pulse of each input (deviations)."),
    ]


def curves(results: dict[str, Any], ctx: JobContext) -> list[Curve]:
    """The selected model's curves per output (names suffixed ``_out<i>`` when there are several)."""
    out = []
    for i, r in enumerate(results.values()):
        for c in _sweep_curves(r):
            out.append(c if len(results) == 1 else dataclasses.replace(c, name=f"{c.name}_out{i}"))
    return out


KIND = JobKind(
    name="order_sweep",
    summary="ARX order sweep (least squares of every order, one or several inputs; one sweep per output) "
    "with AIC/FPE/BIC/F-test/validation order selection.",
    params_model=OrderSweepParams,
    inputs=(1, None),
    outputs=(1, None),
    references=(0, 0),
    check=check,
    compute=compute,
    document=document,
    curves=curves,
    model_of=lambda results: {name: r.model for name, r in results.items()},
)
