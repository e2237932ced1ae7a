"""Job documents: creation, the status state machine, and what the API shows.

A job document (``jobs/<id>/job.json``) is written by the API (create, cancel), by the worker running
it (running, progress, succeeded, failed) and by the reaper (re-queue after a dead worker). All writes
go through ``Storage.update_job`` (locked), and a terminal status is never overwritten.
"""

from __future__ import annotations

import re
import time
from datetime import UTC, datetime
from typing import Any

TERMINAL = frozenset({"succeeded", "failed", "canceled"})  # of the statuses in schemas.JobStatus


def now_iso() -> str:
    """The current UTC time as ISO 8601 with milliseconds (``2026-01-01T12:00:00.123Z``)."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def new_job_doc(
    job_id: str,
    kind: str,
    record_id: str,
    inputs: list[str],
    outputs: list[str],
    references: list[str],
    params: dict[str, Any],
    fingerprint: str | None,
) -> dict[str, Any]:
    ts = now_iso()
    return {
        "id": job_id,
        "kind": kind,
        "record_id": record_id,
        "inputs": inputs,
        "outputs": outputs,
        "references": references,
        "params": params,
        "status": "queued",
        "progress": {"fraction": 0.0, "stage": "queued"},
        "created_at": ts,
        "updated_at": ts,
        "started_at": None,
        "finished_at": None,
        "attempt": 1,
        "error": None,
        "cancel_requested": False,
        "elapsed_s": None,
        "curves": [],
        "artifacts": [],
        "created_ts": time.time(),
        "fingerprint": fingerprint,
        "rq_id": None,
        "runner": None,
    }


def public_view(doc: dict[str, Any]) -> dict[str, Any]:
    """The job as the API shows it (internal bookkeeping removed, links added)."""
    jid = doc["id"]
    out = {
        k: doc.get(k)
        for k in (
            "id",
            "kind",
            "record_id",
            "inputs",
            "outputs",
            "references",
            "params",
            "status",
            "progress",
            "created_at",
            "updated_at",
            "started_at",
            "finished_at",
            "attempt",
            "error",
            "cancel_requested",
            "elapsed_s",
            "curves",
            "artifacts",
        )
    }
    if doc.get("callback_url"):
        out["callback_url"] = doc["callback_url"]
        out["deliveries"] = doc.get("deliveries") or []
    links = {"self": f"/v1/jobs/{jid}", "record": f"/v1/records/{doc['record_id']}"}
    if doc["status"] == "succeeded":
        links["result"] = f"/v1/jobs/{jid}/result"
        links["curves"] = f"/v1/jobs/{jid}/curves"
    out["links"] = links
    return out


_STATUS_PHRASES = {
    "queued": "is queued",
    "running": "is running",
    "succeeded": "has succeeded",
    "failed": "has failed",
    "canceled": "was canceled",
}


def status_phrase(status: str) -> str:
    """The status as it reads after "job X": ``has succeeded``, ``was canceled``, ``is running``."""
    return _STATUS_PHRASES.get(status, f"is {status}")


def is_terminal(doc: dict[str, Any]) -> bool:
    return doc["status"] in TERMINAL


def is_current(doc: dict[str, Any], attempt: int) -> bool:
    """Whether ``attempt`` is the job's live attempt (not superseded by a re-run, a cancel or an outcome)."""
    return not is_terminal(doc) and doc.get("attempt") == attempt


def job_problem(title: str, detail: str, slug: str, *, status: int = 500, **ext: Any) -> dict[str, Any]:
    """A problem document stored as a failed job's ``error`` (``status``: the HTTP status it would have)."""
    from service.problems import TYPE_BASE

    return {"type": TYPE_BASE + slug, "title": title, "status": status, "detail": detail, **ext}


_ROLES = {"u": ("input", "inputs"), "y": ("output", "outputs"), "r": ("reference", "references")}
# the library's argument names as its messages use them: "u must vary", "r (channel 0) is ...",
# "input u is zero"; a letter followed by "(" or "=" (formulas such as u(t-d), r=2) is left alone
_LIBRARY_NAME = re.compile(
    r"\b(?:(?:input|output|reference) )?([uyr])(?: \(channel (\d+)\))?(?= (?:must|is|has|and|contains)\b)"
)


def in_channel_terms(message: str, doc: dict[str, Any]) -> str:
    """A library message with its argument names (``u``, ``y``, ``r``, ``u (channel 1)``) replaced by the
    job's channel names: ``u must vary`` -> ``input channel 'voltage' must vary``."""

    def name(m: re.Match[str]) -> str:
        role, key = _ROLES[m.group(1)]
        channels = doc.get(key) or []
        j = int(m.group(2)) if m.group(2) is not None else (0 if len(channels) == 1 else None)
        if j is None or j >= len(channels):
            return m.group(0)
        return f"{role} channel {channels[j]!r}"

    return _LIBRARY_NAME.sub(name, message)


def timeout_problem(timeout_s: int) -> dict[str, Any]:
    """The problem of a job that ran past ``SYSID_JOB_TIMEOUT_S``."""
    return job_problem(
        "Job timed out",
        f"the job ran longer than the time limit of {timeout_s} s (SYSID_JOB_TIMEOUT_S)",
        "job-timeout",
        status=504,
    )


_PATH = re.compile(r"(?<![\w.])(?:[A-Za-z]:)?(?:[/\\][\w.@+-]+){2,}[/\\]?")


def without_paths(text: str) -> str:
    """``text`` with file system paths replaced by ``<path>`` (what clients see names none)."""
    return _PATH.sub("<path>", text)[:2000]
