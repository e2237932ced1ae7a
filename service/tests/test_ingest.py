"""Parsers and the shared record checks, without HTTP."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from service.ingest import IngestError, Limits, RawRecord, finalize
from service.ingest.csv_format import parse_csv
from service.ingest.json_format import parse_json
from service.ingest.mcap_format import parse_mcap


def test_csv_roundtrip_with_time_column_semicolons_and_crlf():
    body = b"t;u;y\r\n0.0;1.5;2\r\n0.5;2.5;3\r\n1.0;3.5;4\r\n"
    rec = finalize(parse_csv(body))
    assert rec.dt == 0.5 and rec.t0 == 0.0 and list(rec.channels) == ["u", "y"]
    np.testing.assert_array_equal(rec.channels["u"], [1.5, 2.5, 3.5])


def test_csv_errors_name_line_and_column():
    with pytest.raises(IngestError, match=r"line 3, column 'y': 'x1' is not a number"):
        parse_csv(b"time,u,y\n0,1,2\n1,2,x1\n")
    with pytest.raises(IngestError, match=r"time column \('time'\) and \?dt= was given"):
        parse_csv(b"time,u\n0,1\n1,2\n", dt=0.1)


def test_json_strictness():
    with pytest.raises(IngestError, match="duplicate key 'u'"):
        parse_json(b'{"dt": 1, "channels": {"u": [1, 2], "u": [1, 2]}}')
    with pytest.raises(IngestError, match="sample 1 is true"):
        parse_json(b'{"dt": 1, "channels": {"u": [1, true]}}')
    with pytest.raises(IngestError, match="not both"):
        parse_json(b'{"dt": 1, "time": [0, 1], "channels": {"u": [1, 2]}}')
    rec = finalize(parse_json(b'{"time": [0, 0.1, 0.2, 0.3], "channels": {"u": [1, 2, 3, 4]}}'))
    assert abs(rec.dt - 0.1) < 1e-15


def test_uniformity_tolerance_and_linear_resampling():
    t = np.arange(100) * 0.01
    t_jit = t + np.where(np.arange(100) % 2, 0.00002, 0.0)  # 0.2 % jitter: within the 1 % tolerance
    assert finalize(RawRecord({"u": np.sin(t)}, time=t_jit)).n_samples == 100
    t_gap = t.copy()
    t_gap[60:] += 0.05
    with pytest.raises(IngestError, match=r"worst gap is 0.06.* between samples 59 and 60"):
        finalize(RawRecord({"u": np.sin(t_gap)}, time=t_gap))
    rec = finalize(RawRecord({"u": 2 * t_gap}, time=t_gap), resample="linear")
    assert rec.resampled and rec.n_samples == 105
    np.testing.assert_allclose(rec.channels["u"], 2 * (0.01 * np.arange(105)), atol=1e-12)  # linear is exact


def test_limits():
    with pytest.raises(IngestError) as exc:
        finalize(RawRecord({"u": np.zeros(11)}, dt=1.0), limits=Limits(max_samples=10))
    assert exc.value.status == 413


def _mcap_bytes(encoding: str = MessageEncoding.JSON) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    sid = w.register_schema(name="s", encoding=SchemaEncoding.JSONSchema, data=b"{}")
    cid = w.register_channel(topic="/imu", message_encoding=encoding, schema_id=sid)
    for i in range(50):
        msg = {"acc": {"x": float(i), "z": -1.0}, "temp": 20 + i % 3, "ok": True, "name": "a"}
        w.add_message(cid, log_time=1000 + i * 1_000_000, publish_time=0, data=json.dumps(msg).encode())
    w.finish()
    return buf.getvalue()


def test_mcap_nested_numeric_fields_become_channels():
    rec = finalize(parse_mcap(_mcap_bytes()))
    assert sorted(rec.channels) == ["/imu/acc/x", "/imu/acc/z", "/imu/temp"]
    assert abs(rec.dt - 1e-3) < 1e-15 and rec.n_samples == 50
    np.testing.assert_array_equal(rec.channels["/imu/acc/x"], np.arange(50.0))


def test_mcap_refuses_other_encodings_and_truncation():
    with pytest.raises(IngestError, match="message encoding 'cdr'"):
        parse_mcap(_mcap_bytes("cdr"))
    with pytest.raises(IngestError, match="could not be read"):
        parse_mcap(_mcap_bytes()[:200])


def test_mcap_field_missing_in_a_later_message_names_the_channel():
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    cid = w.register_channel(topic="/rig", message_encoding=MessageEncoding.JSON, schema_id=0)
    for i in range(5):
        msg = {"u": 1.0 * i} if i != 3 else {"v": 2.0}
        w.add_message(cid, log_time=i * 1000, publish_time=0, data=json.dumps(msg).encode())
    w.finish()
    with pytest.raises(IngestError, match="channel '/rig/u': message 3 of topic '/rig' has it missing"):
        parse_mcap(buf.getvalue())


def test_headerless_whitespace_table_with_comments_tabs_and_names():
    body = b"% rig 2\n# columns: time u y\n  0.0\t 1.5  2\n  0.5\t 2.5  3\n\n  1.0\t 3.5  4\n"
    raw = parse_csv(body)
    assert list(raw.channels) == ["c0", "c1", "c2"] and raw.time is None
    rec = finalize(parse_csv(body, names="time,u,y"))
    assert rec.dt == 0.5 and list(rec.channels) == ["u", "y"]
    np.testing.assert_array_equal(rec.channels["y"], [2, 3, 4])
    rec = finalize(parse_csv(body, names="time,u,y", columns="y"))
    assert list(rec.channels) == ["y"]
    tabbed = finalize(parse_csv(b"u\ty\n1\t2\n3\t4\n", dt=0.1))
    np.testing.assert_array_equal(tabbed.channels["y"], [2, 4])
    with pytest.raises(IngestError, match=r"\?names= gives 2 names but the table has 3 columns"):
        parse_csv(body, names="a,b")


def test_benchmark_layout_trailing_comma_and_first_row_metadata():
    body = b'"u","y","Fs","Ovld",\n1,2,400,0,\n3,4,,,\n5,6,,,\n'
    raw = parse_csv(body)
    assert list(raw.channels) == ["u", "y"] and raw.metadata == {"Fs": 400.0, "Ovld": 0.0}
    assert raw.dt == 1 / 400
    with pytest.raises(IngestError, match=r"line 3, column 'v': the cell is empty.*\?columns="):
        parse_csv(b"u,v\n1,2\n3,\n5,6\n", dt=1.0)
    assert list(parse_csv(b"u,v\n1,2\n3,\n5,6\n", dt=1.0, columns="u").channels) == ["u"]


def test_decimal_comma_with_semicolons():
    rec = finalize(parse_csv("t;débit\n0,0;1,5\n0,25;-2,5e-1\n".encode("cp1252"), encoding="cp1252"))
    assert rec.dt == 0.25
    np.testing.assert_array_equal(rec.channels["débit"], [1.5, -0.25])


@pytest.mark.parametrize("charset", ["rot13", "base64", "zlib_codec", "uu"])
def test_charsets_must_be_text_encodings(charset):
    with pytest.raises(IngestError, match="not a text encoding") as exc:
        parse_csv(b"time,u\n0,1\n1,2\n", encoding=charset)
    assert exc.value.status == 415


def test_json_fast_path_and_its_strict_fallbacks():
    body = b'{"dt": 0.5, "channels": {"u": [1, 2.5], "y": [3, 4]}, "metadata": {"k": [{"a": 1}]}}'
    rec = finalize(parse_json(body))
    assert rec.metadata == {"k": [{"a": 1}]}
    with pytest.raises(IngestError, match="duplicate key 'k'"):  # orjson keeps the last: the key count tells
        parse_json(b'{"dt": 1, "channels": {"u": [1, 2]}, "metadata": {"k": 1, "k": 2}}')
    with pytest.raises(IngestError, match="non-finite"):  # NaN: not JSON for orjson, reported by finalize
        finalize(parse_json(b'{"dt": 1, "channels": {"u": [1, NaN]}}'))
    body = b'{"dt": 1, "channels": {"u": [1, 2]}, "name": "a \\"k\\": b"}'  # a key-like string: still fine
    assert parse_json(body).name == 'a "k": b'


def test_metadata_nesting_and_size_are_bounded():
    deep: dict = {}
    node = deep
    for _ in range(20):
        node["a"] = node = {}
    with pytest.raises(IngestError, match="nested 21 levels deep.*SYSID_MAX_METADATA_DEPTH"):
        finalize(RawRecord({"u": np.ones(3)}, dt=1.0, metadata=deep))
    with pytest.raises(IngestError, match="SYSID_MAX_METADATA_BYTES"):
        finalize(RawRecord({"u": np.ones(3)}, dt=1.0, metadata={"x": "y" * 70_000}))


def _two_rate_mcap(duplicate: bool = False) -> bytes:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    fast = w.register_channel(topic="/fast", message_encoding=MessageEncoding.JSON, schema_id=0)
    slow = w.register_channel(topic="/slow", message_encoding=MessageEncoding.JSON, schema_id=0)
    for i in range(100):  # 1 ms steps: u = 2 t
        w.add_message(fast, log_time=i * 1_000_000, publish_time=0, data=json.dumps({"u": 2e-3 * i}).encode())
    for i in range(26):  # 4 ms steps: w = 1 - t (and a second message at the same time: w + 1)
        t = i * 4_000_000
        w.add_message(slow, log_time=t, publish_time=0, data=json.dumps({"w": 1 - 4e-3 * i}).encode())
        if duplicate:
            w.add_message(slow, log_time=t, publish_time=0, data=json.dumps({"w": 2 - 4e-3 * i}).encode())
    w.finish()
    return buf.getvalue()


def test_mcap_topics_at_different_rates_on_one_grid():
    with pytest.raises(IngestError, match="different log_times; resend with \\?resample=linear"):
        parse_mcap(_two_rate_mcap())
    rec = finalize(parse_mcap(_two_rate_mcap(), resample="linear"), resample="linear")
    assert rec.resampled and rec.dt == 1e-3 and rec.n_samples == 100  # the fast topic's step, the shared span
    t = 1e-3 * np.arange(100)
    np.testing.assert_allclose(rec.channels["/fast/u"], 2 * t, atol=1e-12)
    np.testing.assert_allclose(rec.channels["/slow/w"], 1 - t, atol=1e-12)  # linear: exact
    with pytest.raises(IngestError, match="repeats an earlier one.*resample=linear"):
        parse_mcap(_two_rate_mcap(duplicate=True), topics="/slow")
    rec = finalize(parse_mcap(_two_rate_mcap(duplicate=True), resample="linear", dt=2e-3), resample="linear")
    assert rec.dt == 2e-3
    np.testing.assert_allclose(rec.channels["/slow/w"], 1.5 - 2e-3 * np.arange(rec.n_samples), atol=1e-12)
    only = finalize(parse_mcap(_two_rate_mcap(), topics="/slow", fields="w"))
    assert list(only.channels) == ["/slow/w"] and only.dt == 4e-3


def test_csv_header_cells_that_look_like_formulas_are_escaped():
    from service.csv_export import csv_header

    assert csv_header(["time", "=1+2", "+x", "-3.5", "@sum", "u-1"]) == "time,'=1+2,'+x,-3.5,'@sum,u-1\n"


def test_mcap_messages_decoded_in_batches_keep_order_and_message_numbers():
    from mcap.writer import CompressionType

    n = 45_000  # three batches of the decoder
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.NONE)  # uncompressed, so one message can be edited below
    w.start()
    cid = w.register_channel(topic="/rig", message_encoding=MessageEncoding.JSON, schema_id=0)
    for i in range(n):
        w.add_message(cid, log_time=i * 1000, publish_time=0, data=b'{"u": %d, "s": {"t": %d}}' % (i, i))
    w.finish()
    rec = finalize(parse_mcap(buf.getvalue()))
    np.testing.assert_array_equal(rec.channels["/rig/u"], np.arange(n))
    rec = finalize(parse_mcap(buf.getvalue(), time_source="s/t"))  # a field in seconds
    assert rec.dt == 1.0 and list(rec.channels) == ["/rig/u"]
    bad = buf.getvalue().replace(b'{"u": 30001,', b'{"v": 30001,')
    with pytest.raises(IngestError, match="message 30001 of topic '/rig' has it missing"):
        parse_mcap(bad)
