# ruff: noqa: UP031 - JSON bodies are clearer with %-formatting than with doubled f-string braces
"""Regression tests for what fuzzing (schemathesis) and hand-crafted nasty inputs found.

Every case here once answered a 500 (or an unhelpful message) through the real stack: each must now be
a 4xx problem document naming what was wrong, store nothing, and leave the service healthy.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import time

import httpx
import pytest
from mcap.writer import Writer

from api_tests.helpers import arx_record, assert_problem, submit, upload_json, wait_for

BIG_INT = "1" + "0" * 400  # an integer literal beyond float64
DEEP = "[" * 5000 + "]" * 5000


def _mcap(messages: list[tuple[int, str]], topic: str = "/rig") -> bytes:
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    cid = w.register_channel(topic=topic, message_encoding="json", schema_id=0)
    for t, data in messages:
        w.add_message(cid, log_time=t, publish_time=t, data=data.encode())
    w.finish()
    return buf.getvalue()


def _body(data: str | bytes) -> bytes:
    return data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass")


J = "application/json"
CSV = "text/csv"
MCAP = "application/x-mcap"
NESTED_META = '{"dt": 0.1, "channels": {"u": [1, 2]}, "metadata": %s}' % ('{"a":' * 3000 + "1" + "}" * 3000)
# case: (content type, body, query, status, words the problem must contain)
RECORD_CASES: dict[str, tuple[str, str | bytes, dict, int, list[str]]] = {
    # were 500s
    "integer beyond float64 in a channel": (
        J,
        '{"dt": 0.1, "channels": {"u": [1, %s, 2]}}' % BIG_INT,
        {},
        422,
        ["'u'", "sample 1", "float64"],
    ),
    "5000-digit integer (beyond Python's int parsing limit)": (
        J,
        '{"dt": 0.1, "channels": {"u": [1, %s]}}' % ("7" * 5000),
        {},
        422,
        ["'u'", "sample 1"],
    ),
    "integer dt beyond float64": (
        J,
        '{"dt": %s, "channels": {"u": [1, 2]}}' % BIG_INT,
        {},
        422,
        ["dt", "finite"],
    ),
    "t0 NaN": (J, '{"dt": 0.1, "t0": NaN, "channels": {"u": [1, 2]}}', {}, 422, ["t0", "finite"]),
    "t0 1e400": (J, '{"dt": 0.1, "t0": 1e400, "channels": {"u": [1, 2]}}', {}, 422, ["t0", "finite"]),
    "dt x samples overflows": (J, '{"dt": 1e308, "channels": {"u": [1, 2, 3]}}', {}, 422, ["time axis"]),
    "metadata NaN": (
        J,
        '{"dt": 0.1, "channels": {"u": [1, 2]}, "metadata": {"gain": NaN}}',
        {},
        422,
        ["metadata", "NaN"],
    ),
    "deeply nested metadata": (J, NESTED_META, {}, 422, ["nested too deeply"]),
    "deeply nested body": (J, DEEP, {}, 422, ["nested too deeply"]),
    "lone surrogate in the name": (
        J,
        '{"name": "\\ud800", "dt": 0.1, "channels": {"u": [1, 2]}}',
        {},
        422,
        ["name", "unicode"],
    ),
    "lone surrogate channel name": (
        J,
        '{"dt": 0.1, "channels": {"\\udfff": [1, 2]}}',
        {},
        422,
        ["channel name", "unicode"],
    ),
    "lone surrogate in metadata": (
        J,
        '{"dt": 0.1, "channels": {"u": [1, 2]}, "metadata": {"k": "\\ud800"}}',
        {},
        422,
        ["metadata", "unicode"],
    ),
    "time column spanning the float range": (
        CSV,
        "time,u\n-1e308,1\n0,2\n1e308,3\n",
        {},
        422,
        ["float64 range"],
    ),
    "resampling to more than 1e308 samples": (
        CSV,
        "time,u\n0,1\n1e-300,2\n2e-300,3\n1e300,4\n",
        {"resample": "linear"},
        413,
        ["resampling", "limit"],
    ),
    "CSV with CR-only line endings is read": (CSV, "time,u\r0,1\r1,2\r", {}, 201, []),
    "t0=nan in the query": (CSV, "u\n1\n2\n", {"dt": "0.1", "t0": "nan"}, 422, ["t0", "finite"]),
    "dt=inf in the query": (CSV, "u\n1\n2\n", {"dt": "inf"}, 422, ["dt", "finite"]),
    "dt so small 1/dt overflows": (CSV, "u\n1\n2\n", {"dt": "5e-324"}, 422, ["dt", "too small"]),
    "MCAP field beyond float64": (
        MCAP,
        _mcap([(i * 10, '{"u": %s}' % BIG_INT) for i in range(3)]),
        {},
        422,
        ["'/rig/u'", "float64"],
    ),
    "MCAP message nested too deeply": (
        MCAP,
        _mcap([(i, '{"a":' * 3000 + "1" + "}" * 3000) for i in range(2)]),
        {},
        422,
        ["/rig", "nested too deeply"],
    ),
    "MCAP log_time beyond int64 is read": (
        MCAP,
        _mcap([(2**63 + i * 10_000_000, json.dumps({"u": i})) for i in range(3)]),
        {},
        201,
        [],
    ),
    "MCAP lone surrogate field name": (
        MCAP,
        _mcap([(i * 10, '{"\\ud800": %d}' % i) for i in range(3)]),
        {},
        422,
        ["channel name", "unicode"],
    ),
    # were 4xx with an unhelpful or wrong message, or refused readable input
    "quoted CSV numbers are read": (CSV, 'time,u\n"0","1.5"\n"1","2.5"\n', {}, 201, []),
    "CSV number with an underscore": (CSV, "time,u\n0,1_000\n1,2\n", {}, 422, ["line 2", "'u'", "'1_000'"]),
    "JSON sent as CSV": (
        CSV,
        '{"dt": 0.1, "channels": {"u": [1, 2]}}',
        {},
        422,
        ["looks like JSON", "application/json"],
    ),
    "latin-1 CSV with its charset is read": (
        "text/csv; charset=iso-8859-1",
        "time,d\xe9bit\n0,1\n1,2\n".encode("latin-1"),
        {},
        201,
        [],
    ),
    "latin-1 CSV without a charset": (
        CSV,
        "time,d\xe9bit\n0,1\n1,2\n".encode("latin-1"),
        {},
        422,
        ["UTF-8", "charset"],
    ),
    "unknown charset": ("text/csv; charset=klingon", "time,u\n0,1\n1,2\n", {}, 415, ["charset", "klingon"]),
    "JSON with a +json media type is read": (
        "application/vnd.rig+json",
        '{"dt": 1, "channels": {"u": [1, 2]}}',
        {},
        201,
        [],
    ),
    "empty channel name": (J, '{"dt": 0.1, "channels": {"": [1, 2]}}', {}, 422, ["empty name"]),
    "control character in a channel name": (CSV, "ti\x00me,u\n0,1\n1,2\n", {}, 422, ["control characters"]),
    "MCAP messages that are not objects": (
        MCAP,
        _mcap([(i, str(i)) for i in range(3)]),
        {},
        422,
        ["no numeric fields", "JSON-object"],
    ),
    "MCAP timestamps not increasing (plain numbers in the message)": (
        MCAP,
        _mcap([(5, json.dumps({"u": i})) for i in range(3)]),
        {},
        422,
        ["repeats an earlier one", "resample=linear"],
    ),
}


def _record_ids(api: httpx.Client) -> set[str]:
    return {x["id"] for x in api.get("/v1/records", params={"page_size": 200}).json()["items"]}


@pytest.mark.parametrize("case", list(RECORD_CASES))
def test_nasty_record_uploads(api: httpx.Client, case: str) -> None:
    ctype, body, query, status, words = RECORD_CASES[case]
    before = _record_ids(api)
    r = api.post("/v1/records", content=_body(body), headers={"content-type": ctype}, params=query)
    if status == 201:
        assert r.status_code == 201, r.text
        assert r.json()["n_samples"] >= 2
        assert api.get(r.json()["links"]["data"]).status_code == 200
        return
    assert_problem(r, status, *words)
    assert _record_ids(api) == before  # nothing stored
    assert api.get("/readyz").status_code == 200


def test_values_near_the_float_limit_get_finite_stats(api: httpx.Client) -> None:
    """Sums of values near 1.8e308 overflow: the summary's mean/std must still be right (and JSON)."""
    r = api.post("/v1/records", json={"dt": 0.1, "channels": {"u": [1.7e308, -1.7e308, 1.7e308]}})
    assert r.status_code == 201, r.text
    (ch,) = r.json()["channels"]
    assert ch["mean"] == pytest.approx(1.7e308 / 3)
    assert ch["std"] == pytest.approx(1.7e308 * (8 / 9) ** 0.5)
    # schemathesis (seed 4): values whose squares overflow, though their sum does not
    r = api.post("/v1/records", json={"dt": 0.1, "channels": {"u": [2.7e205, -1.0, 3.0e111]}})
    assert r.status_code == 201, r.text
    assert r.json()["channels"][0]["std"] == pytest.approx(2.7e205 * (2 / 9) ** 0.5)


def test_multipart_file_part_without_a_type_says_so(api: httpx.Client) -> None:
    r = api.post("/v1/records", files={"file": ("data", b"time,u\n0,1\n1,2\n", "")})
    assert_problem(r, 415, "'file' part", "no content type", "'data'", ".csv")
    r = api.post("/v1/records", files={"file": ("rec.csv", b"time,u\n0,1\n1,2\n", "")})
    assert r.status_code == 201, r.text  # the filename's extension is enough


def test_csv_download_quotes_names_per_rfc4180(api: httpx.Client) -> None:
    channels = {'a"b': [1.0, 2.0], "c,d": [3.0, 4.0], "nan_gauge": [5, 6]}
    rec = api.post("/v1/records", json={"dt": 0.5, "channels": channels}).json()
    text = api.get(rec["links"]["data"], params={"format": "csv"}).text
    assert text.splitlines()[0] == 'time,"a""b","c,d",nan_gauge'
    again = api.post("/v1/records", content=text.encode(), headers={"content-type": "text/csv"})
    assert again.status_code == 201, again.text
    assert [c["name"] for c in again.json()["channels"]] == list(channels)


# ----------------------------------------------------------------------------------------------- jobs


def _raw_spec(record_id: str, params_json: str, kind: str = "order_sweep") -> bytes:
    return (
        '{"kind": "%s", "record_id": "%s", "inputs": ["u"], "outputs": ["y"], "params": %s}'
        % (kind, record_id, params_json)
    ).encode()


def _n_jobs(api: httpx.Client) -> int:
    return len(api.get("/v1/jobs", params={"page_size": 200}).json()["items"])


@pytest.mark.parametrize(
    ("params_json", "kind", "words"),
    [
        ('{"alpha": NaN}', "order_sweep", ["alpha", "NaN"]),
        ('{"alpha": 1e400}', "order_sweep", ["alpha", "inf"]),
        ('{"p": 2, "q": 1, "b0": Infinity}', "lp_check", ["b0", "inf"]),
        ('{"p": 2, "q": 1, "bandwidth_hz": NaN}', "lp_check", ["bandwidth_hz"]),
        ('{"\\ud800": 1}', "order_sweep", ["unicode"]),
    ],
)
def test_non_finite_or_non_unicode_params_are_422(api, good_record, params_json, kind, words) -> None:
    n_before = _n_jobs(api)
    r = api.post(
        "/v1/jobs", content=_raw_spec(good_record["id"], params_json, kind), headers={"content-type": J}
    )
    assert assert_problem(r, 422, *words)["errors"]
    assert _n_jobs(api) == n_before


def test_unparseable_job_bodies_say_why(api: httpx.Client, good_record: dict) -> None:
    rid = good_record["id"]
    r = api.post("/v1/jobs", content=_raw_spec(rid, DEEP), headers={"content-type": J})
    assert_problem(r, 400, "nested too deeply")
    r = api.post(
        "/v1/jobs", content=_raw_spec(rid, '{"max_order": %s}' % ("9" * 5000)), headers={"content-type": J}
    )
    assert_problem(r, 400, "integer", "too long")
    body = b'{"kind": "order_sweep", "record_id": }'
    r = api.post("/v1/jobs", content=body, headers={"content-type": J})
    assert_problem(r, 422, "not valid JSON", "Expecting value", f"character {body.index(b'}')}")


def test_job_body_of_another_media_type_is_415(api: httpx.Client, good_record: dict) -> None:
    spec = {"kind": "order_sweep", "record_id": good_record["id"], "inputs": ["u"], "outputs": ["y"]}
    for ctype in ("text/plain", "application/x-www-form-urlencoded"):
        r = api.post("/v1/jobs", content=json.dumps(spec).encode(), headers={"content-type": ctype})
        assert_problem(r, 415, "application/json", ctype)
    r = api.post("/v1/jobs/batch", content=b"{}", headers={"content-type": "text/csv"})
    assert_problem(r, 415, "application/json")


def test_job_body_over_the_json_limit_is_413(api: httpx.Client, good_record: dict) -> None:
    limit = 1024 * 1024  # SYSID_MAX_JSON_BODY_BYTES' default (the stack does not set it)
    pad = " " * limit  # whitespace: still valid JSON, only too long
    spec = '{"kind": "order_sweep", "record_id": "%s", "inputs": ["u"], "outputs": ["y"]}' % good_record["id"]
    n_before = _n_jobs(api)
    r = api.post("/v1/jobs", content=(spec + pad).encode(), headers={"content-type": J})
    p = assert_problem(r, 413, "SYSID_MAX_JSON_BODY_BYTES", str(limit), f"the body is {len(spec) + limit}")
    assert p["limit_bytes"] == limit
    chunks = (c.encode() for c in ['{"jobs": [', spec, *[" " * 65536] * 32, "]}"])  # no Content-Length
    r = api.post("/v1/jobs/batch", content=chunks, headers={"content-type": J})
    assert_problem(r, 413, "exceeds the limit", "SYSID_MAX_JSON_BODY_BYTES")
    assert _n_jobs(api) == n_before
    r = api.post("/v1/jobs", content=(spec + " " * 1000).encode(), headers={"content-type": J})
    assert r.status_code == 202, r.text  # padding under the limit is just JSON whitespace
    wait_for(api, r.json()["id"])


def test_output_that_is_also_an_input_is_refused(api: httpx.Client, good_record: dict) -> None:
    spec = {"kind": "order_sweep", "record_id": good_record["id"], "inputs": ["u"], "outputs": ["u"]}
    assert_problem(api.post("/v1/jobs", json=spec), 422, "'u'", "outputs and as inputs")


def test_job_on_a_record_deleted_while_queued_fails_with_a_problem(api: httpx.Client) -> None:
    rec = upload_json(api, arx_record(n=400, seed=11))
    blockers = [
        submit(api, rec["id"], kind="sleep", params={"seconds": 20, "steps": 200})["id"] for _ in range(2)
    ]
    for b in blockers:  # both workers busy: the next job stays queued
        wait_for(api, b, "running", timeout=30)
    victim = upload_json(api, arx_record(n=400, seed=12))
    job = submit(api, victim["id"], params={"max_order": 3})
    assert api.delete(f"/v1/records/{victim['id']}").status_code == 204
    for b in blockers:
        assert api.post(f"/v1/jobs/{b}/cancel").status_code == 202
    done = wait_for(api, job["id"], timeout=30)
    assert done["status"] == "failed"
    err = done["error"]
    assert err["type"].endswith("/record-deleted") and err["status"] == 410, err
    assert err["record_id"] == victim["id"] and "deleted" in err["detail"]
    assert_problem(api.get(f"/v1/jobs/{job['id']}/result"), 409, "deleted")


def test_job_on_a_record_deleted_while_running_ends(api: httpx.Client) -> None:
    rec = upload_json(api, arx_record(n=400, seed=13))
    job = submit(api, rec["id"], kind="sleep", params={"seconds": 1.0, "steps": 10})
    # "running" is shown from the start (stage "loading record"); the first progress of the
    # computation means the samples are loaded: a record deleted before that fails the job instead
    deadline = time.monotonic() + 30
    while (j := api.get(f"/v1/jobs/{job['id']}").json())["progress"]["fraction"] <= 0.05:
        assert j["status"] in ("queued", "running") and time.monotonic() < deadline, j
        time.sleep(0.02)
    assert api.delete(f"/v1/records/{rec['id']}").status_code == 204
    assert wait_for(api, job["id"], timeout=30)["status"] == "succeeded"  # it had loaded the samples


def test_curve_csv_keeps_series_names_with_nan_in_them(api: httpx.Client) -> None:
    """NaN values become empty cells; a series named after a channel such as 'financial' stays intact."""
    rec = arx_record(n=1000, seed=14)
    channels = {"r": rec["channels"]["u"], "financial": rec["channels"]["y"]}
    rid = api.post("/v1/records", json={"dt": 0.01, "channels": channels}).json()["id"]
    spec = {
        "kind": "closed_loop_subspace",
        "record_id": rid,
        "references": ["r"],
        "outputs": ["financial"],
        "params": {"order": 2, "hankel_rows": 5},
    }
    job = api.post("/v1/jobs", json=spec).json()
    assert wait_for(api, job["id"], timeout=60)["status"] == "succeeded"
    text = api.get(f"/v1/jobs/{job['id']}/curves/simulated_output", params={"format": "csv"}).text
    assert text.splitlines()[0] == "time,financial_measured,financial_simulated"


# ------------------------------------------------------------------------------ listing, signals, HTTP


def _token(obj) -> str:
    return base64.urlsafe_b64encode(json.dumps(obj).encode()).decode().rstrip("=")


def test_altered_page_tokens_are_400(api: httpx.Client) -> None:
    fh = hashlib.sha256(b"{}").hexdigest()[:12]  # the records listing's filter hash: only the rest is wrong
    for token in (
        _token([None, "rec_x", fh]),
        _token(["late", "rec_x", fh]),
        _token([1.0, ["rec_x"], fh]),
        base64.urlsafe_b64encode(b'[NaN, "rec_x", "%s"]' % fh.encode()).decode(),
        base64.urlsafe_b64encode(b"[" * 3000 + b"]" * 3000).decode(),
    ):
        assert_problem(api.get("/v1/records", params={"page_token": token}), 400, "page_token")


@pytest.mark.parametrize(
    ("query", "words"),
    [
        ({"amplitude": "inf"}, ["amplitude", "finite"]),
        ({"offset": "nan"}, ["offset", "finite"]),
        ({"dt": "inf", "store": "true"}, ["dt", "finite"]),
        ({"amplitude": "1e308", "offset": "1e308"}, ["amplitude", "float64"]),
        ({"dt": "1e308", "bits": 3, "store": "true"}, ["dt", "float64"]),
    ],
)
def test_prbs_non_finite_parameters_are_422(api: httpx.Client, query: dict, words: list[str]) -> None:
    before = _record_ids(api)
    assert_problem(api.get("/v1/signals/prbs", params=query), 422, *words)
    assert _record_ids(api) == before


@pytest.mark.parametrize(
    ("path", "allowed"),
    [
        ("/v1/jobs", "GET, HEAD, POST"),
        ("/v1/jobs/job_x", "DELETE, GET, HEAD"),
        ("/v1/records/rec_x", "DELETE, GET, HEAD"),
        ("/v1/records", "GET, HEAD, POST"),
    ],
)
def test_405_lists_every_allowed_method(api: httpx.Client, path: str, allowed: str) -> None:
    r = api.request("PATCH", path)
    assert_problem(r, 405, allowed)
    assert r.headers["allow"] == allowed


def test_service_is_healthy_after_the_nasty_inputs(api: httpx.Client, good_record: dict) -> None:
    assert api.get("/readyz").status_code == 200
    job = submit(api, good_record["id"], params={"max_order": 4})
    assert wait_for(api, job["id"], timeout=60)["status"] == "succeeded"


def test_many_unknown_channels_give_a_bounded_answer(api: httpx.Client, good_record: dict) -> None:
    spec = {
        "kind": "x" * 100_000,
        "record_id": good_record["id"],
        "inputs": [f"c{i}" for i in range(20_000)],
        "outputs": ["y"],
    }
    r = api.post("/v1/jobs", json=spec)
    assert_problem(r, 422, "unknown job kind")
    assert len(r.content) < 2_000
    spec["kind"] = "sleep"
    r = api.post("/v1/jobs", json=spec)
    body = assert_problem(r, 422, "'c0'", "19990 more unknown")
    assert len(r.content) < 20_000 and len(body["errors"]) == 11


def test_long_csv_download_is_streamed_in_blocks_and_round_trips(api: httpx.Client) -> None:
    """Fuzzing timed out on CSV downloads of long records (built whole in memory); now streamed."""
    n = 120_001  # three blocks of 50 000 rows
    u = [((k * 7919) % 1000) / 7.0 for k in range(n)]
    rec = api.post("/v1/records", json={"dt": 0.001, "t0": 5.0, "channels": {"u": u}}).json()
    with api.stream("GET", rec["links"]["data"], params={"format": "csv"}) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
        assert "content-length" not in r.headers  # streamed
        text = r.read().decode()
    lines = text.splitlines()
    assert lines[0] == "time,u" and len(lines) == n + 1
    assert float(lines[50_001].split(",")[0]) == 5.0 + 0.001 * 50_000
    back = api.post("/v1/records", content=text.encode(), headers={"content-type": "text/csv"}).json()
    assert back["n_samples"] == n and back["dt"] == 0.001 and back["t0"] == 5.0
    data = api.get(back["links"]["data"]).json()
    assert data["channels"]["u"] == u  # bit for bit
