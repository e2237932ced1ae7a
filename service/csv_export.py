"""CSV answers (record data, signals, curves): RFC 4180 header cells and row blocks streamed in chunks."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import numpy as np

_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def csv_cell(name: str) -> str:
    """A CSV header cell (RFC 4180: quoted if needed, inner quotes doubled).

    A name that a spreadsheet would run as a formula (starting with ``=``, ``+``, ``-``, ``@``, tab or
    CR, and not a number) gets a leading ``'`` (OWASP's CSV-injection advice).
    """
    if name.startswith(_FORMULA_START) and not _is_number(name):
        name = "'" + name
    if any(c in name for c in ',;"\n\r\t') or name != name.strip():
        return '"' + name.replace('"', '""') + '"'
    return name


def csv_header(names: Iterable[str]) -> str:
    """The header row (with its line end) for columns ``names``."""
    return ",".join(csv_cell(n) for n in names) + "\n"


def csv_chunks(
    header: str,
    t0: float,
    dt: float,
    columns: list[np.ndarray],
    rows: int = 50_000,
    time: np.ndarray | None = None,
) -> Iterator[bytes]:
    """A record as CSV (a time column, then ``columns``) in blocks of ``rows`` rows.

    The time column is ``time`` (the uploaded times) when given, else ``t0 + dt k``. Streamed, so a long
    record's download starts at once and never sits whole in memory.
    """
    yield header.encode()
    n = len(columns[0]) if columns else 0
    for lo in range(0, n, rows):
        hi = min(n, lo + rows)
        t = time[lo:hi] if time is not None else t0 + dt * np.arange(lo, hi)
        cells = [map(repr, c.tolist()) for c in (t, *(c[lo:hi] for c in columns))]
        yield ("\n".join(map(",".join, zip(*cells, strict=True))) + "\n").encode()
