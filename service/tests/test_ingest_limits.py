"""Sizes that MAT, TDMS and MDF files declare are checked against the limits before their data is read."""

from __future__ import annotations

import io

import numpy as np
import pytest

from service.ingest import IngestError, Limits
from service.ingest.mat_format import _v5_unpacked_bytes, parse_mat
from service.ingest.mdf_format import parse_mdf
from service.ingest.tdms_format import parse_tdms

SMALL = Limits(max_decompressed_bytes=1024 * 1024)


def _mat(variables: dict, compress: bool) -> bytes:
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, variables, do_compression=compress)
    return buf.getvalue()


@pytest.mark.parametrize("compress", [True, False])
def test_mat_v5_unpacked_bytes_counts_every_variable(compress):
    body = _mat({"u": np.arange(1000.0), "s": {"a": np.ones(500), "b": "text"}}, compress)
    total = _v5_unpacked_bytes(body, Limits())
    assert 1000 * 8 + 500 * 8 < total < 1000 * 8 + 500 * 8 + 2048  # the data plus the headers


def test_mat_v5_struct_bomb_is_413_before_loadmat(monkeypatch):
    import scipy.io

    body = _mat({"s": {"big": np.zeros(2 * 1024 * 1024 // 8)}}, compress=True)
    assert len(body) < 64 * 1024
    monkeypatch.setattr(scipy.io, "loadmat", lambda *a, **k: pytest.fail("loadmat ran"))
    with pytest.raises(IngestError) as exc:
        parse_mat(body, limits=SMALL)
    assert exc.value.status == 413 and "SYSID_MAX_DECOMPRESSED_BYTES" in exc.value.detail


def test_mat_v5_within_the_limit_still_loads():
    u = np.random.default_rng(1).standard_normal(1000)
    raw = parse_mat(_mat({"u": u, "Ts": 0.01}, compress=True), limits=SMALL)
    np.testing.assert_array_equal(raw.channels["u"], u)


def _tdms(n: int) -> bytes:
    from nptdms import ChannelObject, TdmsWriter

    buf = io.BytesIO()
    with TdmsWriter(buf) as w:
        for _ in range(2):  # two segments
            w.write_segment(
                [
                    ChannelObject("rig", "u", np.arange(n, dtype=np.int16), properties={"wf_increment": 0.1}),
                    ChannelObject("rig", "y", np.arange(n, dtype=np.float32)),
                ]
            )
    return buf.getvalue()


def test_tdms_declared_lengths_are_checked_before_reading(monkeypatch):
    from nptdms import TdmsFile
    from nptdms.tdms import TdmsChannel

    body = _tdms(40_000)  # int16 and float32: 2 x 80 000 values are 1.28 MB as float64
    assert len(body) < 500_000
    monkeypatch.setattr(TdmsChannel, "__getitem__", lambda *a: pytest.fail("channel data read"))
    monkeypatch.setattr(TdmsFile, "read", lambda *a, **k: pytest.fail("the whole file read"))
    with pytest.raises(IngestError) as exc:
        parse_tdms(body, limits=SMALL)
    assert exc.value.status == 413 and "1280000 bytes" in exc.value.detail
    with pytest.raises(IngestError, match="SYSID_MAX_SAMPLES"):
        parse_tdms(body, limits=Limits(max_samples=50_000))


def test_tdms_within_the_limits_reads_every_value():
    raw = parse_tdms(_tdms(1000), limits=SMALL)
    np.testing.assert_array_equal(raw.channels["rig/u"], np.tile(np.arange(1000.0), 2))
    np.testing.assert_array_equal(raw.channels["rig/y"], np.tile(np.arange(1000.0), 2))
    assert raw.dt == 0.1


def _mdf(n: int) -> bytes:
    from asammdf import MDF, Signal

    t = np.arange(n) * 1e-3
    mdf = MDF(version="4.10")
    mdf.append([Signal(np.zeros(n), t, name="u"), Signal(np.ones(n), t, name="y")])
    buf = io.BytesIO()
    mdf.save(buf, compression=2)  # transposed deflate: zeros compress to almost nothing
    return buf.getvalue()


def test_mdf_declared_sizes_are_checked_before_reading(monkeypatch):
    from asammdf import MDF

    body = _mdf(60_000)  # 60 000 records of 24 bytes: 1.44 MB unpacked
    assert len(body) < 100_000
    monkeypatch.setattr(MDF, "iter_channels", lambda *a, **k: pytest.fail("signals read"))
    with pytest.raises(IngestError) as exc:
        parse_mdf(body, limits=SMALL)
    assert exc.value.status == 413 and "SYSID_MAX_DECOMPRESSED_BYTES" in exc.value.detail
    with pytest.raises(IngestError, match="SYSID_MAX_SAMPLES"):
        parse_mdf(body, limits=Limits(max_samples=10_000))


def test_mdf_within_the_limits_reads_every_value():
    raw = parse_mdf(_mdf(1000), limits=SMALL)
    np.testing.assert_array_equal(raw.channels["y"], np.ones(1000))
    np.testing.assert_array_equal(raw.time, np.arange(1000) * 1e-3)
