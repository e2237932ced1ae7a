"""JSON records: ``{"name"?, "dt" | "time", "t0"?, "channels": {name: [...]}, "units"?, "metadata"?}``."""

from __future__ import annotations

import json
import math
import re
from typing import Any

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
    doc = _load(body)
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
    bools = b"true" in body or b"false" in body  # else no value can be a boolean: skip that check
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
