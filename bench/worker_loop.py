"""One RQ worker's own CPU per job: the RQ worker process (the parent) and its executor, from ``/proc``.

Starts its own broker (free port) and ``python -m worker`` with one RQ worker (``SYSID_WORKERS=1``), as
``service.run`` starts them, on a temporary data directory; stores a record and submits jobs one at a
time through the storage and ``service.queue``, as the API does (``service.submission.submit``), each
after the previous one's terminal event (this process waits on the broker's ``sysid:events:all``).
Each round runs ``--jobs`` jobs and reads, before and after, the CPU time of

- the RQ worker process (``worker.main``: RQ's loop, its bookkeeping, the pipe to the executor; all its
  threads, the pub/sub thread included),
- its executor process (``worker.tasks.run_attempt``: the job itself and the service's work around it),
- the broker,

as the sum of the processes' threads' run time in ``/proc/<pid>/task/<tid>/schedstat`` (ns); the
``utime`` and ``stime`` of ``/proc/<pid>/stat`` (10 ms ticks) are printed below the RQ worker's: the
share of its own code and of the kernel's work for it (sockets, the pipe, signals).
It prints, per job, the minimum and the median over the rounds, and the wall clock per job.

The default job is an ``order_sweep`` of max order 2 on 500 samples (about a millisecond of compute: the
RQ worker's share is the same whatever the job computes, bar its heartbeats every
``SYSID_HEARTBEAT_INTERVAL_S``); ``--samples 10000 --max-order 20`` is ``bench/service.py``'s job.
``--callgrind`` runs the RQ worker alone (no supervisor, no warm-up) under valgrind's callgrind, its
instructions counted over the rounds only (``callgrind_control -i on``/``off``): a figure that does not
move with the machine's load (its executor runs under valgrind too, uncounted and slow).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/worker_loop.py [--jobs 200] [--rounds 7] [--callgrind]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import orjson

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.run import child_env, start_broker, start_workers, stop  # noqa: E402

TERMINAL = ("succeeded", "failed", "canceled")


def run_ns(pid: int) -> int:
    """The run time (ns) of the live threads of process ``pid`` (``/proc/<pid>/task/*/schedstat``)."""
    total = 0
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError):  # the thread ended meanwhile
            continue
    return total


def ticks_s(pid: int) -> tuple[float, float]:
    """``utime`` and ``stime`` of process ``pid`` (every thread, ended ones included), in seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tick, int(fields[12]) / tick


def children(pid: int) -> list[int]:
    """The processes whose parent is ``pid``."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    if int(f.read().rsplit(")", 1)[1].split()[1]) == pid:
                        out.append(int(d))
            except (OSError, ValueError):
                continue
    return out


def cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def find_worker(supervisor: int, timeout: float = 120.0) -> tuple[int, int]:
    """The pids of the supervisor's RQ worker process and of that worker's executor (once forked)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rq_workers = [p for p in children(supervisor) if "worker.main" in cmdline(p)]
        if rq_workers:
            executors = children(rq_workers[0])
            if executors:
                return rq_workers[0], executors[0]
        time.sleep(0.2)
    raise RuntimeError("the RQ worker and its executor did not start")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--jobs", type=int, default=200, help="jobs per round")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--warm", type=int, default=30, help="jobs before the first round")
    parser.add_argument("--samples", type=int, default=500)
    parser.add_argument("--max-order", type=int, default=2)
    parser.add_argument(
        "--callgrind", action="store_true",
        help="run the RQ worker (started alone, without its supervisor and warm-up) under valgrind's "
        "callgrind and print the instructions it executes per job over all the rounds",
    )
    args = parser.parse_args()

    tmp = Path(tempfile.mkdtemp(prefix="sysid-worker-loop-"))
    broker, url = start_broker(tmp / "broker")
    env = child_env({"REDIS_URL": url, "SYSID_DATA_DIR": str(tmp / "data"), "SYSID_WORKERS": "1"})
    os.environ.update(REDIS_URL=url, SYSID_DATA_DIR=str(tmp / "data"))
    workers = None
    try:
        if args.callgrind:
            env["SYSID_WORKER_WARMUP"] = "0"
            workers = subprocess.Popen(
                ["valgrind", "--tool=callgrind", "--instr-atstart=no",
                 f"--callgrind-out-file={tmp}/callgrind.%p", sys.executable, "-m", "worker.main"],
                env=env, cwd=ROOT, stdout=open(tmp / "workers.log", "ab"),  # noqa: SIM115
                stderr=subprocess.STDOUT, start_new_session=True,
            )
            rq_worker, executor = workers.pid, find_executor(workers.pid)
        else:
            workers = start_workers(env, log_file=tmp / "workers.log")
            rq_worker, executor = find_worker(workers.pid)
        code = _run(args, broker.pid, rq_worker, executor)
        if args.callgrind:
            t = time.monotonic()
            stop(workers, 600)  # under valgrind, a warm shutdown takes a while
            if time.monotonic() - t > 590:
                print((tmp / "workers.log").read_text()[-3000:])
            instructions = callgrind_total(tmp / f"callgrind.{rq_worker}")
            print(f"  RQ worker, instructions per job (callgrind, {args.rounds * args.jobs} jobs): "
                  f"{instructions / (args.rounds * args.jobs) / 1e6:.3f} M")
        return code
    finally:
        stop(workers, 30)
        stop(broker)
        shutil.rmtree(tmp, ignore_errors=True)


def find_executor(rq_worker: int, timeout: float = 600.0) -> int:
    """The pid of the executor of the RQ worker process ``rq_worker``, once forked."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        executors = children(rq_worker)
        if executors:
            return executors[0]
        time.sleep(0.2)
    raise RuntimeError("the executor did not start")


def callgrind_total(path: Path) -> int:
    """The instructions (``Ir``) a callgrind output file counts in all."""
    totals = [line for line in path.read_text().splitlines() if line.startswith("totals:")]
    if not totals:
        raise RuntimeError(f"no totals in {path} (the RQ worker did not end normally)")
    return int(totals[-1].split()[1])


def _wait_idle(conn: Any, timeout: float = 60.0) -> None:
    """Wait until the RQ worker's broker record says it is idle (then one second more)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        keys = conn.keys("rq:worker:*")
        if keys and all(conn.hget(k, "state") == b"idle" for k in keys if conn.type(k) == b"hash"):
            break
        time.sleep(0.1)
    time.sleep(1.0)


def _run(args: argparse.Namespace, broker_pid: int, rq_worker: int, executor: int) -> int:
    from bench.service import arx
    from service import queue as q
    from service import submission
    from service.ingest import Record
    from service.notify import ALL_CHANNEL
    from service.records import save_new_record
    from service.schemas import JobSpec
    from service.settings import get_settings
    from service.storage import Storage

    settings = get_settings()
    st = Storage(settings.data_dir)
    u, y = arx(args.samples)
    summary = save_new_record(st, Record({"u": u, "y": y}, 0.01, 0.0, None, {}, {}, "json"))
    spec = JobSpec(
        kind="order_sweep", record_id=summary["id"], inputs=["u"], outputs=["y"],
        params={"max_order": args.max_order},
    )
    pubsub = q.connection(settings).pubsub(ignore_subscribe_messages=True)
    pubsub.subscribe(ALL_CHANNEL)

    def one_job() -> None:
        job_id = submission.submit(st, settings, spec)["id"]
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            message = pubsub.get_message(timeout=deadline - time.monotonic())
            if message is None:
                continue
            event = orjson.loads(message["data"])
            if event["job_id"] == job_id and event["status"] in TERMINAL:
                if event["status"] != "succeeded":
                    raise RuntimeError(f"job {job_id} ended {event['status']}")
                return
        raise RuntimeError(f"job {job_id} did not end within 60 s")

    for _ in range(args.warm):
        one_job()
    if args.callgrind:
        subprocess.run(["callgrind_control", "-i", "on", str(rq_worker)], check=True, capture_output=True)
    rows: dict[str, list[float]] = {
        "RQ worker": [], "  user (ticks)": [], "  system (ticks)": [], "executor": [], "broker": [],
        "wall clock": [],
    }
    for _ in range(args.rounds):
        before = (run_ns(rq_worker), ticks_s(rq_worker), run_ns(executor), run_ns(broker_pid))
        t = time.perf_counter()
        for _ in range(args.jobs):
            one_job()
        wall = time.perf_counter() - t
        after = (run_ns(rq_worker), ticks_s(rq_worker), run_ns(executor), run_ns(broker_pid))
        if children(rq_worker) != [executor]:
            raise RuntimeError("the executor was replaced during the round")
        per_job = 1 / args.jobs
        rows["RQ worker"].append((after[0] - before[0]) / 1e6 * per_job)
        rows["  user (ticks)"].append((after[1][0] - before[1][0]) * 1e3 * per_job)
        rows["  system (ticks)"].append((after[1][1] - before[1][1]) * 1e3 * per_job)
        rows["executor"].append((after[2] - before[2]) / 1e6 * per_job)
        rows["broker"].append((after[3] - before[3]) / 1e6 * per_job)
        rows["wall clock"].append(wall * 1e3 * per_job)
    pubsub.close()
    _wait_idle(q.connection(settings))  # RQ's bookkeeping of the last job done: a warm shutdown is clean
    if args.callgrind:
        subprocess.run(["callgrind_control", "-i", "off", str(rq_worker)], check=True, capture_output=True)

    print(f"one RQ worker, {args.rounds} rounds of {args.jobs} sequential order_sweep jobs (max order "
          f"{args.max_order}, {args.samples} samples); ms per job, min / median over rounds; "
          f"load average {os.getloadavg()[0]:.1f}")
    for label, values in rows.items():
        print(f"  {label:24s} {min(values):7.3f} / {statistics.median(values):7.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
