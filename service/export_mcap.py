"""A finished job as an MCAP file for Foxglove: the record, every per-sample track and every curve.

Channels (JSON messages with a JSON schema each, so Foxglove's Plot panel can plot any field):

- ``/record``: one message per sample, ``{"t": s, <channel>: value, ...}`` (the record's channels);
- ``/tracks/<curve>``: one message per point of each curve over time (``x_label == "time"``: residuals,
  simulated output, modal frequencies and damping, ...), ``{"t": s, <series>: value or null}``;
- ``/curves/<curve>``: one message for each other curve (loss vs order, autocorrelation vs lag, frequency
  response), parallel arrays ``{"<x_label>": [...], <series>: [...]}`` (Foxglove plots them against the
  array index or an x field);
- ``/result``: the result document, once.

Log times are integer nanoseconds of the record's time axis (``t0 + k dt``; shifted to start at 0 when
``t0`` is negative); the curves and the result are logged at the record's start. The file's metadata
``job`` names the job, kind and record.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from typing import Any

import numpy as np
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from service.kinds import Curve

NULLABLE = {"type": ["number", "null"]}


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _per_sample_schema(title: str, fields: Iterable[str]) -> dict[str, Any]:
    props = {"t": {"type": "number", "description": "time (s)"}} | {f: NULLABLE for f in fields}
    return {"title": title, "type": "object", "properties": props, "required": ["t"]}


def _arrays_schema(title: str, fields: Iterable[str]) -> dict[str, Any]:
    props = {f: {"type": "array", "items": NULLABLE} for f in fields}
    return {"title": title, "type": "object", "properties": props, "required": list(props)}


class _Out:
    """An MCAP writer with one JSON-schema channel per topic."""

    def __init__(self, buf: io.BytesIO, offset_s: float) -> None:
        self.w = Writer(buf)
        self.w.start(profile="", library="sysid-service")
        self.offset_s = offset_s
        self.seq = 0

    def channel(self, topic: str, schema: dict[str, Any]) -> int:
        sid = self.w.register_schema(
            name=schema["title"], encoding=SchemaEncoding.JSONSchema, data=json.dumps(schema).encode()
        )
        return self.w.register_channel(topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid)

    def message(self, channel: int, t_s: float, body: dict[str, Any]) -> None:
        ns = round((t_s + self.offset_s) * 1e9)
        self.seq += 1
        data = json.dumps(body, allow_nan=False, separators=(",", ":")).encode()
        self.w.add_message(channel, log_time=ns, publish_time=ns, data=data, sequence=self.seq)


def job_to_mcap(
    job: dict[str, Any],
    result: dict[str, Any],
    curves: list[Curve],
    record: dict[str, np.ndarray] | None,
    dt: float,
    t0: float,
) -> bytes:
    """The MCAP file of a succeeded job.

    Parameters
    ----------
    job : dict
        The job document (``id``, ``kind``, ``record_id``).
    result : dict
        The result document.
    curves : list of Curve
        The job's curves.
    record : dict of str -> ndarray, or None
        The record's channels (``None`` if the record was deleted: no ``/record`` topic then).
    dt, t0 : float
        The record's sample time and start time (s).

    Returns
    -------
    bytes
        A finished (indexed, summarised) MCAP file.
    """
    buf = io.BytesIO()
    out = _Out(buf, offset_s=max(0.0, -t0))
    if record:
        names = list(record)
        ch = out.channel("/record", _per_sample_schema("sysid.RecordSample", names))
        columns = [np.asarray(record[n], dtype=np.float64) for n in names]
        for k in range(len(columns[0])):
            t = t0 + k * dt
            out.message(ch, t, {"t": t, **{n: _num(c[k]) for n, c in zip(names, columns, strict=True)}})
    for c in curves:
        series = list(c.series)
        if c.x_label == "time":
            ch = out.channel(f"/tracks/{c.name}", _per_sample_schema(f"sysid.Track.{c.name}", series))
            order = np.argsort(c.x, kind="stable")  # log times must not go back within a channel
            for k in order:
                t = float(c.x[k])
                out.message(ch, t, {"t": t, **{s: _num(c.series[s][k]) for s in series}})
        else:
            fields = [c.x_label, *[s for s in series if s != c.x_label]]
            ch = out.channel(f"/curves/{c.name}", _arrays_schema(f"sysid.Curve.{c.name}", fields))
            body = {c.x_label: [_num(v) for v in c.x]} | {
                s: [_num(v) for v in c.series[s]] for s in fields[1:]
            }
            out.message(ch, t0, body)
    ch = out.channel("/result", {"title": "sysid.Result", "type": "object"})
    out.message(ch, t0, result)
    out.w.add_metadata("job", {"job_id": job["id"], "kind": job["kind"], "record_id": job["record_id"]})
    out.w.finish()
    return buf.getvalue()
