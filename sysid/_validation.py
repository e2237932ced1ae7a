"""Input checks shared by the public ``sysid`` functions: one rule per kind of argument, one message style.

Every check raises :class:`ValueError` with ``"<name> must be <what>; got <value>"`` and returns the
value in the form the numerical code wants (``int``, ``float``, a float array). The rules:

- an integer is a Python or numpy integer; ``bool`` and floats (``3.0`` included) are refused;
- a number is a finite real (Python or numpy int or float); ``bool``, strings and complex are refused;
- a signal is a non-empty float array of shape ``(samples,)`` or ``(samples, channels)`` with finite samples.
"""

from __future__ import annotations

import numbers
import reprlib
from typing import Any

import numpy as np

__all__ = ["boolean", "choice", "integer", "number", "signal", "signal_2d", "siso_record", "varying"]


def _shown(value: Any) -> str:
    """``repr`` of a value for a message: numpy scalars as plain Python values, long containers cut."""
    if isinstance(value, np.generic):
        value = value.item()
    return reprlib.repr(value)


def _bound(v: float) -> str:
    return str(v) if isinstance(v, numbers.Integral) else f"{v:g}"


def _range(minimum: float | None, maximum: float | None, open_low: bool, open_high: bool) -> str:
    """``"in [a, b)"``, ``">= a"``, ``"< b"`` or ``""`` (no bounds)."""
    if minimum is not None and maximum is not None:
        lo, hi = "(" if open_low else "[", ")" if open_high else "]"
        return f"in {lo}{_bound(minimum)}, {_bound(maximum)}{hi}"
    if minimum is not None:
        return f"{'>' if open_low else '>='} {_bound(minimum)}"
    if maximum is not None:
        return f"{'<' if open_high else '<='} {_bound(maximum)}"
    return ""


def _in_range(
    v: float, minimum: float | None, maximum: float | None, open_low: bool, open_high: bool
) -> bool:
    if minimum is not None and (v <= minimum if open_low else v < minimum):
        return False
    return maximum is None or (v < maximum if open_high else v <= maximum)


def integer(name: str, value: Any, *, minimum: int | None = None, maximum: int | None = None) -> int:
    """An integer argument, optionally within ``[minimum, maximum]``.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : object
        What the caller passed: a Python or numpy integer (``bool`` and floats such as ``3.0`` are refused).
    minimum, maximum : int, optional
        Inclusive bounds.

    Returns
    -------
    int
        ``value`` as a Python ``int``.

    Raises
    ------
    ValueError
        For a non-integer or an integer out of range; the message names the argument, the allowed range
        and the value given.
    """
    ok = isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))
    if not (ok and _in_range(int(value), minimum, maximum, False, False)):
        what = " ".join(filter(None, ("an integer", _range(minimum, maximum, False, False))))
        raise ValueError(f"{name} must be {what}; got {_shown(value)}")
    return int(value)


def number(
    name: str,
    value: Any,
    *,
    minimum: float | None = None,
    maximum: float | None = None,
    open_low: bool = False,
    open_high: bool = False,
) -> float:
    """A finite real argument, optionally within bounds (closed unless ``open_low`` / ``open_high``).

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : object
        What the caller passed: a Python or numpy int or float (``bool``, strings and complex are refused).
    minimum, maximum : float, optional
        Bounds; ``minimum=0, open_low=True`` is "positive".
    open_low, open_high : bool
        Exclude the bound itself.

    Returns
    -------
    float
        ``value`` as a Python ``float``.

    Raises
    ------
    ValueError
        For a non-number, NaN, infinity, or a number out of range.
    """
    ok = isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))
    try:
        v = float(value) if ok else float("nan")
    except OverflowError:  # an int beyond float's range
        v = float("inf")
    if not (np.isfinite(v) and _in_range(v, minimum, maximum, open_low, open_high)):
        # both bounds given: "in (a, b]" says finite; one or none: say it
        kind = "a number" if minimum is not None and maximum is not None else "a finite number"
        what = " ".join(filter(None, (kind, _range(minimum, maximum, open_low, open_high))))
        raise ValueError(f"{name} must be {what}; got {_shown(value)}")
    return v


def boolean(name: str, value: Any) -> bool:
    """A true/false argument (Python or numpy ``bool``; ``0``, ``1`` and strings are refused).

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : object
        What the caller passed.

    Returns
    -------
    bool
    """
    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False; got {_shown(value)}")
    return bool(value)


def choice(name: str, value: Any, options: tuple[str, ...]) -> str:
    """One of a fixed set of option names.

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    value : object
        What the caller passed.
    options : tuple of str
        The allowed names, in the order the message lists them.

    Returns
    -------
    str
        ``value``.
    """
    if not (isinstance(value, str) and value in options):
        raise ValueError(f"{name} must be one of {', '.join(map(repr, options))}; got {_shown(value)}")
    return value


def _samples(name: str, x: Any, n_samples: int | None, one_channel: bool) -> np.ndarray:
    """The float array ``(N, channels)`` behind :func:`signal` and :func:`signal_2d`."""
    shape = "(samples,) or (samples, 1)" if one_channel else "(samples,) or (samples, channels)"
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an array of numbers of shape {shape}; got {_shown(x)}") from None
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.size == 0 or (one_channel and a.shape[1] != 1):
        raise ValueError(f"{name} must be a non-empty array of shape {shape}; got shape {np.shape(x)}")
    if n_samples is not None and a.shape[0] != n_samples:
        raise ValueError(f"{name} must have {n_samples} samples; got {a.shape[0]}")
    # one cheap pass (a NaN or inf makes the sum non-finite); only then look sample by sample
    with np.errstate(over="ignore"):
        total = a.sum()
    if not np.isfinite(total):
        bad = ~np.isfinite(a)
        if bad.any():
            row, col = (int(i) for i in np.argwhere(bad)[0])
            where = f"sample {row}" if one_channel else f"sample {row}, channel {col}"
            raise ValueError(
                f"{name} must be finite; got {a[row, col]} at {where} "
                f"({int(bad.sum())} of {a.size} values non-finite)"
            )
    return np.ascontiguousarray(a)


def signal(name: str, x: Any, n_samples: int | None = None) -> np.ndarray:
    """One channel of samples: a non-empty, finite float array ``(N,)`` (``(N, 1)`` is accepted).

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    x : array_like
        The samples.
    n_samples : int, optional
        The length ``x`` must have (that of another channel of the same record).

    Returns
    -------
    ndarray, shape (N,)
        Contiguous float64 samples (a view of ``x``, no copy, when it already is one).

    Raises
    ------
    ValueError
        For non-numbers, another shape, an empty or wrong-length array, or a NaN/inf sample (the message
        names the first).
    """
    return _samples(name, x, n_samples, one_channel=True)[:, 0]


def signal_2d(name: str, x: Any, n_samples: int | None = None) -> np.ndarray:
    """Channels of samples: a non-empty, finite float array ``(N, channels)`` (``(N,)`` is one channel).

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    x : array_like
        The samples, one column per channel.
    n_samples : int, optional
        The number of rows ``x`` must have.

    Returns
    -------
    ndarray, shape (N, channels)
        Contiguous float64 samples.

    Raises
    ------
    ValueError
        For non-numbers, another shape, an empty or wrong-length array, or a NaN/inf value (the message
        names the first one's sample and channel).
    """
    return _samples(name, x, n_samples, one_channel=False)


def siso_record(u: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
    """The input ``u`` and output ``y`` of a one-input, one-output record: two :func:`signal` s of one length.

    Parameters
    ----------
    u, y : array_like, shape (N,)
        Input and output samples.

    Returns
    -------
    u, y : ndarray, shape (N,)
    """
    u, y = signal("u", u), signal("y", y)
    if y.size != u.size:
        raise ValueError(f"y must have as many samples as u ({u.size}); got {y.size}")
    return u, y


def varying(name: str, x: np.ndarray, *, rtol: float = 1e-12) -> np.ndarray:
    """Refuse a constant channel: peak-to-peak ``<= rtol * max |x|`` (column by column for 2-D ``x``).

    Parameters
    ----------
    name : str
        The argument's name, for the message.
    x : ndarray, shape (N,) or (N, channels)
        Finite samples (as :func:`signal` or :func:`signal_2d` return them).
    rtol : float
        Relative spread below which a channel counts as constant.

    Returns
    -------
    ndarray
        ``x``.
    """
    cols = x.reshape(x.shape[0], -1)
    spread = np.ptp(cols, axis=0)
    scale = np.maximum(np.max(np.abs(cols), axis=0), np.finfo(float).tiny)
    flat = np.flatnonzero(spread <= rtol * scale)
    if flat.size:
        j = int(flat[0])
        where = "" if x.ndim == 1 else f" (channel {j})"
        raise ValueError(
            f"{name}{where} must vary, a constant carries no information; got every sample at {cols[0, j]:g}"
        )
    return x
