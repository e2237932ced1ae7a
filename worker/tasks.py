"""The RQ job function: ``run_job(job_id, attempt)`` runs one attempt of one job of any kind.

Load the job document and the record, call the kind's ``compute``, turn the result into the result
document, curves and artifacts, assemble them in a temporary directory and install it atomically,
then mark the job ``succeeded``. A failure inside the kind ends the job ``failed`` with a problem
document; the worker lives on. RQ's ``JobTimeoutException`` is recorded and re-raised, never swallowed.
Attempts are fenced: an attempt that is no longer the job's current one writes nothing.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import redis
from pydantic import BaseModel
from rq.timeouts import JobTimeoutException

from service import notify
from service import queue as q
from service.jobs import is_current, job_problem, now_iso, timeout_problem
from service.kinds import Curve, JobCanceled, JobContext, get_kind
from service.settings import get_settings
from service.storage import NotFound, Storage, atomic_write_bytes

log = logging.getLogger("sysid.worker")

_storage: Storage | None = None


def storage() -> Storage:
    global _storage
    root = get_settings().data_dir
    if _storage is None or _storage.root != root.resolve():
        _storage = Storage(root)
    return _storage


class _RecordDeleted(LookupError):  # noqa: N818
    """The job's record was deleted before the job could load it."""


class _Superseded(Exception):  # noqa: N818
    """This attempt is no longer the job's current one (re-queued, canceled or finished elsewhere)."""


def _versions() -> dict[str, str]:
    import service
    import sysid

    return {"version": sysid.__version__, "service_version": service.__version__}


def run_job(job_id: str, attempt: int) -> dict[str, Any]:
    """Run attempt ``attempt`` of job ``job_id`` (the RQ entry point; JSON-serialisable return)."""
    st = storage()
    t_start = time.monotonic()
    try:
        doc = st.update_job(job_id, lambda d: _mark_running(d, attempt), fsync=False)
    except (_Superseded, NotFound):
        return _outcome(job_id, attempt, "superseded")
    _announce(doc)
    report = _ProgressReport(st, doc, attempt)
    try:
        kind = get_kind(doc["kind"])
        if kind is None:
            raise LookupError(f"this worker does not know job kind {doc['kind']!r}")
        ctx = _context(st, doc, kind.params_model, report)
        report(0.05, "computing")
        result = kind.compute(ctx)
        report(0.8, "building curves")
        body = kind.document(result)
        curves = kind.curves(result, ctx)
        artifacts = kind.artifacts(result, ctx)
        report(0.9, "writing results", force=True)
        elapsed = time.monotonic() - t_start
        document = _result_document(doc, body, elapsed)
        tmp = st.new_output_dir()
        try:
            _write_outputs(tmp, document, curves, artifacts)
            _finish(
                st,
                job_id,
                attempt,
                "succeeded",
                tmp=tmp,
                elapsed=elapsed,
                curves=[c.name for c in curves],
                artifacts=sorted(artifacts),
            )
        finally:
            st.discard(tmp)
        return _outcome(job_id, attempt, "succeeded")
    except JobTimeoutException:
        _finish(st, job_id, attempt, "failed", error=timeout_problem(get_settings().job_timeout_s))
        raise  # RQ must see its own timeout (never swallowed)
    except JobCanceled:
        return _outcome(job_id, attempt, "canceled")
    except _Superseded:
        return _outcome(job_id, attempt, "superseded")
    except _RecordDeleted as exc:
        error = job_problem(
            "Record deleted",
            f"record {exc} was deleted before the job ran; upload the record again and resubmit the job",
            "record-deleted",
            status=410,
            record_id=str(exc),
        )
        _finish(st, job_id, attempt, "failed", error=error)
        return _outcome(job_id, attempt, "failed")
    except Exception as exc:  # the kind failed: the job fails, the worker lives on
        log.warning("job %s attempt %s failed: %s", job_id, attempt, exc)
        error = job_problem(
            "Job failed",
            f"{type(exc).__name__}: {exc}",
            "job-failed",
            status=422,
            exception=type(exc).__name__,
            traceback=traceback.format_exc(limit=5),
        )
        _finish(st, job_id, attempt, "failed", error=error)
        return _outcome(job_id, attempt, "failed")


def _outcome(job_id: str, attempt: int, outcome: str) -> dict[str, Any]:
    """What ``run_job`` returns to RQ (never read back: the job document holds the outcome)."""
    return {"job_id": job_id, "attempt": attempt, "outcome": outcome}


def _mark_running(doc: dict[str, Any], attempt: int) -> dict[str, Any]:
    """The job document as this attempt starts running (``_Superseded`` if it is not the current one)."""
    if not is_current(doc, attempt):
        raise _Superseded
    ts = now_iso()
    doc.update(
        status="running",
        started_at=doc.get("started_at") or ts,
        updated_at=ts,
        progress={"fraction": 0.0, "stage": "loading record"},
        runner={
            "host": socket.gethostname(),
            "pid": os.getpid(),
            "worker_pid": os.getppid(),
            "rq_worker": os.environ.get("RQ_WORKER_ID"),
        },
    )
    return doc


class _ProgressReport:
    """``JobContext.report``: progress to the broker at most every 0.2 s, a cancel check every 0.05 s.

    Progress is kept in the broker (``service.notify``), not in the job document; a job shorter than
    0.2 s publishes none. Raises ``JobCanceled`` once the client canceled, ``_Superseded`` once the
    attempt is no longer current (both read from the job document).
    """

    def __init__(self, st: Storage, doc: dict[str, Any], attempt: int) -> None:
        self.st = st
        self.job_id = doc["id"]
        self.tenant = doc.get("tenant")
        self.attempt = attempt
        self.last_write = self.last_check = time.monotonic()

    def __call__(self, fraction: float, stage: str, *, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self.last_check < 0.05:
            return
        self.last_check = now
        self._check()
        if now - self.last_write < 0.2:
            return
        self.last_write = now
        with contextlib.suppress(redis.RedisError, OSError, RuntimeError):
            notify.report_progress(
                q.connection(), self.job_id, self.attempt, fraction, stage, tenant=self.tenant
            )

    def _check(self) -> None:
        try:
            doc = self.st.load_job(self.job_id)
        except (NotFound, ValueError):
            raise _Superseded from None
        if doc["status"] == "canceled":
            raise JobCanceled
        if not is_current(doc, self.attempt):
            raise _Superseded


def _context(
    st: Storage, doc: dict[str, Any], params_model: type[BaseModel], report: Callable[[float, str], None]
) -> JobContext:
    """The kind's view of the job: the record's arrays and time base, the channels, the params."""
    try:
        arrays = st.record_arrays(doc["record_id"])
        summary = st.record_summary(doc["record_id"])
    except NotFound:
        raise _RecordDeleted(doc["record_id"]) from None
    params = params_model(**doc["params"])

    def load(record_id: str) -> tuple[dict[str, Any], dict[str, Any]]:  # a validation record
        try:
            return st.record_arrays(record_id), st.record_summary(record_id)
        except NotFound:
            raise _RecordDeleted(record_id) from None

    return JobContext(
        job_id=doc["id"],
        record_id=doc["record_id"],
        dt=summary["dt"],
        t0=summary["t0"],
        channels=arrays,
        inputs=doc["inputs"],
        outputs=doc["outputs"],
        references=doc["references"],
        params=params,
        report=report,
    ).with_validation(doc.get("validation"), load)


def _result_document(doc: dict[str, Any], body: dict[str, Any], elapsed: float) -> dict[str, Any]:
    """The kind's document under the envelope every result carries (JSON-ready)."""
    from sysid._jsonable import jsonable

    envelope = {
        "kind": doc["kind"],
        "job_id": doc["id"],
        "record_id": doc["record_id"],
        "channels": {"inputs": doc["inputs"], "outputs": doc["outputs"], "references": doc["references"]},
        "params": doc["params"],
        "elapsed_s": elapsed,
        **_versions(),
    }
    clash = sorted(set(envelope) & set(body))
    if clash:
        raise RuntimeError(f"kind {doc['kind']} result document uses envelope keys {clash}")
    return jsonable({**envelope, **body})


def _write_outputs(
    tmp: Path, document: dict[str, Any], curves: list[Curve], artifacts: dict[str, bytes]
) -> None:
    """Write the result document, curves and artifacts into the output directory ``tmp`` (fsynced)."""
    atomic_write_bytes(tmp / "result.json", json.dumps(document, allow_nan=False).encode(), fsync=False)
    for c in curves:
        atomic_write_bytes(tmp / "curves" / f"{c.name}.npz", c.to_npz_bytes(), fsync=False)
    for name, data in artifacts.items():
        atomic_write_bytes(tmp / "artifacts" / name, data, fsync=False)
    _fsync_tree(tmp)


def _announce(doc: dict[str, Any], *, terminal: bool = False) -> None:
    """Publish the stored state of the job (best effort: waiters fall back to reading the document)."""
    with contextlib.suppress(redis.RedisError, OSError, RuntimeError):
        conn = q.connection()
        if terminal:
            notify.finish(conn, doc)
        else:
            notify.publish(conn, notify.JobEvent.from_doc(doc))


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            fd = os.open(os.path.join(dirpath, f), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _finish(
    st: Storage,
    job_id: str,
    attempt: int,
    status: str,
    *,
    tmp: Path | None = None,
    elapsed: float | None = None,
    curves: list[str] | None = None,
    artifacts: list[str] | None = None,
    error: dict[str, Any] | None = None,
) -> None:
    """Make the attempt's outcome the job's, unless the attempt was superseded (then discard it)."""

    def change(doc: dict[str, Any]) -> dict[str, Any] | None:
        if not is_current(doc, attempt):
            return None
        if tmp is not None:
            st.install_outputs(job_id, tmp)
        ts = now_iso()
        doc.update(
            status=status,
            finished_at=ts,
            updated_at=ts,
            error=error,
            elapsed_s=elapsed,
            curves=curves or [],
            artifacts=artifacts or [],
            progress={
                "fraction": 1.0 if status == "succeeded" else doc["progress"]["fraction"],
                "stage": "done" if status == "succeeded" else status,
            },
        )
        return doc

    try:
        doc = st.update_job(job_id, change)
    except NotFound:
        return
    if doc["status"] == status:
        _announce(doc, terminal=True)
    with contextlib.suppress(Exception):  # the reaper also drops terminal jobs from the set
        q.deactivate(job_id)
