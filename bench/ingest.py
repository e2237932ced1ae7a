"""Ingest benchmark: upload time and the API's peak memory per record format, next to the parsers' own time.

Starts its own broker (free port) and, per format, a fresh uvicorn on a temporary data directory, then
uploads a record of ``--samples`` samples x 4 columns (10^6 by default; a time column and three channels)
in each format, raw (``--repeat`` times, 3 by default; the fastest is shown, and the baselines below are
timed the same way). For each it prints:

- the upload's wall time (request to 201: parse, checks, store);
- the baseline measured in this process on the same bytes: ``pandas.read_csv`` and ``numpy.loadtxt`` for
  CSV, ``json.loads`` and ``orjson.loads`` for JSON, the format's own reader for the others (the ``mcap``
  reader iterating the messages, ``scipy.io.loadmat``, ``TdmsFile.read``, asammdf, ``pyarrow``);
- the service's own parse and checks on the same bytes in this process (``parse_record``: no HTTP, no
  storage), so the parser's cost can be told from the transfer's and the store's;
- upload/base and parse/base (target: <= 1.5 against pandas.read_csv and json.loads; CSV upload < 3 s);
- the API process's CPU seconds (all threads, from /proc) in that upload, next to the baseline's CPU
  seconds: on a loaded machine the wall times stretch, the CPU times much less;
- the API's peak RSS during the first upload minus its idle RSS (VmHWM of a fresh uvicorn process per
  format, warmed up by a small upload of that format, reset through /proc/<pid>/clear_refs), and that
  peak as a multiple of D, the decoded samples' bytes (samples x 4 x 8).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/ingest.py [--samples 1000000] [--formats csv,json]
        [--repeat 3]
"""

from __future__ import annotations

import argparse
import http.client
import io
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.run import child_env, free_port, start_api, start_broker, stop  # noqa: E402


def columns(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(1)
    return {"time": 1e-3 * np.arange(n), **{k: rng.standard_normal(n) for k in ("u", "y", "w")}}


def csv_body(cols: dict[str, np.ndarray]) -> bytes:
    buf = io.StringIO()
    buf.write(",".join(cols) + "\n")
    np.savetxt(buf, np.column_stack(list(cols.values())), delimiter=",", fmt="%.17g")
    return buf.getvalue().encode()


def json_body(cols: dict[str, np.ndarray]) -> bytes:
    doc = {"time": cols["time"].tolist(), "channels": {k: v.tolist() for k, v in cols.items() if k != "time"}}
    return json.dumps(doc).encode()


def mcap_body(cols: dict[str, np.ndarray]) -> bytes:
    from mcap.writer import CompressionType, Writer

    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    w.start()
    cid = w.register_channel(topic="/rig", message_encoding="json", schema_id=0)
    t_ns = np.round(cols["time"] * 1e9).astype(np.int64).tolist()
    rows = zip(cols["u"].tolist(), cols["y"].tolist(), cols["w"].tolist(), strict=True)
    for t, (u, y, v) in zip(t_ns, rows, strict=True):
        w.add_message(cid, log_time=t, publish_time=t, data=b'{"u":%r,"y":%r,"w":%r}' % (u, y, v))
    w.finish()
    return buf.getvalue()


def mat_body(cols: dict[str, np.ndarray]) -> bytes:
    import scipy.io

    buf = io.BytesIO()
    scipy.io.savemat(buf, {k: v[:, None] for k, v in cols.items()})
    return buf.getvalue()


def tdms_body(cols: dict[str, np.ndarray]) -> bytes:
    from nptdms import ChannelObject, TdmsWriter

    buf = io.BytesIO()
    props = {"wf_increment": 1e-3, "wf_start_offset": 0.0}
    channels = [ChannelObject("rig", k, v, properties=props) for k, v in cols.items() if k != "time"]
    with TdmsWriter(buf) as w:
        w.write_segment(channels)
    return buf.getvalue()


def mdf_body(cols: dict[str, np.ndarray]) -> bytes:
    from asammdf import MDF, Signal

    mdf = MDF(version="4.10")
    mdf.append([Signal(v, cols["time"], name=k) for k, v in cols.items() if k != "time"])
    buf = io.BytesIO()
    mdf.save(buf)
    return buf.getvalue()


def parquet_body(cols: dict[str, np.ndarray]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    sink = pa.BufferOutputStream()
    pq.write_table(pa.table(cols), sink)
    return sink.getvalue().to_pybytes()


def _loadmat(body: bytes) -> object:
    import scipy.io

    return scipy.io.loadmat(io.BytesIO(body))


def _tdms_read(body: bytes) -> object:
    from nptdms import TdmsFile

    return [c[:] for g in TdmsFile.read(io.BytesIO(body)).groups() for c in g.channels()]


def _mdf_read(body: bytes) -> object:
    from asammdf import MDF

    return [s.samples for s in MDF(io.BytesIO(body)).iter_channels()]


def _parquet_read(body: bytes) -> object:
    import pyarrow as pa
    import pyarrow.parquet as pq

    return pq.read_table(pa.BufferReader(body))


def _pandas_csv(body: bytes) -> object:
    import pandas as pd

    return pd.read_csv(io.BytesIO(body)).to_numpy()


def _loadtxt(body: bytes) -> object:
    return np.loadtxt(io.BytesIO(body), delimiter=",", skiprows=1)


def _orjson(body: bytes) -> object:
    import orjson

    return orjson.loads(body)


def _mcap_read(body: bytes) -> object:
    from mcap.reader import make_reader

    return sum(1 for _ in make_reader(io.BytesIO(body)).iter_messages())


Baselines = dict[str, Callable[[bytes], object]]
FORMATS: dict[str, tuple[str, Callable[[dict[str, np.ndarray]], bytes], Baselines]] = {
    "csv": ("text/csv", csv_body, {"pandas.read_csv": _pandas_csv, "numpy.loadtxt": _loadtxt}),
    "json": ("application/json", json_body, {"json.loads": json.loads, "orjson.loads": _orjson}),
    "mcap": ("application/x-mcap", mcap_body, {"mcap iter_messages": _mcap_read}),
    "mat": ("application/x-matlab-data", mat_body, {"scipy.io.loadmat": _loadmat}),
    "tdms": ("application/x-tdms", tdms_body, {"TdmsFile.read": _tdms_read}),
    "mdf": ("application/x-mdf", mdf_body, {"asammdf MDF": _mdf_read}),
    "parquet": ("application/vnd.apache.parquet", parquet_body, {"pyarrow read_table": _parquet_read}),
}


def best_of(f: Callable[[], object], repeat: int) -> float:
    return timed(f, repeat)[0]


def timed(f: Callable[[], object], repeat: int) -> tuple[float, float]:
    """(best wall seconds, CPU seconds of this process in that run) of ``repeat`` calls of ``f``."""
    best = (float("inf"), 0.0)
    for _ in range(repeat):
        c, t = time.process_time(), time.perf_counter()
        f()
        best = min(best, (time.perf_counter() - t, time.process_time() - c))
    return best


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads) so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_kib(pid: int, field: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} for process {pid}")


def reset_peak(pid: int) -> None:
    Path(f"/proc/{pid}/clear_refs").write_text("5")  # resets VmHWM to the current RSS (Linux >= 4.0)


def service_parse(name: str, body: bytes, repeat: int) -> float:
    """Seconds the service's own parser and checks take on ``body`` in this process (no HTTP, no storage)."""
    from service.ingest.formats import BY_NAME, IngestOptions, parse_record

    data = bytearray(body)  # what the upload route hands the parser
    return best_of(lambda: parse_record(BY_NAME[name], data, IngestOptions()), repeat)


def _upload(conn: http.client.HTTPConnection, ctype: str, body: bytes) -> None:
    """``POST /v1/records`` with ``body`` raw; raises unless the answer is 201."""
    conn.request("POST", "/v1/records", body=body, headers={"Content-Type": ctype})
    r = conn.getresponse()
    answer = r.read()
    if r.status != 201:
        raise RuntimeError(f"upload: {r.status} {answer[:300]!r}")


def measure_upload(
    env: dict[str, str], ctype: str, small: bytes, body: bytes, repeat: int
) -> tuple[float, float, int]:
    """(best upload seconds of ``repeat``, the API's CPU seconds in that upload, peak RSS above the idle
    RSS in KiB during the first) on a fresh API process.

    A small upload of the same format first imports the format's libraries, so the peak is the upload's.
    The client is the standard library's (one ``sendall`` of the body): httpx, on the same cores, made a
    78 MB upload to a minimal ASGI app on uvicorn take 0.34-0.62 s against 0.15-0.17 s.
    """
    port = free_port()
    api = start_api(env, "127.0.0.1", port)
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=600)
    try:
        _upload(conn, ctype, small)
        before = rss_kib(api.pid, "VmRSS")
        reset_peak(api.pid)
        times, peak = [], 0
        for _ in range(repeat):
            t, c0 = time.perf_counter(), cpu_s(api.pid)
            _upload(conn, ctype, body)
            times.append((time.perf_counter() - t, cpu_s(api.pid) - c0))
            if not peak:
                peak = rss_kib(api.pid, "VmHWM") - before
        best = min(times)
        return best[0], best[1], peak
    finally:
        conn.close()
        stop(api)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=1_000_000)
    ap.add_argument("--formats", default=",".join(FORMATS))
    ap.add_argument("--repeat", type=int, default=3, help="uploads and baseline runs per format (best shown)")
    args = ap.parse_args()
    cols = columns(args.samples)
    small_cols = columns(100)
    decoded = args.samples * 4 * 8
    with tempfile.TemporaryDirectory() as tmp:
        data_dir = Path(tmp)
        broker, url = start_broker(data_dir, free_port())
        env = child_env({"REDIS_URL": url, "SYSID_DATA_DIR": str(data_dir), "SYSID_WORKERS": "0"})
        try:
            print(f"{args.samples} samples x 4 columns; D = decoded samples = {decoded / 2**20:.0f} MiB")
            print(
                f"{'format':7} {'bytes':>6} {'upload s':>8} {'parse s':>7} {'baseline':>20} {'base s':>6} "
                f"{'upload/base':>11} {'parse/base':>10} {'api cpu s':>9} {'base cpu s':>10} "
                f"{'cpu/base':>8} {'peak MiB':>8} {'peak/D':>6}"
            )
            for name in args.formats.split(","):
                ctype, build, baselines = FORMATS[name]
                body = build(cols)
                base = {k: timed(lambda f=f, b=body: f(b), args.repeat) for k, f in baselines.items()}
                parse = service_parse(name, body, args.repeat)
                upload, api_cpu, peak = measure_upload(env, ctype, build(small_cols), body, args.repeat)
                mib, per_d = peak / 1024, peak * 1024 / decoded
                for k, (v, v_cpu) in base.items():
                    print(
                        f"{name:7} {len(body) / 1e6:5.0f}M {upload:8.2f} {parse:7.2f} {k:>20} {v:6.2f} "
                        f"{upload / v:11.2f} {parse / v:10.2f} {api_cpu:9.2f} {v_cpu:10.2f} "
                        f"{api_cpu / max(v_cpu, 1e-9):8.2f} {mib:8.0f} {per_d:6.2f}",
                        flush=True,
                    )
                    name = ""
        finally:
            stop(broker)
    return 0


if __name__ == "__main__":
    sys.exit(main())
