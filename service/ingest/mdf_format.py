"""ASAM MDF records (``asammdf``; MDF 4 and 3): every numeric signal becomes a channel.

Signals that share their time stamps form a record as they are. Signals of different rates (or
channel groups with different time stamps) go onto one uniform grid with ``resample=linear``, as for
MCAP topics (the fastest group's median step, or ``dt``). ``columns`` keeps only the named signals.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.ingest import IngestError, Limits, RawRecord, open_bytes
from service.ingest.grid import on_common_grid


def _too_large(detail: str) -> IngestError:
    return IngestError(detail, status=413, title="Record too large")


def _check_declared_sizes(mdf: Any, limits: Limits) -> None:
    """413 if the file's channel groups declare more than the limits, before any sample is read.

    Per channel group: the records it declares (``cycles_nr``) against ``SYSID_MAX_SAMPLES``, and the
    bytes its records and its data blocks take unpacked (the larger of ``cycles_nr`` x record size and
    the original sizes that compressed ``DZ`` blocks declare) against ``SYSID_MAX_DECOMPRESSED_BYTES``.
    """
    total = 0
    for i, group in enumerate(getattr(mdf, "groups", [])):
        cg = group.channel_group
        cycles = int(getattr(cg, "cycles_nr", 0) or 0)
        record = int(getattr(cg, "samples_byte_nr", 0) or 0)
        record += int(getattr(cg, "invalidation_bytes_nr", 0) or 0)
        if cycles > limits.max_samples:
            raise _too_large(
                f"MDF channel group {i} declares {cycles} samples; the limit is {limits.max_samples} "
                "(SYSID_MAX_SAMPLES)"
            )
        infos = list(group.data_blocks or [])
        for per_channel in getattr(group, "signal_data", None) or []:  # variable-length signal data
            infos.extend(per_channel if isinstance(per_channel, list) else [])
        blocks = sum(int(getattr(b, "original_size", 0) or 0) for b in infos)
        total += max(cycles * record, blocks)
        if total > limits.max_decompressed_bytes:
            raise _too_large(
                f"the MDF channel groups declare more than {limits.max_decompressed_bytes} bytes of "
                "records (unpacked); the limit is SYSID_MAX_DECOMPRESSED_BYTES"
            )


def parse_mdf(
    body: bytes,
    *,
    resample: str | None = None,
    dt: float | None = None,
    columns: str | None = None,
    name: str | None = None,
    limits: Limits | None = None,
) -> RawRecord:
    """Parse an MDF file (see the module docstring).

    Parameters
    ----------
    body : bytes
        The file (``MDF     `` identification block).
    resample : {None, "linear"}
        Put signals with different time stamps on one uniform grid.
    dt : float, optional
        The grid step when resampling.
    columns : str, optional
        Comma-separated signal names to keep.
    name : str, optional
        The record's name.
    limits : Limits, optional
        Samples and decompressed bytes allowed.

    Returns
    -------
    RawRecord
    """
    from asammdf import MDF

    limits = limits or Limits()
    wanted = None if columns is None else [c.strip() for c in columns.split(",") if c.strip()]
    try:
        mdf = MDF(open_bytes(body))
    except Exception as exc:  # noqa: BLE001 - any reader failure is an unreadable file
        raise IngestError(f"the MDF file could not be read: {type(exc).__name__}: {exc}") from None
    try:
        _check_declared_sizes(mdf, limits)
    except BaseException:
        mdf.close()
        raise
    groups: dict[bytes, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
    units: dict[str, str] = {}
    budget = limits.max_decompressed_bytes
    try:
        for sig in mdf.iter_channels():
            if wanted is not None and sig.name not in wanted:
                continue
            samples = np.asarray(sig.samples)
            if samples.ndim != 1 or samples.dtype.kind not in "fiub" or samples.dtype.kind == "b":
                continue
            budget -= samples.size * 16
            if budget < 0:
                raise IngestError(
                    "the MDF signals hold more than the limit of decompressed bytes "
                    f"({limits.max_decompressed_bytes}, SYSID_MAX_DECOMPRESSED_BYTES)",
                    status=413,
                    title="Record too large",
                )
            times = np.asarray(sig.timestamps, dtype=np.float64)
            key = times.tobytes()[:64] + len(times).to_bytes(8, "little")
            group = groups.setdefault(key, (times, {}))
            if sig.name in group[1] or any(sig.name in g for _, g in groups.values() if g is not group[1]):
                raise IngestError(
                    f"the MDF file has several signals named {sig.name!r}; select with ?columns="
                )
            group[1][sig.name] = samples.astype(np.float64, copy=False)
            if sig.unit:
                units[sig.name] = str(sig.unit)
    except IngestError:
        raise
    except Exception as exc:  # noqa: BLE001
        raise IngestError(f"the MDF file could not be read: {type(exc).__name__}: {exc}") from None
    finally:
        mdf.close()
    if wanted is not None:
        have = {k for _, g in groups.values() for k in g}
        missing = [c for c in wanted if c not in have]
        if missing:
            raise IngestError(f"?columns= names {missing}, which are not numeric signals of the file")
    if not groups:
        raise IngestError("the MDF file has no numeric signals")
    if len(groups) == 1:
        times, cols = next(iter(groups.values()))
        return RawRecord(
            channels=cols,
            time=times,
            time_source="the MDF time stamps",
            name=name,
            units=units,
            source_format="mdf",
        )
    if resample != "linear":
        sizes = sorted(len(t) for t, _ in groups.values())
        raise IngestError(
            f"the MDF signals come in {len(groups)} groups with different time stamps ({sizes} samples); "
            "resend with ?resample=linear to interpolate them onto one uniform grid, or choose signals of "
            "one group with ?columns="
        )
    start, step, out = on_common_grid({str(i): g for i, g in enumerate(groups.values())}, dt, limits)
    return RawRecord(
        channels=out, dt=step, t0=start, name=name, units=units, source_format="mdf", resampled=True
    )
