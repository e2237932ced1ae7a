"""``/v1/records``: upload (JSON, CSV, MCAP, multipart), list, get, download, delete."""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse, StreamingResponse

from service import pagination
from service.csv_export import csv_chunks, csv_header
from service.dependencies import SettingsDep, StorageDep
from service.ingest import IngestError, Limits, RawRecord, Record
from service.ingest.formats import (
    IngestOptions,
    RecordFormat,
    UnknownFormatError,
    detect_format,
    known_types,
    parse_record,
    parse_stream,
)
from service.ingest.stream import BodyFeed
from service.problems import TYPE_BASE, ProblemError
from service.records import UploadData, public_summary, record_time, save_new_record
from service.routes.body import JSONBodyRoute, read_body_into, replayed, stream_body_to, upload_slot
from service.schemas import RecordPage, RecordSummary
from service.storage import NotFound

if TYPE_CHECKING:
    from service.ingest.csv_format import ColumnSinks

router = APIRouter(prefix="/v1/records", tags=["records"], route_class=JSONBodyRoute)

_UPLOAD_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"$ref": "#/components/schemas/RecordData"}},
        "text/csv": {"schema": {"type": "string"}, "example": "time,u,y\n0.0,1.0,0.0\n0.01,0.5,0.1\n"},
        "application/x-mcap": {"schema": {"type": "string", "format": "binary"}},
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["file"],
                "properties": {"file": {"type": "string", "format": "binary"}},
            }
        },
    },
}


def _not_found(record_id: str) -> ProblemError:
    return ProblemError(
        404, "Record not found", f"there is no record {record_id!r}", type_=TYPE_BASE + "record-not-found"
    )


def _charset(content_type: str) -> str | None:
    """The ``charset`` parameter of a content-type header value, if any."""
    for param in content_type.split(";")[1:]:
        key, _, value = param.partition("=")
        if key.strip().lower() == "charset" and value.strip():
            return value.strip().strip('"')
    return None


async def _multipart_file(
    request: Request, body: bytes | bytearray
) -> tuple[str, bytes, str | None, str | None]:
    """The ``file`` part of a multipart body: (content type, bytes, filename, charset)."""
    try:
        form = await replayed(request, bytes(body)).form(max_files=1, max_fields=20)
    except Exception as exc:  # malformed multipart
        raise ProblemError(400, "Bad request", f"the multipart body could not be parsed: {exc}") from None
    part = form.get("file")
    if part is None or isinstance(part, str):
        raise ProblemError(
            422,
            "Invalid record",
            "the multipart body needs a 'file' part with the record",
            type_=TYPE_BASE + "invalid-record",
            errors=[{"loc": ["body", "file"], "msg": "missing file part", "type": "missing"}],
        )
    data = await part.read()
    full = part.content_type or ""
    return full.split(";")[0].strip().lower(), data, part.filename, _charset(full)


@dataclass(frozen=True)
class _Upload:
    """An upload's record bytes (the ``file`` part of a multipart body), their format and charset."""

    format: RecordFormat
    data: bytes
    charset: str | None
    filename: str | None = None


async def _read_upload(request: Request, limit: int) -> _Upload:
    """Read the body (at most ``limit`` bytes, else 413) and find its record format (else 415)."""
    full_ctype = request.headers.get("content-type", "")
    ctype = full_ctype.split(";")[0].strip().lower()
    charset = _charset(full_ctype)
    body: bytes | bytearray = await read_body_into(request, limit, "SYSID_MAX_UPLOAD_BYTES")
    filename = None
    multipart = ctype == "multipart/form-data"
    if multipart:
        ctype, body, filename, charset = await _multipart_file(request, body)
    fmt = detect_format(ctype, body, filename)
    if fmt is None:
        what = f"content type {ctype or '(none)'!r}"
        if multipart:
            what = (
                f"the 'file' part (filename {filename!r}, content type {ctype or '(none)'!r})"
                if ctype
                else f"the 'file' part has no content type and its filename {filename!r} has no record "
                "format's extension, so it"
            )
        raise _unsupported(what)
    return _Upload(fmt, body, charset, filename)


def _unsupported(what: str) -> ProblemError:
    return ProblemError(
        415,
        "Unsupported media type",
        f"{what} is not a record format; send one of {known_types()}, or multipart/form-data with "
        "a 'file' part of one of these",
        type_=TYPE_BASE + "unsupported-media-type",
    )


async def _stream_upload(
    request: Request,
    ctype: str,
    options: IngestOptions,
    limits: Limits,
    on_parsed: Callable[[RawRecord], object] | None = None,
    column_sinks: ColumnSinks | None = None,
) -> Record:
    """Parse a raw upload in a thread while its body arrives (413 past ``SYSID_MAX_UPLOAD_BYTES``).

    The parser reads what the event loop receives through a ``BodyFeed`` (tables are parsed as the bytes
    come in); a body the parser refuses early is still read to its end, so the client gets the answer.
    ``on_parsed`` gets the parsed arrays before the checks, and a table's rows are also written where
    ``column_sinks`` says (``parse_stream``).
    """
    settings = request.app.state.settings
    declared = request.headers.get("content-length")
    feed = BodyFeed(int(declared) if declared and declared.isdigit() else None)
    spool_dir = str(request.app.state.storage.root / "tmp")
    work = asyncio.get_running_loop().run_in_executor(
        None, parse_stream, ctype, feed, options, limits, spool_dir, on_parsed, column_sinks
    )
    try:
        await stream_body_to(request, feed, settings.max_upload_bytes, "SYSID_MAX_UPLOAD_BYTES")
    except BaseException:
        feed.abort()
        with contextlib.suppress(Exception):
            await work
        raise
    feed.finish()
    try:
        return await work
    except UnknownFormatError:
        raise _unsupported(f"content type {ctype or '(none)'!r}") from None


def _stem(filename: str | None) -> str | None:
    """A multipart filename without its directories and extension (the record's default name)."""
    if not filename:
        return None
    base = filename.replace("\\", "/").rsplit("/", 1)[-1]
    stem = base.rsplit(".", 1)[0] if "." in base.lstrip(".") else base
    return stem[:200] or None


@router.post(
    "",
    status_code=201,
    response_model=RecordSummary,
    summary="Upload a record",
    openapi_extra={"requestBody": _UPLOAD_BODY},
    responses={400: {}, 413: {}, 415: {}, 422: {}, 503: {}},
)
async def upload_record(
    request: Request,
    storage: StorageDep,
    settings: SettingsDep,
    dt: Annotated[
        float | None,
        Query(gt=0, allow_inf_nan=False, description="Sample time (s) for CSV without a time column."),
    ] = None,
    t0: Annotated[
        float | None,
        Query(allow_inf_nan=False, description="Start time (s) for CSV without a time column."),
    ] = None,
    name: Annotated[str | None, Query(max_length=200, description="Record name.")] = None,
    resample: Annotated[
        Literal["linear"] | None,
        Query(description="Interpolate non-uniform timestamps onto a uniform grid instead of refusing them."),
    ] = None,
    time_column: Annotated[
        str | None, Query(description="Tables: name of the time column (default time or t).")
    ] = None,
    names: Annotated[
        str | None,
        Query(
            max_length=2000,
            description="Tables: comma-separated channel names for the columns (replacing a header row "
            "or the default c0, c1, ...).",
        ),
    ] = None,
    columns: Annotated[
        str | None,
        Query(max_length=2000, description="Tables: comma-separated names of the channels to keep."),
    ] = None,
    topics: Annotated[
        str | None,
        Query(max_length=2000, description="MCAP: comma-separated topics to read (default all)."),
    ] = None,
    fields: Annotated[
        str | None,
        Query(
            max_length=2000,
            description="MCAP: comma-separated fields (or channel names topic/field) to keep (default all "
            "numeric fields).",
        ),
    ] = None,
    time_source: Annotated[
        str | None,
        Query(
            max_length=200,
            description="MCAP: log_time (default), publish_time, or a message field holding the time "
            "(seconds, or a ROS time {sec, nanosec} such as header/stamp).",
        ),
    ] = None,
) -> JSONResponse:
    """Upload a record in one of the formats of the README's table, raw or as a multipart ``file`` part."""
    async with upload_slot(request.app, settings.max_concurrent_uploads):
        full_ctype = request.headers.get("content-type", "")
        ctype = full_ctype.split(";")[0].strip().lower()
        options = IngestOptions(
            dt=dt,
            t0=t0,
            name=name,
            resample=resample,
            time_column=time_column,
            charset=_charset(full_ctype),
            names=names,
            columns=columns,
            topics=topics,
            fields=fields,
            time_source=time_source,
        )
        limits = Limits(
            settings.max_samples,
            settings.max_channels,
            settings.time_tolerance,
            settings.max_decompressed_bytes,
            settings.max_metadata_bytes,
            settings.max_metadata_depth,
        )
        data = UploadData(storage)  # the record's data.npz, begun while the upload is parsed
        try:
            if ctype == "multipart/form-data":
                up = await _read_upload(request, settings.max_upload_bytes)
                options = replace(options, name=name or _stem(up.filename), charset=up.charset)
                rec = await run_in_threadpool(parse_record, up.format, up.data, options, limits)
                del up
            else:
                rec = await _stream_upload(request, ctype, options, limits, data.parsed, data.column_file)
            summary = await run_in_threadpool(save_new_record, storage, rec, data.written)
        except IngestError as exc:
            raise ProblemError(
                exc.status,
                exc.title,
                exc.detail,
                type_=TYPE_BASE + "invalid-record",
                errors=exc.errors or None,
            ) from None
        finally:  # what was not installed is removed before the answer (it waits for its write)
            await run_in_threadpool(data.discard)
    return JSONResponse(
        public_summary(summary), status_code=201, headers={"Location": f"/v1/records/{summary['id']}"}
    )


@router.get("", response_model=RecordPage, summary="List records (newest first)", responses={400: {}})
def list_records(
    storage: StorageDep,
    page_size: Annotated[int, Query(ge=1, le=200)] = 50,
    page_token: Annotated[str | None, Query()] = None,
) -> dict[str, Any]:
    page, last = storage.page_records(pagination.decode_token(page_token, {}), page_size)
    items = [public_summary(x) for x in page if _listable(x)]
    return {"items": items, "next_page_token": pagination.encode_token(last, {})}


def _listable(summary: Any) -> bool:
    """A stored summary that the listing can show (one unreadable summary must not fail the listing)."""
    try:
        RecordSummary.model_validate(public_summary(summary))
        json.dumps(summary, allow_nan=False)
        float(summary.get("created_ts", 0.0))
    except Exception:  # noqa: BLE001 - malformed, too deep, not JSON: leave it out of the listing
        return False
    return True


@router.get("/{record_id}", response_model=RecordSummary, summary="A record's summary", responses={404: {}})
def get_record(storage: StorageDep, record_id: str) -> dict[str, Any]:
    try:
        return public_summary(storage.record_summary(record_id))
    except NotFound:
        raise _not_found(record_id) from None


@router.get(
    "/{record_id}/data",
    summary="Download a record's samples",
    responses={
        200: {
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/RecordData"}},
                "text/csv": {"schema": {"type": "string"}},
            }
        },
        404: {},
    },
)
def get_record_data(
    storage: StorageDep, record_id: str, format: Annotated[Literal["json", "csv"], Query()] = "json"
) -> Response:  # noqa: A002
    """The samples in the upload's own shape (``json``: dt, t0, channels) or as CSV with a time column."""
    try:
        summary = storage.record_summary(record_id)
        arrays = storage.record_arrays(record_id)
    except NotFound:
        raise _not_found(record_id) from None
    if format == "csv":
        header = csv_header(["time", *arrays])
        time = record_time(storage, summary)
        return StreamingResponse(
            csv_chunks(header, summary["t0"], summary["dt"], list(arrays.values()), time=time),
            media_type="text/csv",
            headers={"Content-Disposition": f'attachment; filename="{record_id}.csv"'},
        )
    doc = {
        "name": summary.get("name"),
        "dt": summary["dt"],
        "t0": summary["t0"],
        "channels": {k: v.tolist() for k, v in arrays.items()},
        "units": summary.get("units") or {},
        "metadata": summary.get("metadata") or {},
    }
    return Response(json.dumps(doc, allow_nan=False), media_type="application/json")


@router.delete("/{record_id}", status_code=204, summary="Delete a record", responses={404: {}})
def delete_record(storage: StorageDep, record_id: str) -> Response:
    try:
        storage.delete_record(record_id)
    except NotFound:
        raise _not_found(record_id) from None
    return Response(status_code=204)
