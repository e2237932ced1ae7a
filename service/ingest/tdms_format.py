"""NI TDMS records (``npTDMS``): each group's channels become ``group/channel``.

The waveform properties give the time base: ``wf_increment`` sets ``dt`` and ``wf_start_offset``
``t0`` (the first channel that has them; all must agree). ``columns`` keeps only the named channels.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.ingest import IngestError, Limits, RawRecord, open_bytes


def _read_channels(
    f: Any, columns: str | None, limits: Limits
) -> tuple[dict[str, np.ndarray], dict[str, float], dict[str, float]]:
    """The numeric channels of an opened ``TdmsFile`` as float64, and their waveform increments and
    start offsets; 413 if the declared lengths exceed the limits (checked before reading the data)."""
    try:
        found = [(f"{g.name}/{c.name}", c) for g in f.groups() for c in g.channels()]
    except Exception as exc:  # noqa: BLE001
        raise IngestError(f"the TDMS file could not be read: {type(exc).__name__}: {exc}") from None
    if columns is not None:
        wanted = [c.strip() for c in columns.split(",") if c.strip()]
        by_name = dict(found)
        missing = [c for c in wanted if c not in by_name]
        if missing:
            raise IngestError(
                f"?columns= names {missing}, which are not channels of the file: {sorted(by_name)}"
            )
        found = [(c, by_name[c]) for c in wanted]
    found = [(k, c) for k, c in found if c.dtype is not None and np.dtype(c.dtype).kind in "fiu"]
    total = sum(len(c) * 8 for _, c in found)
    longest = max((len(c) for _, c in found), default=0)
    if total > limits.max_decompressed_bytes:
        raise IngestError(
            f"the TDMS channels hold {total} bytes as float64 (the lengths their metadata declares); the "
            f"limit is {limits.max_decompressed_bytes} (SYSID_MAX_DECOMPRESSED_BYTES)",
            status=413,
            title="Record too large",
        )
    if longest > limits.max_samples:
        raise IngestError(
            f"a TDMS channel declares {longest} samples; the limit is {limits.max_samples} "
            "(SYSID_MAX_SAMPLES)",
            status=413,
            title="Record too large",
        )
    if len(found) > limits.max_channels:
        raise IngestError(
            f"the TDMS file has {len(found)} numeric channels; the limit is {limits.max_channels} "
            "(SYSID_MAX_CHANNELS)",
            status=413,
            title="Record too large",
        )
    channels: dict[str, np.ndarray] = {}
    increments: dict[str, float] = {}
    offsets: dict[str, float] = {}
    try:
        for key, ch in found:
            data = np.asarray(ch[:])
            if data.dtype.kind not in "fiu" or data.size == 0:
                continue
            channels[key] = data.astype(np.float64, copy=False)
            props = ch.properties
            if "wf_increment" in props:
                increments[key] = float(props["wf_increment"])
                offsets[key] = float(props.get("wf_start_offset", 0.0))
    except Exception as exc:  # noqa: BLE001
        raise IngestError(f"the TDMS file could not be read: {type(exc).__name__}: {exc}") from None
    return channels, increments, offsets


def parse_tdms(
    body: bytes,
    *,
    dt: float | None = None,
    t0: float | None = None,
    columns: str | None = None,
    name: str | None = None,
    limits: Limits | None = None,
) -> RawRecord:
    """Parse a TDMS file (see the module docstring).

    Parameters
    ----------
    body : bytes
        The file (``TDSm`` lead-in).
    dt, t0 : float, optional
        Sample time and start time (override ``wf_increment`` / ``wf_start_offset``).
    columns : str, optional
        Comma-separated channel names (``group/channel``) to keep.
    name : str, optional
        The record's name.
    limits : Limits, optional
        Decompressed bytes allowed (DAQmx raw data is scaled to float64 here).

    Returns
    -------
    RawRecord
    """
    from nptdms import TdmsFile

    limits = limits or Limits()
    try:  # the metadata only: the declared channel lengths are checked before any data is read
        f = TdmsFile.open(open_bytes(body))
    except Exception as exc:  # noqa: BLE001 - any reader failure is an unreadable file
        raise IngestError(f"the TDMS file could not be read: {type(exc).__name__}: {exc}") from None
    with f:
        channels, increments, offsets = _read_channels(f, columns, limits)
        properties = {k: v for k, v in f.properties.items() if isinstance(v, (int, float, str))}
    if not channels:
        raise IngestError("the TDMS file has no numeric channels with data")
    if len(set(increments.values())) > 1:
        raise IngestError(
            f"the TDMS channels have different wf_increment values {sorted(set(increments.values()))}; "
            "select channels of one rate with ?columns="
        )
    file_dt = next(iter(increments.values()), None)
    file_t0 = next(iter(offsets.values()), 0.0)
    return RawRecord(
        channels=channels,
        dt=dt if dt is not None else file_dt,
        t0=float(t0) if t0 is not None else file_t0,
        name=name,
        metadata=properties,
        source_format="tdms",
    )
