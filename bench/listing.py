"""Listing jobs at scale: ``GET /v1/jobs`` pages over 10^5 jobs through the real API (uvicorn, loopback).

Writes N job documents into a fresh data directory (as the API would, without the fsyncs), rebuilds the
listing index from it (timed: what a start without the index costs), starts uvicorn on that directory and
measures

- sequential page latency (p50/p99) walking the first pages and pages deep in the listing (tokens),
  and a filtered listing (``status=succeeded``);
- throughput with C concurrent clients (asyncio, keep-alive) for a few seconds;
- the baseline in the same run: one page the way listings worked before the index (read every job
  document, sort, cut), in-process.

Targets (issue "Listings at scale"): at 10^5 jobs, p50 <= 20 ms per page and >= 200 req/s with 20 clients.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/listing.py [--jobs 100000] [--clients 20] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service import pagination  # noqa: E402
from service.jobs import new_job_doc, now_iso  # noqa: E402
from service.run import child_env, free_port, start_api, stop  # noqa: E402
from service.storage import Storage  # noqa: E402


def write_jobs(root: Path, n: int) -> None:
    """N job documents (one in four succeeded) written straight into ``root/jobs``."""
    jobs = root / "jobs"
    jobs.mkdir(parents=True, exist_ok=True)
    t0 = time.time() - n
    for i in range(n):
        jid = f"job_{i:020d}"
        doc = new_job_doc(jid, "order_sweep", f"rec_{i % 100:020d}", ["u"], ["y"], [], {"max_order": 5}, None)
        doc["created_ts"] = t0 + i
        if i % 4 == 0:
            doc.update(status="succeeded", finished_at=now_iso())
        d = jobs / jid
        d.mkdir()
        (d / "job.json").write_text(json.dumps(doc, separators=(",", ":")))


def cpu_s(pid: int) -> float:
    """User + system CPU seconds used so far by process ``pid`` (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def percentiles(xs: list[float]) -> tuple[float, float]:
    xs = sorted(xs)
    return statistics.median(xs), xs[min(len(xs) - 1, int(0.99 * len(xs)))]


def sequential(url: str, pages: int, params: dict[str, str]) -> tuple[list[float], int]:
    """Walk ``pages`` pages (following tokens); returns per-page latencies (s) and items seen."""
    lat, seen, token = [], 0, None
    with httpx.Client(base_url=url, timeout=30) as c:
        for _ in range(pages):
            q = {**params, **({"page_token": token} if token else {})}
            t = time.perf_counter()
            r = c.get("/v1/jobs", params=q)
            lat.append(time.perf_counter() - t)
            r.raise_for_status()
            body = r.json()
            seen += len(body["items"])
            token = body["next_page_token"]
            if token is None:
                break
    return lat, seen


async def concurrent(
    url: str, clients: int, seconds: float, tokens: list[str]
) -> tuple[int, int, list[float]]:
    """``clients`` tasks fetching pages (first pages and deep ones by token) for ``seconds``."""
    done = errors = 0
    lat: list[float] = []
    deadline = time.perf_counter() + seconds
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits) as c:

        async def client(k: int) -> None:
            nonlocal done, errors
            i = k
            while time.perf_counter() < deadline:
                token = tokens[i % len(tokens)]
                i += 1
                t = time.perf_counter()
                r = await c.get("/v1/jobs", params={"page_token": token} if token else {})
                lat.append(time.perf_counter() - t)
                if r.status_code == 200:
                    done += 1
                else:
                    errors += 1

        await asyncio.gather(*(client(k) for k in range(clients)))
    return done, errors, lat


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--jobs", type=int, default=100_000)
    ap.add_argument("--clients", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--pages", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="sysid-listing-") as tmp:
        root = Path(tmp)
        t = time.perf_counter()
        write_jobs(root, args.jobs)
        print(f"jobs written: {args.jobs} in {time.perf_counter() - t:.1f} s")
        t = time.perf_counter()
        st = Storage(root)  # no index file yet: rebuilt from the data directory
        print(f"index rebuilt from the data directory: {time.perf_counter() - t:.1f} s")

        t = time.perf_counter()
        docs = st.list_jobs()  # the listing before the index: every document read for every page
        pagination.paginate(docs, 50, None, {"status": None, "kind": None, "record_id": None})
        baseline = time.perf_counter() - t
        print(f"baseline (read every document, sort, cut one page, in-process): {baseline * 1e3:.0f} ms")

        port = free_port()
        env = child_env({"SYSID_DATA_DIR": str(root), "REDIS_URL": "redis://127.0.0.1:1/0"})
        api = start_api(env, "127.0.0.1", port, log_file=root / "api.log")
        url = f"http://127.0.0.1:{port}"
        try:
            lat, seen = sequential(url, args.pages, {})
            p50, p99 = percentiles(lat)
            print(f"walk {len(lat)} pages of 50 ({seen} jobs): p50 {p50 * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms"
                  f"  (baseline / p50 = {baseline / p50:.0f}x)")
            flat, _ = sequential(url, 50, {"status": "succeeded"})
            fp50, fp99 = percentiles(flat)
            print(f"status=succeeded, {len(flat)} pages: p50 {fp50 * 1e3:.1f} ms, p99 {fp99 * 1e3:.1f} ms")
            # tokens for pages spread over the whole listing (first page, 1/4, 1/2, 3/4, the end)
            no_filters = {"status": None, "kind": None, "record_id": None}
            tokens: list[str] = [""]
            with httpx.Client(base_url=url, timeout=30) as c:
                for frac in (0.25, 0.5, 0.75, 0.99):
                    jid = f"job_{int(args.jobs * (1 - frac)):020d}"
                    ts = json.loads((root / "jobs" / jid / "job.json").read_text())["created_ts"]
                    tokens.append(pagination.encode_token((float(ts), jid), no_filters) or "")
                    assert c.get("/v1/jobs", params={"page_token": tokens[-1]}).status_code == 200
            cpu0 = cpu_s(api.pid)
            n, errors, clat = asyncio.run(concurrent(url, args.clients, args.seconds, tokens))
            cpu_per_req = (cpu_s(api.pid) - cpu0) / max(n, 1)
            cp50, cp99 = percentiles(clat)
            rate = n / args.seconds
            print(f"{args.clients} clients, {args.seconds:g} s: {rate:.0f} req/s, p50 {cp50 * 1e3:.1f} ms, "
                  f"p99 {cp99 * 1e3:.1f} ms, errors {errors}; server CPU {cpu_per_req * 1e3:.2f} ms per "
                  f"request (one free core: ~{1 / cpu_per_req:.0f} req/s)")
            ok = p50 <= 0.020 and rate >= 200 and errors == 0
            print(f"targets (p50 <= 20 ms, >= 200 req/s with {args.clients} clients, no errors): "
                  f"{'met' if ok else 'NOT met'}")
        finally:
            stop(api)
    return 0


if __name__ == "__main__":
    sys.exit(main())
