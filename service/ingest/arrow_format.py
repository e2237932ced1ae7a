"""Apache Parquet and Arrow IPC (file or stream) records (``pyarrow``): numeric columns become channels.

A column called ``time``/``t`` (or the client's ``time_column``; a timestamp or duration column counts in
seconds) is the time base, else ``dt`` is needed. Non-numeric columns are left out; ``columns`` keeps
only the named ones.
"""

from __future__ import annotations

import numpy as np

from service.ingest import IngestError, Limits, RawRecord
from service.ingest.csv_format import TIME_NAMES

PARQUET_MAGIC = b"PAR1"
ARROW_FILE_MAGIC = b"ARROW1"
ARROW_STREAM_MAGIC = b"\xff\xff\xff\xff"


def _read(body: bytes, limits: Limits):  # noqa: ANN202 - a pyarrow.Table
    import pyarrow as pa
    import pyarrow.ipc
    import pyarrow.parquet as pq

    src = pa.BufferReader(body)
    if body.startswith(PARQUET_MAGIC):
        f = pq.ParquetFile(src)
        size = sum(f.metadata.row_group(i).total_byte_size for i in range(f.metadata.num_row_groups))
        if size > limits.max_decompressed_bytes:
            raise IngestError(
                f"the Parquet row groups hold {size} bytes uncompressed; the limit is "
                f"{limits.max_decompressed_bytes} (SYSID_MAX_DECOMPRESSED_BYTES)",
                status=413,
                title="Record too large",
            )
        return f.read()
    if body.startswith(ARROW_FILE_MAGIC):
        return pyarrow.ipc.open_file(src).read_all()
    return pyarrow.ipc.open_stream(src).read_all()


def parse_arrow(
    body: bytes,
    *,
    dt: float | None = None,
    t0: float | None = None,
    time_column: str | None = None,
    columns: str | None = None,
    name: str | None = None,
    limits: Limits | None = None,
) -> RawRecord:
    """Parse a Parquet file or an Arrow IPC file/stream (see the module docstring).

    Parameters
    ----------
    body : bytes
        The file.
    dt, t0 : float, optional
        Sample time and start time when there is no time column.
    time_column : str, optional
        The time column (default ``time`` or ``t``).
    columns : str, optional
        Comma-separated names of the columns to keep as channels.
    name : str, optional
        The record's name.
    limits : Limits, optional
        Decompressed bytes allowed.

    Returns
    -------
    RawRecord
    """
    import pyarrow as pa

    limits = limits or Limits()
    try:
        table = _read(body, limits)
    except IngestError:
        raise
    except Exception as exc:  # noqa: BLE001 - any reader failure is an unreadable file
        raise IngestError(f"the Parquet/Arrow data could not be read: {type(exc).__name__}: {exc}") from None
    names = table.column_names
    lower = {c.lower(): c for c in names}
    time_name = time_column or next((lower[t] for t in TIME_NAMES if t in lower), None)
    if time_name is not None and time_name not in names:
        raise IngestError(f"time column {time_name!r} is not in the columns {names}")
    wanted = None if columns is None else [c.strip() for c in columns.split(",") if c.strip()]
    if wanted is not None and [c for c in wanted if c not in names]:
        raise IngestError(
            f"?columns= names {[c for c in wanted if c not in names]}, not in the columns {names}"
        )
    channels: dict[str, np.ndarray] = {}
    time = None
    for col in names:
        arr = table.column(col)
        typ = arr.type
        if col == time_name:
            if pa.types.is_timestamp(typ) or pa.types.is_duration(typ):
                ns = arr.cast(pa.timestamp("ns") if pa.types.is_timestamp(typ) else pa.duration("ns"))
                time = ns.cast(pa.int64()).to_numpy().astype(np.float64) * 1e-9
            else:
                time = arr.to_numpy().astype(np.float64, copy=False)
            continue
        if wanted is not None and col not in wanted:
            continue
        if not (pa.types.is_integer(typ) or pa.types.is_floating(typ)):
            continue
        if arr.null_count:
            raise IngestError(
                f"column {col!r} has {arr.null_count} null values; select the others with ?columns="
            )
        channels[col] = arr.to_numpy().astype(np.float64, copy=False)
    if time is not None and dt is not None:
        raise IngestError(f"the table has a time column ({time_name!r}) and ?dt= was given; give one of them")
    return RawRecord(
        channels=channels,
        dt=dt,
        t0=float(t0 or 0.0),
        time=time,
        time_source=f"time column {time_name!r}",
        name=name,
        source_format="parquet" if body.startswith(PARQUET_MAGIC) else "arrow",
    )
