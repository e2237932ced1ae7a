"""Record documents: a new record's id and summary (stored beside its samples), and what the API shows."""

from __future__ import annotations

import time
import uuid
from typing import Any

import numpy as np

from service.ingest import RawRecord, Record, channel_stats
from service.jobs import now_iso
from service.storage import ColumnFile, RecordData, Storage


def new_record_id() -> str:
    return "rec_" + uuid.uuid4().hex[:20]


def new_summary(record_id: str, rec: Record) -> dict[str, Any]:
    """The summary stored with a record: shape, time base, per-channel stats, provenance."""
    n = rec.n_samples
    return {
        "id": record_id,
        "name": rec.name,
        "n_samples": n,
        "dt": rec.dt,
        "t0": rec.t0,
        "duration_s": rec.dt * (n - 1),
        "channels": [
            {"name": k, "unit": rec.units.get(k), **channel_stats(v)} for k, v in rec.channels.items()
        ],
        "units": rec.units,
        "metadata": rec.metadata,
        "source_format": rec.source_format,
        "resampled": rec.resampled,
        "created_at": now_iso(),
        "created_ts": time.time(),
    }


def stored_arrays(rec: Record | RawRecord) -> list[np.ndarray]:
    """The arrays a record's ``data.npz`` holds: the channels in order, then the uploaded time vector
    when there is one (``time_stored``), so a download gives back those times and not ``t0 + k dt``
    with new rounding."""
    return [*rec.channels.values(), *([] if rec.time is None else [rec.time])]


class UploadData:
    """An upload's ``data.npz``, begun before the record is complete so its write and fsync overlap the
    parse or the checks: written while a table is parsed (``column_file``, a ``ColumnFile``), or from
    the parsed arrays while the checks run (``parsed``, ``Storage.write_record_data``).

    ``written`` goes to :func:`save_new_record`; ``discard`` removes what was not installed (it waits
    for a write still running).
    """

    def __init__(self, storage: Storage) -> None:
        self._storage = storage
        self._columns: ColumnFile | None = None
        self.written: RecordData | None = None

    def column_file(self, n_columns: int, capacity: int) -> ColumnFile | None:
        """A file for a table's rows as they are parsed (the fast path's sink)."""
        self._columns = self._storage.new_column_file(n_columns, capacity)
        return self._columns

    def parsed(self, raw: RawRecord) -> None:
        """The parser's arrays, before the checks: finish the column file if it holds them, else write."""
        arrays = stored_arrays(raw)
        if self._columns is not None and raw.table_columns is not None:
            self.written = self._storage.column_record_data(self._columns, raw.table_columns, arrays)
        if self.written is None:
            self.written = self._storage.write_record_data(arrays)

    def discard(self) -> None:
        if self.written is not None:
            self.written.discard()
        if self._columns is not None:
            self._columns.discard()


def save_new_record(storage: Storage, rec: Record, data: RecordData | None = None) -> dict[str, Any]:
    """Store ``rec`` under a new id; returns its summary.

    ``data`` is its data already being written (``Storage.write_record_data`` on the parsed arrays
    before the checks), used if the checks left those arrays as they were.
    """
    summary = new_summary(new_record_id(), rec)
    if rec.time is not None:
        summary["time_stored"] = True
    storage.save_record(summary["id"], summary, stored_arrays(rec), data)
    return summary


def record_time(storage: Storage, summary: dict[str, Any]) -> np.ndarray | None:
    """The uploaded time vector of a record that kept it (``save_new_record``), else None."""
    if not summary.get("time_stored"):
        return None
    with np.load(storage.record_dir(summary["id"]) / "data.npz", allow_pickle=False) as z:
        return z[f"c{len(summary['channels'])}"]


_INTERNAL = ("created_ts", "units", "time_stored", "tenant")


def public_summary(summary: dict[str, Any]) -> dict[str, Any]:
    """The record's summary as the API shows it (internal bookkeeping removed, links added)."""
    out = {k: v for k, v in summary.items() if k not in _INTERNAL}
    rid = summary["id"]
    out["links"] = {"self": f"/v1/records/{rid}", "data": f"/v1/records/{rid}/data"}
    return out
