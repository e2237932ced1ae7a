"""Ingest through the live stack: sizes declared by MAT/TDMS/MDF headers checked before the data is
loaded (413, the API's memory checked), lz4-compressed MCAP chunks and ``time_source=publish_time``, and
a large table parsed while it arrives (values compared)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import httpx
import numpy as np
import pytest

from api_tests.helpers import assert_problem, still_healthy

N = 400


def _rss_mib(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise AssertionError(field)


def _post(api: httpx.Client, body: bytes, ctype: str, **params: object) -> httpx.Response:
    return api.post("/v1/records", content=body, headers={"content-type": ctype}, params=params)


def _channels(api: httpx.Client, summary: dict) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in api.get(summary["links"]["data"]).json()["channels"].items()}


def test_mat_v5_bomb_inside_a_struct_is_413_before_it_is_unpacked(api, stack, good_record):
    import scipy.io

    # 300 MiB of zeros in a field of a 1 x 1 struct: whosmat sees a 1 x 1 variable, loadmat would unpack
    big = np.zeros(300 * 1024 * 1024 // 8)
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"u": np.arange(10.0), "s": {"big": big}}, do_compression=True)
    del big
    body = buf.getvalue()
    assert len(body) < 2 * 1024 * 1024
    pid = stack.api.pid
    Path(f"/proc/{pid}/clear_refs").write_text("5")
    before = _rss_mib(pid, "VmRSS")
    r = _post(api, body, "application/x-matlab-data", dt=0.1)
    assert_problem(r, 413, "SYSID_MAX_DECOMPRESSED_BYTES")
    assert _rss_mib(pid, "VmHWM") - before < 64
    still_healthy(api, good_record["id"])


def test_mdf_groups_declaring_too_many_samples_are_413(api):
    from asammdf import MDF, Signal

    t = np.arange(N) * 1e-3
    mdf = MDF(version="4.10")
    mdf.append([Signal(np.sin(t), t, name="u")])
    buf = io.BytesIO()
    mdf.save(buf, compression=2)
    body = bytearray(buf.getvalue())
    # the channel group block (##CG) records its cycle count after its header and 6 links
    cg = body.index(b"##CG")
    cycles_at = cg + 24 + 6 * 8 + 8
    assert int.from_bytes(body[cycles_at : cycles_at + 8], "little") == N
    body[cycles_at : cycles_at + 8] = (10**12).to_bytes(8, "little")
    r = _post(api, bytes(body), "application/x-mdf")
    assert_problem(r, 413, "SYSID_MAX_SAMPLES")
    ok = _post(api, buf.getvalue(), "application/x-mdf")
    assert ok.status_code == 201, ok.text
    np.testing.assert_array_equal(_channels(api, ok.json())["u"], np.sin(t))


def _mcap_json(compression: str, jitter_publish: bool) -> tuple[bytes, np.ndarray, np.ndarray]:
    from mcap.writer import CompressionType, Writer

    rng = np.random.default_rng(3)
    u = rng.standard_normal(N)
    publish = 1_700_000_000_000_000_000 + np.arange(N, dtype=np.int64) * 5_000_000  # 5 ms
    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType[compression.upper()], chunk_size=4096)
    w.start()
    cid = w.register_channel(topic="/rig", message_encoding="json", schema_id=0)
    for i in range(N):
        # log_time: arrival with jitter of up to 2 ms (not uniform), publish_time: the sender's clock
        log = int(publish[i]) + (int(rng.integers(0, 2_000_000)) if jitter_publish else 0)
        w.add_message(cid, log_time=log, publish_time=int(publish[i]), data=json.dumps({"u": u[i]}).encode())
    w.finish()
    return buf.getvalue(), u, publish


@pytest.mark.parametrize("compression", ["lz4", "zstd"])
def test_mcap_chunks_lz4_and_zstd_values_match_the_writer(api, compression):
    from mcap.reader import make_reader

    body, u, publish = _mcap_json(compression, jitter_publish=False)
    chunks = [r for r in make_reader(io.BytesIO(body)).get_summary().chunk_indexes]
    assert len(chunks) > 1 and {c.compression for c in chunks} == {compression}
    r = _post(api, body, "application/x-mcap")
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["n_samples"] == N and s["dt"] == pytest.approx(0.005, rel=1e-12)
    assert s["t0"] == pytest.approx(publish[0] * 1e-9, abs=1e-6)
    np.testing.assert_array_equal(_channels(api, s)["/rig/u"], u)


def test_mcap_time_source_publish_time(api):
    body, u, publish = _mcap_json("lz4", jitter_publish=True)
    r = _post(api, body, "application/x-mcap")  # log_time is jittered: refused with the advice
    assert_problem(r, 422, "resample=linear")
    r = _post(api, body, "application/x-mcap", time_source="publish_time")
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["n_samples"] == N and s["dt"] == pytest.approx(0.005, rel=1e-12) and not s["resampled"]
    assert s["t0"] == pytest.approx(publish[0] * 1e-9, abs=1e-6)
    np.testing.assert_array_equal(_channels(api, s)["/rig/u"], u)


@pytest.mark.parametrize("declared", [False, True])
def test_a_large_table_streamed_in_small_pieces_keeps_every_value(api, declared):
    """Without a Content-Length (the array and the record's file grow past their first estimate) and
    with one (the rows are written to the record's file as they are parsed, ``ColumnFile``)."""
    rng = np.random.default_rng(11)
    n = 120_000  # about 5 MB, under the stack's 8 MiB SYSID_MAX_UPLOAD_BYTES
    cols = {"time": np.arange(n) * 1e-3, "u": rng.standard_normal(n), "y": rng.standard_normal(n) * 1e-7}
    rows = zip(*(v.tolist() for v in cols.values()), strict=True)
    text = "time,u,y\n" + "".join(f"{t!r},{a!r},{b!r}\n" for t, a, b in rows)
    body = text.encode()

    def pieces():  # a client that sends small, odd-sized pieces (chunked transfer, no Content-Length)
        for i in range(0, len(body), 10_007):
            yield body[i : i + 10_007]

    r = api.post("/v1/records", content=body if declared else pieces(), headers={"content-type": "text/csv"})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["n_samples"] == n and s["dt"] == 0.001
    got = _channels(api, s)
    np.testing.assert_array_equal(got["u"], cols["u"])
    np.testing.assert_array_equal(got["y"], cols["y"])
    csv = api.get(s["links"]["data"], params={"format": "csv"}).text.splitlines()
    assert csv[1].split(",")[0] == "0.0" and csv[-1].split(",")[0] == repr(float(cols["time"][-1]))
