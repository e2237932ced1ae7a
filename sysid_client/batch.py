"""``sysid batch MANIFEST``: upload a manifest's records and submit its jobs, idempotently.

A manifest (YAML or JSON) lists records to upload and jobs on them::

    records:
      - {name: dryer, file: dryer.csv, dt: 0.08}      # file relative to the manifest
    jobs:
      - {kind: order_sweep, record: dryer, inputs: [u], outputs: [y], params: {max_order: 8}}
      - {kind: lp_check, record_id: rec_..., inputs: [u], outputs: [y]}

Rerunning it does not duplicate anything: the ids of uploaded records are kept in a state file beside the
manifest (``MANIFEST.state.json``) with a fingerprint of the file and its options, and reused while the
record still exists and the fingerprint matches; each job is submitted with an ``Idempotency-Key`` derived
from its resolved spec, so the service returns the job it created the first time.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

from sysid_client.client import Client, _spec
from sysid_client.errors import ApiError

RECORD_KEYS = {"name", "file", "dt", "t0", "time_column", "resample"}
JOB_KEYS = {
    "kind",
    "record",
    "record_id",
    "inputs",
    "outputs",
    "references",
    "params",
    "callback_url",
    "name",
}


def load_manifest(path: Path) -> dict[str, Any]:
    """The manifest at ``path`` (``.json``, else YAML), checked for shape; ``ValueError`` names a problem."""
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        doc = json.loads(text)
    else:
        try:
            import yaml
        except ImportError:  # pragma: no cover - pyyaml is optional for the client
            raise ValueError(
                "a YAML manifest needs pyyaml (pip install pyyaml), or write it as .json"
            ) from None
        doc = yaml.safe_load(text)
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: a manifest is a mapping with 'records' and/or 'jobs'")
    records, jobs = doc.get("records") or [], doc.get("jobs") or []
    names = set()
    for i, r in enumerate(records):
        if not isinstance(r, dict) or "name" not in r or "file" not in r:
            raise ValueError(f"{path}: records[{i}] needs 'name' and 'file'")
        if unknown := set(r) - RECORD_KEYS:
            raise ValueError(f"{path}: records[{i}] has unknown keys {sorted(unknown)}")
        names.add(r["name"])
    for i, j in enumerate(jobs):
        if not isinstance(j, dict) or "kind" not in j or ("record" not in j) == ("record_id" not in j):
            raise ValueError(
                f"{path}: jobs[{i}] needs 'kind' and one of 'record' (a manifest name) or 'record_id'"
            )
        if unknown := set(j) - JOB_KEYS:
            raise ValueError(f"{path}: jobs[{i}] has unknown keys {sorted(unknown)}")
        if "record" in j and j["record"] not in names:
            raise ValueError(
                f"{path}: jobs[{i}] names record {j['record']!r}, not in records {sorted(names)}"
            )
    return {"records": records, "jobs": jobs}


def _record_fingerprint(entry: dict[str, Any], data: bytes) -> str:
    options = {k: entry.get(k) for k in sorted(RECORD_KEYS - {"file"})}
    return hashlib.sha256(json.dumps(options, sort_keys=True).encode() + data).hexdigest()


def _load_state(path: Path) -> dict[str, Any]:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {"records": {}}


def _save_state(path: Path, state: dict[str, Any]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(state, f, indent=2)
    os.replace(tmp, path)


def _existing(client: Client, record_id: str) -> bool:
    try:
        client.record(record_id)
    except ApiError as exc:
        if exc.status == 404:
            return False
        raise
    return True


def run_manifest(
    client: Client, manifest: dict[str, Any], state_path: Path, base_dir: Path
) -> dict[str, Any]:
    """Upload what is not uploaded yet and submit every job; returns ``{"records": [...], "jobs": [...]}``.

    Parameters
    ----------
    client : Client
    manifest : dict
        As ``load_manifest`` returns it.
    state_path : Path
        The state file (record name -> id and fingerprint), rewritten after each upload.
    base_dir : Path
        What relative ``file`` paths are relative to.

    Returns
    -------
    dict
        ``records``: ``{name, id, reused}`` each; ``jobs``: the job documents, in manifest order.
    """
    state = _load_state(state_path)
    ids: dict[str, str] = {}
    records = []
    for entry in manifest["records"]:
        path = base_dir / entry["file"]
        fp = _record_fingerprint(entry, path.read_bytes())
        known = state["records"].get(entry["name"])
        reused = bool(known and known["fingerprint"] == fp and _existing(client, known["id"]))
        if reused:
            rid = known["id"]
        else:
            options = {k: entry[k] for k in ("dt", "t0", "time_column", "resample") if k in entry}
            rid = client.upload(path, name=entry["name"], **options)["id"]
            state["records"][entry["name"]] = {"id": rid, "fingerprint": fp}
            _save_state(state_path, state)
        ids[entry["name"]] = rid
        records.append({"name": entry["name"], "id": rid, "reused": reused})
    jobs = []
    for entry in manifest["jobs"]:
        rid = entry.get("record_id") or ids[entry["record"]]
        spec = _spec(
            entry["kind"],
            rid,
            entry.get("inputs", []),
            entry.get("outputs", []),
            entry.get("references", []),
            entry.get("params"),
            entry.get("callback_url"),
        )
        key = "batch-" + hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:40]
        job = client.submit(
            spec["kind"],
            rid,
            spec["inputs"],
            spec["outputs"],
            spec["references"],
            spec["params"],
            idempotency_key=key,
            callback_url=spec.get("callback_url"),
        )
        jobs.append(job)
    return {"records": records, "jobs": jobs}
