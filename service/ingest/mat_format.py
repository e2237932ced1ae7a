"""MATLAB ``.mat`` records: v5 (``scipy.io.loadmat``) and v7.3 / HDF5 (``h5py``).

Numeric vectors become channels named after their variable; a matrix of n samples x k columns becomes
``name/0 .. name/k-1`` (samples along the longer axis); struct fields are ``struct/field``. A scalar
``Ts``/``dt`` (or ``fs``) sets ``dt``; a vector ``t``/``time`` (or the client's ``time_column``) is the
time base. Vectors shorter than the longest are not channels: up to 64 elements they go into the
record's metadata, like other scalars. ``columns`` keeps only the named channels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.ingest import IngestError, Limits, RawRecord, open_bytes
from service.ingest.csv_format import RATE_NAMES, STEP_NAMES, TIME_NAMES

HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"
_SMALL = 64


_MI_MATRIX, _MI_COMPRESSED = 14, 15


def _too_large(what: str, total: int | str, limits: Limits) -> IngestError:
    return IngestError(
        f"{what} hold {total} bytes; the limit of decompressed bytes is {limits.max_decompressed_bytes} "
        "(SYSID_MAX_DECOMPRESSED_BYTES)",
        status=413,
        title="Record too large",
    )


def _v5_unpacked_bytes(body: bytes, limits: Limits) -> int:
    """The bytes the top-level variables of a v5 MAT file take unpacked, before any is loaded.

    A compressed variable (``miCOMPRESSED``) is inflated in 1 MiB steps and only counted, so the count
    of a decompression bomb stops at the limit (413) with nothing kept; ``scipy.io.whosmat`` cannot be
    trusted for this, as it reads a variable's header only (a struct or cell of 1 x 1 may hold any
    amount). A malformed layout is left to scipy's reader to report.
    """
    import struct
    import zlib

    view = memoryview(body)
    order = ">" if bytes(view[126:128]) == b"MI" else "<"
    budget = limits.max_decompressed_bytes
    pos, total = 128, 0
    while pos + 8 <= len(view):
        mdtype, nbytes = struct.unpack_from(order + "II", view, pos)
        if mdtype >> 16:  # a small data element: not a variable
            pos += 8
            continue
        data = view[pos + 8 : pos + 8 + nbytes]
        pos += 8 + nbytes
        if mdtype != _MI_COMPRESSED:
            total += len(data)
        else:
            inflate = zlib.decompressobj()
            try:
                for i in range(0, len(data), 1 << 16):
                    piece = data[i : i + (1 << 16)]
                    while piece:
                        total += len(inflate.decompress(piece, 1 << 20))
                        piece = inflate.unconsumed_tail
                        if total > budget:
                            raise _too_large("the MAT file's variables", f"more than {budget}", limits)
                    if inflate.eof:
                        break
            except zlib.error:
                return total  # scipy's reader says what is wrong with the stream
        if total > budget:
            raise _too_large("the MAT file's variables", f"more than {budget}", limits)
    return total


def _variables_v5(body: bytes, limits: Limits) -> dict[str, Any]:
    import scipy.io

    if bytes(body[:10]) == b"MATLAB 5.0":
        _v5_unpacked_bytes(body, limits)
    try:
        sizes = scipy.io.whosmat(open_bytes(body))
    except Exception as exc:  # noqa: BLE001 - any reader failure is an unreadable file
        raise IngestError(f"the MAT file could not be read: {type(exc).__name__}: {exc}") from None
    total = sum(int(np.prod(shape)) * 8 for _, shape, _ in sizes)
    if total > limits.max_decompressed_bytes:
        raise _too_large("the MAT file's variables", total, limits)
    try:
        out = scipy.io.loadmat(open_bytes(body), simplify_cells=True)
    except Exception as exc:  # noqa: BLE001
        raise IngestError(f"the MAT file could not be read: {type(exc).__name__}: {exc}") from None
    return {k: v for k, v in out.items() if not k.startswith("__")}


def _variables_h5(body: bytes, limits: Limits) -> dict[str, Any]:
    import h5py

    out: dict[str, Any] = {}
    try:
        with h5py.File(open_bytes(body), "r") as f:
            datasets: list[tuple[str, Any]] = []
            f.visititems(
                lambda name, obj: datasets.append((name, obj)) if isinstance(obj, h5py.Dataset) else None
            )
            numeric = [
                (name, d)
                for name, d in datasets
                if not name.startswith("#")
                and d.dtype.kind in "fiu"
                and d.attrs.get("MATLAB_class", b"double") not in (b"char", b"logical", b"cell")
            ]
            total = sum(d.size * d.dtype.itemsize for _, d in numeric)
            if total > limits.max_decompressed_bytes:
                raise IngestError(
                    f"the HDF5 file's numeric datasets hold {total} bytes; the limit of decompressed bytes "
                    f"is {limits.max_decompressed_bytes} (SYSID_MAX_DECOMPRESSED_BYTES)",
                    status=413,
                    title="Record too large",
                )
            for name, d in numeric:
                out[name] = np.asarray(d[()]).T  # MATLAB writes column-major: back to its own shape
    except IngestError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise IngestError(f"the MAT (HDF5) file could not be read: {type(exc).__name__}: {exc}") from None
    return out


def _flatten(name: str, value: Any, out: dict[str, np.ndarray], scalars: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{name}/{k}", v, out, scalars)
        return
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        scalars[name] = float(value)
        return
    if isinstance(value, str):
        scalars[name] = value[:200]
        return
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu" or arr.size == 0:
        return
    if arr.size == 1:
        scalars[name] = float(arr.reshape(-1)[0])
    elif arr.ndim == 1 or (arr.ndim == 2 and min(arr.shape) == 1):
        out[name] = arr.reshape(-1).astype(np.float64, copy=False)
    elif arr.ndim == 2:
        cols = arr if arr.shape[0] >= arr.shape[1] else arr.T
        for j in range(cols.shape[1]):
            out[f"{name}/{j}"] = np.ascontiguousarray(cols[:, j], dtype=np.float64)


def parse_mat(
    body: bytes,
    *,
    dt: float | None = None,
    t0: float | None = None,
    time_column: str | None = None,
    columns: str | None = None,
    name: str | None = None,
    limits: Limits | None = None,
) -> RawRecord:
    """Parse a MATLAB file (see the module docstring).

    Parameters
    ----------
    body : bytes
        A v5 MAT file (``MATLAB 5.0 MAT-file`` header) or a v7.3 / HDF5 one.
    dt, t0 : float, optional
        Sample time and start time (``dt`` overrides a ``Ts``/``dt``/``fs`` variable).
    time_column : str, optional
        The variable holding the time vector (default ``t`` or ``time`` if present).
    columns : str, optional
        Comma-separated names of the channels to keep.
    name : str, optional
        The record's name.
    limits : Limits, optional
        Decompressed bytes allowed.

    Returns
    -------
    RawRecord
    """
    limits = limits or Limits()
    is_h5 = body.startswith(HDF5_MAGIC) or body[512:520] == HDF5_MAGIC
    variables = _variables_h5(body, limits) if is_h5 else _variables_v5(body, limits)
    vectors: dict[str, np.ndarray] = {}
    scalars: dict[str, Any] = {}
    for k, v in variables.items():
        _flatten(k, v, vectors, scalars)
    if not vectors:
        raise IngestError("the MAT file has no numeric vectors or matrices (channels come from them)")
    n = max(len(v) for v in vectors.values())
    for k in [k for k, v in vectors.items() if len(v) < n]:
        short = vectors.pop(k)
        if len(short) <= _SMALL:
            scalars[k] = short.tolist()
    lower = {k.lower(): k for k in vectors}
    time_name = time_column or next((lower[t] for t in TIME_NAMES if t in lower), None)
    if time_name is not None and time_name not in vectors:
        raise IngestError(f"time variable {time_name!r} is not a vector of {n} samples in the MAT file")
    time = vectors.pop(time_name) if time_name is not None else None
    file_dt = None
    for k, v in scalars.items():
        if isinstance(v, float) and v > 0 and k.lower() in RATE_NAMES:
            file_dt = 1.0 / v
        elif isinstance(v, float) and v > 0 and k.lower() in STEP_NAMES:
            file_dt = v
    if columns is not None:
        wanted = [c.strip() for c in columns.split(",") if c.strip()]
        missing = [c for c in wanted if c not in vectors]
        if missing:
            raise IngestError(
                f"?columns= names {missing}, which are not channels of the file: {sorted(vectors)}"
            )
        vectors = {c: vectors[c] for c in wanted}
    if time is not None and dt is not None:
        raise IngestError(
            f"the MAT file has a time vector ({time_name!r}) and ?dt= was given; give one of them"
        )
    return RawRecord(
        channels=vectors,
        dt=dt if dt is not None else (file_dt if time is None else None),
        t0=float(t0 or 0.0),
        time=time,
        time_source=f"time variable {time_name!r}",
        name=name,
        metadata=scalars,
        source_format="mat",
    )
