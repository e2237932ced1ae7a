"""The job function without a broker: outcomes, fencing of stale attempts, and the timeout re-raise."""

from __future__ import annotations

import errno
import json
import os
import time
import zipfile

import numpy as np
import pytest
from rq.timeouts import JobTimeoutException

import service.kinds as kinds
from service.jobs import new_job_doc
from service.kinds.base import Curve, JobKind
from service.kinds.testing import SleepParams
from service.settings import get_settings
from service.storage import Storage
from worker import tasks


@pytest.fixture
def st(tmp_path, monkeypatch):
    monkeypatch.setenv("SYSID_DATA_DIR", str(tmp_path))
    monkeypatch.delenv("REDIS_URL", raising=False)
    get_settings.cache_clear()
    storage = Storage(tmp_path)
    storage.save_record(
        "rec_1",
        {"id": "rec_1", "dt": 0.1, "t0": 0.0, "n_samples": 50, "channels": [{"name": "y"}]},
        [np.arange(50.0)],
    )
    yield storage
    get_settings.cache_clear()


def _kind(monkeypatch, compute):
    kind = JobKind(
        name="probe",
        summary="",
        params_model=SleepParams,
        compute=compute,
        document=lambda r: {"value": r},
        curves=lambda r, ctx: [Curve("c", "time", np.arange(3.0), {"v": np.array([1.0, np.nan, 3.0])})],
    )
    monkeypatch.setattr(kinds, "get_kind", lambda name: kind)
    monkeypatch.setattr(tasks, "get_kind", lambda name: kind)


def _job(st, attempt=1):
    doc = new_job_doc("job_1", "probe", "rec_1", [], ["y"], [], {}, None)
    doc["attempt"] = attempt
    st.create_job(doc)


def test_success_writes_result_and_curves(st, monkeypatch):
    _kind(monkeypatch, lambda ctx: float(ctx.y.sum()))
    _job(st)
    assert tasks.run_job("job_1", 1)["outcome"] == "succeeded"
    doc = st.load_job("job_1")
    assert doc["status"] == "succeeded" and doc["curves"] == ["c"] and doc["progress"]["fraction"] == 1.0
    res = json.loads(st.result_bytes("job_1"))
    assert res["value"] == 1225.0 and res["kind"] == "probe" and res["channels"]["outputs"] == ["y"]
    assert Curve.load(st.curve_file("job_1", "c")).series["v"][2] == 3.0


def test_the_outcome_is_one_durable_write(st, monkeypatch):
    """Document and outputs go into one bundle with one fsync; job.json is not rewritten after it."""
    _kind(monkeypatch, lambda ctx: float(ctx.y.sum()))
    _job(st)
    fsyncs = []
    real_fsync = os.fsync

    def counting_fsync(fd: int) -> None:
        fsyncs.append(os.readlink(f"/proc/self/fd/{fd}"))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", counting_fsync)
    assert tasks.run_job("job_1", 1)["outcome"] == "succeeded"
    assert len(fsyncs) == 1 and fsyncs[0].endswith(".zip"), fsyncs
    assert sorted(p.name for p in st.job_dir("job_1").iterdir()) == [".lock", "job.json", "outcome.zip"]
    assert not list((st.root / "tmp").iterdir())
    on_disk = json.loads((st.job_dir("job_1") / "job.json").read_text())
    doc = st.load_job("job_1")  # from the bundle
    assert on_disk["status"] == "queued" and doc["status"] == "succeeded"  # too short to be marked running
    assert doc["runner"]["pid"] == os.getpid() and doc["started_at"] <= doc["finished_at"]
    with zipfile.ZipFile(st.job_dir("job_1") / "outcome.zip") as z:
        assert z.testzip() is None and z.namelist()[0] == "job.json"
        assert json.loads(z.read("job.json")) == doc
    # job.json damaged or empty (a crash while it was written): the bundle still answers
    (st.job_dir("job_1") / "job.json").write_text("")
    assert st.load_job("job_1") == doc
    # a later change of the document is written from the bundle's: job.json is terminal from then on
    st.update_job("job_1", lambda d: {**d, "note": "kept"})
    on_disk = json.loads((st.job_dir("job_1") / "job.json").read_text())
    assert on_disk == {**doc, "note": "kept"} == st.load_job("job_1")
    # ... and a cancel finds it terminal
    assert st.update_job("job_1", lambda d: None if d["status"] == "succeeded" else {**d, "status": "x"}) == \
        {**doc, "note": "kept"}


class _Broker:
    """What the attempt sends to the broker, in order: events published, progress, the outcome."""

    def __init__(self, monkeypatch):
        self.log = []
        broker = self

        class Pipe:
            def __enter__(self):
                return self

            def __exit__(self, *exc):
                return False

            def srem(self, *args):
                pass

            def execute(self):
                broker.log.append(("outcome",))

        class Client:
            def pipeline(self, transaction=True):
                return Pipe()

        monkeypatch.setattr(tasks.q, "connection", lambda: Client())
        log = self.log
        monkeypatch.setattr(tasks.notify, "publish", lambda conn, event: log.append(("event", event.status)))
        monkeypatch.setattr(tasks.notify, "report_progress", lambda *a, **kw: log.append(("progress",)))
        monkeypatch.setattr(tasks.notify, "finish", lambda *a, **kw: None)


def test_a_short_job_is_not_marked_running(st, monkeypatch):
    """A job that ends within RUNNING_AFTER_S goes from queued to its outcome: no running write, no
    running event, and none left to come after the outcome."""
    broker = _Broker(monkeypatch)
    writes = []
    real = Storage._write_job_doc
    monkeypatch.setattr(
        Storage, "_write_job_doc", lambda self, *a, **kw: writes.append(a) or real(self, *a, **kw)
    )
    _kind(monkeypatch, lambda ctx: 1.0)
    _job(st)
    assert tasks.run_job("job_1", 1)["outcome"] == "succeeded"
    time.sleep(tasks.RUNNING_AFTER_S + 0.1)  # past the mark's time: it was dropped with the outcome
    assert broker.log == [("outcome",)] and writes == []
    assert json.loads((st.job_dir("job_1") / "job.json").read_text())["status"] == "queued"


def test_a_longer_job_is_marked_running_while_it_computes_before_its_progress(st, monkeypatch):
    """Past RUNNING_AFTER_S the mark is written by the process's mark thread even while the job is
    inside one long call, and goes out before the job's first progress and its outcome."""
    broker = _Broker(monkeypatch)
    seen = {}

    def compute(ctx):
        time.sleep(tasks.RUNNING_AFTER_S + 0.15)  # one long call: no progress step meanwhile
        seen["doc"] = st.load_job("job_1")
        seen["log"] = list(broker.log)
        ctx.progress(0.5, "half")
        return 1.0

    _kind(monkeypatch, compute)
    _job(st)
    assert tasks.run_job("job_1", 1)["outcome"] == "succeeded"
    running = seen["doc"]
    assert running["status"] == "running" and running["progress"] == {"fraction": 0.05, "stage": "computing"}
    assert running["runner"]["pid"] == os.getpid() and seen["log"] == [("event", "running")]
    assert broker.log[:2] == [("event", "running"), ("progress",)] and broker.log[-1] == ("outcome",)
    assert ("event", "running") not in broker.log[1:], broker.log
    doc = st.load_job("job_1")
    assert doc["started_at"] == running["started_at"] and doc["runner"] == running["runner"]


def test_a_mark_due_at_the_first_progress_is_written_first(st, monkeypatch):
    """A progress step past RUNNING_AFTER_S writes the mark itself if the thread has not yet; the
    running event carries that step's progress, which is not published a second time (a client sees
    every progress once, increasing: api_tests/test_events.py), and the next step's is."""
    broker = _Broker(monkeypatch)
    _job(st)
    report = tasks._ProgressReport(st, st.load_job("job_1"), 1)
    mark = tasks._RunningMark()
    monkeypatch.setattr(tasks, "_RUNNING_MARK", mark)
    mark.arm(lambda: tasks._mark_running(st, "job_1", 1, {"started_at": "t", "runner": {}}, report), 60)
    report.started -= tasks.RUNNING_AFTER_S
    report(0.3, "fitting")
    assert broker.log == [("event", "running")]
    assert st.load_job("job_1")["progress"] == {"fraction": 0.3, "stage": "fitting"}
    report(0.6, "simulating")
    assert broker.log == [("event", "running"), ("progress",)]
    mark.disarm()


def test_failed_job_shows_a_problem_with_an_error_id_and_logs_the_traceback(st, monkeypatch, caplog):
    def boom(ctx):
        raise ValueError("cannot read /opt/site-packages/sysid/secret_place.py at line 3")

    _kind(monkeypatch, boom)
    _job(st)
    with caplog.at_level("ERROR", logger="sysid.worker"):
        assert tasks.run_job("job_1", 1)["outcome"] == "failed"
    err = st.load_job("job_1")["error"]
    assert set(err) == {"type", "title", "status", "detail", "exception", "error_id"}
    assert err["detail"] == "ValueError: cannot read <path> at line 3"
    logged = [r for r in caplog.records if err["error_id"] in r.getMessage()]
    assert logged and "Traceback" in caplog.text and "secret_place.py" in caplog.text


def test_failure_becomes_a_problem(st, monkeypatch):
    def boom(ctx):
        raise np.linalg.LinAlgError("Singular matrix")

    _kind(monkeypatch, boom)
    _job(st)
    assert tasks.run_job("job_1", 1)["outcome"] == "failed"
    err = st.load_job("job_1")["error"]
    assert (
        err["title"] == "Job failed"
        and "Singular matrix" in err["detail"]
        and err["exception"] == "LinAlgError"
    )


def test_timeout_is_recorded_and_reraised(st, monkeypatch):
    def slow(ctx):
        raise JobTimeoutException("Task exceeded maximum timeout value")

    _kind(monkeypatch, slow)
    _job(st)
    with pytest.raises(JobTimeoutException):
        tasks.run_job("job_1", 1)
    assert st.load_job("job_1")["error"]["type"].endswith("job-timeout")


def test_stale_attempt_writes_nothing(st, monkeypatch):
    _kind(monkeypatch, lambda ctx: 1.0)
    _job(st, attempt=2)
    assert tasks.run_job("job_1", 1)["outcome"] == "superseded"
    assert st.load_job("job_1")["status"] == "queued"
    assert sorted(p.name for p in st.job_dir("job_1").iterdir()) == [".lock", "job.json"]


def test_cancel_is_noticed_at_a_progress_step(st, monkeypatch):
    def cancel_midway(ctx):
        st.update_job("job_1", lambda d: {**d, "status": "canceled"})
        time.sleep(0.06)  # the cancel check runs at most every 0.05 s
        ctx.progress(0.5, "half")
        raise AssertionError("progress() should have raised JobCanceled")

    _kind(monkeypatch, cancel_midway)
    _job(st)
    assert tasks.run_job("job_1", 1)["outcome"] == "canceled"
    assert st.load_job("job_1")["status"] == "canceled"


def test_a_new_stage_is_published_at_once_within_the_throttle(st, monkeypatch):
    published = []
    monkeypatch.setattr(tasks.q, "connection", lambda: "broker")
    monkeypatch.setattr(
        tasks.notify, "report_progress", lambda conn, job_id, attempt, f, stage, **kw: published.append(stage)
    )
    _job(st)
    report = tasks._ProgressReport(st, st.load_job("job_1"), 1)
    report(0.05, "quick")  # the first 0.2 s: nothing goes out (short jobs publish nothing)
    time.sleep(0.25)
    report(0.1, "first")
    report(0.2, "long step")  # within 0.2 s of the last one, but a new stage
    report(0.25, "long step")  # the same stage within 0.2 s: not published
    assert published == ["first", "long step"]


def test_a_full_disk_sends_the_attempt_back_not_to_failed(st, monkeypatch):
    """ENOSPC while writing the outputs is not the job's fault: the attempt raises (RQ records it failed,
    the reaper queues the next attempt, up to SYSID_MAX_ATTEMPTS) and the job is not ended ``failed``."""
    _kind(monkeypatch, lambda ctx: 1.0)
    _job(st)

    def full(*a, **kw):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Storage, "_install_outcome", full)
    with pytest.raises(OSError, match="No space left"):
        tasks.run_job("job_1", 1)
    doc = st.load_job("job_1")
    assert doc["status"] == "queued" and doc["error"] is None  # the reaper's to re-queue
    assert list((st.root / "tmp").iterdir()) == []  # nothing half-written left behind


def test_a_job_reads_its_document_only_to_start_to_mark_it_running_and_to_end_it(st, monkeypatch):
    """The cancel checks compare the document's stamp with the one taken as the attempt read it or wrote
    its running mark: a job nobody touched reads its document three times (to start, and under the lock
    to mark it running and to end it), however many steps it has."""
    reads = []
    real = Storage.load_job
    monkeypatch.setattr(Storage, "load_job", lambda self, job_id: reads.append(job_id) or real(self, job_id))

    def steps(ctx):
        for i in range(5):
            time.sleep(0.06)  # past the 0.05 s between checks
            ctx.progress(i / 5, f"step {i}")
        return 1.0

    _kind(monkeypatch, steps)
    _job(st)
    assert tasks.run_job("job_1", 1)["outcome"] == "succeeded"
    assert reads == ["job_1", "job_1", "job_1"]
