"""An upload's record format (from its content type, file name or first bytes) and the parse into a record."""

from __future__ import annotations

from typing import Literal

from service.ingest import Limits, RawRecord, Record, finalize
from service.ingest.csv_format import parse_csv
from service.ingest.json_format import parse_json
from service.ingest.mcap_format import parse_mcap

RecordFormat = Literal["json", "csv", "mcap"]

JSON_TYPES = ("application/json",)
CSV_TYPES = ("text/csv", "application/csv")
MCAP_TYPES = ("application/x-mcap", "application/mcap")


def detect_format(ctype: str, data: bytes, filename: str | None) -> RecordFormat | None:
    """The format of an upload with content type ``ctype`` (lower case, no parameters); None if unknown.

    A declared record type wins; then the file name's extension; then, for untyped or generic bodies,
    the MCAP magic or a leading ``{`` (and plain text as CSV).
    """
    if ctype in JSON_TYPES or (ctype.startswith("application/") and ctype.endswith("+json")):
        return "json"
    if ctype in MCAP_TYPES:
        return "mcap"
    if ctype in CSV_TYPES:
        return "csv"
    name = (filename or "").lower()
    extensions: tuple[tuple[str, RecordFormat], ...] = ((".json", "json"), (".csv", "csv"), (".mcap", "mcap"))
    for ext, fmt in extensions:
        if name.endswith(ext):
            return fmt
    if ctype in ("", "application/octet-stream", "text/plain"):
        if data.startswith(b"\x89MCAP"):
            return "mcap"
        if data.lstrip()[:1] == b"{":
            return "json"
        if ctype == "text/plain" or name.endswith(".txt"):
            return "csv"
    return None


def parse_record(
    fmt: RecordFormat,
    data: bytes,
    dt: float | None,
    t0: float | None,
    name: str | None,
    resample: str | None,
    time_column: str | None,
    charset: str | None = None,
    limits: Limits | None = None,
) -> Record:
    """Parse ``data`` in format ``fmt`` and apply the checks all formats share (``IngestError`` if bad).

    ``limits``: samples, channels and the uniformity tolerance (the app's settings); default ``Limits()``.
    """
    raw: RawRecord
    if fmt == "json":
        raw = parse_json(data)
        if name and not raw.name:
            raw.name = name
    elif fmt == "csv":
        raw = parse_csv(data, dt=dt, t0=t0, time_column=time_column, name=name, encoding=charset)
    else:
        raw = parse_mcap(data, resample=resample, name=name)
    return finalize(raw, resample=resample, limits=limits)
