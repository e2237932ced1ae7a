"""Every file in ../shared/data/ uploaded raw through the live stack, checked against an independent reader.

Tables are compared with numpy (``loadtxt`` / ``genfromtxt``), MCAP files with the ``mcap`` reader and its
ROS 2 decoder (or ``json`` for JSON messages): channel names, sample counts and every value.
"""

from __future__ import annotations

import json
from pathlib import Path

import httpx
import numpy as np
import pytest
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DAISY = sorted((DATA / "daisy").glob("*.dat"))
BENCHMARKS = sorted((DATA / "benchmarks").glob("*.csv"))
MCAPS = sorted((DATA / "mcap").glob("*.mcap"))
# files whose sample time is not in the file: the one documented option (?dt=) gives it
SILVERBOX_DT = 2**14 / 1e7

pytestmark = pytest.mark.skipif(not DATA.is_dir(), reason="the shared test data is not beside the project")


def _data(api: httpx.Client, summary: dict) -> dict:
    r = api.get(summary["links"]["data"])
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.parametrize("path", DAISY, ids=lambda p: p.name)
def test_daisy_dat_files_upload_raw(api, path):
    """Headerless whitespace tables sent as application/octet-stream: channels c0..ck, exact values."""
    expected = np.loadtxt(path, ndmin=2)
    r = api.post(
        "/v1/records",
        content=path.read_bytes(),
        params={"dt": 1.0},
        headers={"content-type": "application/octet-stream"},
    )
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["source_format"] == "csv" and s["n_samples"] == expected.shape[0]
    assert [c["name"] for c in s["channels"]] == [f"c{i}" for i in range(expected.shape[1])]
    data = _data(api, s)
    for i in range(expected.shape[1]):
        np.testing.assert_array_equal(data["channels"][f"c{i}"], expected[:, i])


def test_daisy_multipart_octet_stream_with_time_column_names_the_record(api):
    path = DATA / "daisy" / "heating_system.dat"
    expected = np.loadtxt(path)
    r = api.post(
        "/v1/records",
        params={"names": "time,u,y"},
        files={"file": (path.name, path.read_bytes(), "application/octet-stream")},
    )
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["name"] == "heating_system" and s["dt"] == 2.0 and s["n_samples"] == 801
    assert [c["name"] for c in s["channels"]] == ["u", "y"]
    data = _data(api, s)
    np.testing.assert_array_equal(data["channels"]["y"], expected[:, 2])
    csv = api.get(s["links"]["data"], params={"format": "csv"}).text.splitlines()
    assert csv[0] == "time,u,y"
    assert [float(line.split(",")[0]) for line in csv[1:]] == expected[:, 0].tolist()  # the uploaded times


@pytest.mark.parametrize("path", BENCHMARKS, ids=lambda p: p.name)
def test_benchmark_csvs_with_trailing_comma_and_metadata_row(api, path):
    raw = np.genfromtxt(path, delimiter=",", skip_header=1)
    header = [h.strip('"') for h in path.read_text().splitlines()[0].split(",")]
    meta = {h for i, h in enumerate(header) if h and np.isnan(raw[1:, i]).all() and not np.isnan(raw[0, i])}
    channels = [(i, h) for i, h in enumerate(header) if h and h not in meta]
    params = {"dt": SILVERBOX_DT} if path.stem in ("SNLS80mV", "Schroeder80mV") else {}
    headers = {"content-type": "text/csv"}
    r = api.post("/v1/records", content=path.read_bytes(), params=params, headers=headers)
    assert r.status_code == 201, r.text
    s = r.json()
    assert [c["name"] for c in s["channels"]] == [h for _, h in channels]
    assert s["n_samples"] == raw.shape[0]
    assert s["metadata"] == {h: raw[0, header.index(h)] for h in meta}
    rate = {h.lower(): raw[0, header.index(h)] for h in meta}
    if "fs" in rate:
        assert s["dt"] == pytest.approx(1 / rate["fs"], rel=1e-12)
    elif "ts" in rate:
        assert s["dt"] == rate["ts"]
    else:
        assert s["dt"] == pytest.approx(SILVERBOX_DT, rel=1e-12)
    data = _data(api, s)
    for i, h in channels:
        np.testing.assert_array_equal(data["channels"][h], raw[:, i])


def _field(msg: object, path: list[str]) -> float:
    for key in path:
        msg = msg[int(key)] if key.isdigit() else (msg[key] if isinstance(msg, dict) else getattr(msg, key))
    return float(msg)


class _JsonDecoder(McapDecoderFactory):
    def decoder_for(self, message_encoding, schema):  # noqa: ANN001, ANN201 - the mcap interface
        return json.loads if message_encoding == "json" else None


def _messages(path: Path) -> dict[str, list[tuple[int, object]]]:
    """Every message per topic as the mcap reader decodes it (ROS 2 CDR or JSON): (log_time, message)."""
    out: dict[str, list[tuple[int, object]]] = {}
    with path.open("rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory(), _JsonDecoder()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            out.setdefault(channel.topic, []).append((message.log_time, decoded))
    return out


RESAMPLE = {"rosbag2_cdr_test_0", "cartpole_kinda_works"}  # topics at different / repeated log times


@pytest.mark.parametrize("path", MCAPS, ids=lambda p: p.name)
def test_mcap_files_upload_raw_and_match_the_mcap_reader(api, path):
    params = {"resample": "linear"} if path.stem in RESAMPLE else {}
    headers = {"content-type": "application/x-mcap"}
    r = api.post("/v1/records", content=path.read_bytes(), params=params, headers=headers)
    assert r.status_code == 201, r.text
    s = r.json()
    data = _data(api, s)
    msgs = _messages(path)
    names = list(data["channels"])
    assert names and len(names) == len(s["channels"])
    t_first = min(t for topic in msgs.values() for t, _ in topic)
    grid = (s["t0"] - t_first * 1e-9) + s["dt"] * np.arange(s["n_samples"])  # seconds after the first message
    for name in names:
        topic = next(t for t in msgs if name.startswith(t.rstrip("/") + "/"))
        rel = name[len(topic.rstrip("/")) + 1 :].split("/")
        times = np.array([t - t_first for t, _ in msgs[topic]], dtype=np.float64) * 1e-9
        values = np.array([_field(m, rel) for _, m in msgs[topic]])
        got = np.asarray(data["channels"][name])
        if not s["resampled"]:
            assert s["n_samples"] == len(values)
            np.testing.assert_array_equal(got, values)
            continue
        # messages at one log time averaged, then linear interpolation onto the record's grid
        sums: dict[float, list[float]] = {}
        for t, v in zip(times, values, strict=True):
            sums.setdefault(t, []).append(v)
        ts = np.array(sorted(sums))
        mean = np.array([np.mean(sums[t]) for t in ts])
        # rtol: the grid's epoch-second t0 carries ~1e-7 s of rounding
        expected = np.interp(grid, ts, mean)
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6 * (1 + abs(mean).max()))
