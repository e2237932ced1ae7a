"""Service benchmark: what a job costs through the service against the same job in-process.

Starts its own broker (free port), uvicorn and the workers (``SYSID_WORKERS``, default 2) on a temporary
data directory, uploads a 10^4-sample ARX record and runs ``order_sweep`` jobs (max order 20) on it:

1. baseline, in this process: the library call ``sysid.order_sweep`` and the whole job as a worker runs
   it (``compute`` + result document + curves), the median of 30 runs each;
2. latency: one client, one job at a time, ``POST /v1/jobs`` then ``GET /v1/jobs/{id}?wait=30`` (the
   answer comes when the job ends, no polling; ``--wait-in-post``: ``POST /v1/jobs?wait=30``, one
   request); p50 / p95 end to end, then the median of its parts over as many jobs again (always with the
   two requests): the POST, and the job's path from the POST's sending to RQ's enqueue and RQ's start
   (RQ's job hash), the job's start and end (its document), the terminal event's publication (the
   service's event log) and the client's answer;
3. throughput: 16 clients, each submitting a job and waiting for it (``?wait=``), again and again until
   ``--jobs`` jobs have succeeded; jobs/s and the latency under that load.

Targets (issue 17): 2 workers and 16 clients >= 60 jobs/s; one client p50 <= 25 ms.
``--uploads`` also times uploads of a 10^6 x 4 record as CSV and as MCAP.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/service.py [--jobs 400] [--clients 16] [--workers 2]
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import io
import json
import os
import shutil
import sys
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from service.run import child_env, free_port, start_api, start_broker, start_workers, stop  # noqa: E402

PARAMS = {"max_order": 20}


def arx(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    u = rng.standard_normal(n)
    y = np.zeros(n)
    e = 0.05 * rng.standard_normal(n)
    for t in range(2, n):
        y[t] = 1.5 * y[t - 1] - 0.7 * y[t - 2] + u[t - 1] + 0.5 * u[t - 2] + e[t]
    return u, y


def baseline_ms(u: np.ndarray, y: np.ndarray, reps: int = 30) -> tuple[float, float, float]:
    """Median ms of the library call and of the whole job as the worker runs it (same params), and the
    job's mean CPU ms (what it costs whatever else runs on the machine)."""
    from service.kinds import JobContext, get_kind
    from sysid.order_sweep import order_sweep

    kind = get_kind("order_sweep")
    params = kind.params_model(**PARAMS)

    def library() -> None:
        order_sweep(u, y, dt=0.01, max_order=PARAMS["max_order"])

    def job() -> None:
        ctx = JobContext("job_b", "rec_b", 0.01, 0.0, {"u": u, "y": y}, ["u"], ["y"], [], params)
        result = kind.compute(ctx)
        json.dumps(kind.document(result), default=float)
        for c in kind.curves(result, ctx):
            c.to_npz_bytes()

    out = []
    for fn in (library, job):
        fn()
        times = []
        cpu = time.process_time()
        for _ in range(reps):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        out.append(float(np.median(times)) * 1e3)
    job_cpu_ms = (time.process_time() - cpu) / reps * 1e3
    return out[0], out[1], job_cpu_ms


def cpu_seconds(root: int) -> float:
    """CPU seconds (user + system) used so far by the tree under ``root`` (exited children included)."""
    tick = os.sysconf("SC_CLK_TCK")
    stats = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            # utime + stime, and cutime + cstime: what its exited children used (forked work horses)
            stats[int(d.name)] = (int(fields[1]), sum(int(f) for f in fields[11:15]) / tick)
    tree, total = {root}, 0.0
    while True:
        more = {pid for pid, (ppid, _) in stats.items() if ppid in tree} - tree
        if not more:
            break
        tree |= more
    for pid in tree:
        total += stats.get(pid, (0, 0.0))[1]
    return total


POLL_S: float | None = None  # --poll: poll every POLL_S s instead of ?wait= (servers without it)
WAIT_IN_POST = False  # --wait-in-post: submit and wait in one request (POST /v1/jobs?wait=)
TERMINAL = ("succeeded", "failed", "canceled")
CLIENT = "http.client"  # --client: the HTTP client of the load (see LeanClient)


class LeanClient:
    """A keep-alive HTTP/1.1 client on the standard library's ``http.client``, for the load's requests.

    The clients run on the same cores as the service; ``httpx`` costs several times more CPU per request
    (``--client httpx`` measures with it). Same interface as the calls of ``run_job``: ``post(path,
    json=)`` and ``get(path, params=)`` returning an object with ``status_code``, ``text``, ``json()``.
    """

    class _Answer:
        def __init__(self, status: int, body: bytes) -> None:
            self.status_code, self.body = status, body

        @property
        def text(self) -> str:
            return self.body.decode()

        def json(self) -> Any:
            return json.loads(self.body)

    def __init__(self, base_url: str, timeout: float = 60) -> None:
        u = urllib.parse.urlsplit(base_url)
        self.conn = http.client.HTTPConnection(u.hostname, u.port, timeout=timeout)

    def _request(self, method: str, path: str, body: bytes | None = None) -> LeanClient._Answer:
        headers = {"Content-Type": "application/json"} if body is not None else {}
        for retry in (True, False):
            try:
                self.conn.request(method, path, body=body, headers=headers)
                r = self.conn.getresponse()
                return self._Answer(r.status, r.read())
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                self.conn.close()  # the server closed an idle keep-alive connection: once more
                if not retry:
                    raise
        raise AssertionError("unreachable")

    def post(self, path: str, json: Any) -> LeanClient._Answer:  # noqa: A002 - as httpx's
        return self._request("POST", path, _json_bytes(json))

    def get(self, path: str, params: dict[str, Any] | None = None) -> LeanClient._Answer:
        if params:
            path += "?" + urllib.parse.urlencode(params)
        return self._request("GET", path)

    def __enter__(self) -> LeanClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.conn.close()


def _json_bytes(value: Any) -> bytes:
    return json.dumps(value, separators=(",", ":")).encode()


def client(url: str) -> Any:
    """A client of the kind ``--client`` names."""
    return httpx.Client(base_url=url, timeout=60) if CLIENT == "httpx" else LeanClient(url)


@dataclass
class Stack:
    """A broker, uvicorn and (when started) the workers on a temporary data directory."""

    tmp: Path
    env: dict[str, str]
    base: str
    broker: Any
    api: Any
    workers: Any = None

    def start_workers(self) -> None:
        self.workers = start_workers(self.env, log_file=self.tmp / "workers.log")

    def stop_workers(self) -> None:
        stop(self.workers, 30)
        self.workers = None


@contextlib.contextmanager
def stack(n_workers: int, prefix: str = "sysid-bench-") -> Iterator[Stack]:
    """Start a broker (free port) and uvicorn on a new data directory, answering ``/readyz``; on exit
    stop them (and the workers, if started) and remove the directory."""
    tmp = Path(tempfile.mkdtemp(prefix=prefix))
    broker, url = start_broker(tmp)
    port = free_port()
    env = child_env({"REDIS_URL": url, "SYSID_DATA_DIR": str(tmp), "SYSID_WORKERS": str(n_workers)})
    api = start_api(env, "127.0.0.1", port, log_file=tmp / "api.log")
    s = Stack(tmp, env, f"http://127.0.0.1:{port}", broker, api)
    try:
        with LeanClient(s.base) as c:
            while c.get("/readyz").status_code != 200:
                time.sleep(0.1)
        yield s
    finally:
        stop(s.workers, 30)
        stop(api)
        stop(broker)
        shutil.rmtree(tmp, ignore_errors=True)


def sweep_spec(c: Any, u: np.ndarray, y: np.ndarray) -> dict:
    """Upload the record ``(u, y)`` and return the benchmark job's spec on it."""
    rec = c.post("/v1/records", json={"dt": 0.01, "channels": {"u": u.tolist(), "y": y.tolist()}}).json()
    spec = {"kind": "order_sweep", "record_id": rec["id"], "inputs": ["u"], "outputs": ["y"]}
    return {**spec, "params": PARAMS}


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def job_phases(c: Any, spec: dict) -> tuple[str, list[float]]:
    """One job, one client: its id and the times (s since the epoch) of the ``POST``'s sending and answer,
    of the job's start (``started_at``) and end (``finished_at``, as its outcome is written) and of the
    client's answer. The job document's times have millisecond resolution and come from the same clock
    (one machine)."""
    t0 = time.time()
    r = c.post("/v1/jobs", json=spec)
    t1 = time.time()
    assert r.status_code == 202, r.text
    j = c.get(f"/v1/jobs/{r.json()['id']}", params={"wait": 30}).json()
    t2 = time.time()
    assert j["status"] == "succeeded", j
    return j["id"], [t0, t1, _ts(j["started_at"]), _ts(j["finished_at"]), t2]


def broker_times(redis_url: str, job_ids: list[str]) -> dict[str, tuple[float, float, float]]:
    """Per job, from the broker (s since the epoch): when RQ's job was staged by the API (``enqueued_at``)
    and started by its RQ worker (``started_at``, both in RQ's job hash of the first attempt), and when
    the terminal event was published (the millisecond of its id in the service's event log,
    ``service.notify.EVENT_LOG``, which the broker's clock gives)."""
    import redis

    from service import notify
    from service.queue import rq_id

    conn = redis.Redis.from_url(redis_url)
    published = {}
    for entry_id, fields in conn.xrange(notify.EVENT_LOG):
        event = json.loads(next(iter(fields.values())))
        if event.get("status") in TERMINAL:
            published[event.get("job_id")] = int(entry_id.split(b"-")[0]) / 1e3
    out = {}
    for job_id in job_ids:
        rq_job = conn.hmget(f"rq:job:{rq_id(job_id, 1)}", "enqueued_at", "started_at")
        enqueued, started = (_ts(v.decode()) if v else float("nan") for v in rq_job)
        out[job_id] = (enqueued, started, published.get(job_id, float("nan")))
    return out


PARTS = ("POST", "the POST sent to RQ's enqueue", "to RQ's start", "to the job's start", "the job",
         "to its terminal event", "to the client's answer")


def phase_medians(
    stamps: dict[str, list[float]], broker: dict[str, tuple[float, float, float]]
) -> list[float]:
    """Median ms of the parts (:data:`PARTS`) of the jobs of :func:`job_phases`, with :func:`broker_times`:
    the ``POST`` (sent to answered), then the path of the job from the ``POST``'s sending to the client's
    answer."""
    parts = []
    for job_id, (t0, t1, started, finished, t2) in stamps.items():
        enqueued, rq_started, event = broker[job_id]
        parts.append([t1 - t0, enqueued - t0, rq_started - enqueued, started - rq_started, finished - started,
                      event - finished, t2 - event])
    return list(np.median(np.array(parts), axis=0) * 1e3)


def run_job(c: Any, spec: dict) -> float:
    """Submit one job and wait for it (``GET ?wait=``, the submission's own ``?wait=`` with
    ``--wait-in-post``, or polling with ``--poll``); seconds end to end."""
    t = time.perf_counter()
    r = c.post("/v1/jobs?wait=30" if WAIT_IN_POST else "/v1/jobs", json=spec)
    assert r.status_code == 202, r.text
    j = r.json()  # terminal already if the submission waited (--wait-in-post)
    while j["status"] not in TERMINAL:
        j = c.get(f"/v1/jobs/{j['id']}", params={} if POLL_S else {"wait": 30}).json()
        if POLL_S and j["status"] not in TERMINAL:
            time.sleep(POLL_S)
    assert j["status"] == "succeeded", j
    return time.perf_counter() - t


def load(url: str, spec: dict, n_jobs: int, n_clients: int) -> tuple[float, list[float]]:
    """``n_clients`` threads submit-and-wait until ``n_jobs`` jobs are done; (jobs/s, latencies)."""
    left = [n_jobs]
    lock = threading.Lock()
    lat: list[float] = []
    errors: list[BaseException] = []

    def one_client() -> None:
        with client(url) as c:
            while True:
                with lock:
                    if left[0] <= 0:
                        return
                    left[0] -= 1
                try:
                    s = run_job(c, spec)
                except BaseException as exc:  # noqa: BLE001 - reported after the run
                    errors.append(exc)
                    return
                with lock:
                    lat.append(s)

    threads = [threading.Thread(target=one_client) for _ in range(n_clients)]
    t = time.perf_counter()
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    elapsed = time.perf_counter() - t
    if errors:
        raise RuntimeError(f"{len(errors)} clients failed; first: {errors[0]!r}")
    return len(lat) / elapsed, lat


def csv_body(n: int) -> bytes:
    rng = np.random.default_rng(1)
    data = np.column_stack([1e-3 * np.arange(n), rng.standard_normal((n, 4))])
    buf = io.StringIO()
    buf.write("time,u,y1,y2,y3\n")
    np.savetxt(buf, data, delimiter=",", fmt="%.10g")
    return buf.getvalue().encode()


def mcap_body(n: int) -> bytes:
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import Writer

    rng = np.random.default_rng(2)
    rows = rng.standard_normal((n, 4)).tolist()
    buf = io.BytesIO()
    w = Writer(buf)
    w.start()
    schema = {"type": "object", "properties": {k: {"type": "number"} for k in ("u", "y1", "y2", "y3")}}
    sid = w.register_schema(name="rig", encoding=SchemaEncoding.JSONSchema, data=json.dumps(schema).encode())
    cid = w.register_channel(topic="/rig", message_encoding=MessageEncoding.JSON, schema_id=sid)
    t0 = 1_700_000_000_000_000_000
    for i in range(n):
        a, b, c, d = rows[i]
        msg = f'{{"u":{a!r},"y1":{b!r},"y2":{c!r},"y3":{d!r}}}'.encode()
        w.add_message(cid, log_time=t0 + i * 1_000_000, publish_time=t0 + i * 1_000_000, data=msg)
    w.finish()
    return buf.getvalue()


def uploads(c: httpx.Client, n: int) -> None:
    for label, body, ctype in (
        ("CSV", csv_body(n), "text/csv"),
        ("MCAP", mcap_body(n), "application/x-mcap"),
    ):
        t = time.perf_counter()
        r = c.post("/v1/records", content=body, headers={"content-type": ctype})
        took = time.perf_counter() - t
        assert r.status_code == 201, r.text[:300]
        print(f"upload {n} x 4 {label} ({len(body) / 1e6:.0f} MB): {took:6.2f} s", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=400, help="jobs of the throughput run")
    ap.add_argument("--latency-jobs", type=int, default=100, help="jobs of the one-client run")
    ap.add_argument("--clients", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--samples", type=int, default=10_000)
    ap.add_argument("--uploads", action="store_true", help="also time 10^6 x 4 CSV and MCAP uploads")
    ap.add_argument("--poll", type=float, default=None, help="poll every POLL s instead of ?wait=")
    ap.add_argument("--wait-in-post", action="store_true",
                    help="submit and wait in one request (POST /v1/jobs?wait=), not POST then GET ?wait=")
    ap.add_argument(
        "--client",
        choices=("http.client", "httpx"),
        default="http.client",
        help="the load's HTTP client (the standard library's costs the shared cores least)",
    )
    args = ap.parse_args()
    global POLL_S, CLIENT, WAIT_IN_POST
    POLL_S, CLIENT, WAIT_IN_POST = args.poll, args.client, args.wait_in_post

    u, y = arx(args.samples)
    lib_ms, job_ms, job_cpu_ms = baseline_ms(u, y)

    with stack(args.workers) as st:
        st.start_workers()
        base, api, workers, broker = st.base, st.api, st.workers, st.broker
        c = httpx.Client(base_url=base, timeout=60)
        spec = sweep_spec(c, u, y)
        load(base, spec, 4 * args.workers, args.workers)  # every worker up and warm
        with client(base) as one:
            lat = np.array([run_job(one, spec) for _ in range(args.latency_jobs)]) * 1e3
            stamps = dict(job_phases(one, spec) for _ in range(args.latency_jobs))
        phases = phase_medians(stamps, broker_times(st.env["REDIS_URL"], list(stamps)))
        procs = {"api": api.pid, "workers": workers.pid, "broker": broker.pid}
        cpu0 = {k: cpu_seconds(p) for k, p in procs.items()}
        clients0 = time.process_time()
        thr, under_load = load(base, spec, args.jobs, args.clients)
        clients_ms = (time.process_time() - clients0) / args.jobs * 1e3
        cpu = {k: (cpu_seconds(p) - cpu0[k]) / args.jobs * 1e3 for k, p in procs.items()}
        loaded = np.array(under_load) * 1e3
        # the in-process job again, with the service idle: on a shared machine its CPU time drifts with
        # the load; the mean of the two is what the service's figures are compared with
        job_cpu_before = job_cpu_ms
        job_cpu_ms = (job_cpu_ms + baseline_ms(u, y)[2]) / 2

        how = "POST ?wait=" if WAIT_IN_POST else "POST, GET ?wait="
        print(f"order_sweep, {args.samples} samples, max_order {PARAMS['max_order']}; "
              f"{args.workers} workers; each client: {how}")
        print(f"  in-process, sysid.order_sweep:              {lib_ms:7.1f} ms")
        print(f"  in-process, whole job (compute+doc+curves):  {job_ms:7.1f} ms")
        print(
            f"  1 client, end to end ({args.latency_jobs} jobs): p50 {np.percentile(lat, 50):6.1f} ms, "
            f"p95 {np.percentile(lat, 95):6.1f} ms  (target p50 <= 25; "
            f"{np.percentile(lat, 50) / job_ms:.1f}x the in-process job)"
        )
        print(
            f"    its parts ({args.latency_jobs} more jobs, medians, ms): "
            + ", ".join(f"{name} {value:.1f}" for name, value in zip(PARTS, phases, strict=True))
        )
        print(
            f"  {args.clients} clients ({args.jobs} jobs): {thr:6.1f} jobs/s (target >= 60; in-process job "
            f"on {args.workers} cores would be {args.workers * 1e3 / job_ms:.0f}/s), latency "
            f"p50 {np.percentile(loaded, 50):6.1f} ms, p99 {np.percentile(loaded, 99):6.1f} ms",
            flush=True,
        )
        total = sum(cpu.values())
        print(
            "  CPU ms per job in the throughput run: "
            + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items())
            + f"; total {total:.1f} = {total / job_cpu_ms:.2f}x the in-process job's {job_cpu_ms:.1f}"
            f" (CPU, mean of {job_cpu_before:.1f} before and {2 * job_cpu_ms - job_cpu_before:.1f} after)"
            f" -> at most {2e3 / total:.0f} jobs/s on 2 cores of their own",
            flush=True,
        )
        print(
            f"  service overhead beyond the job, CPU ms per job: workers {cpu['workers'] - job_cpu_ms:.1f}, "
            f"API {cpu['api']:.1f}, broker {cpu['broker']:.1f}",
            flush=True,
        )
        print(
            f"  CPU ms per job of this benchmark's own {args.clients} clients ({CLIENT}, on the same cores): "
            f"{clients_ms:.1f}; service + clients {total + clients_ms:.1f} -> at most "
            f"{2e3 / (total + clients_ms):.0f} jobs/s on 2 cores",
            flush=True,
        )
        if args.uploads:
            uploads(c, 1_000_000)
    return 0


if __name__ == "__main__":
    sys.exit(main())
