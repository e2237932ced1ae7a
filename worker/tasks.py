"""The RQ job function: ``run_job(job_id, attempt)`` runs one attempt of one job of any kind.

In an RQ worker, ``run_job`` hands the attempt to the worker's executor process and waits
(``worker/executor.py``); the executor runs :func:`run_attempt`: load the record, call the kind's
``compute``, turn the result into the result document, curves and artifacts, and install them with the
``succeeded`` document in one durable write (``Storage.update_job(..., outputs=...)``). A job that runs
longer than ``RUNNING_AFTER_S`` is marked running on the way (a document write without fsync, and the
running event); progress goes to the broker (``service/notify.py``), not to the document. A failure
inside the kind ends the job ``failed`` with a problem document (``title``, ``detail`` without file
paths, ``error_id``; the traceback goes to the worker log under that id); the worker lives on. RQ's
``JobTimeoutException`` is recorded and re-raised, never swallowed. Attempts are fenced: an attempt that is
no longer the job's current one writes nothing.

The executor keeps the records it loaded (:class:`RecordCache`, bounded by ``SYSID_RECORD_CACHE_BYTES``):
a stored record never changes, so a stat of its files tells whether the copy in memory is still the
record (a deleted record is gone at once).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

import numpy as np
import orjson
import redis
from pydantic import BaseModel
from rq.timeouts import JobTimeoutException

from service import notify
from service import queue as q
from service.diskspace import is_disk_full
from service.jobs import (
    in_channel_terms,
    is_current,
    is_terminal,
    job_problem,
    now_iso,
    timeout_problem,
    without_paths,
)
from service.kinds import JobCanceled, JobContext, get_kind
from service.settings import get_settings
from service.storage import JobOutputs, NotFound, Storage
from worker.executor import ExecutorLostError, answer_now
from worker.executor import active as active_executor

log = logging.getLogger("sysid.worker")

_storage: Storage | None = None


def storage() -> Storage:
    global _storage
    root = get_settings().data_dir
    if _storage is None or _storage.root != root.resolve():
        _storage = Storage(root)
    return _storage


class RecordCache:
    """Records loaded by this process, least recently used dropped first beyond ``max_bytes``.

    An entry is the record's channel arrays (read-only) and summary, with the version of its files it
    was read from (:meth:`Storage.record_version`): a lookup stats the files and reads the record again
    if they changed, and raises ``NotFound`` at once if the record was deleted.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        # (data dir, record id) -> (version, arrays, summary, bytes)
        self._entries: OrderedDict[tuple[str, str], tuple[Any, dict[str, np.ndarray], dict[str, Any], int]]
        self._entries = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, st: Storage, record_id: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The record's arrays and summary (``NotFound`` if there is no such record)."""
        version = st.record_version(record_id)  # NotFound if the record is gone
        key = (str(st.root), record_id)
        with self._lock:
            entry = self._entries.get(key)
            if entry is not None and entry[0] == version:
                self._entries.move_to_end(key)
                self.hits += 1
                return entry[1], entry[2]
        self.misses += 1
        summary = st.record_summary(record_id)
        arrays = st.record_arrays(record_id)
        if st.record_version(record_id) != version:  # replaced while it was read: do not keep it
            return arrays, summary
        size = sum(a.nbytes for a in arrays.values())
        for a in arrays.values():
            a.flags.writeable = False  # shared by the jobs that follow: a kind must not write its input
        with self._lock:
            old = self._entries.pop(key, None)
            if old is not None:
                self._bytes -= old[3]
            if size <= self.max_bytes:
                self._entries[key] = (version, arrays, summary, size)
                self._bytes += size
                while self._bytes > self.max_bytes:
                    _, dropped = self._entries.popitem(last=False)
                    self._bytes -= dropped[3]
        return arrays, summary

    def clear(self) -> None:
        with self._lock:
            self._entries.clear()
            self._bytes = 0


_records: RecordCache | None = None


def records() -> RecordCache:
    """This process's record cache."""
    global _records
    if _records is None:
        _records = RecordCache(get_settings().record_cache_bytes)
    return _records


class _RecordDeleted(LookupError):  # noqa: N818
    """The job's record was deleted before the job could load it."""


class _Superseded(Exception):  # noqa: N818
    """This attempt is no longer the job's current one (re-queued, canceled or finished elsewhere)."""


def _versions() -> dict[str, str]:
    import service
    import sysid

    return {"version": sysid.__version__, "service_version": service.__version__}


def run_job(job_id: str, attempt: int) -> dict[str, Any]:
    """Run attempt ``attempt`` of job ``job_id``: the RQ entry point (JSON-serialisable return).

    In an RQ worker the attempt runs in the worker's executor process (``worker/executor.py``); this
    function waits for it there. Elsewhere (tests, a notebook) it runs inline (:func:`run_attempt`).
    """
    executor = active_executor()
    if executor is None:
        return run_attempt(job_id, attempt)
    try:
        return executor.run(job_id, attempt)
    except JobTimeoutException:  # RQ's alarm in this process; the executor process was killed
        _finish(storage(), job_id, attempt, "failed", error=timeout_problem(get_settings().job_timeout_s))
        raise  # RQ must see its own timeout (never swallowed)
    except ExecutorLostError:
        try:
            doc = storage().load_job(job_id)
        except NotFound:
            return _outcome(job_id, attempt, "superseded")
        if doc["status"] == "canceled":  # the cancel killed the executor process, as it should
            return _outcome(job_id, attempt, "canceled")
        if not is_current(doc, attempt):
            return _outcome(job_id, attempt, "superseded")
        raise  # killed from outside (OOM ...): RQ marks the attempt failed, the reaper re-runs it


def run_attempt(job_id: str, attempt: int) -> dict[str, Any]:
    """Run attempt ``attempt`` of job ``job_id`` in this process (see the module docstring)."""
    st = storage()
    t_start = time.monotonic()
    stamp = st.job_stamp(job_id)  # before the read: a later write shows at the first cancel check
    try:
        doc = st.load_job(job_id)
    except NotFound:
        return _outcome(job_id, attempt, "superseded")
    if not is_current(doc, attempt):
        return _outcome(job_id, attempt, "superseded")
    report = _ProgressReport(st, doc, attempt, stamp=stamp)
    started = {"started_at": now_iso(), "runner": _runner()}
    _RUNNING_MARK.arm(lambda: _mark_running(st, job_id, attempt, started, report), RUNNING_AFTER_S)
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
        outputs = JobOutputs(
            result=_result_bytes(document),
            curves={c.name: c.to_npz_bytes() for c in curves},
            artifacts=artifacts,
        )
        _finish(
            st,
            job_id,
            attempt,
            "succeeded",
            outputs=outputs,
            elapsed=elapsed,
            curves=[c.name for c in curves],
            artifacts=sorted(artifacts),
            started=started,
            # the RQ worker records the outcome and takes its next job while the bundle's fsync runs
            installed=lambda doc: answer_now(_outcome(job_id, attempt, "succeeded")),
        )
        return _outcome(job_id, attempt, "succeeded")
    except JobTimeoutException:
        error = timeout_problem(get_settings().job_timeout_s)
        _finish(st, job_id, attempt, "failed", error=error, fraction=report.fraction, started=started)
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
        _finish(st, job_id, attempt, "failed", error=error, fraction=report.fraction, started=started)
        return _outcome(job_id, attempt, "failed")
    except Exception as exc:  # the kind failed: the job fails, the worker lives on
        if is_disk_full(exc):  # not the job's fault: RQ marks the attempt failed, the reaper re-queues it
            log.error("job %s attempt %s: storage full (%s); the attempt goes back to the queue", job_id,
                      attempt, exc)
            raise
        error_id = uuid.uuid4().hex[:16]
        log.error("job %s attempt %s failed (error_id %s)", job_id, attempt, error_id, exc_info=True)
        error = job_problem(
            "Job failed",
            without_paths(f"{type(exc).__name__}: {in_channel_terms(str(exc), doc)}"),
            "job-failed",
            status=422,
            exception=type(exc).__name__,
            error_id=error_id,
        )
        _finish(st, job_id, attempt, "failed", error=error, fraction=report.fraction, started=started)
        return _outcome(job_id, attempt, "failed")
    finally:
        _RUNNING_MARK.disarm()


def _outcome(job_id: str, attempt: int, outcome: str) -> dict[str, Any]:
    """What ``run_job`` returns to RQ (never read back: the job document holds the outcome)."""
    return {"job_id": job_id, "attempt": attempt, "outcome": outcome}


def _runner() -> dict[str, Any]:
    """Where the attempt runs (the job document's ``runner``)."""
    return {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "worker_pid": os.getppid(),
        "rq_worker": os.environ.get("RQ_WORKER_ID"),
    }


def _mark_running(
    st: Storage, job_id: str, attempt: int, started: dict[str, Any], report: _ProgressReport
) -> None:
    """Write the job document as running (no fsync) and publish the running event, unless the attempt
    is no longer the job's current one; the report's stamp follows the write (no re-read at its next
    cancel check)."""

    def change(doc: dict[str, Any]) -> dict[str, Any] | None:
        if not is_current(doc, attempt):
            return None
        doc.update(
            status="running",
            started_at=doc.get("started_at") or started["started_at"],
            updated_at=now_iso(),
            progress=report.progress,
            runner=started["runner"],
        )
        return doc

    def stored(doc: dict[str, Any]) -> None:
        report.stamp = st.job_stamp(job_id)
        report.published = doc["progress"]  # the running event carries it: not published again
        with contextlib.suppress(redis.RedisError, OSError, RuntimeError):  # best effort, as every event
            notify.publish(q.connection(), notify.JobEvent.from_doc(doc))

    with contextlib.suppress(NotFound):
        st.update_job(job_id, change, fsync=False, stored=stored)


# A job shows ``running`` (its document, the listing index, the running event) once it has run this long,
# and publishes progress only from then on: a shorter job goes from queued to its outcome without a
# document write or an event for its start (docs/throughput.md, "The running mark only for a job that
# runs a while").
RUNNING_AFTER_S = 0.2


class _RunningMark:
    """The running mark of the attempt in progress (:func:`_mark_running`), written by a thread of this
    process once the attempt has run for ``after_s``, or at once by :meth:`now` (before progress goes
    out). :meth:`disarm` (before the outcome is written) drops a mark not yet written and waits for one
    being written, so the running write and event come before the outcome's.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._due: tuple[float, Callable[[], None]] | None = None  # (monotonic deadline, the write)
        self._thread: threading.Thread | None = None
        self._sleeps_until: float | None = None  # when the thread wakes by itself (None: only if notified)

    def arm(self, write: Callable[[], None], after_s: float) -> None:
        """Have ``write`` run ``after_s`` from now unless :meth:`disarm` comes first."""
        with self._cond:
            deadline = time.monotonic() + after_s
            self._due = (deadline, write)
            if self._thread is None:
                self._thread = threading.Thread(target=self._serve, name="sysid-running-mark", daemon=True)
                self._thread.start()
            elif self._sleeps_until is None or deadline < self._sleeps_until:
                self._cond.notify()  # (otherwise it wakes before the deadline: no switch to it per job)

    def now(self) -> None:
        """Write the armed mark now, if it is armed."""
        with self._cond:
            self._write()

    def disarm(self) -> None:
        """Drop the armed mark (waits for one being written)."""
        with self._cond:
            self._due = None

    def _write(self) -> None:
        due, self._due = self._due, None
        if due is not None:
            try:
                due[1]()
            except Exception:  # the job goes on; its outcome is written as usual
                log.warning("the running mark could not be written", exc_info=True)

    def _serve(self) -> None:
        with self._cond:
            while True:
                if self._due is not None and self._due[0] <= time.monotonic():
                    self._write()
                self._sleeps_until = None if self._due is None else self._due[0]
                self._cond.wait(None if self._due is None else self._due[0] - time.monotonic())


_RUNNING_MARK = _RunningMark()


def _new_running_mark() -> None:
    """A forked child starts with a mark of its own (the parent's thread does not exist in it)."""
    global _RUNNING_MARK
    _RUNNING_MARK = _RunningMark()


os.register_at_fork(after_in_child=_new_running_mark)


class _ProgressReport:
    """``JobContext.report``: progress to the broker at most every 0.2 s within a stage (a new stage at
    once, after the first 0.2 s), a cancel check at most every 0.05 s (and when ``force``-d).

    Progress is kept in the broker (``service.notify``), not in the job document; a job shorter than
    ``RUNNING_AFTER_S`` publishes none, and the running mark goes out before the first progress. Raises
    ``JobCanceled`` once the client canceled, ``_Superseded`` once the attempt is no longer current (both
    read from the job document). A check costs a stat of the job document; the document is read only if
    it was rewritten since this attempt read it or wrote its running mark.
    """

    def __init__(
        self, st: Storage, doc: dict[str, Any], attempt: int, *, stamp: tuple[int, int, int] | None = None
    ) -> None:
        self.st = st
        self.job_id = doc["id"]
        self.tenant = doc.get("tenant")
        self.attempt = attempt
        self.fraction = 0.0  # the latest fraction reported (written with the outcome)
        self.started = self.last_write = time.monotonic()
        self.last_check = float("-inf")  # the first report checks
        self.last_stage = ""  # the stage last published
        # the progress last reported, as one object (the running mark's thread reads it), and the
        # progress last published (by a progress event or the running mark's)
        self.progress: dict[str, Any] = {"fraction": 0.0, "stage": "loading record"}
        self.published: dict[str, Any] | None = None
        # the version of the document last read (or written by this attempt's running mark)
        self.stamp = stamp

    def __call__(self, fraction: float, stage: str, *, force: bool = False) -> None:
        self.fraction, self.progress = fraction, {"fraction": fraction, "stage": stage}
        now = time.monotonic()
        new_stage = stage != self.last_stage
        if force or now - self.last_check >= 0.05:
            self.last_check = now
            self._check()
        elif not new_stage:
            return
        # a new stage goes out at once (a long step must not show the stage before it), except in a
        # job's first RUNNING_AFTER_S, so that short jobs publish nothing
        if now - self.started < RUNNING_AFTER_S or (not new_stage and now - self.last_write < 0.2):
            return
        self.last_write = now
        self.last_stage = stage
        _RUNNING_MARK.now()  # the running mark goes first
        if self.published == self.progress:
            return  # the running mark's event carried this progress
        self.published = self.progress
        with contextlib.suppress(redis.RedisError, OSError, RuntimeError):
            notify.report_progress(
                q.connection(), self.job_id, self.attempt, fraction, stage, tenant=self.tenant
            )

    def _check(self) -> None:
        stamp = self.st.job_stamp(self.job_id)  # taken before the read: a later write shows next time
        if stamp is not None and stamp == self.stamp:
            return  # nobody rewrote the document since the last check read it
        try:
            doc = self.st.load_job(self.job_id)
        except (NotFound, ValueError):
            raise _Superseded from None
        if doc["status"] == "canceled":
            raise JobCanceled
        if not is_current(doc, self.attempt):
            raise _Superseded
        self.stamp = stamp


def _context(
    st: Storage, doc: dict[str, Any], params_model: type[BaseModel], report: Callable[[float, str], None]
) -> JobContext:
    """The kind's view of the job: the record's arrays and time base, the channels, the params."""
    def load(record_id: str) -> tuple[dict[str, Any], dict[str, Any]]:
        try:
            return records().get(st, record_id)
        except NotFound:
            raise _RecordDeleted(record_id) from None

    arrays, summary = load(doc["record_id"])
    params = params_model(**doc["params"])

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
    """The kind's document under the envelope every result carries."""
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
    return {**envelope, **body}


def _result_bytes(document: dict[str, Any]) -> bytes:
    """The result document as JSON: orjson for plain values and numpy arrays (NaN and infinities become
    ``null``, as ``jsonable`` makes them), the ``jsonable`` walk only for what orjson cannot carry."""
    from sysid._jsonable import jsonable

    try:
        return orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)
    except (TypeError, orjson.JSONEncodeError):
        return json.dumps(jsonable(document), allow_nan=False).encode()


def _last_fraction(doc: dict[str, Any], fraction: float | None) -> float:
    """The progress an ending attempt reached: as it reported it, else as the broker holds it."""
    if fraction is None:
        with contextlib.suppress(redis.RedisError, OSError, RuntimeError):
            live = notify.live_progress(q.connection(), doc["id"])
            if live is not None and live.get("attempt") == doc["attempt"]:
                fraction = live["fraction"]
    return round(float(doc["progress"]["fraction"] if fraction is None else fraction), 4)


def _finish(
    st: Storage,
    job_id: str,
    attempt: int,
    status: str,
    *,
    outputs: JobOutputs | None = None,
    elapsed: float | None = None,
    curves: list[str] | None = None,
    artifacts: list[str] | None = None,
    error: dict[str, Any] | None = None,
    fraction: float | None = None,
    started: dict[str, Any] | None = None,
    installed: Callable[[dict[str, Any]], None] | None = None,
) -> None:
    """Make the attempt's outcome the job's, unless the attempt was superseded (then discard it).

    ``started``: the attempt's ``started_at`` and ``runner``, for a document the running mark did not
    reach (a job shorter than ``RUNNING_AFTER_S``). ``installed``: see ``Storage.update_job``.
    """
    _RUNNING_MARK.disarm()  # a running mark being written goes first

    def change(doc: dict[str, Any]) -> dict[str, Any] | None:
        if not is_current(doc, attempt):
            return None
        ts = now_iso()
        for key, value in (started or {}).items():
            if not doc.get(key):
                doc[key] = value
        doc.update(
            status=status,
            finished_at=ts,
            updated_at=ts,
            error=error,
            elapsed_s=elapsed,
            curves=curves or [],
            artifacts=artifacts or [],
            progress={
                "fraction": 1.0 if status == "succeeded" else _last_fraction(doc, fraction),
                "stage": "done" if status == "succeeded" else status,
            },
        )
        return doc

    def announce(doc: dict[str, Any]) -> None:
        # as soon as readers find the outcome (for a success: once the bundle is durable and indexed);
        # the terminal event also queues the webhook delivery (notify.finish; worker/webhooks.py sends it)
        with contextlib.suppress(redis.RedisError, OSError, RuntimeError):  # the reaper also deactivates it
            conn = q.connection()
            with conn.pipeline(transaction=False) as pipe:
                notify.finish(conn, doc, pipeline=pipe)
                pipe.srem(q.ACTIVE_SET, job_id)
                pipe.execute()

    try:
        doc = st.update_job(job_id, change, outputs=outputs, stored=announce, installed=installed)
    except NotFound:
        return
    if doc["status"] != status and is_terminal(doc):  # superseded by an ending (a cancel): not active
        with contextlib.suppress(redis.RedisError, OSError, RuntimeError):
            q.deactivate(job_id, q.connection())
