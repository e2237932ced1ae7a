"""Record ingest: JSON / CSV / MCAP bodies -> uniformly sampled float64 channels.

Every parser produces a ``RawRecord`` (channels + either ``dt`` or a time vector); ``finalize`` checks
what all formats share (non-empty, equal lengths, finite, uniform time or ``resample=linear``) and
returns the ``Record`` that storage keeps. Problems raise ``IngestError`` with a message that names the
channel / row / column at fault.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from typing import Any

import numpy as np


class _View(io.RawIOBase):
    """A seekable, read-only file over a bytes-like object, without copying it."""

    def __init__(self, data: bytes | bytearray | memoryview) -> None:
        self._data = memoryview(data).cast("B")
        self._pos = 0

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        n = max(0, min(len(buffer), len(self._data) - self._pos))
        buffer[:n] = self._data[self._pos : self._pos + n]
        self._pos += n
        return n

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: len(self._data)}[whence]
        self._pos = max(0, base + offset)
        return self._pos

    def tell(self) -> int:
        return self._pos


def open_bytes(data: bytes | bytearray, offset: int = 0) -> io.BufferedReader:
    """A binary file over ``data[offset:]`` that shares its memory (``io.BytesIO`` copies a bytearray)."""
    return io.BufferedReader(_View(memoryview(data)[offset:]), buffer_size=1024 * 1024)


class IngestError(ValueError):
    """An upload that cannot become a record (answered as a 4xx problem)."""

    def __init__(
        self,
        detail: str,
        *,
        status: int = 422,
        title: str = "Invalid record",
        errors: list[dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(detail)
        self.detail = detail
        self.status = status
        self.title = title
        self.errors = errors or []


@dataclass
class RawRecord:
    """What a parser found, before the shared checks."""

    channels: dict[str, np.ndarray]
    dt: float | None = None
    t0: float = 0.0
    time: np.ndarray | None = None
    t_offset: float = 0.0  # added to time (MCAP: epoch seconds of the first log_time)
    time_source: str = "time"  # what to call the time base in messages (column, topic, ...)
    name: str | None = None
    units: dict[str, str] = field(default_factory=dict)
    metadata: dict[str, Any] = field(default_factory=dict)
    source_format: str = "json"
    resampled: bool = False  # the parser already put the channels on a uniform grid (resample=linear)
    first_data_line: int = 2  # tables: the file line of the first data row (for messages)
    # tables read by the fast path: the table column of each channel, then of the time column if any
    table_columns: list[int] | None = None


@dataclass
class Record:
    """A uniformly sampled record ready to store."""

    channels: dict[str, np.ndarray]
    dt: float
    t0: float
    name: str | None
    units: dict[str, str]
    metadata: dict[str, Any]
    source_format: str
    resampled: bool = False
    time: np.ndarray | None = None  # the uploaded times when they were kept (uniform within tolerance)

    @property
    def n_samples(self) -> int:
        return len(next(iter(self.channels.values())))


@dataclass(frozen=True)
class Limits:
    """What one upload may hold (the ``SYSID_MAX_*`` settings)."""

    max_samples: int = 10_000_000
    max_channels: int = 256
    time_tolerance: float = 0.01
    max_decompressed_bytes: int = 256 * 1024 * 1024  # MCAP chunks, compressed parts of containers
    max_metadata_bytes: int = 64 * 1024
    max_metadata_depth: int = 16


def finalize(raw: RawRecord, *, resample: str | None = None, limits: Limits | None = None) -> Record:
    """Check a parsed upload and make it uniformly sampled.

    Parameters
    ----------
    raw : RawRecord
        Parser output.
    resample : {None, "linear"}
        ``"linear"`` interpolates non-uniform timestamps onto a uniform grid (median step) instead of
        refusing them.
    limits : Limits
        Sample/channel limits and the relative tolerance of "uniform".

    Returns
    -------
    Record
    """
    limits = limits or Limits()
    _check_text(raw)
    _check_metadata(raw.metadata, limits)
    if not raw.channels:
        raise IngestError("the record has no channels", errors=[_err(["channels"], "no channels")])
    if len(raw.channels) > limits.max_channels:
        raise IngestError(
            f"the record has {len(raw.channels)} channels; the limit is {limits.max_channels} "
            "(SYSID_MAX_CHANNELS)",
            status=413,
            title="Record too large",
        )
    lengths = {name: len(v) for name, v in raw.channels.items()}
    first_name, n = next(iter(lengths.items()))
    for name, length in lengths.items():
        if length != n:
            raise IngestError(
                f"channel {name!r} has {length} samples but channel {first_name!r} has {n}; "
                "all channels must have the same length",
                errors=[_err(["channels", name], f"length {length}, expected {n}")],
            )
    if n == 0:
        raise IngestError("the record is empty (0 samples)", errors=[_err(["channels"], "no samples")])
    if n == 1:
        raise IngestError(
            "the record has a single sample; at least 2 are needed", errors=[_err(["channels"], "one sample")]
        )
    if n > limits.max_samples:
        raise IngestError(
            f"the record has {n} samples; the limit is {limits.max_samples} (SYSID_MAX_SAMPLES)",
            status=413,
            title="Record too large",
        )
    for name, v in raw.channels.items():
        if v.dtype.kind not in "fiub":
            raise IngestError(
                f"channel {name!r} is not numeric", errors=[_err(["channels", name], "not numeric")]
            )
        if not np.isfinite(v).all():
            i = int(np.argmax(~np.isfinite(v)))
            raise IngestError(
                f"channel {name!r} has a non-finite value ({v[i]}) at sample {i}"
                f"{_row_hint(raw, i)}; NaN, Inf and numbers beyond the float64 range (about 1.8e308) "
                "are not accepted",
                errors=[_err(["channels", name, i], f"non-finite value {v[i]}")],
            )
    channels = {k: np.asarray(v, dtype=np.float64) for k, v in raw.channels.items()}
    t0_given = _finite_number(raw.t0, "t0")

    if raw.time is None:
        if raw.dt is None:
            raise IngestError(
                "no sample time: give dt (the JSON field, or ?dt=) or a time column",
                errors=[_err(["dt"], "missing")],
            )
        try:
            dt = float(raw.dt)
        except (TypeError, ValueError, OverflowError):
            dt = float("nan")
        if not np.isfinite(dt) or dt <= 0:
            raise IngestError(
                f"dt must be a positive number, got {raw.dt}", errors=[_err(["dt"], "must be > 0")]
            )
        _check_time_span(t0_given, dt, n)
        return Record(
            channels, dt, t0_given, raw.name, raw.units, raw.metadata, raw.source_format, raw.resampled
        )

    t = np.asarray(raw.time, dtype=np.float64)
    if len(t) != n:
        raise IngestError(f"{raw.time_source} has {len(t)} samples but the channels have {n}")
    if not np.isfinite(t).all():
        i = int(np.argmax(~np.isfinite(t)))
        raise IngestError(f"{raw.time_source} has a non-finite value at sample {i}{_row_hint(raw, i)}")
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.diff(t)
        span = t[-1] - t[0]
    if not np.isfinite(d).all() or not np.isfinite(span):
        raise IngestError(
            f"{raw.time_source} spans {float(t[0])!r} to {float(t[-1])!r} s, beyond the float64 range",
            errors=[_err([raw.time_source], "time span out of range")],
        )
    if (d <= 0).any():
        i = int(np.argmax(d <= 0))
        raise IngestError(
            f"{raw.time_source} is not strictly increasing: sample {i + 1}{_row_hint(raw, i + 1)} "
            f"(t={float(t[i + 1])!r}) does not come after sample {i} (t={float(t[i])!r})",
            errors=[_err([raw.time_source, i + 1], "timestamps must increase")],
        )
    # one array of the record's length for the steps (the median partitions it, then it holds |d - step|)
    step = float(np.median(d, overwrite_input=True))
    dev = np.subtract(t[1:], t[:-1], out=d)
    dev -= step
    np.abs(dev, out=dev)
    worst = int(np.argmax(dev))
    gap = float(t[worst + 1] - t[worst])
    uniform = dev[worst] <= limits.time_tolerance * step
    if uniform:
        dt = float(f"{(t[-1] - t[0]) / (n - 1):.12g}")  # 12 digits: 0.01, not 0.009999999999999998
        t0 = float(t[0]) + raw.t_offset
        _check_time_span(t0, dt, n)
        kept = None if raw.resampled else (t if raw.t_offset == 0 else t + raw.t_offset)
        return Record(
            channels, dt, t0, raw.name, raw.units, raw.metadata, raw.source_format, raw.resampled, kept
        )
    if resample != "linear":
        raise IngestError(
            f"{raw.time_source} is not uniformly sampled: the worst gap is {gap!r} s between samples "
            f"{worst} and {worst + 1}{_row_hint(raw, worst)} where the median step is {step!r} s (tolerance "
            f"{limits.time_tolerance:.3g} relative); resend with ?resample=linear to interpolate onto a "
            f"uniform grid",
            errors=[
                _err(
                    [raw.time_source, worst + 1],
                    f"gap {gap!r} s, median step {step!r} s",
                    "non_uniform_time",
                )
            ],
        )
    with np.errstate(over="ignore"):
        m_float = np.floor(span / step + 1e-9) + 1  # may overflow to inf: compare as a float
    if not m_float <= limits.max_samples:
        m_text = f"{int(m_float)}" if np.isfinite(m_float) else "more than 1e308"
        raise IngestError(
            f"resampling would give {m_text} samples (span {float(span)!r} s at the median step "
            f"{step!r} s); the limit is {limits.max_samples} (SYSID_MAX_SAMPLES)",
            status=413,
            title="Record too large",
        )
    m = int(m_float)
    _check_time_span(float(t[0]) + raw.t_offset, step, m)
    grid = t[0] + step * np.arange(m)
    channels = {k: np.interp(grid, t, v) for k, v in channels.items()}
    return Record(
        channels,
        step,
        float(t[0]) + raw.t_offset,
        raw.name,
        raw.units,
        raw.metadata,
        raw.source_format,
        resampled=True,
    )


def _finite_number(value: Any, field_name: str) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError):
        out = float("nan")
    if not np.isfinite(out):
        raise IngestError(
            f"{field_name} must be a finite number, got {value!r}"[:200],
            errors=[_err([field_name], "not a finite number")],
        )
    return out


def _check_time_span(t0: float, dt: float, n: int) -> None:
    """The record's time axis (t0 .. t0 + dt (n - 1)) and its rate 1/dt must be finite floats."""
    with np.errstate(over="ignore", divide="ignore"):
        end = t0 + dt * (n - 1)
        rate = 1.0 / dt
    if not (np.isfinite(end) and np.isfinite(dt * (n - 1))):
        raise IngestError(
            f"the time axis overflows: t0={t0!r} s, dt={dt!r} s and {n} samples end beyond the float64 "
            "range",
            errors=[_err(["dt"], "time axis out of range")],
        )
    if not np.isfinite(rate):
        raise IngestError(
            f"dt={dt!r} s is too small: its sample rate 1/dt is not a finite number",
            errors=[_err(["dt"], "too small")],
        )


_MAX_NAME = 200


def _bad_text(value: str) -> str | None:
    """Why ``value`` cannot be a name (not valid Unicode, control characters), or None."""
    try:
        value.encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid Unicode (it contains a lone surrogate escape such as \\ud800)"
    if any(ord(c) < 32 or ord(c) == 127 for c in value):
        return "contains control characters (newline, tab, NUL, ...)"
    return None


def _check_text(raw: RawRecord) -> None:
    """Names, units and metadata must be storable and echoable as UTF-8 JSON; channel names non-empty."""
    import json

    for name in raw.channels:
        shown = repr(name)[:60]
        if not name.strip():
            raise IngestError("a channel has an empty name", errors=[_err(["channels", name], "empty name")])
        if len(name) > _MAX_NAME:
            raise IngestError(
                f"channel name {shown}... is {len(name)} characters long; the limit is {_MAX_NAME}",
                errors=[_err(["channels", name[:_MAX_NAME]], "name too long")],
            )
        why = _bad_text(name)
        if why:
            raise IngestError(
                f"channel name {shown} {why}",
                errors=[_err(["channels", name.encode("utf-8", "backslashreplace").decode()], why)],
            )
    if raw.name is not None:
        why = _bad_text(raw.name.replace("\n", " ").replace("\t", " "))
        if why or len(raw.name) > _MAX_NAME:
            why = why or f"is longer than {_MAX_NAME} characters"
            raise IngestError(f"the record name {why}", errors=[_err(["name"], why)])
    for where, value in (("units", raw.units), ("metadata", raw.metadata)):
        try:
            json.dumps(value, allow_nan=False, ensure_ascii=False).encode("utf-8")
        except ValueError as exc:  # NaN/Infinity (ValueError) or lone surrogates (UnicodeEncodeError)
            what = (
                "contains a string that is not valid Unicode (a lone surrogate escape such as \\ud800)"
                if isinstance(exc, UnicodeEncodeError)
                else "contains NaN or Infinity (or a number beyond the float64 range), which JSON does not "
                "allow"
            )
            raise IngestError(f"'{where}' {what}", errors=[_err([where], what)]) from None
        except RecursionError:
            raise IngestError(f"'{where}' is nested too deeply", errors=[_err([where], "too deep")]) from None


def _depth(value: Any) -> int:
    """How deeply objects/arrays nest in ``value`` (0 for a scalar), without recursion."""
    deepest, stack = 0, [(value, 0)]
    while stack:
        v, d = stack.pop()
        if isinstance(v, dict):
            stack.extend((x, d + 1) for x in v.values())
        elif isinstance(v, list):
            stack.extend((x, d + 1) for x in v)
        else:
            deepest = max(deepest, d)
            continue
        deepest = max(deepest, d + 1)
    return deepest


def _check_metadata(metadata: dict[str, Any], limits: Limits) -> None:
    """Metadata is stored in the summary that every listing reads: bound its nesting and size."""
    depth = _depth(metadata)
    if depth > limits.max_metadata_depth:
        raise IngestError(
            f"'metadata' is nested {depth} levels deep; the limit is {limits.max_metadata_depth} "
            "(SYSID_MAX_METADATA_DEPTH)",
            errors=[_err(["metadata"], "too deep")],
        )
    import json

    size = len(json.dumps(metadata, ensure_ascii=False, default=str).encode("utf-8", "replace"))
    if size > limits.max_metadata_bytes:
        raise IngestError(
            f"'metadata' is {size} bytes as JSON; the limit is {limits.max_metadata_bytes} "
            "(SYSID_MAX_METADATA_BYTES)",
            errors=[_err(["metadata"], "too large")],
        )


def _row_hint(raw: RawRecord, i: int) -> str:
    if raw.source_format == "csv":
        return f" (data row {i + 1}, file line {i + raw.first_data_line})"
    return ""


def _err(loc: list[Any], msg: str, type_: str = "value_error") -> dict[str, Any]:
    return {"loc": loc, "msg": msg, "type": type_}


def channel_stats(v: np.ndarray) -> dict[str, float]:
    """Per-channel statistics shown in a record's summary."""
    lo, hi = float(v.min()), float(v.max())
    scale = max(abs(lo), abs(hi))
    if scale <= 1e150:  # squares (<= 1e300) summed over <= 1e7 samples stay finite
        return {"min": lo, "max": hi, "mean": float(v.mean()), "std": float(v.std())}
    w = v / scale  # larger: the sums of squares would overflow; take the moments of v / max|v|
    return {"min": lo, "max": hi, "mean": float(w.mean()) * scale, "std": float(w.std()) * scale}
