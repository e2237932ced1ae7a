"""Records through the real API: every upload format, list/get/download/delete, and each bad input."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import Writer

from api_tests.helpers import arx_record, assert_problem, still_healthy, submit, wait_for


def _csv(t: np.ndarray | None, cols: dict[str, np.ndarray]) -> bytes:
    names = (["time"] if t is not None else []) + list(cols)
    data = np.column_stack(([t] if t is not None else []) + list(cols.values()))
    buf = io.StringIO()
    buf.write(",".join(names) + "\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.17g")
    return buf.getvalue().encode()


def _mcap(
    n: int = 500, dt_ns: int = 10_000_000, topics: tuple[str, ...] = ("/rig",), jitter: bool = False
) -> tuple[bytes, dict[str, np.ndarray]]:
    rng = np.random.default_rng(3)
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="", library="sysid-tests")
    schema = {
        "type": "object",
        "properties": {"u": {"type": "number"}, "y": {"type": "number"}, "label": {"type": "string"}},
    }
    sid = w.register_schema(
        name="rig.Sample", encoding=SchemaEncoding.JSONSchema, data=json.dumps(schema).encode()
    )
    values: dict[str, np.ndarray] = {}
    t0 = 1_700_000_000_000_000_000
    for topic in topics:
        cid = w.register_channel(topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid)
        u, y = rng.standard_normal(n), rng.standard_normal(n)
        values[f"{topic}/u"], values[f"{topic}/y"] = u, y
        for i in range(n):
            t = t0 + i * dt_ns + (int(dt_ns * 0.4) if jitter and i == n // 2 else 0)
            msg = {"u": float(u[i]), "y": float(y[i]), "label": "x"}
            w.add_message(cid, log_time=t, publish_time=t, data=json.dumps(msg).encode(), sequence=i)
    w.finish()
    return buf.getvalue(), values


def test_json_upload_get_download_roundtrip(api):
    rec = arx_record(n=300, seed=11)
    rec["t0"] = 2.5
    rec["units"] = {"u": "V", "y": "m/s"}
    rec["metadata"] = {"rig": "bench-3"}
    r = api.post("/v1/records", json=rec)
    assert r.status_code == 201, r.text
    s = r.json()
    assert r.headers["location"] == f"/v1/records/{s['id']}"
    assert s["n_samples"] == 300 and s["dt"] == 0.01 and s["t0"] == 2.5 and s["source_format"] == "json"
    by_name = {c["name"]: c for c in s["channels"]}
    assert set(by_name) == {"u", "y"} and by_name["u"]["unit"] == "V"
    assert by_name["y"]["max"] == max(rec["channels"]["y"])
    assert api.get(f"/v1/records/{s['id']}").json()["n_samples"] == 300
    data = api.get(f"/v1/records/{s['id']}/data").json()
    assert data["dt"] == 0.01 and data["t0"] == 2.5 and data["units"] == {"u": "V", "y": "m/s"}
    assert data["channels"] == rec["channels"]  # the same numbers, bit for bit
    csv = api.get(f"/v1/records/{s['id']}/data", params={"format": "csv"})
    assert csv.headers["content-type"].startswith("text/csv")
    arr = np.loadtxt(io.StringIO(csv.text), delimiter=",", skiprows=1)
    assert csv.text.splitlines()[0] == "time,u,y"
    np.testing.assert_array_equal(arr[:, 1], rec["channels"]["u"])
    np.testing.assert_allclose(arr[:, 0], 2.5 + 0.01 * np.arange(300), rtol=0, atol=1e-12)


def test_csv_upload_with_time_column_and_with_dt(api):
    t = 0.002 * np.arange(400)
    u, y = np.sin(t * 40), np.cos(t * 30)
    r = api.post("/v1/records", content=_csv(t, {"u": u, "y": y}), headers={"content-type": "text/csv"})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["n_samples"] == 400 and abs(s["dt"] - 0.002) < 1e-15 and s["source_format"] == "csv"
    data = api.get(f"/v1/records/{s['id']}/data").json()
    np.testing.assert_array_equal(data["channels"]["u"], u)
    r = api.post(
        "/v1/records",
        params={"dt": 0.5, "name": "no-time"},
        content=_csv(None, {"a": u, "b": y}),
        headers={"content-type": "text/csv"},
    )
    assert r.status_code == 201, r.text
    assert r.json()["dt"] == 0.5 and r.json()["name"] == "no-time"
    assert [c["name"] for c in r.json()["channels"]] == ["a", "b"]


def test_mcap_upload_written_with_mcap_writer(api):
    body, values = _mcap(n=500, topics=("/rig", "/aux"))
    r = api.post("/v1/records", content=body, headers={"content-type": "application/x-mcap"})
    assert r.status_code == 201, r.text
    s = r.json()
    assert s["source_format"] == "mcap" and s["n_samples"] == 500
    assert abs(s["dt"] - 0.01) < 1e-12 and abs(s["t0"] - 1.7e9) < 1
    assert sorted(c["name"] for c in s["channels"]) == ["/aux/u", "/aux/y", "/rig/u", "/rig/y"]  # no "label"
    data = api.get(f"/v1/records/{s['id']}/data").json()
    for k, v in values.items():
        np.testing.assert_array_equal(data["channels"][k], v)
    job = submit(api, s["id"], inputs=["/rig/u"], outputs=["/rig/y"], params={"max_order": 3})
    assert wait_for(api, job["id"])["status"] == "succeeded"


@pytest.mark.parametrize("fmt", ["csv", "json", "mcap"])
def test_multipart_upload(api, fmt):
    rec = arx_record(n=200, seed=5)
    if fmt == "csv":
        files = {
            "file": (
                "rec.csv",
                _csv(0.01 * np.arange(200), {k: np.array(v) for k, v in rec["channels"].items()}),
                "text/csv",
            )
        }
    elif fmt == "json":
        files = {"file": ("rec.json", json.dumps(rec).encode(), "application/json")}
    else:
        files = {"file": ("rec.mcap", _mcap(n=200)[0], "application/octet-stream")}
    r = api.post("/v1/records", files=files)
    assert r.status_code == 201, r.text
    assert r.json()["source_format"] == fmt and r.json()["n_samples"] == 200


def test_list_pagination_and_delete(api):
    ids = [api.post("/v1/records", json=arx_record(n=50, seed=100 + i)).json()["id"] for i in range(5)]
    seen, token = [], None
    while True:
        params = {"page_size": 2} | ({"page_token": token} if token else {})
        page = api.get("/v1/records", params=params).json()
        assert len(page["items"]) <= 2
        seen += [x["id"] for x in page["items"]]
        token = page.get("next_page_token")
        if not token:
            break
    assert len(seen) == len(set(seen)) and set(ids) <= set(seen)
    assert seen.index(ids[-1]) < seen.index(ids[0])  # newest first
    assert_problem(api.get("/v1/records", params={"page_token": "garbage"}), 400)
    assert api.delete(f"/v1/records/{ids[0]}").status_code == 204
    assert_problem(api.get(f"/v1/records/{ids[0]}"), 404, ids[0])
    assert_problem(api.delete(f"/v1/records/{ids[0]}"), 404)
    assert_problem(api.get(f"/v1/records/{ids[0]}/data"), 404)


def test_non_uniform_time_refused_then_resampled(api):
    t = 0.01 * np.arange(300)
    t[150:] += 0.004  # one 14 ms gap among 10 ms steps
    body = _csv(t, {"u": np.sin(t), "y": np.cos(t)})
    p = assert_problem(
        api.post("/v1/records", content=body, headers={"content-type": "text/csv"}),
        422,
        "time",
        "not uniformly sampled",
        "worst gap",
        "0.014",
        "resample=linear",
    )
    assert p["errors"][0]["loc"][-1] == 150
    r = api.post(
        "/v1/records", params={"resample": "linear"}, content=body, headers={"content-type": "text/csv"}
    )
    assert r.status_code == 201, r.text
    assert r.json()["resampled"] is True and abs(r.json()["dt"] - 0.01) < 1e-12
    data = api.get(f"/v1/records/{r.json()['id']}/data").json()
    grid = 0.01 * np.arange(len(data["channels"]["u"]))
    np.testing.assert_allclose(data["channels"]["u"], np.interp(grid, t, np.sin(t)), atol=1e-12)


def test_mcap_non_uniform_log_time(api):
    body, _ = _mcap(n=100, jitter=True)
    assert_problem(
        api.post("/v1/records", content=body, headers={"content-type": "application/x-mcap"}),
        422,
        "log_time",
        "/rig",
        "worst gap",
    )


_UNIFORM = {"dt": 0.1, "channels": {"u": [1.0, 2.0, 3.0], "y": [1.0, 0.0, 1.0]}}
BAD_INPUTS = {
    "different lengths": (
        "application/json",
        json.dumps({"dt": 0.1, "channels": {"u": [1, 2, 3], "y": [1, 2]}}),
        422,
        ["'y'", "2 samples", "3"],
    ),
    "NaN in JSON": (
        "application/json",
        '{"dt": 0.1, "channels": {"u": [1, NaN, 3], "y": [1, 2, 3]}}',
        422,
        ["'u'", "sample 1", "non-finite"],
    ),
    "Inf in CSV": ("text/csv", "time,u,y\n0,1,2\n0.1,inf,3\n0.2,1,1\n", 422, ["'u'", "sample 1", "line 3"]),
    "null sample": (
        "application/json",
        '{"dt": 0.1, "channels": {"u": [1, null, 3], "y": [1, 2, 3]}}',
        422,
        ["'u'", "sample 1", "not a number"],
    ),
    "empty record": ("application/json", '{"dt": 0.1, "channels": {"u": [], "y": []}}', 422, ["empty"]),
    "one sample": (
        "application/json",
        '{"dt": 0.1, "channels": {"u": [1], "y": [2]}}',
        422,
        ["single sample"],
    ),
    "no channels": ("application/json", '{"dt": 0.1, "channels": {}}', 422, ["no channels"]),
    "empty CSV": ("text/csv", "", 422, ["empty"]),
    "header-only CSV": ("text/csv", "time,u,y\n", 422, ["empty"]),
    "duplicate JSON channel": (
        "application/json",
        '{"dt": 0.1, "channels": {"u": [1, 2], "u": [3, 4]}}',
        422,
        ["duplicate", "'u'"],
    ),
    "duplicate CSV column": ("text/csv", "time,u,u\n0,1,2\n0.1,2,3\n", 422, ["duplicate", "'u'"]),
    "unparseable JSON": ("application/json", '{"dt": 0.1, "channels": {"u": [1, 2', 422, ["not valid JSON"]),
    "unparseable CSV cell": ("text/csv", "time,u,y\n0,1,2\n0.1,abc,3\n", 422, ["line 3", "'u'", "'abc'"]),
    "ragged CSV row": ("text/csv", "time,u,y\n0,1,2\n0.1,3\n", 422, ["line 3", "2 columns"]),
    "headerless table without dt": ("text/csv", "0,1,2\n0.1,3,4\n", 422, ["dt"]),
    "CSV without time or dt": ("text/csv", "u,y\n1,2\n3,4\n", 422, ["dt"]),
    "decreasing time": (
        "text/csv",
        "time,u\n0,1\n0.2,2\n0.1,3\n",
        422,
        ["not strictly increasing", "sample 2"],
    ),
    "negative dt": ("application/json", '{"dt": -1, "channels": {"u": [1, 2]}}', 422, ["dt", "positive"]),
    "missing dt": ("application/json", '{"channels": {"u": [1, 2]}}', 422, ["dt"]),
    "unknown JSON field": (
        "application/json",
        json.dumps({**_UNIFORM, "sample_rate": 10}),
        422,
        ["sample_rate"],
    ),
    "string channel": (
        "application/json",
        '{"dt": 0.1, "channels": {"u": "1,2,3"}}',
        422,
        ["channels.u", "array"],
    ),
    "garbage MCAP": ("application/x-mcap", "\x89MCAP0\r\nthis is not really mcap", 422, ["MCAP"]),
    "not MCAP at all": ("application/x-mcap", "hello", 422, ["MCAP"]),
    "wrong content type": ("application/xml", "<record/>", 415, ["application/xml"]),
    "no content type": ("", "u,y\n1,2\n", 415, ["content type"]),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_bad_input_is_a_problem_and_the_service_lives_on(api, good_record, case):
    ctype, body, status, words = BAD_INPUTS[case]
    before = {x["id"] for x in api.get("/v1/records", params={"page_size": 200}).json()["items"]}
    headers = {"content-type": ctype} if ctype else {}
    r = api.post("/v1/records", content=body.encode("latin-1"), headers=headers)
    assert_problem(r, status, *words)
    after = {x["id"] for x in api.get("/v1/records", params={"page_size": 200}).json()["items"]}
    assert after == before  # nothing stored
    still_healthy(api, good_record["id"])


def test_too_large_upload_is_413(api, good_record):
    body = b"time,u\n" + b"0.0,1.0\n" * (9 * 1024 * 1024 // 8)  # over the stack's 8 MiB limit
    assert_problem(
        api.post("/v1/records", content=body, headers={"content-type": "text/csv"}),
        413,
        "SYSID_MAX_UPLOAD_BYTES",
    )
    still_healthy(api, good_record["id"])


def test_multipart_without_file_part(api, good_record):
    r = api.post("/v1/records", data={"dt": "0.1"}, files={"other": ("x.csv", b"u\n1\n2\n", "text/csv")})
    assert_problem(r, 422, "file")
    still_healthy(api, good_record["id"])
