"""Turn result objects into plain JSON values (used by every result's ``to_dict``)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

_SMALL = 256  # arrays up to this size are checked for non-finite values in Python, larger ones by numpy


def real_array(value: np.ndarray) -> Any:
    """:func:`jsonable` of a real (bool, integer or float) ndarray: nested lists of Python numbers, NaN and
    infinities as ``None`` (what a caller that knows it holds such an array calls directly)."""
    # tolist() gives the Python numbers; only non-finite values need the walk
    if value.dtype.kind != "f":
        return value.tolist()
    if value.size <= _SMALL:
        # a finite sum means every element is finite (a NaN or an infinity makes the sum NaN or
        # infinite; an overflowing sum of finite values only sends the array down the walk); for
        # the coefficient-sized arrays of a result this is ~3x cheaper than np.isfinite(...).all()
        flat = value.ravel().tolist()
        if math.isfinite(sum(flat)):
            return flat if value.ndim == 1 else value.tolist()
    elif np.isfinite(value).all():
        return value.tolist()
    return jsonable(value.tolist())


def jsonable(value: Any) -> Any:
    """Recursively convert numpy scalars/arrays, complex numbers and dataclass-likes to JSON values.

    Non-finite floats become ``None`` (JSON has no NaN); complex numbers become ``{"real", "imag"}``.
    Objects with a ``to_dict()`` method are converted through it.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, float):  # the common leaf first (numpy's float64 is a float too)
        f = float(value)
        return f if math.isfinite(f) else None
    kind = type(value)
    if kind is int:
        return value
    if kind is complex or kind is np.complex128:  # poles and zeros
        return {"real": jsonable(value.real), "imag": jsonable(value.imag)}
    if kind is dict:  # plain containers before the to_dict lookup
        return {str(k): jsonable(v) for k, v in value.items()}
    if kind is list or kind is tuple:
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return real_array(value)
    if hasattr(value, "to_dict") and callable(value.to_dict):
        return jsonable(value.to_dict())
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (complex, np.complexfloating)):
        return {"real": jsonable(float(value.real)), "imag": jsonable(float(value.imag))}
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    raise TypeError(f"cannot convert {type(value).__name__} to JSON")
