"""What the event log adds to publishing a job event (``service.notify.publish``).

Against a broker of its own (redis-server from PATH, else the embedded valkey), times N publications of
a progress event through a pipeline, one round trip each, as the worker sends them:

- ``log``: ``notify.publish`` (one EVAL: XADD to the capped log + PUBLISH on the three channels);
- ``before``: the three PUBLISH commands alone, as publishing worked before the log.

It prints the time per event (client wall time, the round trip included) and the broker's CPU per event
(``INFO cpu``, used_cpu_sys + used_cpu_user), and the log's memory at its cap.

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/event_log.py [--events 20000]
"""

from __future__ import annotations

import argparse
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import redis  # noqa: E402

from service import notify  # noqa: E402
from service.run import broker_binary, free_port, start_broker  # noqa: E402


def broker_cpu(conn: redis.Redis) -> float:
    info = conn.info("cpu")
    return float(info["used_cpu_sys"]) + float(info["used_cpu_user"])


def run(conn: redis.Redis, n: int, with_log: bool) -> tuple[float, float]:
    event = notify.JobEvent("job_0123456789abcdef0123", "running", 1, {"fraction": 0.5, "stage": "sweeping"},
                            "tenant-a")
    data = event.to_json()
    cpu0, t0 = broker_cpu(conn), time.perf_counter()
    for _ in range(n):
        with conn.pipeline(transaction=False) as pipe:
            if with_log:
                notify.publish(conn, event, pipeline=pipe)
            else:
                for ch in event.channels():
                    pipe.publish(ch, data)
            pipe.execute()
    return (time.perf_counter() - t0) / n, (broker_cpu(conn) - cpu0) / n


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--events", type=int, default=20000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        binary = shutil.which("redis-server") or broker_binary()
        proc, url = start_broker(Path(tmp), free_port(), binary=binary)
        try:
            conn = redis.Redis.from_url(url)
            run(conn, 500, True)  # warm both paths
            run(conn, 500, False)
            before = run(conn, args.events, False)
            log = run(conn, args.events, True)
            mem = conn.memory_usage(notify.EVENT_LOG) or 0
            print(f"{'':8} {'us/event':>9} {'broker CPU us/event':>20}")
            for name, (wall, cpu) in (("before", before), ("log", log)):
                print(f"{name:8} {wall * 1e6:>9.1f} {cpu * 1e6:>20.1f}")
            print(f"event log: {conn.xlen(notify.EVENT_LOG)} entries, {mem / 1e6:.2f} MB")
        finally:
            proc.kill()
            proc.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
