"""``GET /v1/jobs/{id}/export?format=mcap`` read back with the ``mcap`` reader and validated against the
messages' JSON schemas; the CLI's ``sysid export`` writes the same file."""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import httpx
import jsonschema
import numpy as np
from mcap.reader import NonSeekingReader, make_reader

from api_tests.helpers import arx_record, submit, upload_json, wait_for
from api_tests.stack import Stack
from sysid.subspace.examples import two_link_arm


def read_back(data: bytes) -> tuple[dict, dict[str, list], dict]:
    """Summary, decoded messages by topic (validated against their schemas, times non-decreasing) and
    the metadata of an MCAP file."""
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    by_topic: dict[str, list] = defaultdict(list)
    last: dict[str, int] = {}
    validators: dict[int, jsonschema.protocols.Validator] = {}
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
        if schema.id not in validators:
            spec = json.loads(schema.data)
            jsonschema.Draft202012Validator.check_schema(spec)
            validators[schema.id] = jsonschema.Draft202012Validator(spec)
        body = json.loads(message.data)
        validators[schema.id].validate(body)
        assert message.log_time >= last.get(channel.topic, 0), channel.topic
        last[channel.topic] = message.log_time
        by_topic[channel.topic].append((message.log_time, body))
    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert sum(1 for _ in NonSeekingReader(io.BytesIO(data), validate_crcs=True).iter_messages()) == sum(
        len(v) for v in by_topic.values()
    )
    assert summary.statistics.message_count == sum(len(v) for v in by_topic.values())
    return summary, by_topic, meta


def test_order_sweep_export_has_record_tracks_curves_and_result(api: httpx.Client):
    rec = arx_record(n=1500, seed=21)
    rid = upload_json(api, rec)["id"]
    job = wait_for(api, submit(api, rid, params={"max_order": 5})["id"])
    r = api.get(f"/v1/jobs/{job['id']}/export", params={"format": "mcap"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-mcap"
    _, topics, meta = read_back(r.content)
    assert meta["job"] == {"job_id": job["id"], "kind": "order_sweep", "record_id": rid}
    samples = topics["/record"]
    assert len(samples) == 1500
    assert [b["u"] for _, b in samples] == rec["channels"]["u"]  # the numbers uploaded, bit for bit
    assert samples[10][0] == round(10 * 0.01 * 1e9) and samples[10][1]["t"] == 10 * 0.01
    curves = {c["name"]: c for c in api.get(f"/v1/jobs/{job['id']}/curves").json()["curves"]}
    for name, c in curves.items():
        if c["x_label"] == "time":
            assert len(topics[f"/tracks/{name}"]) == c["n_points"], name
        else:
            [(_, body)] = topics[f"/curves/{name}"]
            assert len(body[c["x_label"]]) == c["n_points"] and set(c["series"]) <= set(body), name
    full = api.get(f"/v1/jobs/{job['id']}/curves/residuals").json()
    track = topics["/tracks/residuals"]
    assert [b["residual"] for _, b in track] == full["series"]["residual"]
    [(_, result)] = topics["/result"]
    assert result == api.get(f"/v1/jobs/{job['id']}/result").json()


def test_closed_loop_export_has_the_modal_tracks_and_cli_writes_it(stack: Stack, api: httpx.Client, tmp_path):
    arm = two_link_arm(0, snr=50, n_samples=1500)
    channels = {f"r{i}": arm.r[:, i].tolist() for i in range(2)} | {
        f"y{i}": arm.y[:, i].tolist() for i in range(4)
    }
    rid = upload_json(api, {"name": "arm", "dt": arm.dt, "channels": channels})["id"]
    r = api.post(
        "/v1/jobs",
        json={
            "kind": "closed_loop_subspace",
            "record_id": rid,
            "outputs": ["y0", "y1", "y2", "y3"],
            "references": ["r0", "r1"],
            "params": {"order": 4, "hankel_rows": 10},
        },
    )
    assert r.status_code == 202, r.text
    job = wait_for(api, r.json()["id"], timeout=180)
    assert job["status"] == "succeeded", job
    out = tmp_path / "arm.mcap"
    cli = subprocess.run(
        [sys.executable, "-m", "sysid_client.cli", "--url", stack.url, "export", job["id"], "-o", str(out)],
        capture_output=True,
        text=True,
    )
    assert cli.returncode == 0, cli.stderr
    _, topics, _ = read_back(Path(out).read_bytes())
    freq = topics["/tracks/frequency"]
    assert len(freq) == 1500 and set(freq[0][1]) == {"t", "mode_1", "mode_2"}
    settled = [b["mode_1"] for _, b in freq if b["mode_1"] is not None]
    assert settled and np.all(np.isfinite(settled))
    assert len(topics["/record"]) == 1500 and {"r0", "y3"} <= set(topics["/record"][0][1])


def test_export_before_the_job_finished_is_a_409(api: httpx.Client, good_record: dict):
    job = submit(api, good_record["id"], kind="sleep", params={"seconds": 5, "steps": 5})
    r = api.get(f"/v1/jobs/{job['id']}/export")
    assert r.status_code == 409 and r.headers["content-type"].startswith("application/problem+json")
    api.post(f"/v1/jobs/{job['id']}/cancel")
