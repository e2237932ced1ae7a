"""An upload's record format (from its content type, file name or first bytes) and the parse into a record."""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from typing import IO, TYPE_CHECKING, Any

from service.ingest import IngestError, Limits, RawRecord, Record, finalize
from service.ingest.stream import BodyFeed

if TYPE_CHECKING:
    from service.ingest.csv_format import ColumnSinks


@dataclass(frozen=True)
class IngestOptions:
    """The client's upload options (query parameters); each format uses those that apply to it."""

    dt: float | None = None
    t0: float | None = None
    name: str | None = None
    resample: str | None = None
    time_column: str | None = None
    charset: str | None = None
    names: str | None = None
    columns: str | None = None
    topics: str | None = None
    fields: str | None = None
    time_source: str | None = None


@dataclass(frozen=True)
class RecordFormat:
    """One record format: how it is recognised and parsed."""

    name: str
    content_types: tuple[str, ...]
    extensions: tuple[str, ...]
    magic: tuple[bytes, ...]
    parse: Callable[[bytes, IngestOptions, Limits], RawRecord]


def _json(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.json_format import parse_json

    raw = parse_json(data)
    if o.name and not raw.name:
        raw.name = o.name
    return raw


def _table_options(o: IngestOptions) -> dict[str, Any]:
    """The keywords of ``parse_csv`` / ``parse_csv_stream`` from the upload options."""
    return {"dt": o.dt, "t0": o.t0, "time_column": o.time_column, "name": o.name, "encoding": o.charset,
            "names": o.names, "columns": o.columns}


def _table(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.csv_format import parse_csv

    return parse_csv(data, **_table_options(o))


def _mcap(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.mcap_format import parse_mcap

    return parse_mcap(
        data,
        resample=o.resample,
        name=o.name,
        dt=o.dt,
        topics=o.topics,
        fields=o.fields,
        time_source=o.time_source,
        limits=limits,
    )


def _mat(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.mat_format import parse_mat

    return parse_mat(
        data, dt=o.dt, t0=o.t0, time_column=o.time_column, columns=o.columns, name=o.name, limits=limits
    )


def _tdms(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.tdms_format import parse_tdms

    return parse_tdms(data, dt=o.dt, t0=o.t0, columns=o.columns, name=o.name, limits=limits)


def _mdf(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.mdf_format import parse_mdf

    return parse_mdf(data, resample=o.resample, dt=o.dt, columns=o.columns, name=o.name, limits=limits)


def _arrow(data: bytes, o: IngestOptions, limits: Limits) -> RawRecord:
    from service.ingest.arrow_format import parse_arrow

    return parse_arrow(
        data, dt=o.dt, t0=o.t0, time_column=o.time_column, columns=o.columns, name=o.name, limits=limits
    )


FORMATS: tuple[RecordFormat, ...] = (
    RecordFormat("json", ("application/json",), (".json",), (), _json),
    RecordFormat(
        "csv",
        ("text/csv", "application/csv", "text/tab-separated-values"),
        (".csv", ".tsv", ".dat", ".txt", ".asc"),
        (),
        _table,
    ),
    RecordFormat("mcap", ("application/x-mcap", "application/mcap"), (".mcap",), (b"\x89MCAP",), _mcap),
    RecordFormat(
        "mat",
        ("application/x-matlab-data", "application/x-hdf5"),
        (".mat", ".h5", ".hdf5"),
        (b"MATLAB 5.0 MAT-file", b"MATLAB 7.3 MAT-file", b"\x89HDF\r\n\x1a\n"),
        _mat,
    ),
    RecordFormat("tdms", ("application/x-tdms",), (".tdms",), (b"TDSm",), _tdms),
    RecordFormat("mdf", ("application/x-mdf", "application/x-mf4"), (".mf4", ".mdf"), (b"MDF     ",), _mdf),
    RecordFormat(
        "parquet",
        ("application/vnd.apache.parquet", "application/x-parquet"),
        (".parquet",),
        (b"PAR1",),
        _arrow,
    ),
    RecordFormat(
        "arrow",
        ("application/vnd.apache.arrow.file", "application/vnd.apache.arrow.stream"),
        (".arrow", ".feather", ".arrows"),
        (b"ARROW1", b"\xff\xff\xff\xff"),
        _arrow,
    ),
)
BY_NAME = {f.name: f for f in FORMATS}
GENERIC_TYPES = ("application/octet-stream", "text/plain")


def _looks_like_text(data: bytes) -> bool:
    head = data[:4096]
    return bool(head.strip()) and b"\x00" not in head


def detect_format(ctype: str, data: bytes, filename: str | None) -> RecordFormat | None:
    """The format of an upload with content type ``ctype`` (lower case, no parameters); None if unknown.

    A declared record type wins; then the file name's extension; then, for generic bodies
    (``application/octet-stream``, ``text/plain``), the first bytes: a format's magic number, a leading
    ``{`` (JSON), else text is a table.
    """
    for f in FORMATS:
        if ctype in f.content_types:
            return f
    if ctype.startswith("application/") and ctype.endswith("+json"):
        return BY_NAME["json"]
    name = (filename or "").lower()
    for f in FORMATS:
        if name.endswith(f.extensions):
            return f
    if ctype in GENERIC_TYPES:
        for f in FORMATS:
            if f.magic and data.startswith(f.magic):
                return f
        if data[:4096].lstrip()[:1] == b"{":
            return BY_NAME["json"]
        if _looks_like_text(data):
            return BY_NAME["csv"]
    return None


def known_types() -> str:
    """The content types and extensions of the record formats, for a 415 message."""
    types = ", ".join(f.content_types[0] for f in FORMATS)
    exts = " ".join(e for f in FORMATS for e in f.extensions)
    return f"{types} (file extensions {exts})"


class UnknownFormatError(Exception):
    """The upload is in none of the record formats (answered 415)."""


def _spooled(feed: BodyFeed, spool_dir: str | None) -> IO[bytes]:
    """The rest of the body written to a temporary file (removed when closed), positioned at its start."""
    spool = tempfile.TemporaryFile(dir=spool_dir)  # noqa: SIM115 - the caller's context manager closes it
    try:
        block = bytearray(1 << 20)
        while k := feed.readinto(block):
            spool.write(memoryview(block)[:k])
        spool.seek(0)
    except BaseException:
        spool.close()
        raise
    return spool


def parse_stream(
    ctype: str,
    feed: BodyFeed,
    options: IngestOptions,
    limits: Limits | None = None,
    spool_dir: str | None = None,
    on_parsed: Callable[[RawRecord], object] | None = None,
    column_sinks: ColumnSinks | None = None,
) -> Record:
    """``parse_record`` on a body that is still arriving through ``feed`` (run in a thread).

    The format is found from the content type and the first bytes. Tables are parsed while the body
    arrives (``parse_csv_stream``); JSON is spooled to a file and read from there in passes that never
    hold the whole text (``parse_json_file``); MCAP is spooled too and read from the file record by record
    (``parse_mcap``); the other formats read it whole first. ``on_parsed`` is called with a table's or
    JSON record's parsed arrays before the checks (``finalize``): the upload starts storing them then.
    ``column_sinks`` gives where a table's fast path also writes its rows (``parse_csv_stream``).

    Raises
    ------
    UnknownFormatError
        No record format matches (415).
    IngestError
        The body is not a valid record.
    """
    try:
        head = feed.peek_head(4096)
        fmt = detect_format(ctype, head, None)
        if fmt is None:
            raise UnknownFormatError(ctype)
        limits = limits or Limits()
        if fmt.name == "csv":
            from service.ingest.csv_format import parse_csv_stream

            raw = parse_csv_stream(feed, column_sinks, **_table_options(options))
        elif fmt.name == "json":
            from service.ingest.json_format import parse_json_file

            with _spooled(feed, spool_dir) as spool:
                raw = parse_json_file(spool)
            if options.name and not raw.name:
                raw.name = options.name
        elif fmt.name == "mcap":  # read from the spool record by record, never held whole
            with _spooled(feed, spool_dir) as spool:
                return parse_record(fmt, spool, options, limits)  # type: ignore[arg-type]
        else:
            return parse_record(fmt, feed.read_all(), options, limits)
        if options.resample not in (None, "linear"):
            raise IngestError(f"resample={options.resample!r}: the only method is 'linear'")
        if on_parsed is not None:
            on_parsed(raw)
        return finalize(raw, resample=options.resample, limits=limits)
    finally:
        feed.reader_done()


def parse_record(
    fmt: RecordFormat, data: bytes, options: IngestOptions, limits: Limits | None = None
) -> Record:
    """Parse ``data`` in format ``fmt`` and apply the checks all formats share (``IngestError`` if bad).

    Parameters
    ----------
    fmt : RecordFormat
        From ``detect_format``.
    data : bytes
        The upload.
    options : IngestOptions
        The client's options.
    limits : Limits, optional
        Samples, channels, decompressed bytes and the uniformity tolerance (the app's settings).

    Returns
    -------
    Record
    """
    limits = limits or Limits()
    raw = fmt.parse(data, options, limits)
    if options.resample not in (None, "linear"):
        raise IngestError(f"resample={options.resample!r}: the only method is 'linear'")
    return finalize(raw, resample=options.resample, limits=limits)
