"""Job kind ``lp_check``: continuous-time identification by linear programming (``sysid.lp_check``).

One or more inputs (several in the continuous domain: ``q`` and ``b0`` per input or one for all), one
output. ``params`` are the keyword arguments of ``sysid.lp_check`` but ``dt`` (which comes
from the record). Curves (issue 5): ``equation_error`` (x = time), ``simulated_output`` (measured vs the
refit model's ``scipy.signal.lsim`` response) and ``coefficients`` (x = coefficient index; the
over-parameterised and the refit values).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, model_validator

from service.kinds.base import Curve, JobContext, JobKind, KindParams, RecordInfo, SubmissionError

_MAX_ORDER = 12  # = sysid.lp_check.MAX_ORDER (a test checks it); the params model needs no sysid import
_Order = Annotated[int, Field(ge=0, le=_MAX_ORDER)]


class LpCheckParams(KindParams):
    """Parameters of ``sysid.lp_check`` (the library's arguments and defaults, without ``dt``)."""

    p: int = Field(..., ge=1, le=_MAX_ORDER, description="Assumed denominator order (highest y derivative).")
    q: _Order | list[_Order] = Field(
        ..., description="Assumed numerator order (highest u derivative): one for all inputs, or per input."
    )
    b0: float | list[float | None] = Field(
        1.0,
        description=(
            "Fixed normalisation coefficient of u (continuous domain; non-zero). With several inputs a number"
            " fixes the first input's b_0 and the others are estimated; a list gives one per input (null:"
            " estimated; at least one fixed)."
        ),
    )
    nonnegative: bool = Field(False, description="Constrain the coefficients to >= 0 (the paper's form).")
    integration: Literal["spline", "trapezoid"] = Field(
        "spline",
        description="Exact integration of the cubic spline through the samples, or the trapezoid rule.",
    )
    initial_conditions: Literal["auto", "zero", "estimate"] = Field(
        "auto",
        description=(
            "estimate: free terms for unknown initial states (records not at rest); auto: estimate them"
            " on the plain-integration path when the (detrended) record does not start at rest."
        ),
    )
    zero_tol: float = Field(
        0.01,
        ge=0,
        lt=1,
        description=(
            "Trailing terms this small relative to the largest are zero (the size rule, the start of the"
            " step-down; the step-down then drops terms whose removal at most doubles the L1 objective)."
        ),
    )
    refit: bool = Field(True, description="Solve again at the detected order.")
    domain: Literal["continuous", "discrete"] = Field(
        "continuous", description="continuous: integral/SVF equation; discrete: L1 ARX on the samples."
    )
    filter: Literal["auto", "integral", "svf"] = Field(
        "auto", description="integral (paper), svf (state-variable filter), auto: integral up to 400 samples."
    )
    bandwidth_hz: float | None = Field(
        None, gt=0, description="SVF cut-off in Hz; default from the output's 99 % power bandwidth."
    )
    detrend: Literal["auto", "mean", "initial", "none"] = Field(
        "auto",
        description=(
            "Levels removed from u and y before fitting: mean, initial (mean of the first 5 samples), none;"
            " auto: none for a record starting at rest (or with initial_conditions=estimate), initial when"
            " it starts still, else mean."
        ),
    )

    @model_validator(mode="after")
    def _orders(self) -> LpCheckParams:
        qs = self.q if isinstance(self.q, list) else [self.q]
        b0s = self.b0 if isinstance(self.b0, list) else [self.b0]
        if self.domain == "continuous" and max(qs, default=0) > self.p:
            raise ValueError(f"q ({self.q}) must not exceed p ({self.p}) in the continuous domain")
        if self.domain == "continuous" and (0 in b0s or all(b is None for b in b0s)):
            raise ValueError("b0 (the normalisation) must be non-zero, and fix at least one input's b_0")
        if self.filter == "integral" and self.bandwidth_hz is not None:
            raise ValueError(
                "bandwidth_hz applies to the state-variable filter only (filter 'svf' or 'auto')"
            )
        return self


def check(
    record: RecordInfo, inputs: list[str], outputs: list[str], references: list[str], params: LpCheckParams
) -> None:
    from sysid.lp_check import required_samples

    for name, value in (("q", params.q), ("b0", params.b0)):
        if isinstance(value, list) and len(value) != len(inputs):
            raise SubmissionError(
                f"{name} holds {len(value)} values for {len(inputs)} inputs",
                [{"loc": ["params", name], "msg": f"must hold one value per input ({len(inputs)})",
                  "type": "inputs_mismatch"}],
            )
    if params.domain == "discrete" and len(inputs) > 1:
        raise SubmissionError(
            f"the discrete domain takes one input; got {len(inputs)}",
            [{"loc": ["inputs"], "msg": "one input in the discrete domain", "type": "too_long"}],
        )
    qs = params.q if isinstance(params.q, list) else [params.q] * len(inputs)
    need = required_samples(params.p, sum(qs) + len(inputs) - 1, params.initial_conditions)
    if record.n_samples < need:
        raise SubmissionError(
            f"record {record.id} has {record.n_samples} samples; "
            f"p={params.p}, q={params.q} needs at least {need}",
            [
                {
                    "loc": ["params", "p"],
                    "msg": f"too large for a record of {record.n_samples} samples",
                    "type": "record_too_short",
                }
            ],
        )
    if params.bandwidth_hz is not None and params.bandwidth_hz >= 0.5 / record.dt:
        nyq = 0.5 / record.dt
        raise SubmissionError(
            f"bandwidth_hz {params.bandwidth_hz} is not below the record's Nyquist frequency {nyq:g} Hz",
            [{"loc": ["params", "bandwidth_hz"], "msg": f"must be < {nyq:g}", "type": "less_than"}],
        )


def compute(ctx: JobContext) -> Any:
    from sysid.lp_check import lp_check

    p: LpCheckParams = ctx.params  # type: ignore[assignment]
    u = ctx.u
    return lp_check(
        u[:, 0] if u.shape[1] == 1 else u, ctx.y[:, 0], dt=ctx.dt, progress=ctx.progress, **p.model_dump()
    )


def curves(result: Any, ctx: JobContext) -> list[Curve]:
    labels = ", ".join(f"{i}={name}" for i, name in enumerate(result.coefficient_labels))
    return [
        Curve(
            "equation_error",
            "time",
            np.asarray(result.time),
            {"equation_error": np.asarray(result.equation_error)},
            {"time": "s"},
            "Equation error of the over-parameterised L1 fit (filtered/integrated equation).",
        ),
        Curve(
            "simulated_output",
            "time",
            np.asarray(result.time),
            {
                "measured": np.asarray(result.measured_output),
                "simulated": np.asarray(result.simulated_output),
            },
            {"time": "s"},
            "Measured output and the refit model's response to the same input (scipy.signal.lsim).",
        ),
        Curve(
            "coefficients",
            "coefficient_index",
            np.arange(len(result.coefficient_labels), dtype=float),
            {
                "overparameterised": np.asarray(result.coefficients_overparameterised),
                "refit": np.asarray(result.coefficients_refit),
            },
            {},
            f"Coefficients by index ({labels}); refit is 0 where the detected order drops the term.",
        ),
    ]


def model_of(result: Any) -> Any:
    """The refit (else the over-parameterised) model with the removed offsets, for validation and export:
    an ``ArxModel`` (discrete domain) or a ``ContinuousModel`` (``lti(b reversed, a)``, as lp_check runs it).
    """
    import scipy.signal

    from sysid.arx import ArxModel
    from sysid.validation import ContinuousModel

    fit = result.refit if result.refit is not None else result
    if isinstance(fit.b, list):
        return None  # several inputs: b per input
    a, b = np.asarray(fit.a, dtype=float), np.asarray(fit.b, dtype=float)
    off = getattr(result, "offsets", None) or {"u": 0.0, "y": 0.0}
    if b.ndim != 1 or a.ndim != 1 or not np.all(np.isfinite(a)) or a.size < 1 or a[0] == 0:
        return None  # several inputs or a model that cannot be simulated: nothing to validate or export
    if result.domain == "discrete":
        return ArxModel(order=a.size - 1, a=a / a[0], b=b / a[0], delay=0, dt=result.dt, u_offset=off["u"],
                        y_offset=off["y"])
    if b.size > a.size:  # improper: it cannot be simulated
        return None
    return ContinuousModel(scipy.signal.lti(b[::-1], a), result.dt, off["u"], off["y"])


KIND = JobKind(
    name="lp_check",
    summary="Continuous-time model and its true order by L1 linear programming (paper 003).",
    params_model=LpCheckParams,
    inputs=(1, None),
    outputs=(1, 1),
    references=(0, 0),
    check=check,
    compute=compute,
    curves=curves,
    model_of=model_of,
)
