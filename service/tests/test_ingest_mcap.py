"""MCAP chunks decoded as they are read: values, order and memory, without HTTP."""

from __future__ import annotations

import io
import tracemalloc

import numpy as np
import pytest
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer

from service.ingest import IngestError, finalize
from service.ingest.mcap_format import parse_mcap


def _interleaved(n: int, chunk_size: int, compression: CompressionType = CompressionType.ZSTD) -> bytes:
    """Two topics in many small chunks: /a every 1 ms (u = k, v = -k), /b every 2 ms (w = k / 2), with
    /b's messages written a little out of time order."""
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=chunk_size, compression=compression)
    w.start()
    a = w.register_channel(topic="/a", message_encoding=MessageEncoding.JSON, schema_id=0)
    b = w.register_channel(topic="/b", message_encoding=MessageEncoding.JSON, schema_id=0)
    for k in range(n):
        w.add_message(a, log_time=k * 1_000_000, publish_time=7, data=b'{"u": %d, "v": %d}' % (k, -k))
        if k % 2 == 0:
            j = k + 2 if k % 4 == 0 else k - 2  # pairs swapped: 2, 0, 6, 4, ...
            j = min(max(j, 0), n - 2 if n % 2 == 0 else n - 1)
            w.add_message(b, log_time=j * 1_000_000, publish_time=7, data=b'{"w": %r}' % (j / 2))
    w.finish()
    return buf.getvalue()


def test_many_chunks_two_topics_values_and_order_from_bytes_and_from_a_file():
    n = 3000
    body = _interleaved(n, chunk_size=2048)
    assert body.count(b"\x06") > 20  # many chunks (opcode 0x06), so topics span chunk boundaries
    for src in (body, io.BytesIO(body)):
        raw = parse_mcap(src, topics="/a")
        np.testing.assert_array_equal(raw.channels["/a/u"], np.arange(n))
        np.testing.assert_array_equal(raw.channels["/a/v"], -np.arange(n))
        np.testing.assert_allclose(raw.time, 1e-3 * np.arange(n), rtol=0, atol=1e-12)
    raw = parse_mcap(io.BytesIO(body), topics="/b")  # written out of order: sorted by time
    np.testing.assert_array_equal(raw.channels["/b/w"], np.sort(np.unique([
        min(max(k + 2 if k % 4 == 0 else k - 2, 0), n - 2) / 2 for k in range(0, n, 2)
    ])))
    rec = finalize(parse_mcap(io.BytesIO(body), resample="linear"), resample="linear")
    assert rec.dt == pytest.approx(1e-3)
    t = rec.dt * np.arange(rec.n_samples)
    np.testing.assert_allclose(rec.channels["/a/u"], t * 1e3, atol=1e-9)
    np.testing.assert_allclose(rec.channels["/b/w"], t * 1e3 / 2, atol=1e-9)  # w = k/2 at k ms
    raw = parse_mcap(io.BytesIO(body), topics="/a", time_source="publish_time", resample="linear")
    assert len(raw.time) == 1  # every /a message at publish_time 7: averaged into one sample
    assert raw.channels["/a/u"][0] == pytest.approx((n - 1) / 2)


def test_a_bad_message_in_a_later_chunk_keeps_its_number():
    body = _interleaved(3000, chunk_size=2048, compression=CompressionType.NONE)
    bad = body.replace(b'{"u": 2345, "v": -2345}', b'{"x": 2345, "v": -2345}')
    with pytest.raises(IngestError, match="channel '/a/u': message 2345 of topic '/a' has it missing"):
        parse_mcap(bad)
    with pytest.raises(IngestError, match="could not be read"):
        parse_mcap(io.BytesIO(body[: len(body) // 2]))


def test_decompressed_payloads_do_not_outlive_their_chunk():
    """The parse's peak is the columns and times (grown by doubling) plus about one chunk, not the
    messages' payloads (2.1 decoded here; 7.2 when they were kept until the end)."""
    n = 200_000
    buf = io.BytesIO()
    w = Writer(buf, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
    w.start()
    cid = w.register_channel(topic="/rig", message_encoding=MessageEncoding.JSON, schema_id=0)
    payload = 0
    for k in range(n):
        data = b'{"u": %r, "y": %r, "w": %r}' % (k * 0.1, k * 0.2, k * 0.3)
        payload += len(data)
        w.add_message(cid, log_time=k * 1000, publish_time=k * 1000, data=data)
    w.finish()
    decoded = n * 4 * 8  # three float64 columns and the uint64 times
    assert payload > 1.5 * decoded  # payloads held until the end would exceed the bound below
    stream = io.BytesIO(buf.getvalue())
    tracemalloc.start()
    try:
        raw = parse_mcap(stream)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    np.testing.assert_array_equal(raw.channels["/rig/w"], np.arange(n) * 0.3)
    assert peak < 1.75 * decoded + 4 * 2**20, (peak, decoded, payload)  # before: 7.2 decoded
