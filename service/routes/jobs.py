"""``/v1/jobs``: submit (single, batch, idempotent), status, list, cancel, result, curves, artifacts."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Annotated, Any, Literal, TypeVar

import orjson
import redis
from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.responses import JSONResponse

from service import curves, notify, pagination, submission
from service import queue as q
from service.dependencies import SettingsDep, StorageDep, storage_of
from service.jobs import is_terminal, now_iso, public_view, status_phrase
from service.kinds import Curve, registry
from service.problems import TYPE_BASE, ProblemError
from service.routes.body import JSONBodyRoute
from service.schemas import (
    ArtifactList,
    BatchResult,
    BatchSpec,
    CurveData,
    CurveList,
    JobPage,
    JobSpec,
    JobStatus,
    JobView,
)
from service.settings import Settings
from service.storage import NotFound, Storage

log = logging.getLogger("sysid.jobs")
router = APIRouter(prefix="/v1/jobs", tags=["jobs"], route_class=JSONBodyRoute)

T = TypeVar("T")
# Submissions run in these threads (their fsync must not block the event loop). The routes hand them
# over with asyncio's executor: Starlette's run_in_threadpool (anyio), which a synchronous route gets,
# costs more CPU per hand-off (docs/throughput.md, "API per request").
_SUBMITTERS = ThreadPoolExecutor(max_workers=8, thread_name_prefix="sysid-submit")


async def _in_thread(fn: Callable[..., T], *args: Any) -> T:
    """``fn(*args)`` in a submission thread, awaited on the event loop."""
    return await asyncio.get_running_loop().run_in_executor(_SUBMITTERS, functools.partial(fn, *args))


def _job_not_found(job_id: str) -> ProblemError:
    return ProblemError(
        404, "Job not found", f"there is no job {job_id!r}", type_=TYPE_BASE + "job-not-found"
    )


def load_job(storage: Storage, job_id: str) -> dict[str, Any]:
    """The job document of the path's ``job_id``; ``404`` if there is none."""
    try:
        return storage.load_job(job_id)
    except NotFound:
        raise _job_not_found(job_id) from None


async def _job_doc(storage: StorageDep, job_id: str) -> dict[str, Any]:
    # async: a small file read on the event loop costs less than FastAPI's hand-off to its thread pool
    return load_job(storage, job_id)


JobDoc = Annotated[dict[str, Any], Depends(_job_doc)]

# ``?wait=S`` of a job's GET and of a submission: answer once the job is terminal or S seconds passed
Wait = Annotated[
    float | None,
    Query(
        ge=0,
        le=60,
        description="Answer as soon as the job is terminal (succeeded, failed, canceled), or after "
        "this many seconds with the job as it is then (no polling needed).",
    ),
]


def _json(body: Any, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    """A JSON answer serialised by orjson (the route's ``response_model`` documents it)."""
    return Response(
        orjson.dumps(body), status_code=status_code, headers=headers, media_type="application/json"
    )


def _accepted(doc: dict[str, Any]) -> Response:
    return _json(public_view(doc), 202, {"Location": f"/v1/jobs/{doc['id']}", "Retry-After": "1"})


async def _waited(
    storage: Storage, settings: Settings, doc: dict[str, Any], wait: float | None
) -> dict[str, Any]:
    """The job document once the job is terminal or ``wait`` seconds passed (at once without ``wait``),
    with the broker's live progress if it is running.

    On the event loop throughout: the document is a small file read, the wait an event of the process's
    one broker subscription (service/notify.py).
    """
    client = notify.async_client(settings.redis_url) if settings.redis_url else None
    job_id = doc["id"]
    if wait and not is_terminal(doc):

        async def load() -> dict[str, Any]:
            return load_job(storage, job_id)

        doc = await notify.wait_for_job(client, job_id, wait, load)
    if client is not None and doc["status"] == "running":
        with contextlib.suppress(redis.RedisError, OSError):
            doc = notify.with_live_progress(doc, await notify.async_live_progress(client, job_id))
    return doc


@router.post(
    "",
    status_code=202,
    response_model=JobView,
    summary="Submit a job",
    responses={404: {}, 409: {}, 422: {}, 503: {}},
)
async def submit_job(
    request: Request,
    spec: JobSpec,
    idempotency_key: Annotated[
        str | None,
        Header(
            max_length=200,
            description="Retrying a submission with the same key returns the first job "
            "(as long as that job exists); the same key with a different body is refused (422).",
        ),
    ] = None,
    wait: Wait = None,
) -> Response:
    """Validate and queue a job: ``202`` with the job and ``Location: /v1/jobs/{id}`` (with ``wait``, the
    job as it is when it ends or the time is up)."""
    # the storage and settings from the request, not as dependencies: two fewer solves per submission
    storage, settings = storage_of(request), request.app.state.settings
    doc = await _in_thread(submission.submit, storage, settings, spec, idempotency_key)
    if wait:
        doc = await _waited(storage, settings, doc, wait)
    return _accepted(doc)


@router.post(
    "/batch",
    status_code=202,
    response_model=BatchResult,
    summary="Submit several jobs",
    responses={413: {}, 422: {}, 503: {}},
)
async def submit_batch(storage: StorageDep, settings: SettingsDep, batch: BatchSpec) -> JSONResponse:
    """All-or-nothing: every spec is validated first; if one is refused, none is queued."""
    docs = await _in_thread(submission.submit_batch, storage, settings, batch.jobs)
    return JSONResponse({"jobs": [public_view(d) for d in docs]}, status_code=202)


@router.get("", response_model=JobPage, summary="List jobs (newest first)", responses={400: {}, 422: {}})
def list_jobs(
    storage: StorageDep,
    settings: SettingsDep,
    status: Annotated[JobStatus | None, Query()] = None,
    kind: Annotated[str | None, Query()] = None,
    record_id: Annotated[str | None, Query()] = None,
    page_size: Annotated[int, Query(ge=1, le=200)] = 50,
    page_token: Annotated[str | None, Query()] = None,
) -> Response:
    """A page from the listing index (service/index.py); the body is the documents as stored, so it is
    sent without another validation pass (``JobPage`` documents it)."""
    if kind is not None and kind not in registry(settings):
        known = sorted(registry(settings))
        raise ProblemError(
            422,
            "Request validation failed",
            f"unknown job kind {kind[:100]!r} in the filter; known kinds: {known}",
            errors=[{"loc": ["query", "kind"], "msg": f"expected one of {known}", "type": "enum"}],
        )
    filters = {"status": status, "kind": kind, "record_id": record_id}
    after = pagination.decode_token(page_token, filters)
    page, last = storage.page_jobs(filters, after, page_size)
    token = pagination.encode_token(last, filters)
    body = {"items": [public_view(d) for d in page], "next_page_token": token}
    return Response(json.dumps(body, separators=(",", ":")), media_type="application/json")


@router.get("/{job_id}", response_model=JobView, summary="A job's status and progress", responses={404: {}})
async def get_job(
    storage: StorageDep,
    settings: SettingsDep,
    doc: JobDoc,
    wait: Wait = None,
) -> Response:
    view = public_view(await _waited(storage, settings, doc, wait))
    view.setdefault("callback_url", None)  # as JobView serialises them (this answer skips its validation)
    view.setdefault("deliveries", None)
    return _json(view)


@router.post(
    "/{job_id}/cancel",
    status_code=202,
    response_model=JobView,
    summary="Cancel a job",
    responses={404: {}, 409: {}},
)
def cancel_job(storage: StorageDep, settings: SettingsDep, doc: JobDoc) -> JSONResponse:
    """Cancel a queued job, or stop a running one (its executor process is killed): it ends ``canceled``."""
    doc = _cancel(storage, settings, doc["id"])
    return JSONResponse(public_view(doc), status_code=202, headers={"Location": f"/v1/jobs/{doc['id']}"})


def _cancel(storage: Storage, settings: Settings, job_id: str) -> dict[str, Any]:
    """Mark the job ``canceled`` and stop its attempt; ``409`` if it had already finished."""

    def change(doc: dict[str, Any]) -> dict[str, Any]:
        if is_terminal(doc):
            raise ProblemError(
                409,
                "Job already finished",
                f"job {job_id} {status_phrase(doc['status'])}; only queued or running jobs can be canceled",
                type_=TYPE_BASE + "job-finished",
                status_now=doc["status"],
            )
        ts = now_iso()
        fraction = notify.with_live_progress(doc, live)["progress"]["fraction"]
        doc.update(
            status="canceled",
            cancel_requested=True,
            finished_at=ts,
            updated_at=ts,
            progress={"fraction": fraction, "stage": "canceled"},
        )
        return doc

    live = None
    with contextlib.suppress(redis.RedisError, OSError):  # the progress the job had reached
        live = notify.live_progress(q.connection(settings), job_id)
    doc = storage.update_job(job_id, change)
    try:
        notify.finish(q.connection(settings), doc)
        q.cancel(job_id, doc["attempt"], settings)
    except redis.RedisError as exc:  # the worker notices the canceled document at its next progress step
        log.warning("cancel of %s: broker unreachable (%s); relying on the job's own check", job_id, exc)
    return doc


@router.delete("/{job_id}", status_code=204, summary="Delete a job and its results", responses={404: {}})
def delete_job(storage: StorageDep, settings: SettingsDep, doc: JobDoc) -> Response:
    """Delete a job with its result, curves and artifacts (a queued or running job is canceled first)."""
    job_id = doc["id"]
    if not is_terminal(doc):
        with contextlib.suppress(ProblemError):  # it finished meanwhile
            _cancel(storage, settings, job_id)
    try:
        storage.delete_job(job_id)
    except NotFound:
        raise _job_not_found(job_id) from None
    return Response(status_code=204)


def finished_job(doc: JobDoc) -> dict[str, Any]:
    """The job document of the path's ``job_id`` if the job succeeded; ``409`` while it has no result."""
    if doc["status"] != "succeeded":
        job_id = doc["id"]
        detail = f"job {job_id} {status_phrase(doc['status'])}"
        if doc["status"] in ("queued", "running"):
            detail += "; poll GET /v1/jobs/{id} until it has succeeded".replace("{id}", job_id)
        elif doc["status"] == "failed" and doc.get("error"):
            detail += f": {doc['error'].get('detail')}"
        raise ProblemError(
            409,
            "Job not finished" if doc["status"] in ("queued", "running") else "Job has no result",
            detail,
            type_=TYPE_BASE + "job-not-finished",
            status_now=doc["status"],
            headers={"Retry-After": "1"} if doc["status"] in ("queued", "running") else None,
        )
    return doc


async def _finished_doc(doc: JobDoc) -> dict[str, Any]:
    return finished_job(doc)


FinishedJob = Annotated[dict[str, Any], Depends(_finished_doc)]


@router.get("/{job_id}/result", summary="The job's result document", responses={404: {}, 409: {}})
def get_result(storage: StorageDep, doc: FinishedJob) -> Response:
    """The kind's result document with the envelope (kind, params, record_id, channels, elapsed_s, ...)."""
    return Response(storage.result_bytes(doc["id"]), media_type="application/json")


@router.get(
    "/{job_id}/curves", response_model=CurveList, summary="The job's curves", responses={404: {}, 409: {}}
)
def list_curves(storage: StorageDep, doc: FinishedJob) -> dict[str, Any]:
    job_id = doc["id"]
    entries = []
    for name in storage.curve_names(job_id):
        c = Curve.load(storage.curve_file(job_id, name))
        entries.append(curves.listing_entry(c, name, href=f"/v1/jobs/{job_id}/curves/{name}"))
    return {"job_id": job_id, "curves": entries}


@router.get(
    "/{job_id}/curves/{name}",
    response_model=CurveData,
    summary="One curve",
    responses={
        200: {"content": {"application/json": {}, "text/csv": {"schema": {"type": "string"}}}},
        404: {},
        409: {},
    },
)
def get_curve(
    storage: StorageDep,
    job_id: str,
    name: str,
    format: Annotated[Literal["json", "csv"], Query()] = "json",  # noqa: A002
    max_points: Annotated[
        int | None,
        Query(
            ge=4,
            le=10_000_000,
            description=(
                "Thin to max_points points (at least 2 x number of series + 2 are allowed): the first "
                "and last samples, each bucket's minimum and maximum of every series (peaks survive), "
                "and evenly spaced samples up to the budget."
            ),
        ),
    ] = None,
) -> Response:
    # looked up here, not as a dependency: a malformed query (422) is answered before the lookup (404/409)
    finished_job(load_job(storage, job_id))
    try:
        c = Curve.load(storage.curve_file(job_id, name))
    except NotFound:
        names = storage.curve_names(job_id)
        raise ProblemError(
            404,
            "Curve not found",
            f"job {job_id} has no curve {name!r}; it has {names}",
            type_=TYPE_BASE + "curve-not-found",
        ) from None
    shown = curves.thinned(c, max_points)
    if format == "csv":
        return Response(curves.to_csv(shown), media_type="text/csv")
    return Response(curves.to_json(shown, n_points_total=len(c.x)), media_type="application/json")


@router.get(
    "/{job_id}/artifacts",
    response_model=ArtifactList,
    summary="The job's binary artifacts",
    responses={404: {}, 409: {}},
)
def list_artifacts(storage: StorageDep, doc: FinishedJob) -> dict[str, Any]:
    job_id = doc["id"]
    items = []
    for n in storage.artifact_names(job_id):
        items.append(
            {
                "name": n,
                "size": storage.artifact_size(job_id, n),
                "href": f"/v1/jobs/{job_id}/artifacts/{n}",
            }
        )
    return {"job_id": job_id, "artifacts": items}


@router.get(
    "/{job_id}/artifacts/{name}",
    summary="Download one artifact",
    dependencies=[Depends(_finished_doc)],
    responses={
        200: {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}},
        404: {},
        409: {},
    },
)
def get_artifact(storage: StorageDep, job_id: str, name: str) -> Response:
    try:
        data = storage.artifact_bytes(job_id, name)
    except NotFound:
        raise ProblemError(
            404,
            "Artifact not found",
            f"job {job_id} has no artifact {name!r}; it has {storage.artifact_names(job_id)}",
            type_=TYPE_BASE + "artifact-not-found",
        ) from None
    media = "application/json" if name.endswith(".json") else "application/octet-stream"
    return Response(data, media_type=media, headers={"Content-Disposition": f'attachment; filename="{name}"'})
