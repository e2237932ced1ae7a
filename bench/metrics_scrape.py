"""What a ``GET /metrics`` scrape costs as the stored jobs grow.

For each N, writes N job documents into a fresh data directory (as the API would, without the fsyncs; a
third of them succeeded with a run time), builds the listing index, and times in-process:

- ``scrape``: the app's whole ``GET /metrics`` (TestClient; the counters kept by the index's triggers; no
  broker configured, so the broker gauges answer ``sysid_broker_up 0`` at once);
- ``before``: what a scrape read before the counters, for the same N: every job document
  (``Storage.list_jobs``) and a walk of the data directory for the stored bytes.

Target: the scrape's time does not grow with N (the "before" column does, linearly).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/metrics_scrape.py [--jobs 1000 10000 30000]
"""

from __future__ import annotations

import argparse
import logging
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastapi.testclient import TestClient  # noqa: E402

from service.app import create_app  # noqa: E402
from service.jobs import new_job_doc  # noqa: E402
from service.settings import Settings  # noqa: E402
from service.storage import Storage, atomic_write_json  # noqa: E402


def fill(root: Path, n: int) -> None:
    st = Storage(root)
    for i in range(n):
        doc = new_job_doc(f"job_{i:07d}", ("order_sweep", "lp_check", "closed_loop_subspace")[i % 3],
                          f"rec_{i % 50}", ["u"], ["y"], [], {}, None)
        if i % 3 == 0:
            doc.update(status="succeeded", elapsed_s=0.01 * (i % 97))
        atomic_write_json(root / "jobs" / doc["id"] / "job.json", doc, fsync=False)
    st.rebuild_index()
    st.index.close()


def walk_bytes(root: Path) -> int:
    total = 0
    for dirpath, _dirs, files in os.walk(root):
        for f in files:
            total += os.stat(os.path.join(dirpath, f)).st_size
    return total


def timed(fn, repeat: int) -> float:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return statistics.median(out)


def measure(root: Path, n: int) -> tuple[float, float]:
    """(scrape, before) median seconds at ``n`` stored jobs."""
    fill(root, n)
    settings = Settings(SYSID_DATA_DIR=str(root), REDIS_URL="", SYSID_TEST_KINDS="0")
    client = TestClient(create_app(settings))
    assert client.get("/metrics").status_code == 200
    scrape = timed(lambda: client.get("/metrics"), 20)
    st = client.app.state.storage
    before = timed(lambda: (st.list_jobs(), walk_bytes(root / "jobs"), walk_bytes(root / "records")), 3)
    return scrape, before


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, nargs="+", default=[1000, 10000, 30000])
    args = ap.parse_args()
    logging.getLogger("httpx").setLevel(logging.WARNING)
    print(f"{'jobs':>8} {'scrape ms':>10} {'before ms':>10}")
    for n in args.jobs:
        with tempfile.TemporaryDirectory() as tmp:
            scrape, before = measure(Path(tmp), n)
            print(f"{n:>8} {scrape * 1e3:>10.2f} {before * 1e3:>10.1f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
