"""Tables parsed as they arrive: the pyarrow fast path against the general (pandas) path, and the feed."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from service.ingest import IngestError, RawRecord
from service.ingest import csv_format as cf
from service.ingest.formats import BY_NAME, IngestOptions, UnknownFormatError, parse_record, parse_stream
from service.ingest.stream import BodyAbortedError, BodyFeed

rng = np.random.default_rng(7)
LONG = "time,u,y\n" + "".join(f"{k * 0.01!r},{rng.standard_normal()!r},{k}\n" for k in range(20000))


def _with_blank_lines_and_a_gap(table: str, end: str) -> str:
    """``table`` with an empty line after every 97th line and an empty cell (u) in data row 15000."""
    lines = table.split(end)
    lines[15001] = lines[15001].replace(",", ",,", 1).split(",,")[0] + ",," + lines[15001].rsplit(",", 1)[1]
    return end.join(line + (end if k % 97 == 96 else "") for k, line in enumerate(lines))


# every table dialect the api_tests upload, and the cases the fast reader must hand to the general path
BODIES = {
    "header": "time,u,y\n0,1.5,2\n0.5,2.5,3\n1,3.5,4\n",
    "crlf_semicolon": "t;u;y\r\n0.0;1.5;2\r\n0.5;2.5;3\r\n1.0;3.5;4\r\n",
    "cr_only": "t,u\r0,1\r1,2\r2,3",
    "bom_tab": "\ufefftime\tu\n0\t1\n1\t2\n2\t3\n",
    "decimal_comma": "u;y\n1,5;2\n3;4,25e1\n-0,5;,5\n",
    "decimal_comma_with_a_dot": "u;y\n1,5;2\n3;4.25\n",
    "headerless": "1,2,3\n4,5,6\n7,8,9\n",
    "trailing_separator": "u,y,\n1,2,\n3,4,\n5,6,\n",
    "first_row_metadata": "u,y,fs,\n1,2,100,\n3,4,,\n5,6,,\n",
    "quoted": 'time,"u"\n"0","1.5"\n"1"," 2.5"\n"2",3\n',
    "comment_lines_first": "# rig 3\n% more\ntime,u\n0,1\n1,2\n2,3\n",
    "comment_line_later": "time,u\n0,1\n# pause\n1,2\n2,3\n",
    "comment_after_value": "time,u\n0,1 # first\n1,2\n2,3\n",
    "whitespace": "  1.0  2.0\n  3.0  4.0\n  5.0  6.0\n",
    "blank_lines": "time,u\n\n0,1\n\n1,2\n2,3\n\n",
    "nan_literal": "time,u\n0,1\n1,NaN\n2,3\n",
    "inf": "time,u\n0,1\n1,inf\n2,3\n",
    "empty_cell": "time,u,y\n0,1,2\n1,,3\n2,3,4\n",
    "short_row": "time,u,y\n0,1,2\n1,2\n2,3,4\n",
    "long_row": "time,u,y\n0,1,2\n1,2,3,4\n2,3,4\n",
    "not_a_number": "time,u,y\n0,1,2\n1,2,x1\n",
    "underscore": "time,u\n0,1_000\n1,2\n",
    "spaces_only_cell": "time,u\n0,1\n1,   \n2,3\n",
    "header_only": "time,u\n",
    "one_column": "u\n1\n\n2\n3\n",
    "long": LONG,
    "long_comment_late": LONG + "# end of run\n",
    "long_bad_late": LONG + "201,x,3\n",
    "long_crlf_gap_late": LONG.replace("\n", "\r\n") + "\r\n201,,3\r\n",
    "long_comment_mid": LONG.replace("\n100.0,", "\n# pause\n100.0,"),
    "long_blank_lines_gap": _with_blank_lines_and_a_gap(LONG, "\n"),
    "long_cr_blank_lines_gap": _with_blank_lines_and_a_gap(LONG.replace("\n", "\r"), "\r"),
    "long_crlf_blank_lines_gap": _with_blank_lines_and_a_gap(LONG.replace("\n", "\r\n"), "\r\n"),
}


def _outcome(fn):
    try:
        raw = fn()
    except IngestError as exc:
        return ("error", exc.status, exc.detail, exc.errors)
    assert isinstance(raw, RawRecord)
    return (
        "ok",
        {k: v.tolist() for k, v in raw.channels.items()},
        None if raw.time is None else raw.time.tolist(),
        raw.dt,
        raw.metadata,
        raw.time_source,
        raw.first_data_line,
    )


def _streamed_outcome(body: bytes, piece: int = 1000) -> tuple:
    """``_outcome`` of ``parse_csv_stream`` on ``body`` put in pieces of ``piece`` bytes."""

    async def run():
        feed = BodyFeed(len(body), max_buffered=64 * 1024)
        parse = lambda: _outcome(lambda: cf.parse_csv_stream(feed))  # noqa: E731
        work = asyncio.get_running_loop().run_in_executor(None, parse)
        for i in range(0, len(body), piece):
            await feed.put(body[i : i + piece])
        feed.finish()
        return await work

    return asyncio.run(run())


def _general(monkeypatch, body: bytes, **kw):
    with monkeypatch.context() as m:
        m.setattr(cf, "_arrow_numbers", lambda *a: None)
        return _outcome(lambda: cf.parse_csv(body, **kw))


@pytest.mark.parametrize("case", sorted(BODIES))
@pytest.mark.parametrize("piece", [None, 97, 1000])
def test_fast_path_gives_what_the_general_path_gives(monkeypatch, case, piece):
    """Whole, and cut into pieces of about ``piece`` bytes (ends of lines, CRLF and CR split between
    pieces, pieces parsed on two threads)."""
    body = BODIES[case].encode()
    want = _general(monkeypatch, body)
    if piece is not None:
        monkeypatch.setattr(cf, "_CHUNK_BYTES", piece)
    assert _outcome(lambda: cf.parse_csv(body)) == want


@pytest.mark.parametrize("case", sorted(BODIES))
def test_a_streamed_table_cut_into_small_pieces_gives_what_the_general_path_gives(monkeypatch, case):
    """The fast path stops at the first piece it cannot read (a comment line, a bad cell, a NaN) and the
    general path reads only the rest of the body: the same numbers and the same lines named."""
    body = BODIES[case].encode()
    want = _general(monkeypatch, body)
    monkeypatch.setattr(cf, "_CHUNK_BYTES", 997)
    assert _streamed_outcome(body) == want


class _Rows:
    """A sink that keeps what the fast path appends."""

    def __init__(self, n_columns: int, capacity: int) -> None:
        self.shape = (n_columns, capacity)
        self.pieces: list[list[np.ndarray]] = []

    def append(self, columns: list[np.ndarray]) -> None:
        self.pieces.append([c.copy() for c in columns])


@pytest.mark.parametrize(
    "case", ["header", "crlf_semicolon", "trailing_separator", "long", "long_comment_late"]
)
def test_a_streamed_table_appends_its_rows_to_the_sink_and_names_its_columns(monkeypatch, case):
    monkeypatch.setattr(cf, "_CHUNK_BYTES", 4096)
    sinks: list[_Rows] = []

    def sink(n_columns: int, capacity: int) -> _Rows:
        sinks.append(_Rows(n_columns, capacity))
        return sinks[-1]

    body = BODIES[case].encode()

    async def run():
        feed = BodyFeed(len(body))
        loop = asyncio.get_running_loop()
        work = loop.run_in_executor(None, lambda: cf.parse_csv_stream(feed, sink))
        for i in range(0, len(body), 1000):
            await feed.put(body[i : i + 1000])
        feed.finish()
        return await work

    if case == "long_comment_late":  # the general path reads it: the sink's rows are not the record's
        assert asyncio.run(run()).table_columns is None
        return
    raw = asyncio.run(run())
    table = np.concatenate([np.vstack(p) for p in sinks[0].pieces if len(p[0])], axis=1)
    stored = [*raw.channels.values(), *([] if raw.time is None else [raw.time])]
    assert raw.table_columns is not None and len(raw.table_columns) == len(stored)
    for j, array in zip(raw.table_columns, stored, strict=True):
        np.testing.assert_array_equal(table[j], array)


def test_the_fast_path_is_taken_for_plain_tables_and_not_for_the_others(monkeypatch):
    calls = []
    real = cf._read_numbers
    monkeypatch.setattr(cf, "_read_numbers", lambda *a: calls.append(1) or real(*a))
    for case in ("header", "crlf_semicolon", "decimal_comma", "trailing_separator", "long", "quoted"):
        cf.parse_csv(BODIES[case].encode())
    assert calls == []
    for case in ("whitespace", "comment_line_later", "long_comment_late"):
        cf.parse_csv(BODIES[case].encode())
    with pytest.raises(IngestError, match="could not be parsed as numbers"):
        cf.parse_csv(BODIES["nan_literal"].encode())
    assert len(calls) == 4


def test_the_row_estimate_grows_when_the_head_has_long_lines():
    cells = [f"{k}.{'0' * 40}{k % 7}" for k in range(2000)] + [str(k) for k in range(2000, 60000)]
    raw = cf.parse_csv("".join(f"{c},{k}\n" for k, c in enumerate(cells)).encode(), dt=1.0)
    np.testing.assert_array_equal(raw.channels["c0"], [float(c) for c in cells])
    np.testing.assert_array_equal(raw.channels["c1"], np.arange(60000.0))


def _stream(body: bytes, chunk: int, ctype: str = "text/csv", declared: bool = True, **options):
    """parse_stream on ``body`` put in chunks of ``chunk`` bytes by an event loop."""

    async def run():
        feed = BodyFeed(len(body) if declared else None, max_buffered=64 * 1024)
        loop = asyncio.get_running_loop()
        work = loop.run_in_executor(None, parse_stream, ctype, feed, IngestOptions(**options), None, None)
        for i in range(0, len(body), chunk):
            await feed.put(body[i : i + chunk])
        feed.finish()
        return await work

    return asyncio.run(run())


@pytest.mark.parametrize("case", ["header", "decimal_comma", "whitespace", "long", "long_comment_late"])
@pytest.mark.parametrize("chunk", [1, 4093, 1 << 20])
def test_streamed_tables_equal_the_in_memory_parse(case, chunk):
    body = BODIES[case].encode()
    if chunk == 1 and len(body) > 5000:
        chunk = 7
    options = {"dt": 0.1} if case in ("whitespace", "decimal_comma") else {}
    got = _stream(body, chunk, declared=chunk != 7, **options)
    want = parse_record(BY_NAME["csv"], body, IngestOptions(**options))
    assert list(got.channels) == list(want.channels)
    for k in want.channels:
        np.testing.assert_array_equal(got.channels[k], want.channels[k])
    assert (got.dt, got.t0) == (want.dt, want.t0)


def test_streamed_errors_name_the_line_as_in_memory():
    body = BODIES["long_bad_late"].encode()
    with pytest.raises(IngestError) as streamed:
        _stream(body, 65536)
    with pytest.raises(IngestError) as whole:
        parse_record(BY_NAME["csv"], body, IngestOptions())
    assert streamed.value.detail == whole.value.detail
    assert "line 20002, column 'u'" in streamed.value.detail


def test_streamed_other_formats_and_unknown_ones():
    body = b'{"dt": 0.5, "channels": {"u": [1, 2, 3]}}'
    rec = _stream(body, 5, ctype="application/octet-stream")
    assert rec.source_format == "json" and rec.channels["u"].tolist() == [1, 2, 3]
    with pytest.raises(UnknownFormatError):
        _stream(b"\x00\x01binary", 3, ctype="application/octet-stream")


def test_an_aborted_feed_stops_the_reader_and_a_full_one_waits():
    feed = BodyFeed(None, max_buffered=10)
    seen: list[object] = []

    def reader():
        try:
            seen.append(feed.read_all())
        except BodyAbortedError as exc:
            seen.append(exc)

    async def run():
        thread = threading.Thread(target=reader)
        thread.start()
        waited = asyncio.ensure_future(feed.put(b"x" * 100))  # over max_buffered: waits for the reader
        await asyncio.wait_for(waited, 5)  # the reader takes it, which wakes the producer
        feed.abort()
        await asyncio.get_running_loop().run_in_executor(None, thread.join, 5)
        assert not thread.is_alive()

    asyncio.run(run())
    assert len(seen) == 1 and isinstance(seen[0], BodyAbortedError)


def test_a_reader_that_stopped_drops_later_chunks_without_blocking():
    feed = BodyFeed(None, max_buffered=10)
    feed.reader_done()

    async def run():
        for _ in range(100):
            await asyncio.wait_for(feed.put(b"y" * 1000), 1)

    asyncio.run(run())


# ---------------------------------------------------------------- JSON: large flat arrays in pieces

_U = ",".join(repr(x) for x in rng.standard_normal(30_000).tolist())
_T = ",".join(repr(k * 0.5) for k in range(30_000))
_I = ",".join(str(k * 3) for k in range(30_000))
def _fill(template: str, *arrays: str) -> str:
    """``template`` with each ``%s`` replaced by the next of ``arrays``."""
    for a in arrays:
        template = template.replace("%s", a, 1)
    return template


JSON_BODIES = {
    "dt": _fill('{"dt": 0.5, "channels": {"u": [%s], "y": [%s]}}', _U, _I),
    "time": _fill('{"name": "r", "time": [%s], "channels": {"u": [%s]}, "metadata": {"a": [1, 2]}}', _T, _U),
    "nan": _fill('{"dt": 0.5, "channels": {"u": [%s, NaN]}}', _U),
    "null": _fill('{"dt": 0.5, "channels": {"u": [%s, null]}}', _U),
    "bool": _fill('{"dt": 0.5, "channels": {"u": [%s, true]}}', _U),
    "empty_element": _fill('{"dt": 0.5, "channels": {"u": [%s,, 1]}}', _U),
    "trailing_comma": _fill('{"dt": 0.5, "channels": {"u": [%s,]}}', _U),
    "duplicate": _fill('{"dt": 0.5, "channels": {"u": [%s], "u": [%s]}}', _U, _U),
    "syntax_after": _fill('{"dt": 0.5, "channels": {"u": [%s]}, "name": }', _U),
    "in_a_string": _fill('{"dt": 0.5, "name": "[%s]", "channels": {"u": [1, 2]}}', _I),
    "in_metadata": _fill('{"dt": 0.5, "channels": {"u": [1, 2]}, "metadata": {"m": [%s]}}', _I),
    "dt_array": _fill('{"dt": [%s], "channels": {"u": [1, 2]}}', _I),
    "nested": _fill('{"dt": 0.5, "channels": {"u": [[%s]]}}', _U),
    "sentinel_text": _fill('{"dt": 0.5, "t0": -7.00000000e-301, "channels": {"u": [%s]}}', _U),
    "huge_int": _fill('{"dt": 0.5, "channels": {"u": [%s, 123456789012345678901234567890]}}', _U),
    "overflow": _fill('{"dt": 0.5, "channels": {"u": [%s, 1e400]}}', _U),
}


def _json_outcome(body: bytes, large: bool, monkeypatch):
    from service.ingest import json_format as jf

    with monkeypatch.context() as m:
        if large:
            m.setattr(jf, "_LARGE", 0)
            m.setattr(jf, "_PIECE", 4096)  # many pieces
        else:
            m.setattr(jf, "_load_large", lambda body: None)
        try:
            raw = jf.parse_json(body)
        except IngestError as exc:
            return ("error", exc.status, exc.detail, exc.errors)
    return (
        "ok",
        {k: v.tolist() for k, v in raw.channels.items()},
        None if raw.time is None else raw.time.tolist(),
        raw.dt,
        raw.t0,
        raw.name,
        raw.metadata,
    )


@pytest.mark.parametrize("case", sorted(JSON_BODIES))
def test_large_json_in_pieces_gives_what_the_whole_parse_gives(monkeypatch, case):
    body = JSON_BODIES[case].encode()
    assert repr(_json_outcome(body, True, monkeypatch)) == repr(_json_outcome(body, False, monkeypatch))


def test_large_json_pieces_are_used_for_flat_arrays(monkeypatch):
    from service.ingest import json_format as jf

    monkeypatch.setattr(jf, "_LARGE", 0)
    seen = []
    real = jf._flat_numbers
    monkeypatch.setattr(jf, "_flat_numbers", lambda *a: seen.append(a[1:]) or real(*a))
    raw = jf.parse_json(JSON_BODIES["time"].encode())
    assert len(seen) == 2 and raw.time[-1] == 0.5 * 29_999
    assert raw.channels["u"].tolist() == [float(x) for x in _U.split(",")]


@pytest.mark.parametrize("case", ["dt", "time", "nan", "duplicate", "in_a_string"])
def test_streamed_json_equals_the_in_memory_parse(monkeypatch, case):
    from service.ingest import json_format as jf

    monkeypatch.setattr(jf, "_LARGE", 1024)
    body = JSON_BODIES[case].encode()

    def outcome(fn):
        try:
            rec = fn()
        except IngestError as exc:
            return ("error", exc.detail)
        return ("ok", {k: v.tolist() for k, v in rec.channels.items()}, rec.dt, rec.t0, rec.name)

    streamed = outcome(lambda: _stream(body, 65536, ctype="application/json", name="given"))
    whole = outcome(lambda: parse_record(BY_NAME["json"], body, IngestOptions(name="given")))
    assert repr(streamed) == repr(whole)
