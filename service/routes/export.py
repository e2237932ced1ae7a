"""``GET /v1/jobs/{id}/export?format=mcap``: a succeeded job as one file for other tools (Foxglove)."""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Response
from fastapi.concurrency import run_in_threadpool

from service.dependencies import StorageDep
from service.export_mcap import job_to_mcap
from service.kinds import Curve
from service.routes.jobs import FinishedJob
from service.storage import NotFound, Storage

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


def _mcap(storage: Storage, doc: dict[str, Any]) -> bytes:
    job_id = doc["id"]
    result = json.loads(storage.result_bytes(job_id))
    curves = [Curve.load(storage.curve_file(job_id, n)) for n in storage.curve_names(job_id)]
    try:
        summary = storage.record_summary(doc["record_id"])
        record = storage.record_arrays(doc["record_id"])
    except NotFound:  # the record was deleted since: the export has the job's outputs only
        summary, record = {"dt": 1.0, "t0": 0.0}, None
    return job_to_mcap(doc, result, curves, record, float(summary["dt"]), float(summary["t0"]))


@router.get(
    "/{job_id}/export",
    summary="The job as one file: MCAP with the record, every track and curve, and the result",
    responses={
        200: {"content": {"application/x-mcap": {"schema": {"type": "string", "format": "binary"}}}},
        404: {},
        409: {},
    },
)
async def export_job(
    storage: StorageDep,
    doc: FinishedJob,
    format: Annotated[Literal["mcap"], Query(description="mcap (JSON-schema messages; Foxglove)")] = "mcap",  # noqa: A002
) -> Response:
    """The record's channels (``/record``), every per-sample curve (``/tracks/<name>``), every other
    curve as arrays (``/curves/<name>``) and the result document (``/result``), as JSON messages with
    JSON schemas, timed on the record's time axis."""
    data = await run_in_threadpool(_mcap, storage, doc)
    return Response(
        data,
        media_type="application/x-mcap",
        headers={"Content-Disposition": f'attachment; filename="{doc["id"]}.mcap"'},
    )
