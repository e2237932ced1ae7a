"""JSON records: ``{"name"?, "dt" | "time", "t0"?, "channels": {name: [...]}, "units"?, "metadata"?}``."""

from __future__ import annotations

import io
import json
import math
import re
from collections.abc import Callable
from typing import Any, BinaryIO

import numpy as np
import orjson

from service.ingest import IngestError, RawRecord

ALLOWED = {"name", "dt", "t0", "time", "channels", "units", "metadata"}


def _no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    seen: dict[str, Any] = {}
    for k, v in pairs:
        if k in seen:
            raise IngestError(
                f"duplicate key {k!r} in the JSON body (keys, channel names included, must be unique)",
                errors=[{"loc": [k], "msg": "duplicate key", "type": "duplicate"}],
            )
        seen[k] = v
    return seen


def _array(name: str, values: Any, where: list[Any], may_have_bools: bool = True) -> np.ndarray:
    if isinstance(values, np.ndarray):  # parsed by _load_large
        return values
    if not isinstance(values, list):
        raise IngestError(
            f"{'.'.join(map(str, where))} must be an array of numbers",
            errors=[{"loc": where, "msg": "expected an array", "type": "list_type"}],
        )
    try:
        arr = np.asarray(values, dtype=np.float64)
        has_bool = may_have_bools and bool in set(map(type, values))
        if arr.ndim == 1 and not np.isnan(arr).any() and not has_bool:
            return arr
    except (TypeError, ValueError, OverflowError):
        arr = None
    for i, v in enumerate(values):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise IngestError(
                f"{name} sample {i} is {json.dumps(v)[:40]}, not a number",
                errors=[{"loc": [*where, i], "msg": "not a number", "type": "float_type"}],
            )
    if arr is not None and arr.ndim == 1:
        return arr  # NaN literals: reported by finalize with the channel and sample
    raise IngestError(f"{name} must be a flat array of numbers")


def _int(text: str) -> int | float:
    # an integer literal longer than any finite float64 becomes inf (reported as out of range by
    # finalize) instead of a Python int that numpy cannot convert (or that Python refuses to parse)
    return int(text) if len(text) <= 300 else float(text)


# a key: a JSON string followed by a colon (inside a string every quote is escaped, so this finds keys)
_KEY = re.compile(rb'"(?:[^"\\]|\\.)*"\s*:')


def _n_keys(value: Any) -> int:
    """The number of object keys in a parsed document, not looking into arrays of numbers."""
    if isinstance(value, dict):
        return len(value) + sum(_n_keys(v) for v in value.values())
    if isinstance(value, list) and value and isinstance(value[0], (dict, list)):
        return sum(_n_keys(v) for v in value)
    return 0


_LARGE = 1 << 20  # bodies from this size try _load_large
_FLAT_MIN = 1 << 16  # arrays of at least this many bytes are parsed piecewise
_PIECE = 1 << 20
_WINDOW = 4 << 20  # the windows of a spooled body read at once


def _sentinel(k: int) -> bytes:
    return b"-7.%08de-301" % k


def _count(
    buf: Any, sub: bytes, start: int, end: int, drop: Callable[[int], None] | None = None
) -> int:
    """``buf.count(sub, start, end)`` for one-byte ``sub``, also for an ``mmap`` (which has no count:
    counted in windows, each released by ``drop`` after it)."""
    if hasattr(buf, "count"):
        return buf.count(sub, start, end)
    n = 0
    for a in range(start, end, _WINDOW):
        n += buf[a : min(end, a + _WINDOW)].count(sub)
        if drop is not None:
            drop(a)
    return n


def _load_large(body: Any, drop: Callable[[int], None] | None = None) -> Any | None:
    """The parsed document of a large body whose big arrays are flat arrays of numbers, or None.

    ``body`` is the text (bytes, or an ``mmap`` of a spooled body); ``drop(n)`` is called once the first
    ``n`` bytes have been read for the last time in a pass (an mmap releases those pages, so the body is
    never resident whole).

    Each flat array of at least 64 KiB (no ``[``, ``{`` or ``"`` inside) is cut out of the text and
    replaced by a sentinel number; the rest (a few bytes: names, dt, metadata) is parsed by ``_load``
    with all its checks. The arrays are parsed by orjson in 1 MiB pieces cut at commas, straight into
    float64 arrays sized by their comma count, so no list of Python floats for a whole channel exists at
    once (that list is 4 times the array). Every sentinel must come back exactly once, as a channel or
    the time: anything else (a sentinel inside a string, a NaN, a boolean, null, a syntax error) returns
    None, and the caller parses the whole body, which gives the precise message.
    """
    drop = drop or (lambda n: None)
    if len(body) < _LARGE:
        return None
    brackets = 0
    for a in range(0, len(body), _WINDOW):  # one pass in windows (an mmap releases each after it)
        window = body[a : a + _WINDOW + 8]
        if any(w in window for w in (b"e-301", b"true", b"false")):
            drop(len(body))
            return None
        brackets += window.count(b"[", 0, _WINDOW)
        drop(a + _WINDOW)
    if brackets > 10_000:
        return None  # many small arrays: nothing to gain
    spans: list[tuple[int, int]] = []
    pos = 0
    while (start := body.find(b"[", pos)) >= 0:
        end = body.find(b"]", start)
        if end < 0:
            return None
        if end - start >= _FLAT_MIN and all(body.find(c, start + 1, end) < 0 for c in (b"[", b"{", b'"')):
            spans.append((start, end))
            pos = end + 1
            drop(pos)
        else:
            pos = start + 1
    drop(len(body))
    if not spans:
        return None
    skeleton = bytearray()
    prev = 0
    for k, (start, end) in enumerate(spans):
        skeleton += body[prev:start]
        skeleton += _sentinel(k)
        prev = end + 1
    skeleton += body[prev:]
    drop(len(body))
    try:
        doc = _load(bytes(skeleton))
    except IngestError:
        return None
    del skeleton
    wanted = {float(_sentinel(k)): k for k in range(len(spans))}
    slots: list[tuple[dict[str, Any], str, int]] = []
    if isinstance(doc, dict):
        if isinstance(doc.get("channels"), dict):
            slots += [(doc["channels"], key, v) for key, v in doc["channels"].items() if isinstance(v, float)]
        if isinstance(doc.get("time"), float):
            slots.append((doc, "time", doc["time"]))
    used = sorted(wanted[v] for _, _, v in slots if v in wanted)
    if used != list(range(len(spans))) or len(slots) != len(spans):
        return None
    for parent, key, v in sorted(slots, key=lambda slot: wanted[slot[2]]):  # in the order of the text
        start, end = spans[wanted[v]]
        arr = _flat_numbers(body, start, end, drop)
        drop(end + 1)
        if arr is None:
            return None
        parent[key] = arr
    return doc


def _flat_numbers(
    body: Any, start: int, end: int, drop: Callable[[int], None] | None = None
) -> np.ndarray | None:
    """The numbers of the flat array ``body[start:end + 1]`` as float64, or None if any is not one."""
    out = np.empty(_count(body, b",", start, end, drop) + 1)
    n, a = 0, start + 1
    while a < end:
        b = end if end - a <= _PIECE else body.rfind(b",", a, a + _PIECE)
        if b <= a:
            return None
        try:
            values = orjson.loads(b"[" + body[a:b] + b"]")
        except orjson.JSONDecodeError:
            return None
        k = len(values)
        if n + k > len(out):
            return None
        try:
            out[n : n + k] = values
        except (TypeError, ValueError, OverflowError):
            return None
        n += k
        a = b + 1
        if drop is not None:
            drop(a)
    if n != len(out) or np.isnan(out).any():
        return None  # an empty element or a null: the full parse says where
    return out


def parse_json_file(f: BinaryIO) -> RawRecord:
    """``parse_json`` on a spooled body (a regular file), without holding the whole text in memory.

    The file is memory-mapped and read by ``_load_large``, which releases the pages it has passed; only
    a body it cannot take (see there) is read whole and parsed by ``parse_json``.
    """
    import mmap

    f.seek(0, io.SEEK_END)
    size = f.tell()
    if size < _LARGE:
        f.seek(0)
        return parse_json(f.read())
    with mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ) as mm:

        def drop(n: int) -> None:
            n -= n % mmap.PAGESIZE
            if n > 0:
                mm.madvise(mmap.MADV_DONTNEED, 0, n)

        doc = _load_large(mm, drop)
    if doc is None:
        f.seek(0)
        return parse_json(f.read())
    return _record(doc, False)


def _load(body: bytes) -> Any:
    """The parsed document; orjson when it can (strict JSON without duplicate keys), else the stdlib.

    The stdlib parser (with a duplicate-key hook) gives the precise messages: NaN literals, duplicate
    keys, integers beyond 64 bits, lone surrogates and too-deep nesting take that path.
    """
    try:
        doc = orjson.loads(body)
    except orjson.JSONDecodeError:
        return _load_strict(body)
    if len(_KEY.findall(body)) == _n_keys(doc):
        return doc
    return _load_strict(body)  # a duplicate key (or a string that looks like a key): check exactly


def _load_strict(body: bytes) -> Any:
    try:
        return json.loads(body, object_pairs_hook=_no_duplicates, parse_int=_int)
    except IngestError:
        raise
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise IngestError(f"the body is not valid JSON: {exc}") from None
    except RecursionError:
        raise IngestError(
            "the JSON body is nested too deeply (arrays/objects more than ~1000 levels deep)"
        ) from None


def parse_json(body: bytes) -> RawRecord:
    """Parse a JSON record body (see the module docstring)."""
    doc = _load_large(body)
    if doc is None:
        doc = _load(body)
    return _record(doc, b"true" in body or b"false" in body)


def _record(doc: Any, bools: bool) -> RawRecord:
    """The record of a parsed document; ``bools``: whether the text has ``true``/``false`` at all."""
    if not isinstance(doc, dict):
        raise IngestError("the JSON body must be an object with 'dt' and 'channels'")
    unknown = sorted(set(doc) - ALLOWED)
    if unknown:
        raise IngestError(
            f"unknown field(s) {unknown}; allowed: {sorted(ALLOWED)}",
            errors=[{"loc": [k], "msg": "unknown field", "type": "extra_forbidden"} for k in unknown],
        )
    channels_doc = doc.get("channels")
    if not isinstance(channels_doc, dict):
        raise IngestError(
            "'channels' must be an object {name: [numbers]}",
            errors=[{"loc": ["channels"], "msg": "expected an object", "type": "dict_type"}],
        )
    channels = {}
    for k in list(channels_doc):  # each list of Python floats is dropped once it is an array
        channels[str(k)] = _array(f"channel {k!r}", channels_doc.pop(k), ["channels", k], bools)
    time = None
    if doc.get("time") is not None:
        if doc.get("dt") is not None:
            raise IngestError("give either 'dt' or 'time', not both")
        time = _array("'time'", doc["time"], ["time"], bools)
    dt = doc.get("dt")
    if dt is not None and (isinstance(dt, bool) or not isinstance(dt, (int, float)) or not math.isfinite(dt)):
        raise IngestError(
            f"'dt' must be a finite number, got {json.dumps(dt)[:40]}",
            errors=[{"loc": ["dt"], "msg": "not a number", "type": "float_type"}],
        )
    t0 = doc.get("t0", 0.0)
    if isinstance(t0, bool) or not isinstance(t0, (int, float)):
        raise IngestError(
            "'t0' must be a number", errors=[{"loc": ["t0"], "msg": "not a number", "type": "float_type"}]
        )
    units = doc.get("units") or {}
    if not isinstance(units, dict) or not all(isinstance(v, str) for v in units.values()):
        raise IngestError("'units' must be an object {channel: unit string}")
    metadata = doc.get("metadata") or {}
    if not isinstance(metadata, dict):
        raise IngestError("'metadata' must be an object")
    name = doc.get("name")
    if name is not None and not isinstance(name, str):
        raise IngestError("'name' must be a string")
    return RawRecord(
        channels=channels,
        dt=dt,
        t0=float(t0),
        time=time,
        time_source="'time'",
        name=name,
        units=units,
        metadata=metadata,
        source_format="json",
    )
