"""``/v1/signals``: excitation signals a rig can fetch from the service (issue 4).

``GET /v1/signals/prbs`` answers a maximal-length binary sequence (``sysid.signals.prbs``) in the shape of
a record's data (``GET /v1/records/{id}/data``): JSON ``{"name", "dt", "t0", "channels": {"u": [...]},
"metadata": {"signal": {...}}}`` or CSV with a ``time`` column, so the answer can be uploaded back
unchanged as a record. With ``store=true`` it is also saved as a record (``201`` and ``Location``, the
record's summary in the JSON body under ``record``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse, Response, StreamingResponse

from service.csv_export import csv_chunks
from service.dependencies import SettingsDep, StorageDep
from service.ingest import Record
from service.problems import TYPE_BASE, ProblemError
from service.records import public_summary, save_new_record
from service.routes.body import JSONBodyRoute

router = APIRouter(prefix="/v1/signals", tags=["signals"], route_class=JSONBodyRoute)


def _too_long(n: int, limit: int) -> ProblemError:
    return ProblemError(
        422,
        "Signal too long",
        f"bits, clock and periods give {n} samples; this service's limit is {limit} (SYSID_MAX_SAMPLES): "
        "use fewer bits, a shorter clock period or fewer periods",
        type_=TYPE_BASE + "signal-too-long",
        errors=[
            {"loc": ["query", "periods"], "msg": f"signal longer than {limit} samples", "type": "too_long"}
        ],
    )


def _check_finite(amplitude: float, offset: float, dt: float, n: int) -> None:
    """offset +- amplitude and the time axis dt (n - 1) must stay finite floats (JSON has no Infinity)."""
    errors = []
    if not np.isfinite(abs(offset) + amplitude):
        errors.append(
            {"loc": ["query", "amplitude"], "msg": "offset +- amplitude is beyond the float64 range",
             "type": "out_of_range"}
        )
    with np.errstate(over="ignore", divide="ignore"):
        dt64 = np.float64(dt)
        if not (np.isfinite(dt64 * (n - 1)) and np.isfinite(1.0 / dt64)):
            errors.append(
                {"loc": ["query", "dt"], "msg": f"dt x {n - 1} samples (or 1/dt) is beyond the float64 range",
                 "type": "out_of_range"}
            )
    if errors:
        raise ProblemError(
            422,
            "Request validation failed",
            "; ".join(f"{e['loc'][1]}: {e['msg']}" for e in errors),
            type_=TYPE_BASE + "validation-failed",
            errors=errors,
        )


@router.get(
    "/prbs",
    summary="A maximal-length binary sequence (PRBS) as an excitation signal",
    responses={
        200: {"content": {"text/csv": {"schema": {"type": "string"}}}},
        201: {"description": "Stored as a record (store=true); Location names it."},
        422: {},
    },
)
def get_prbs(
    storage: StorageDep,
    settings: SettingsDep,
    bits: Annotated[
        int, Query(ge=3, le=24, description="Shift-register length; period 2^bits - 1 chips.")
    ] = 10,
    amplitude: Annotated[
        float,
        Query(gt=0, allow_inf_nan=False, description="The signal switches between offset +- amplitude."),
    ] = 1.0,
    clock: Annotated[int, Query(ge=1, description="Clock period in samples (samples per chip).")] = 1,
    periods: Annotated[int, Query(ge=1, description="Number of whole periods.")] = 1,
    offset: Annotated[
        float, Query(allow_inf_nan=False, description="Level the signal switches around.")
    ] = 0.0,
    dt: Annotated[float, Query(gt=0, allow_inf_nan=False, description="Sample time in seconds.")] = 1.0,
    format: Annotated[Literal["json", "csv"], Query(description="json (record-data shape) or csv.")] = "json",
    store: Annotated[bool, Query(description="Also save the signal as a record.")] = False,
    name: Annotated[str | None, Query(max_length=200, description="Record name (store=true).")] = None,
) -> Response:
    """Generate ``sysid.signals.prbs(bits, amplitude=, clock=, periods=, offset=)`` sampled at ``dt``."""
    from sysid.signals import prbs

    limit = settings.max_samples
    n = (2**bits - 1) * clock * periods
    if n > limit:
        raise _too_long(n, limit)
    _check_finite(amplitude, offset, dt, n)
    sig = prbs(bits, amplitude=amplitude, clock=clock, periods=periods, offset=offset)
    desc = sig.to_dict(include_samples=False)
    desc["dt"] = dt
    rec_name = name or f"prbs-{bits}bit-clock{clock}-x{periods}"
    headers: dict[str, str] = {}
    status = 200
    stored: dict[str, Any] | None = None
    if store:
        rec = Record(
            channels={"u": np.asarray(sig.u, dtype=float)},
            dt=dt,
            t0=0.0,
            name=rec_name,
            units={},
            metadata={"generated_by": "GET /v1/signals/prbs", "signal": desc},
            source_format="generated",
        )
        summary = save_new_record(storage, rec)
        stored = public_summary(summary)
        headers["Location"] = f"/v1/records/{summary['id']}"
        status = 201
    if format == "csv":
        return StreamingResponse(
            csv_chunks("time,u\n", 0.0, dt, [np.asarray(sig.u, dtype=float)]),
            status_code=status,
            media_type="text/csv",
            headers=headers,
        )
    body: dict[str, Any] = {
        "name": rec_name,
        "dt": dt,
        "t0": 0.0,
        "channels": {"u": sig.u.tolist()},
        "metadata": {"signal": desc},
    }
    if stored is not None:
        body["record"] = stored
    return JSONResponse(body, status_code=status, headers=headers)
