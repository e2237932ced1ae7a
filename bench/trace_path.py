"""Where one client's job spends its time: a timeline of the job's path through every process.

Starts ``bench/service.py``'s stack (its own broker, uvicorn, 2 workers) with the time stamps of
``bench/path_trace/sitecustomize.py`` in every process (the functions of its ``STEPS``: the API's
request, guard, submission thread and answer, the broker transactions, the RQ worker's hand-over, the
executor's steps, the storage's writes and fsyncs, the index rows, the terminal event), runs
``bench/service.py``'s one-client loop (``POST``, ``GET ?wait=``; warm-up first, then ``--jobs`` jobs,
``--pause`` s apart) and prints, for each step, when it began and ended after the client sent its
``POST``: the 25th percentile, median and 75th percentile over the jobs, in ms. A step that occurs
several times in a job is numbered (``#2``...). The stamps cost a few µs each, some 50 per job.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/trace_path.py [--jobs 80] [--pause 0.01]
"""

from __future__ import annotations

import argparse
import collections
import importlib.util
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HOOK = ROOT / "bench" / "path_trace"
sys.path.insert(0, str(ROOT))


def timeline(trace_dir: Path) -> list[tuple[str, float, float, float]]:
    """The steps of the jobs traced in ``trace_dir``: (step, p25, median, p75 in ms after the client's
    ``POST``), by median, for the steps of most jobs; a job's window runs from one ``client: POST`` to the
    next."""
    stamps = []
    for log in trace_dir.glob("*.log"):
        for line in log.read_text().splitlines():
            t, label = line.split(" ", 1)
            stamps.append((float(t), label))
    stamps.sort()
    offsets: dict[str, list[float]] = collections.defaultdict(list)
    start, seen = None, collections.Counter()
    for t, label in stamps:
        if label == "client: POST >":
            start, seen = t, collections.Counter()
        if start is None:
            continue
        seen[label] += 1
        offsets[label if seen[label] == 1 else f"{label} #{seen[label]}"].append((t - start) * 1e3)
    jobs = len(offsets.get("client: POST >", []))
    rows = []
    for step, values in offsets.items():
        if len(values) >= jobs / 2:  # the steps of most jobs (not the rare ones)
            q1, median, q3 = statistics.quantiles(values, n=4) if len(values) > 1 else values * 3
            rows.append((step, q1, median, q3))
    return sorted(rows, key=lambda row: row[2])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--jobs", type=int, default=80)
    ap.add_argument("--pause", type=float, default=0.01, help="seconds between two jobs")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sysid-trace-") as tmp:
        trace_dir = Path(tmp)
        os.environ["SYSID_TRACE_DIR"] = tmp
        os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HOOK), os.environ.get("PYTHONPATH")]))
        ends = one_client(args.jobs, args.pause)
        rows = timeline(trace_dir)
    print(f"one client, {args.jobs} order_sweep jobs (10^4 samples, max order 20), {args.pause} s apart; "
          f"end to end p50 {statistics.median(ends):.1f} ms")
    print(f"{'step':48s} {'p25':>7s} {'median':>7s} {'p75':>7s}  (ms after the POST was sent)")
    for step, q1, median, q3 in rows:
        print(f"{step:48s} {q1:7.2f} {median:7.2f} {q3:7.2f}")
    return 0


def one_client(jobs: int, pause: float) -> list[float]:
    """``bench/service.py``'s one-client loop on a stack that stamps its steps (warm-up first); ms end to
    end per job. This process's own stamps come from the hook loaded by its path (a ``sitecustomize``
    Python loaded at start-up may be another)."""
    spec = importlib.util.spec_from_file_location("path_trace_hook", HOOK / "sitecustomize.py")
    assert spec is not None and spec.loader is not None
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    mark = hook.mark

    from bench.service import arx, client, run_job, stack, sweep_spec

    with stack(2) as st:
        st.start_workers()
        u, y = arx(10_000)
        with client(st.base) as c:
            spec = sweep_spec(c, u, y)
            for _ in range(20):  # every process warm
                run_job(c, spec)
            ends = []
            for _ in range(jobs):
                mark("POST >")
                ends.append(run_job(c, spec) * 1e3)
                mark("answer <")
                time.sleep(pause)
    return ends


if __name__ == "__main__":
    raise SystemExit(main())
