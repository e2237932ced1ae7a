"""The worker's warm-up: every kind's numba kernels have machine code before the worker takes jobs, a job
then compiles nothing, and a failing warm-up is logged without stopping the worker."""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from rq import Queue

from service.kinds import JobContext, JobKind, registry
from service.kinds.testing import SleepParams
from service.settings import Settings, get_settings
from worker import warmup


def _signatures() -> dict[str, int]:
    return {f"{d.__module__}.{d.__name__}": len(d.signatures) for d in warmup.numba_kernels()}


KERNELS = ("sysid.fmls._nb_core", "sysid.subspace._kernel.run_loop", "sysid.subspace._kernel.simulate",
           "sysid.subspace.realisation._track")


def _job_context(kind: JobKind, channels, inputs, outputs, references, params) -> JobContext:
    params = kind.params_model(**params)
    return JobContext("job", "rec", 0.01, 0.0, channels, inputs, outputs, references, params)


def _jobs_unlike_the_warm_up() -> list[tuple]:
    """Jobs unlike the warm-up's cases (lengths, channel counts, params)."""
    from sysid.subspace.examples import two_link_arm

    arm = two_link_arm(3, snr=30, n_samples=1200)
    rng = np.random.default_rng(7)
    u = rng.standard_normal(1500)
    y = np.convolve(u, [0.0, 1.0, 0.4])[:1500] + 0.1 * rng.standard_normal(1500)
    arm_channels = {f"r{i}": arm.r[:, i] for i in range(2)} | {f"y{i}": arm.y[:, i] for i in range(4)}
    arm_channels |= {f"u{i}": arm.u[:, i] for i in range(2)}
    return [
        ("order_sweep", {"u": u, "y": y}, ["u"], ["y"], [],
         {"max_order": 5, "estimator": "fmls", "noise_order": 2}),
        ("closed_loop_subspace", arm_channels, [], ["y0", "y1"], ["r0", "r1"],
         {"order": 2, "hankel_rows": 6, "tracker": "trend", "horizon": 3.0}),
        ("closed_loop_subspace", arm_channels, ["u0", "u1"], ["y0", "y1", "y2", "y3"], ["r0", "r1"],
         {"order": 4, "hankel_rows": 8, "tracker": "past", "b_route": "direct"}),
    ]


def measure_in_this_process() -> dict:
    """Signature counts of the sysid kernels before the warm-up, after it and after the other jobs, and
    the warm-up's report; meant for a fresh interpreter (``fresh`` below), where nothing ran before."""
    kinds = registry(Settings(test_kinds=False))
    out: dict = {"before": _signatures(), "threads_before": warmup.thread_count()}
    report = warmup.warm_up(kinds)
    out |= {"warmed": _signatures(), "report": dataclasses.asdict(report)}
    for name, ch, i, o, r, params in _jobs_unlike_the_warm_up():
        kinds[name].compute(_job_context(kinds[name], ch, i, o, r, params))
    out["after_jobs"] = _signatures()
    return out


@pytest.fixture(scope="module")
def fresh() -> dict:
    """``measure_in_this_process`` in a new interpreter: in this one earlier tests compiled the kernels."""
    code = "import json; from worker.tests.test_warmup import measure_in_this_process; " \
           "print(json.dumps(measure_in_this_process()))"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         cwd=Path(__file__).resolve().parents[2],
                         env=os.environ | {"OPENBLAS_NUM_THREADS": "1"})
    assert run.returncode == 0, run.stderr[-3000:]
    return json.loads(run.stdout.strip().splitlines()[-1])


def test_warm_up_gives_every_kind_kernel_machine_code(fresh):
    report = fresh["report"]
    assert report["failed"] == [] and len(report["ran"]) == len(warmup.CASES)
    assert report["threads"] == fresh["threads_before"]  # nothing left running that a fork would lose
    for kernel in KERNELS:  # absent before: its module not even imported yet
        assert fresh["before"].get(kernel, 0) == 0 and fresh["warmed"][kernel] >= 1, (kernel, fresh)
    ready = sum(1 for n in fresh["warmed"].values() if n)
    assert report["kernels_ready"] == ready and report["kernels_total"] == len(fresh["warmed"])


def test_a_job_after_the_warm_up_compiles_nothing(fresh):
    assert fresh["after_jobs"] == fresh["warmed"]


def _kind(name: str, compute) -> JobKind:
    return JobKind(name=name, summary="", params_model=SleepParams, compute=compute, curves=lambda r, c: [])


def test_a_failing_case_is_logged_and_the_others_still_run(caplog):
    calls: list[str] = []

    def broken(ctx: JobContext) -> None:
        raise FloatingPointError("kernel blew up")

    kinds = {"broken": _kind("broken", broken), "fine": _kind("fine", lambda ctx: calls.append(ctx.job_id))}
    cases = (warmup.WarmupCase("broken", outputs=("y",)), warmup.WarmupCase("fine", outputs=("y",)),
             warmup.WarmupCase("not_registered", outputs=("y",)))
    with caplog.at_level(logging.INFO, logger="sysid.warmup"):
        report = warmup.warm_up(kinds, cases)
    assert report.failed == ("broken{}",) and report.ran == ("fine{}",) and calls == ["warmup"]
    failure = [r for r in caplog.records if r.levelno == logging.WARNING and "broken" in r.getMessage()]
    assert failure and "FloatingPointError: kernel blew up" in failure[0].getMessage() and failure[0].exc_info
    assert any("1 failed" in r.getMessage() for r in caplog.records)


class _FakeWorker:
    """Stands in for the RQ worker in ``worker.main.main``: records that the worker went on to take jobs."""

    started: list[str] = []
    queue_class = Queue  # what the worker's queue is made of (never connected to: the worker is a fake)

    def __init__(self, queues, **kwargs) -> None:
        self.name = kwargs["name"]

    def work(self, **kwargs) -> None:
        _FakeWorker.started.append(self.name)


@pytest.fixture
def fake_worker(monkeypatch):
    from worker import main

    monkeypatch.setattr(main, "make_worker_class", lambda: _FakeWorker)
    monkeypatch.setenv("REDIS_URL", "redis://127.0.0.1:1/0")  # never connected to: the worker is a fake
    _FakeWorker.started = []
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_the_worker_starts_even_when_the_warm_up_raises(fake_worker, monkeypatch, caplog):
    from worker import main

    def explode(kinds):
        raise RuntimeError("no compiler today")

    monkeypatch.setattr(warmup, "warm_up", explode)
    with caplog.at_level(logging.INFO, logger="sysid.warmup"):
        assert main.main() == 0
    assert len(_FakeWorker.started) == 1
    rec = [r for r in caplog.records if "warm-up failed" in r.getMessage()]
    assert rec and rec[0].exc_info and "no compiler today" in str(rec[0].exc_info[1])


def test_sysid_worker_warmup_false_skips_it(fake_worker, monkeypatch):
    from worker import main

    called: list[object] = []
    monkeypatch.setattr(warmup, "warm_up", lambda kinds: called.append(kinds))
    monkeypatch.setenv("SYSID_WORKER_WARMUP", "false")
    get_settings.cache_clear()
    assert main.main() == 0
    assert called == [] and len(_FakeWorker.started) == 1
    monkeypatch.setenv("SYSID_WORKER_WARMUP", "true")
    get_settings.cache_clear()
    assert main.main() == 0
    assert len(called) == 1 and set(called[0]) >= {"order_sweep", "lp_check", "closed_loop_subspace"}


def test_workers_of_one_host_take_turns(tmp_path, caplog):
    import fcntl

    path = tmp_path / "w.lock"
    with open(path, "a+b") as other:  # another worker's warm-up holds the lock
        fcntl.flock(other, fcntl.LOCK_EX)
        with caplog.at_level(logging.INFO, logger="sysid.warmup"), warmup._one_at_a_time(path, wait_s=0.3):
            pass
        assert any("warming up anyway" in r.getMessage() for r in caplog.records)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="sysid.warmup"), warmup._one_at_a_time(path, wait_s=30), \
            open(path, "a+b") as probe, pytest.raises(BlockingIOError):  # held now ...
        fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
    assert not caplog.records  # ... taken at once (no wait logged)
    with open(path, "a+b") as probe:  # ... and released on exit
        fcntl.flock(probe, fcntl.LOCK_EX | fcntl.LOCK_NB)
