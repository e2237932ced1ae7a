"""The API process's CPU per request, by kind of request, one client at a time.

Starts its own broker (free port) and uvicorn on a temporary data directory (``service.run``), uploads a
10^4-sample ARX record, runs two ``order_sweep`` jobs with one worker (a succeeded job to read, every
code path warm), then measures with the worker stopped, each kind in turn, ``--rounds`` times:

- ``GET /healthz``: the floor of any request (HTTP, middlewares, routing);
- ``GET /v1/jobs/{id}`` of the succeeded job;
- ``GET /v1/jobs/{id}?wait=30`` of the succeeded job (answered at once);
- ``POST /v1/jobs``: a submission (validated, stored with its fsync, queued). The submitted jobs are
  deleted after every 16, outside the measured time, so at most 16 are queued (as with the 16 clients of
  ``bench/service.py``): the quota checks see what that benchmark's load shows them;
- with ``--end-to-end`` a worker is started again and ``POST /v1/jobs`` + ``GET ?wait=30`` (the job
  runs meanwhile) is measured per job: the API's share of ``bench/service.py``'s CPU per job, one client.

The figure is the API process's CPU time (user + system, every thread, ``/proc/<pid>/stat``) over the
requests of a round, per request; the minimum and the median of the rounds are printed, each also as a
multiple of ``GET /healthz`` measured in the same run. The client is ``bench/service.py``'s keep-alive
client on the standard library.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/api_requests.py [--requests 320] [--rounds 5] [--end-to-end]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.service import LeanClient, arx, run_job, stack, sweep_spec  # noqa: E402

BATCH = 16  # submissions between two clean-ups (the queued jobs of 16 clients at most)


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) the process ``pid`` has used so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def measured_ms(pid: int, n: int, request: Callable[[], None], between: Callable[[], None] | None) -> float:
    """CPU ms of process ``pid`` per call of ``request`` over ``n`` calls; ``between`` (if given) runs
    after every ``BATCH`` calls, outside the measured time."""
    spent, done = 0.0, 0
    while done < n:
        k = min(BATCH if between else n, n - done)
        c = process_cpu_s(pid)
        for _ in range(k):
            request()
        spent += process_cpu_s(pid) - c
        done += k
        if between is not None:
            between()
    return 1e3 * spent / n


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--requests", type=int, default=320, help="requests of each kind per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--end-to-end", action="store_true", help="also POST + GET ?wait= with a worker")
    args = ap.parse_args()

    with stack(1, prefix="sysid-bench-api-") as st:
        api = st.api
        c = LeanClient(st.base)
        spec = sweep_spec(c, *arx(10_000))
        st.start_workers()
        run_job(c, spec)
        job_id = c.post("/v1/jobs", json=spec).json()["id"]
        run_job(c, spec)  # the first job has ended too
        st.stop_workers()

        submitted: list[str] = []

        def get(path: str, expect: int = 200) -> Callable[[], None]:
            def request() -> None:
                r = c.get(path)
                assert r.status_code == expect, r.text

            return request

        def submit() -> None:
            r = c.post("/v1/jobs", json=spec)
            assert r.status_code == 202, r.text
            submitted.append(r.json()["id"])

        def clean_up() -> None:
            while submitted:
                r = c._request("DELETE", f"/v1/jobs/{submitted.pop()}")
                assert r.status_code == 204, r.text

        kinds: dict[str, tuple[Callable[[], None], Callable[[], None] | None]] = {
            "GET /healthz": (get("/healthz"), None),
            "GET /v1/jobs/{id}": (get(f"/v1/jobs/{job_id}"), None),
            "GET /v1/jobs/{id}?wait=30 (finished)": (get(f"/v1/jobs/{job_id}?wait=30"), None),
            "POST /v1/jobs": (submit, clean_up),
        }
        figures: dict[str, list[float]] = {k: [] for k in kinds}
        for request, between in kinds.values():  # warm-up
            measured_ms(api.pid, 2 * BATCH, request, between)
        for _ in range(args.rounds):
            for kind, (request, between) in kinds.items():
                figures[kind].append(measured_ms(api.pid, args.requests, request, between))
        if args.end_to_end:
            st.start_workers()
            run_job(c, spec)
            n = max(args.requests // 4, 20)
            figures["POST + GET ?wait=30 (job runs, 1 worker)"] = [
                measured_ms(api.pid, n, lambda: run_job(c, spec), None) for _ in range(args.rounds)
            ]

        floor = min(figures["GET /healthz"])
        print(f"API CPU per request, ms, ms ({args.rounds} rounds of {args.requests}, one keep-alive client)")
        for kind, values in figures.items():
            low, mid = min(values), statistics.median(values)
            print(f"  {kind:42s} min {low:6.3f}  median {mid:6.3f}  ({low / floor:4.1f}x GET /healthz min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
