"""Each record format written by its own library, uploaded through HTTP, every value compared.

Also the ingest bounds through the live stack: a decompression bomb (413, the API's memory checked),
the concurrent-upload limit (503 + Retry-After), metadata depth, charsets, the time column round trip.
"""

from __future__ import annotations

import io
import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from api_tests.helpers import assert_problem, still_healthy

N = 500
DT = 0.002


def _signals(n: int = N, seed: int = 4) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"u": rng.standard_normal(n), "y": rng.standard_normal(n) * 1e3}


def _upload(api: httpx.Client, body: bytes, ctype: str, **params: object) -> dict:
    r = api.post("/v1/records", content=body, headers={"content-type": ctype}, params=params)
    assert r.status_code == 201, r.text
    return r.json()


def _channels(api: httpx.Client, summary: dict) -> dict[str, np.ndarray]:
    return {k: np.asarray(v) for k, v in api.get(summary["links"]["data"]).json()["channels"].items()}


def test_mat_v5_with_a_sample_time_variable_and_a_matrix(api):
    import scipy.io

    sig = _signals()
    m = np.column_stack([sig["u"], -sig["u"], 2 * sig["u"]])
    buf = io.BytesIO()
    scipy.io.savemat(buf, {"u": sig["u"], "y": sig["y"][:, None], "M": m, "Ts": DT, "label": "rig 3"})
    s = _upload(api, buf.getvalue(), "application/octet-stream")
    assert s["source_format"] == "mat" and s["n_samples"] == N and s["dt"] == DT
    assert s["metadata"] == {"Ts": DT, "label": "rig 3"}
    got = _channels(api, s)
    assert sorted(got) == ["M/0", "M/1", "M/2", "u", "y"]
    np.testing.assert_array_equal(got["u"], sig["u"])
    np.testing.assert_array_equal(got["y"], sig["y"])
    for j in range(3):
        np.testing.assert_array_equal(got[f"M/{j}"], m[:, j])


def test_mat_v73_hdf5_with_a_time_vector(api):
    import h5py

    sig = _signals()
    t = 10.0 + DT * np.arange(N)
    buf = io.BytesIO()
    with h5py.File(buf, "w", userblock_size=512) as f:
        for k, v in {"t": t, **sig}.items():  # MATLAB stores an N x 1 column as a 1 x N dataset
            d = f.create_dataset(k, data=v[None, :], compression="gzip")
            d.attrs["MATLAB_class"] = np.bytes_("double")
    body = bytearray(buf.getvalue())
    body[:19] = b"MATLAB 7.3 MAT-file"
    r = api.post("/v1/records", files={"file": ("run7.mat", bytes(body), "application/octet-stream")})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["name"] == "run7" and s["source_format"] == "mat" and s["t0"] == 10.0
    assert s["dt"] == pytest.approx(DT, rel=1e-12)
    got = _channels(api, s)
    assert sorted(got) == ["u", "y"]
    np.testing.assert_array_equal(got["y"], sig["y"])


def test_tdms_groups_and_waveform_increment(api):
    from nptdms import ChannelObject, TdmsWriter

    sig = _signals()
    buf = io.BytesIO()
    props = {"wf_increment": DT, "wf_start_offset": 1.5}
    with TdmsWriter(buf) as w:
        w.write_segment([ChannelObject("rig", k, v, properties=props) for k, v in sig.items()])
    s = _upload(api, buf.getvalue(), "application/x-tdms")
    assert s["source_format"] == "tdms" and s["dt"] == DT and s["t0"] == 1.5
    got = _channels(api, s)
    assert sorted(got) == ["rig/u", "rig/y"]
    np.testing.assert_array_equal(got["rig/u"], sig["u"])


def _mdf(groups: list[tuple[np.ndarray, dict[str, np.ndarray]]]) -> bytes:
    from asammdf import MDF, Signal

    mdf = MDF(version="4.10")
    for t, cols in groups:
        mdf.append([Signal(v, t, name=k, unit="V") for k, v in cols.items()])
    buf = io.BytesIO()
    mdf.save(buf)
    return buf.getvalue()


def test_mdf4_one_rate_and_two_rates_resampled(api):
    sig = _signals()
    t = DT * np.arange(N)
    s = _upload(api, _mdf([(t, sig)]), "application/x-mdf")
    assert s["source_format"] == "mdf" and s["dt"] == DT and s["n_samples"] == N
    got = _channels(api, s)
    np.testing.assert_array_equal(got["u"], sig["u"])
    np.testing.assert_array_equal(got["y"], sig["y"])
    slow_t = t[::4]
    slow = {"w": np.sin(slow_t * 30)}
    body = _mdf([(t, sig), (slow_t, slow)])
    assert_problem(
        api.post("/v1/records", content=body, headers={"content-type": "application/x-mdf"}),
        422,
        "resample=linear",
    )
    s = _upload(api, body, "application/x-mdf", resample="linear")
    assert s["resampled"] and s["dt"] == DT and s["n_samples"] == len(t[t <= slow_t[-1]])
    got = _channels(api, s)
    grid = DT * np.arange(s["n_samples"])
    np.testing.assert_allclose(got["w"], np.interp(grid, slow_t, slow["w"]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(got["u"], sig["u"][: s["n_samples"]], rtol=0, atol=1e-12)


@pytest.mark.parametrize("kind", ["parquet", "arrow file", "arrow stream"])
def test_parquet_and_arrow(api, kind):
    import pyarrow as pa
    import pyarrow.ipc
    import pyarrow.parquet as pq

    sig = _signals()
    table = pa.table({"time": DT * np.arange(N), **sig, "n": np.arange(N, dtype=np.int32), "tag": ["a"] * N})
    sink = pa.BufferOutputStream()
    if kind == "parquet":
        pq.write_table(table, sink)
    elif kind == "arrow file":
        with pyarrow.ipc.new_file(sink, table.schema) as w:
            w.write_table(table)
    else:
        with pyarrow.ipc.new_stream(sink, table.schema) as w:
            w.write_table(table)
    s = _upload(api, sink.getvalue().to_pybytes(), "application/octet-stream")
    assert s["source_format"] == ("parquet" if kind == "parquet" else "arrow")
    assert s["dt"] == pytest.approx(DT, rel=1e-12) and s["n_samples"] == N
    got = _channels(api, s)
    assert sorted(got) == ["n", "u", "y"]  # the string column is not a channel
    np.testing.assert_array_equal(got["y"], sig["y"])
    np.testing.assert_array_equal(got["n"], np.arange(N))


JOINT_STATE = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""


def test_mcap_ros2_joint_state_named_arrays_and_header_stamp(api):
    from mcap_ros2.writer import Writer

    rng = np.random.default_rng(7)
    pos = rng.standard_normal((N, 2))
    buf = io.BytesIO()
    w = Writer(buf)
    schema = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
    t0 = 1_700_000_000_000_000_000
    for i in range(N):
        stamp = t0 + i * 2_000_000
        msg = {
            "header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}, "frame_id": "base"},
            "name": ["shoulder", "elbow"],
            "position": pos[i].tolist(),
            "velocity": [],
            "effort": [],
        }
        log_time = stamp + int(rng.integers(0, 300_000))  # jittered arrival: the stamp is the better clock
        w.write_message("/joints", schema, msg, log_time=log_time, publish_time=log_time)
    w.finish()
    s = _upload(api, buf.getvalue(), "application/x-mcap", time_source="header/stamp")
    assert s["n_samples"] == N and s["dt"] == pytest.approx(0.002, rel=1e-9) and not s["resampled"]
    assert s["t0"] == pytest.approx(t0 * 1e-9, abs=1e-6)
    got = _channels(api, s)
    assert sorted(got) == ["/joints/position/elbow", "/joints/position/shoulder"]
    np.testing.assert_array_equal(got["/joints/position/shoulder"], pos[:, 0])
    np.testing.assert_array_equal(got["/joints/position/elbow"], pos[:, 1])


def _protobuf_class():  # noqa: ANN202 - a generated message class
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fdp = descriptor_pb2.FileDescriptorProto(name="rig_sample.proto", package="rig", syntax="proto3")
    m = fdp.message_type.add(name="Sample")
    f = descriptor_pb2.FieldDescriptorProto
    m.field.add(name="u", number=1, type=f.TYPE_DOUBLE, label=f.LABEL_OPTIONAL)
    m.field.add(name="count", number=2, type=f.TYPE_INT32, label=f.LABEL_OPTIONAL)
    m.field.add(name="acc", number=3, type=f.TYPE_FLOAT, label=f.LABEL_REPEATED)
    m.field.add(name="note", number=4, type=f.TYPE_STRING, label=f.LABEL_OPTIONAL)
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("rig.Sample"))


def test_mcap_protobuf_scalars_and_repeated_fields(api):
    from mcap_protobuf.writer import Writer

    sample = _protobuf_class()
    rng = np.random.default_rng(8)
    u = rng.standard_normal(N)
    acc = rng.standard_normal((N, 3)).astype(np.float32)
    buf = io.BytesIO()
    with Writer(buf) as w:
        for i in range(N):
            msg = sample(u=u[i], count=i % 3, acc=acc[i].tolist(), note="x")  # count 0: proto3 default
            w.write_message("/rig", msg, log_time=i * 2_000_000, publish_time=i * 2_000_000)
    s = _upload(api, buf.getvalue(), "application/x-mcap", fields="u,count,acc")
    got = _channels(api, s)
    assert sorted(got) == ["/rig/acc/0", "/rig/acc/1", "/rig/acc/2", "/rig/count", "/rig/u"]
    assert s["dt"] == pytest.approx(0.002, rel=1e-12)
    np.testing.assert_array_equal(got["/rig/u"], u)
    np.testing.assert_array_equal(got["/rig/count"], np.arange(N) % 3)
    for j in range(3):
        np.testing.assert_array_equal(got[f"/rig/acc/{j}"], acc[:, j].astype(np.float64))


def _bomb(expanded: int, declared: int | None = None) -> bytes:
    """An MCAP file whose one zstd chunk expands to a message of ``expanded`` bytes (built in 1 MiB steps).

    ``declared``: the chunk's uncompressed size as its header states it (default: the truth).
    """
    import struct

    import zstandard
    from mcap.data_stream import RecordBuilder
    from mcap.opcode import Opcode
    from mcap.records import Channel, Chunk, DataEnd, Footer, Header

    head = struct.pack("<BQHIQQ", Opcode.MESSAGE, 2 + 4 + 8 + 8 + expanded, 1, 0, 0, 0) + b'{"u":0'
    z = zstandard.ZstdCompressor().compressobj()
    parts = [z.compress(head)]
    step = b" " * (1024 * 1024)
    steps, rest = divmod(expanded - 7, len(step))  # the message: {"u":0, spaces, }
    for _ in range(steps):
        parts.append(z.compress(step))
    parts.append(z.compress(b" " * rest + b"}"))
    parts.append(z.flush())
    size = len(head) - 6 + expanded
    b = RecordBuilder()
    Header(profile="", library="bomb").write(b)
    Channel(id=1, topic="/b", message_encoding="json", metadata={}, schema_id=0).write(b)
    Chunk(
        compression="zstd",
        data=b"".join(parts),
        message_end_time=0,
        message_start_time=0,
        uncompressed_crc=0,
        uncompressed_size=size if declared is None else declared,
    ).write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    magic = b"\x89MCAP0\r\n"
    return magic + b.end() + magic


def _rss_mib(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise AssertionError(field)


def test_decompression_bomb_is_refused_before_the_memory_is_spent(api, stack, good_record):
    expanded = 300 * 1024 * 1024  # over the 256 MiB default of SYSID_MAX_DECOMPRESSED_BYTES
    pid = stack.api.pid
    for declared, status, words in ((None, 413, "SYSID_MAX_DECOMPRESSED_BYTES"), (1024, 422, "declared")):
        body = _bomb(expanded, declared)  # the truth in the chunk header, or a lie
        assert len(body) < 100 * 1024
        Path(f"/proc/{pid}/clear_refs").write_text("5")  # reset the peak (VmHWM) to the current RSS
        before = _rss_mib(pid, "VmRSS")
        r = api.post("/v1/records", content=body, headers={"content-type": "application/x-mcap"})
        assert_problem(r, status, words)
        assert _rss_mib(pid, "VmHWM") - before < 64  # nothing near the 300 MiB was expanded
    still_healthy(api, good_record["id"])


def test_concurrent_uploads_beyond_the_limit_get_503_with_retry_after(api, stack, good_record):
    limit = 4  # SYSID_MAX_CONCURRENT_UPLOADS default
    release = threading.Event()

    def slow_body():  # an upload that holds its slot until released
        yield b"time,u\n0,1\n"
        release.wait(30)
        yield b"1,2\n"

    results: list[int] = []

    def upload() -> None:
        with httpx.Client(base_url=str(api.base_url), timeout=60) as c:
            r = c.post("/v1/records", content=slow_body(), headers={"content-type": "text/csv"})
            results.append(r.status_code)

    threads = [threading.Thread(target=upload) for _ in range(limit)]
    for t in threads:
        t.start()
    try:
        time.sleep(2)  # the slow uploads connect and take their slots
        deadline = time.monotonic() + 20
        while True:
            r = api.post("/v1/records", content=b"time,u\n0,1\n1,2\n", headers={"content-type": "text/csv"})
            if r.status_code == 503 or time.monotonic() > deadline:
                break
            time.sleep(0.1)
        assert_problem(r, 503, "SYSID_MAX_CONCURRENT_UPLOADS")
        assert r.headers["retry-after"] == "2"
    finally:
        release.set()
        for t in threads:
            t.join(60)
    assert results == [201] * limit
    still_healthy(api, good_record["id"])


def test_metadata_too_deep_is_422_and_the_listing_keeps_working(api):
    deep: dict = {}
    node = deep
    for _ in range(300):
        node["a"] = {}
        node = node["a"]
    r = api.post("/v1/records", json={"dt": 1, "channels": {"u": [1, 2]}, "metadata": deep})
    assert_problem(r, 422, "metadata", "SYSID_MAX_METADATA_DEPTH")
    assert api.get("/v1/records").status_code == 200


@pytest.mark.parametrize("charset", ["rot13", "base64", "zlib", "hex"])
def test_charsets_that_are_not_text_encodings_are_415(api, charset):
    headers = {"content-type": f"text/csv; charset={charset}"}
    r = api.post("/v1/records", content=b"time,u\n0,1\n1,2\n", headers=headers)
    assert_problem(r, 415, "charset")


def test_time_column_round_trips_and_formula_names_are_escaped(api):
    t = ["0.3", "0.35", "0.4", "0.45"]
    body = "time,=cmd,-2dB,u\n" + "".join(f"{x},1,2,{i}\n" for i, x in enumerate(t))
    s = _upload(api, body.encode(), "text/csv")
    lines = api.get(s["links"]["data"], params={"format": "csv"}).text.splitlines()
    assert lines[0] == "time,'=cmd,'-2dB,u"
    assert [line.split(",")[0] for line in lines[1:]] == t  # not 0.35000000000000003


def test_decimal_comma_semicolon_table_with_comments(api):
    body = "% logger v2\n# rig 4\ntime;u;y\n0,0;1,5;-2,25\n0,5;2,5;3,0e-3\n1,0;3,5;4\n".encode("latin-1")
    s = _upload(api, body, "text/plain; charset=latin-1")
    got = _channels(api, s)
    assert s["dt"] == 0.5
    np.testing.assert_array_equal(got["u"], [1.5, 2.5, 3.5])
    np.testing.assert_array_equal(got["y"], [-2.25, 3e-3, 4.0])
    assert json.loads(json.dumps(s["metadata"])) == {}
