"""Bounded load test: C clients submitting and polling jobs for S seconds against a local stack (loopback).

Starts its own broker (free port, a password), uvicorn and W RQ workers on a temporary data directory,
uploads one 2 000-sample record, then runs C asyncio clients for S seconds; each client in a loop submits
an order-sweep job (max_order 3) and polls ``GET /v1/jobs/{id}`` every 0.2 s until the job is terminal.
After the S seconds no new job is submitted and the outstanding ones are waited for (at most 180 s).

Prints: jobs/s (succeeded during the run), request latency p50/p99 (submit, poll), job latency p50/p99
(submit -> seen succeeded), errors (answers other than 2xx, transport errors; a poll that meets a
keep-alive connection closed by the server is retried and counted apart) and lost (submitted with a
202 but not seen succeeded at the end). Baseline in the same run: the same ``order_sweep`` in-process, one
at a time (what W workers could do at most is W / baseline jobs/s).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/load.py [--clients 50] [--seconds 60] [--workers 2]
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.run import (  # noqa: E402
    broker_password,
    child_env,
    free_port,
    start_api,
    start_broker,
    start_workers,
    stop,
)


def arx(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(n)
    y = np.zeros(n)
    for t in range(2, n):
        y[t] = 1.5 * y[t - 1] - 0.7 * y[t - 2] + u[t - 1] + 0.5 * u[t - 2] + 0.02 * rng.standard_normal()
    return u, y


def pct(xs: list[float], q: float) -> float:
    if not xs:
        return float("nan")
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(q * len(xs)))]


class Tally:
    def __init__(self) -> None:
        self.submit: list[float] = []
        self.poll: list[float] = []
        self.job: list[float] = []
        self.errors: list[str] = []
        self.reconnects = 0
        self.accepted: set[str] = set()
        self.succeeded: set[str] = set()
        self.failed: set[str] = set()


async def client(c: httpx.AsyncClient, spec: dict, stop_at: float, grace_until: float, t: Tally) -> None:
    while time.perf_counter() < stop_at:
        t0 = time.perf_counter()
        try:
            r = await c.post("/v1/jobs", json=spec)
        except httpx.HTTPError as exc:
            t.errors.append(f"submit: {type(exc).__name__}")
            continue
        t.submit.append(time.perf_counter() - t0)
        if r.status_code != 202:
            t.errors.append(f"submit: {r.status_code} {r.text[:200]}")
            await asyncio.sleep(0.5)
            continue
        jid = r.json()["id"]
        t.accepted.add(jid)
        while time.perf_counter() < grace_until:
            await asyncio.sleep(0.2)
            p0 = time.perf_counter()
            try:
                r = await c.get(f"/v1/jobs/{jid}")
            except httpx.RemoteProtocolError:  # a keep-alive connection the server closed as it was reused
                t.reconnects += 1  # a GET is idempotent: poll again on a new connection
                continue
            except httpx.HTTPError as exc:
                t.errors.append(f"poll: {type(exc).__name__}")
                continue
            t.poll.append(time.perf_counter() - p0)
            if r.status_code != 200:
                t.errors.append(f"poll: {r.status_code} {r.text[:200]}")
                continue
            status = r.json()["status"]
            if status == "succeeded":
                t.succeeded.add(jid)
                t.job.append(time.perf_counter() - t0)
                break
            if status in ("failed", "canceled"):
                t.failed.add(jid)
                t.errors.append(f"job {jid} {status}: {r.json().get('error')}")
                break


async def run_load(url: str, spec: dict, clients: int, seconds: float) -> tuple[Tally, float]:
    t = Tally()
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as c:
        start = time.perf_counter()
        stop_at = start + seconds
        await asyncio.gather(*(client(c, spec, stop_at, stop_at + 180, t) for _ in range(clients)))
    return t, time.perf_counter() - start


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--clients", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    from sysid.order_sweep import order_sweep

    u, y = arx(2000)
    params = {"max_order": 3}
    order_sweep(u, y, dt=0.01, **params)
    t = time.perf_counter()
    for _ in range(10):
        order_sweep(u, y, dt=0.01, **params)
    base_s = (time.perf_counter() - t) / 10

    tmp = Path(tempfile.mkdtemp(prefix="sysid-load-"))
    broker_dir = tmp / "broker"
    broker, redis_url = start_broker(broker_dir, password=broker_password(broker_dir))
    port = free_port()
    env = child_env({"REDIS_URL": redis_url, "SYSID_DATA_DIR": str(tmp / "data"),
                     "SYSID_WORKERS": str(args.workers)})
    api = start_api(env, "127.0.0.1", port, log_file=tmp / "api.log")
    workers = start_workers(env, log_file=tmp / "workers.log")
    url = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=url, timeout=60) as c:
            while c.get("/readyz").status_code != 200:
                time.sleep(0.2)
            record = {"dt": 0.01, "channels": {"u": u.tolist(), "y": y.tolist()}}
            rec = c.post("/v1/records", json=record).json()
            spec = {"kind": "order_sweep", "record_id": rec["id"], "inputs": ["u"], "outputs": ["y"],
                    "params": params}
            deadline = time.monotonic() + 300
            while True:  # the workers are up once a job has run
                jid = c.post("/v1/jobs", json=spec).json()["id"]
                while c.get(f"/v1/jobs/{jid}").json()["status"] not in ("succeeded", "failed"):
                    time.sleep(0.1)
                if c.get(f"/v1/jobs/{jid}").json()["status"] == "succeeded" or time.monotonic() > deadline:
                    break
        tally, wall = asyncio.run(run_load(url, spec, args.clients, args.seconds))
        lost = tally.accepted - tally.succeeded
        in_run = tally.job
        print(f"load: {args.clients} clients x {args.seconds:g} s, {args.workers} workers, loopback "
              f"(wall {wall:.0f} s with the drain)")
        print(f"jobs: {len(tally.accepted)} accepted, {len(tally.succeeded)} succeeded, "
              f"{len(tally.succeeded) / wall:.1f} jobs/s; baseline in-process order_sweep "
              f"{base_s * 1e3:.1f} ms "
              f"-> at most {args.workers / base_s:.0f} jobs/s on {args.workers} workers")
        print(f"submit: p50 {pct(tally.submit, 0.5) * 1e3:.1f} ms, p99 {pct(tally.submit, 0.99) * 1e3:.1f} ms"
              f"  ({len(tally.submit)} requests)")
        print(f"poll:   p50 {pct(tally.poll, 0.5) * 1e3:.1f} ms, p99 {pct(tally.poll, 0.99) * 1e3:.1f} ms"
              f"  ({len(tally.poll)} requests)")
        med = statistics.median(in_run) if in_run else float("nan")
        print(f"job (submit -> seen succeeded): p50 {med * 1e3:.0f} ms, p99 {pct(in_run, 0.99) * 1e3:.0f} ms")
        print(f"errors = {len(tally.errors)}, lost = {len(lost)} (polls retried on a closed keep-alive "
              f"connection: {tally.reconnects})")
        for e in tally.errors[:10]:
            print("  ", e)
        return 0 if not tally.errors and not lost else 1
    finally:
        stop(workers, 40)
        stop(api)
        stop(broker)


if __name__ == "__main__":
    sys.exit(main())
