"""The executor's own work: ``worker.tasks.run_attempt`` against the same job's kind calls, CPU ms.

One process, its own broker (free port) and a temporary data directory: a 10^4-sample ARX record and
``order_sweep`` jobs (max order 20), as in ``bench/service.py``. Each round runs, alternating,

- the job's kind calls as the executor makes them: ``compute``, ``document``, ``curves``, ``artifacts``,
  the result document's bytes and the curves' ``.npz`` bytes (what run_attempt does besides the service's
  own work);
- ``run_attempt`` inline on submitted jobs: the record from the executor's cache, the same kind calls,
  the outcome bundle with its fsync, the listing index and the terminal event (a job this short is not
  marked running: ``worker.tasks.RUNNING_AFTER_S``);
- ``run_attempt`` on jobs marked running as they start (``RUNNING_AFTER_S = 0``): what a job that runs
  longer also pays, the running document, its index row and the running event;

and prints, per job, the minimum and median over the rounds of each, and of their difference with the
kind calls: the executor's overhead beyond the job (the RQ worker's bookkeeping and the pipe hop are not
in it). CPU time of the whole process (the running mark is written by a thread of its own).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/attempt.py [--rounds 15] [--jobs 20]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--jobs", type=int, default=20, help="jobs per round and side")
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="sysid-attempt-"))
    from service.run import start_broker, stop

    broker, url = start_broker(tmp / "broker")
    os.environ.update(SYSID_DATA_DIR=str(tmp / "data"), REDIS_URL=url)
    try:
        return _run(args.rounds, args.jobs)
    finally:
        stop(broker)
        shutil.rmtree(tmp, ignore_errors=True)


def _run(rounds: int, per_round: int) -> int:
    from bench.service import PARAMS, arx
    from service import submission
    from service.ingest import Record
    from service.kinds import JobContext, get_kind
    from service.records import save_new_record
    from service.schemas import JobSpec
    from service.settings import get_settings
    from worker import tasks

    settings = get_settings()
    st = tasks.storage()
    u, y = arx(10_000)
    summary = save_new_record(st, Record({"u": u, "y": y}, 0.01, 0.0, None, {}, {}, "json"))
    spec = JobSpec(kind="order_sweep", record_id=summary["id"], inputs=["u"], outputs=["y"], params=PARAMS)
    kind = get_kind("order_sweep")
    params = kind.params_model(**PARAMS)
    probe = submission.submit(st, settings, spec)

    def kind_calls() -> None:
        ctx = JobContext(probe["id"], summary["id"], 0.01, 0.0, {"u": u, "y": y}, ["u"], ["y"], [], params)
        result = kind.compute(ctx)
        body = kind.document(result)
        curves = kind.curves(result, ctx)
        kind.artifacts(result, ctx)
        tasks._result_bytes(tasks._result_document(probe, body, 0.01))
        for c in curves:
            c.to_npz_bytes()

    def attempts(marked: bool = False) -> None:
        """One round of attempts; ``marked``: each marked running as it starts."""
        short = tasks.RUNNING_AFTER_S
        tasks.RUNNING_AFTER_S = 0.0 if marked else short
        try:
            for job_id in ids.pop():
                outcome = tasks.run_attempt(job_id, 1)
                assert outcome["outcome"] == "succeeded", outcome
        finally:
            tasks.RUNNING_AFTER_S = short

    ids = [[submission.submit(st, settings, spec)["id"] for _ in range(per_round)]
           for _ in range(2 * rounds + 2)]
    attempts()  # warm: imports, the record cache, the broker connection
    attempts(marked=True)
    for _ in range(3):
        kind_calls()

    def per_job_ms(run: Callable[[], None]) -> float:
        t = time.process_time()
        run()
        return (time.process_time() - t) / per_round * 1e3

    job_ms: list[float] = []
    attempt_ms: list[float] = []
    marked_ms: list[float] = []
    for _ in range(rounds):
        job_ms.append(per_job_ms(lambda: [kind_calls() for _ in range(per_round)]))
        attempt_ms.append(per_job_ms(attempts))
        marked_ms.append(per_job_ms(lambda: attempts(marked=True)))

    print(f"order_sweep on 10^4 samples, max order {PARAMS['max_order']}: {rounds} rounds of {per_round} "
          "jobs each way, CPU ms per job (min / median over rounds)")
    rows = [("the job's kind calls", job_ms), ("run_attempt", attempt_ms),
            ("run_attempt beyond the job", [a - j for a, j in zip(attempt_ms, job_ms, strict=True)]),
            ("  marked running at its start", [a - j for a, j in zip(marked_ms, job_ms, strict=True)])]
    for label, values in rows:
        print(f"  {label:30s} {min(values):6.2f} / {statistics.median(values):6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
