"""MCAP records: the numeric fields of JSON, ROS 2 (CDR) and protobuf messages become channels.

A topic's numeric scalar fields become channels ``topic/field``, nested fields ``topic/field/sub``, and
numeric arrays ``topic/field/0, ...`` (or ``topic/field/<name>`` when a sibling ``name`` array of strings
names the elements, as in ``sensor_msgs/JointState``). The client may choose topics and fields and the
time source: each message's ``log_time`` (default), ``publish_time``, or a field of the message (seconds,
or a ROS time ``{sec, nanosec}`` such as ``header/stamp``).

Topics that share their timestamps form a record as they are. Otherwise, or with timestamps that repeat
within a topic, ``resample=linear`` averages the messages of a topic that share a time and interpolates
every channel onto one uniform grid over the span all topics cover, with the fastest topic's median
step (or the client's ``dt``).

Compressed chunks are decompressed here, each bounded by what is left of ``max_decompressed_bytes``, so
a small file that expands without bound is refused (413) before its memory is spent.

Each chunk's messages are decoded into their topic's columns before the next chunk is read, so no
decompressed payload outlives its chunk; the file itself may be passed as a binary file (the upload's
spool), read record by record.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable, Iterator
from typing import Any, BinaryIO

import numpy as np
import orjson

from service.ingest import IngestError, Limits, RawRecord, open_bytes
from service.ingest.grid import Series, on_common_grid

Path = tuple[str | int, ...]
_NUMBER = (int, float)
TIME_SOURCES = ("log_time", "publish_time")
_BATCH = 20_000  # messages decoded at once (at most)


def _too_large(what: str) -> IngestError:
    return IngestError(what, status=413, title="Record too large")


def _decompress(chunk: Any, budget: int) -> bytes:
    """A chunk's records, refusing (413) output beyond ``budget`` bytes before producing it."""
    if chunk.uncompressed_size > budget:
        raise _too_large(
            f"the MCAP chunks expand to more than the limit of decompressed bytes (SYSID_MAX_DECOMPRESSED_"
            f"BYTES); a chunk declares {chunk.uncompressed_size} bytes with {budget} left"
        )
    if chunk.compression == "":
        return chunk.data
    if chunk.compression == "zstd":
        import zstandard

        out = zstandard.ZstdDecompressor().stream_reader(chunk.data).read(chunk.uncompressed_size + 1)
    elif chunk.compression == "lz4":
        import lz4.frame

        out = lz4.frame.LZ4FrameDecompressor().decompress(chunk.data, max_length=chunk.uncompressed_size + 1)
    else:
        raise IngestError(f"MCAP chunk compression {chunk.compression!r} is not supported (zstd, lz4)")
    if len(out) != chunk.uncompressed_size:
        raise IngestError(
            f"an MCAP chunk decompresses to {'more' if len(out) > chunk.uncompressed_size else 'fewer'} "
            f"bytes than its declared {chunk.uncompressed_size} (corrupt file)"
        )
    return out


def _records(stream: BinaryIO, budget: int) -> Iterator[Any]:
    """The file's records with chunks opened, ``None`` after each chunk's messages (``budget``:
    decompressed bytes allowed in all).

    A failure of the reader (not of the caller's handling of a record) is an ``IngestError``.
    """
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader, breakup_chunk

    records = StreamReader(stream, skip_magic=False, emit_chunks=True).records
    while True:
        try:
            rec = next(records)
            if isinstance(rec, Chunk):
                rec.data = _decompress(rec, budget)
                rec.compression = ""
                budget -= len(rec.data)
                opened = breakup_chunk(rec)
                rec.data = b""  # the decompressed payload does not outlive its chunk
            else:
                opened = [rec]
        except StopIteration:
            return
        except IngestError:
            raise
        except Exception as exc:  # noqa: BLE001 - any reader failure = unreadable file
            raise IngestError(
                f"the MCAP file could not be read (truncated or corrupt?): {type(exc).__name__}: {exc}"
            ) from None
        yield from opened
        if isinstance(rec, Chunk):
            yield None


def _decoder(channel: Any, schema: Any) -> Callable[[bytes], Any] | None:
    """The message decoder of a channel (None for JSON, which is decoded in bulk per topic)."""
    enc = channel.message_encoding
    if enc == "json":
        return None
    if enc == "cdr":
        from mcap_ros2.decoder import DecoderFactory as Ros2Factory

        dec = Ros2Factory().decoder_for(enc, schema)
    elif enc == "protobuf":
        from mcap_protobuf.decoder import DecoderFactory as ProtobufFactory

        dec = ProtobufFactory().decoder_for(enc, schema)
    else:
        dec = None
    if dec is None:
        what = f"schema encoding {schema.encoding!r}" if schema is not None else "no schema"
        raise IngestError(
            f"topic {channel.topic!r} uses message encoding {enc!r} with {what}; supported: json, cdr "
            "(ROS 2, ros2msg schemas) and protobuf"
        )
    return dec


def _sequence(value: Any) -> bool:
    """An array field: list, tuple, bytes (ROS 2 ``uint8[]``) or a protobuf repeated field."""
    if isinstance(value, (list, tuple, bytes, bytearray)):
        return True
    return (
        not isinstance(value, (str, dict))
        and hasattr(value, "__len__")
        and hasattr(value, "__getitem__")
        and not hasattr(value, "DESCRIPTOR")
        and not getattr(type(value), "__slots__", None)
    )


def _children(value: Any) -> dict[str | int, Any] | None:
    """The named parts of a message value (dict, ROS 2 object, protobuf message, array), else None."""
    if isinstance(value, dict):
        return value
    if _sequence(value):
        return dict(enumerate(value))
    descriptor = getattr(value, "DESCRIPTOR", None)
    if descriptor is not None and hasattr(descriptor, "fields"):  # protobuf message
        return {f.name: getattr(value, f.name) for f in descriptor.fields}
    slots = getattr(type(value), "__slots__", None)
    if slots:  # mcap_ros2 message objects
        return {s: getattr(value, s) for s in slots}
    return None


def _element_names(fields: dict[str | int, Any], key: str | int, n: int) -> list[str] | None:
    """Names of the ``n`` elements of array ``key``: a sibling ``name``/``names`` array of strings."""
    for sibling in ("name", "names"):
        names = fields.get(sibling)
        if sibling != key and names is not None and _sequence(names) and len(names) == n:
            names = list(names)
            if all(isinstance(x, str) and x and "/" not in x for x in names) and len(set(names)) == n:
                return names
    return None


def _paths(value: Any, prefix: str, path: Path, out: list[tuple[str, Path]], depth: int = 0) -> None:
    """The numeric leaves of ``value``: (channel name, path of keys/indices from the message)."""
    if isinstance(value, (bool, str)):
        return
    if isinstance(value, _NUMBER):
        out.append((prefix, path))
        return
    if depth > 64:
        raise IngestError(f"{prefix}: the message is nested too deeply (more than 64 levels)")
    fields = _children(value)
    if fields is None:
        return
    for key, v in fields.items():
        names = _element_names(fields, key, len(v)) if isinstance(key, str) and _sequence(v) else None
        if names is None:
            _paths(v, f"{prefix}/{key}", (*path, key), out, depth + 1)
        else:
            for i, element in enumerate(v):
                _paths(element, f"{prefix}/{key}/{names[i]}", (*path, key, i), out, depth + 1)


def _get(msg: Any, path: Path) -> Any:
    for key in path:
        try:
            msg = msg[key] if isinstance(key, int) or isinstance(msg, dict) else getattr(msg, key)
        except (KeyError, IndexError, AttributeError, TypeError):
            return None
    return msg


def _column(values: list[Any], name: str, topic: str, offset: int = 0) -> np.ndarray:
    try:
        arr = np.asarray(values, dtype=np.float64)
        ok = arr.ndim == 1 and set(map(type, values)) <= {int, float}
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        i = next(
            (i for i, v in enumerate(values) if isinstance(v, bool) or not isinstance(v, _NUMBER)), 0
        )
        what = "missing" if values[i] is None else f"{str(values[i])[:30]!r}, not a number"
        raise IngestError(
            f"channel {name!r}: message {i + offset} of topic {topic!r} has it {what}; every message of a "
            "topic needs the same numeric fields"
        )
    return arr


def _split(value: str | None) -> list[str] | None:
    return None if value is None else [v.strip() for v in value.split(",") if v.strip()]


def _selected(name: str, topic: str, fields: list[str] | None) -> bool:
    if fields is None:
        return True
    rel = name[len(topic.rstrip("/")) + 1 :]
    return any(f in (name, rel) or rel.startswith(f + "/") or name.startswith(f + "/") for f in fields)


def _stamp_ns(value: Any) -> int | None:
    """A time field in integer ns: seconds as a number, or a ROS time (sec + nanosec / nsec)."""
    if isinstance(value, bool):
        return None
    if isinstance(value, _NUMBER):
        return round(value * 1e9) if np.isfinite(value) and value >= 0 else None
    sec = _get(value, ("sec",))
    ns = _get(value, ("nanosec",))
    if ns is None:
        ns = _get(value, ("nsec",))
    if isinstance(sec, int) and isinstance(ns, int) and not isinstance(sec, bool) and sec >= 0 <= ns:
        return sec * 1_000_000_000 + ns
    return None


class _Topic:
    """One topic's channels, decoded from its messages batch by batch as the file is read.

    The messages of a batch (at most one chunk's, or ``_BATCH``) wait as payloads back to back in one
    buffer with their end offsets (a JSON topic's each followed by a comma, so the batch is one slice
    for orjson); ``flush`` decodes them into the topic's columns, which grow in place (``ndarray.resize``,
    a ``realloc``), so neither a decompressed payload nor a decoded message outlives its batch. The
    field paths come from the topic's first message; only the chosen time source's stamps are kept.
    """

    def __init__(
        self, topic: str, decoder: Callable[[bytes], Any] | None, fields: list[str] | None, time_source: str
    ) -> None:
        self.topic = topic
        self.decoder = decoder
        self.fields = fields
        self.time_source = time_source
        self.time_path: Path | None = None
        if time_source not in TIME_SOURCES:
            self.time_path = tuple(int(k) if k.isdigit() else k for k in time_source.strip("/").split("/"))
        self.n = 0  # messages decoded
        self.chosen: list[tuple[str, Path]] | None = None  # the channels, from the first message
        self.cols: dict[str, np.ndarray] = {}
        self.times = np.empty(0, dtype=np.uint64)
        self._log_times = array("Q")
        self._publish_times = array("Q")
        self._payloads = bytearray()
        self._ends = array("Q")

    def __len__(self) -> int:
        return self.n + len(self._ends)

    def pending(self) -> int:
        """Messages added and not yet decoded."""
        return len(self._ends)

    def add(self, log_time: int, publish_time: int, data: bytes) -> None:
        self._log_times.append(log_time)
        self._publish_times.append(publish_time)
        self._payloads += data
        if self.decoder is None:
            self._payloads += b","
        self._ends.append(len(self._payloads))

    def _start(self, i: int) -> int:
        return self._ends[i - 1] if i else 0

    def _pending_payloads(self) -> list[bytes]:
        cut = 1 if self.decoder is None else 0
        return [bytes(self._payloads[self._start(i) : self._ends[i] - cut]) for i in range(len(self._ends))]

    def _decode_pending(self) -> list[Any]:
        """The waiting messages decoded (numbered from ``self.n`` in errors)."""
        k = len(self._ends)
        if self.decoder is None:
            try:  # one C-level parse for the whole batch
                out = orjson.loads(b"[" + self._payloads[: self._ends[k - 1] - 1] + b"]")
            except orjson.JSONDecodeError:
                out = None
            if out is not None and len(out) == k:
                return out
            return _decode_json(self.topic, self._pending_payloads(), self.n)
        out = []
        for i, d in enumerate(self._pending_payloads(), start=self.n):
            try:
                out.append(self.decoder(d))
            except Exception as exc:  # noqa: BLE001 - any decoder failure is a corrupt message
                raise IngestError(
                    f"topic {self.topic!r}: message {i} could not be decoded: {type(exc).__name__}: {exc}"
                ) from None
        return out

    def _choose(self, first: Any) -> list[tuple[str, Path]]:
        paths: list[tuple[str, Path]] = []
        if not isinstance(first, (str, bytes, bool, int, float)) and first is not None:
            _paths(first, self.topic.rstrip("/"), (), paths)
        tp = self.time_path
        return [
            (name, path)
            for name, path in paths
            if (tp is None or path[: len(tp)] != tp)  # the time field is not a channel
            and _selected(name, self.topic, self.fields)
        ]

    def _reserve(self, n: int) -> None:
        """Room for ``n`` samples in the columns and times (doubling, in place)."""
        if n <= len(self.times):
            return
        size = max(n, 2 * len(self.times), 1024)
        for arr in (self.times, *self.cols.values()):
            arr.resize(size, refcheck=False)

    def flush(self) -> None:
        """Decode the waiting messages into the columns and drop their payloads."""
        k = len(self._ends)
        if not k:
            return
        if self.chosen is None or self.chosen:
            msgs = self._decode_pending()
            if self.chosen is None:
                self.chosen = self._choose(msgs[0])
                self.cols = {name: np.empty(0) for name, _ in self.chosen}
        if self.chosen:
            lo, hi = self.n, self.n + k
            self._reserve(hi)
            for name, path in self.chosen:
                self.cols[name][lo:hi] = _column([_get(m, path) for m in msgs], name, self.topic, lo)
            if self.time_path is not None:
                self.times[lo:hi] = _stamps(msgs, self.time_path, lo, self.topic, self.time_source)
            else:
                stamps = self._log_times if self.time_source == "log_time" else self._publish_times
                self.times[lo:hi] = np.frombuffer(stamps, dtype=np.uint64)
        self.n += k
        self._log_times = array("Q")
        self._publish_times = array("Q")
        self._payloads = bytearray()
        self._ends = array("Q")

    def series(self) -> Series | None:
        """(times in ns as uint64, channels) sorted by time; None if the topic has no numeric field."""
        self.flush()
        if not self.chosen:
            return None
        n = self.n
        for arr in (self.times, *self.cols.values()):
            arr.resize(n, refcheck=False)
        times, cols = self.times, self.cols
        if n < 2 or bool((times[1:] >= times[:-1]).all()):
            return times, cols  # already in time order (the usual case): no sorted copies
        order = np.argsort(times, kind="stable")
        return times[order], {k: v[order] for k, v in cols.items()}


def _decode_json(topic: str, datas: list[bytes], offset: int) -> list[Any]:
    try:  # one C-level parse for the whole batch
        return orjson.loads(b"[" + b",".join(datas) + b"]")
    except orjson.JSONDecodeError:
        import json

        for i, d in enumerate(datas, start=offset):
            try:
                json.loads(d)
            except RecursionError:
                raise IngestError(f"topic {topic!r}: message {i} is nested too deeply") from None
            except (UnicodeDecodeError, json.JSONDecodeError) as exc:
                raise IngestError(f"topic {topic!r}: message {i} is not valid JSON: {exc}") from None
        # valid for the stdlib: NaN literals, or integers beyond 64 bits (beyond float64: inf, which
        # finalize reports as out of range)
        return [json.loads(d, parse_int=lambda x: int(x) if len(x) <= 300 else float(x)) for d in datas]


def _stamps(msgs: list[Any], path: Path, offset: int, topic: str, time_source: str) -> np.ndarray:
    stamps = [_stamp_ns(_get(m, path)) for m in msgs]
    if any(s is None for s in stamps):
        i = stamps.index(None) + offset
        raise IngestError(
            f"time_source={time_source!r}: message {i} of topic {topic!r} has no such time field "
            "(seconds, or a ROS time with sec and nanosec); use log_time or publish_time"
        )
    return np.asarray(stamps, dtype=np.uint64)


def _merge_duplicates(times: np.ndarray, cols: dict[str, np.ndarray]) -> Series:
    """Messages of one topic that share a time, averaged into one sample."""
    unique, inverse, counts = np.unique(times, return_inverse=True, return_counts=True)
    if len(unique) == len(times):
        return times, cols
    return unique, {k: np.bincount(inverse, weights=v) / counts for k, v in cols.items()}


def _refuse_duplicates(topic: str, times: np.ndarray, time_source: str) -> None:
    unique, counts = np.unique(times, return_counts=True)
    if len(unique) < len(times):
        i = int(np.argmax(counts > 1))
        raise IngestError(
            f"topic {topic!r} has {len(times) - len(unique)} messages whose {time_source} repeats an "
            f"earlier one (up to {int(counts.max())} messages at one time, first at {int(unique[i])} ns); "
            "resend with ?resample=linear to average the messages that share a time and interpolate onto "
            "a uniform grid, or choose another time_source"
        )


def parse_mcap(
    body: bytes | bytearray | BinaryIO,
    *,
    resample: str | None = None,
    name: str | None = None,
    dt: float | None = None,
    topics: str | None = None,
    fields: str | None = None,
    time_source: str | None = None,
    limits: Limits | None = None,
) -> RawRecord:
    """Parse an MCAP file (see the module docstring).

    Parameters
    ----------
    body : bytes, bytearray or binary file
        The file's bytes, or the file itself (read from its start, record by record, so it is never
        held whole).
    resample : {None, "linear"}
        Put topics with different timestamps (or repeated ones) on one uniform grid.
    name : str, optional
        The record's name.
    dt : float, optional
        The grid step when resampling (default: the fastest topic's median step).
    topics, fields : str, optional
        Comma-separated topics / fields (``field``, ``field/sub`` or ``topic/field``) to keep.
    time_source : str, optional
        ``log_time`` (default), ``publish_time`` or a field path of the messages.
    limits : Limits, optional
        Samples and decompressed bytes allowed.

    Returns
    -------
    RawRecord
    """
    from mcap.records import Channel, Message, Schema

    limits = limits or Limits()
    if isinstance(body, (bytes, bytearray, memoryview)):
        stream: BinaryIO = open_bytes(body)
    else:
        stream = body
        stream.seek(0)
    if stream.read(5) != b"\x89MCAP":
        raise IngestError("the body is not an MCAP file (missing the MCAP magic bytes)")
    stream.seek(0)
    wanted = _split(topics)
    field_list = _split(fields)
    source = time_source or "log_time"
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    by_channel: dict[int, _Topic | None] = {}
    by_topic: dict[str, _Topic] = {}
    waiting: set[str] = set()  # topics with messages not yet decoded
    for rec in _records(stream, limits.max_decompressed_bytes):
        if isinstance(rec, Message):
            t = by_channel.get(rec.channel_id, False)
            if t is False:
                ch = channels.get(rec.channel_id)
                if ch is None:
                    raise IngestError(f"an MCAP message refers to an unknown channel {rec.channel_id}")
                if wanted is not None and ch.topic not in wanted:
                    t = None
                else:
                    t = by_topic.get(ch.topic)
                    if t is None:
                        dec = _decoder(ch, schemas.get(ch.schema_id))
                        t = by_topic[ch.topic] = _Topic(ch.topic, dec, field_list, source)
                by_channel[rec.channel_id] = t
            if t is not None:
                t.add(rec.log_time, rec.publish_time, rec.data)
                if len(t) > limits.max_samples:
                    raise _too_large(
                        f"topic {t.topic!r} has more than {limits.max_samples} messages, the limit of "
                        "samples (SYSID_MAX_SAMPLES)"
                    )
                if t.pending() >= _BATCH:
                    t.flush()
                else:
                    waiting.add(t.topic)
        elif rec is None:  # the end of a chunk: its messages are decoded before the next is opened
            for topic in waiting:
                by_topic[topic].flush()
            waiting.clear()
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
    if wanted is not None:
        missing = [w for w in wanted if w not in by_topic]
        if missing:
            known = sorted({c.topic for c in channels.values()})
            raise IngestError(f"?topics= names {missing}, which have no messages; the file's topics: {known}")
    if not by_topic:
        raise IngestError("the MCAP file has no messages")
    per_topic: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    for topic, t in by_topic.items():
        series = t.series()
        if series is not None:
            per_topic[topic] = series
    if not per_topic:
        raise IngestError(
            "the MCAP messages have no numeric fields"
            + (f" matching ?fields={fields}" if fields else "")
            + " (channels come from the numeric fields of JSON-object, ROS 2 or protobuf messages, e.g. "
            "{\"u\": 1.0, \"y\": 0.5})"
        )
    names = [k for _, cols in per_topic.values() for k in cols]
    dupes = sorted({k for k in names if names.count(k) > 1})
    if dupes:
        raise IngestError(f"duplicate channel name(s) {dupes}")
    merged = False
    if resample == "linear":
        sizes = sum(len(v[0]) for v in per_topic.values())
        per_topic = {k: _merge_duplicates(*v) for k, v in per_topic.items()}
        merged = sizes != sum(len(v[0]) for v in per_topic.values())
    else:
        for topic, (times, _) in per_topic.items():
            _refuse_duplicates(topic, times, source)
    ref_topic = max(per_topic, key=lambda k: len(per_topic[k][0]))
    ref_times = per_topic[ref_topic][0]
    shared = all(np.array_equal(times, ref_times) for times, _ in per_topic.values())
    if shared:
        return RawRecord(
            channels={k: v for _, cols in per_topic.values() for k, v in cols.items()},
            time=(ref_times - ref_times[0]).astype(np.float64) * 1e-9,
            t_offset=float(ref_times[0]) * 1e-9,
            time_source=f"{source} of topic {ref_topic!r}",
            name=name,
            source_format="mcap",
            resampled=merged,
        )
    if resample != "linear":
        other = next(k for k, (times, _) in per_topic.items() if not np.array_equal(times, ref_times))
        raise IngestError(
            f"topic {other!r} ({len(per_topic[other][0])} messages) and topic {ref_topic!r} "
            f"({len(ref_times)} messages) have different {source}s; resend with ?resample=linear to "
            "interpolate every channel onto one uniform grid, or choose one topic with ?topics="
        )
    return _on_grid(per_topic, dt, source, name, limits)


def _on_grid(
    per_topic: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]],
    dt: float | None,
    source: str,
    name: str | None,
    limits: Limits,
) -> RawRecord:
    """Every channel interpolated onto one uniform grid over the span that all topics cover."""
    t_min = min(int(times[0]) for times, _ in per_topic.values())
    origin = np.uint64(t_min)  # uint64 differences from the earliest time cannot wrap
    rel = {k: ((times - origin).astype(np.float64) * 1e-9, cols) for k, (times, cols) in per_topic.items()}
    start, step, out = on_common_grid(rel, dt, limits)
    return RawRecord(
        channels=out,
        dt=step,
        t0=t_min * 1e-9 + start,
        time_source=f"the resampling grid ({source})",
        name=name,
        source_format="mcap",
        resampled=True,
    )
