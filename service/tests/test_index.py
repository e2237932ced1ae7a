"""The listing index (service/index.py): pages in O(page), filters, tenants, rebuild from the data."""

from __future__ import annotations

from fastapi.testclient import TestClient

from service.app import create_app
from service.index import FILE_NAME
from service.jobs import new_job_doc, now_iso
from service.settings import Settings
from service.storage import Storage


def _jobs(st: Storage, n: int, tenant: str | None = None, prefix: str = "job_") -> list[str]:
    ids = []
    for i in range(n):
        doc = new_job_doc(f"{prefix}{i:05d}", "order_sweep" if i % 2 else "sleep", f"rec_{i % 3}", [], [], [],
                          {}, None)
        doc.update(created_ts=1000.0 + i // 2, tenant=tenant)  # pairs share a timestamp: ties by id
        assert st.create_job(doc)
        ids.append(doc["id"])
    return ids


def _walk(client: TestClient, **params) -> list[str]:
    seen, token = [], None
    while True:
        q = {**params, **({"page_token": token} if token else {})}
        body = client.get("/v1/jobs", params=q).json()
        seen += [j["id"] for j in body["items"]]
        token = body["next_page_token"]
        if token is None:
            return seen


def _client(tmp_path) -> TestClient:
    settings = Settings(SYSID_DATA_DIR=str(tmp_path), REDIS_URL="redis://127.0.0.1:1/0", SYSID_TEST_KINDS="1")
    return TestClient(create_app(settings))


def test_a_page_is_read_from_the_index_alone(tmp_path, monkeypatch):
    st = Storage(tmp_path)
    ids = _jobs(st, 300)
    reads = []
    original = Storage.load_job
    monkeypatch.setattr(Storage, "load_job", lambda self, jid: reads.append(jid) or original(self, jid))
    client = _client(tmp_path)
    body = client.get("/v1/jobs", params={"page_size": 20}).json()
    newest = sorted(ids, key=lambda i: (1000 + int(i[4:]) // 2, i), reverse=True)
    assert [j["id"] for j in body["items"]] == newest[:20]
    assert reads == []  # not 300 documents read: the index holds the page


def test_pages_walk_every_job_once_with_filters(tmp_path):
    st = Storage(tmp_path)
    ids = _jobs(st, 57)
    client = _client(tmp_path)
    assert sorted(_walk(client, page_size=7)) == sorted(ids)
    sleeps = _walk(client, page_size=5, kind="sleep")
    assert sorted(sleeps) == sorted(i for n, i in enumerate(ids) if n % 2 == 0)
    on_rec = _walk(client, page_size=4, record_id="rec_1", kind="order_sweep")
    assert sorted(on_rec) == sorted(i for n, i in enumerate(ids) if n % 3 == 1 and n % 2)


def test_status_changes_through_update_job_reach_the_index(tmp_path):
    st = Storage(tmp_path)
    ids = _jobs(st, 6)
    st.update_job(ids[2], lambda d: {**d, "status": "succeeded", "finished_at": now_iso()})
    client = _client(tmp_path)
    assert _walk(client, status="succeeded") == [ids[2]]
    assert sorted(_walk(client, status="queued")) == sorted(set(ids) - {ids[2]})
    st.delete_job(ids[2])
    assert _walk(client, status="succeeded") == []


def test_index_is_rebuilt_from_the_data_directory(tmp_path):
    st = Storage(tmp_path)
    ids = _jobs(st, 12, tenant="acme")
    st.index.close()
    (tmp_path / FILE_NAME).unlink()
    st2 = Storage(tmp_path)  # a start without the index file
    docs, last = st2.page_jobs({}, None, 100, tenant="acme")
    assert sorted(d["id"] for d in docs) == sorted(ids) and last is None
    assert st2.page_jobs({}, None, 100, tenant="globex") == ([], None)
    assert st2.index.usage("acme")["active_jobs"] == 12
    (tmp_path / FILE_NAME).write_bytes(b"this is not a database" * 100)  # corrupt: recreated
    st3 = Storage(tmp_path)
    assert len(st3.page_jobs({}, None, 100)[0]) == 12


def test_a_deep_page_seeks_the_index_instead_of_scanning(tmp_path):
    st = Storage(tmp_path)
    ids = _jobs(st, 40)
    for filters, tenant in (({}, None), ({"status": "queued"}, None), ({"record_id": "rec_1"}, "acme")):
        st.index.page("jobs", tenant, filters, (1010.0, ids[20]), 5)
        with st.index._db() as db:
            n = st.index.last_sql.count("?")
            plan = db.execute("EXPLAIN QUERY PLAN " + st.index.last_sql, [0] * n).fetchall()
        details = " ".join(str(row[-1]) for row in plan)
        assert "SEARCH" in details and "(created_ts,id)<" in details.replace(" ", ""), details
        assert "TEMP B-TREE" not in details  # no sort of the matching rows either


def test_the_metrics_counters_follow_every_change_and_a_rebuild(tmp_path):
    """The counters the triggers keep equal a full count of the rows after any sequence of writes."""
    import random

    st = Storage(tmp_path)
    rng = random.Random(4)
    ids = _jobs(st, 60)
    succeeded_elapsed: dict[str, list[float]] = {}

    def set_status(job_id: str, status: str) -> None:
        def change(d):
            d.update(status=status, elapsed_s=rng.uniform(0, 3) if status == "succeeded" else None)
            return d

        before = st.load_job(job_id)["status"]
        doc = st.update_job(job_id, change)
        if status == "succeeded" and before != "succeeded":
            succeeded_elapsed.setdefault(doc["kind"], []).append(doc["elapsed_s"])

    for _ in range(300):
        job_id = rng.choice(ids)
        if rng.random() < 0.05 and job_id in ids:
            st.delete_job(job_id)
            ids.remove(job_id)
            continue
        set_status(job_id, rng.choice(["queued", "running", "succeeded", "failed", "canceled"]))

    def truth() -> dict:
        with st.index._db() as db:
            rows = db.execute("SELECT kind, status, COUNT(*) FROM jobs GROUP BY 1, 2").fetchall()
            job_bytes = db.execute("SELECT COALESCE(SUM(bytes), 0) FROM jobs").fetchone()[0]
        return {(k, s): n for k, s, n in rows}, job_bytes

    counts, job_bytes = truth()
    m = st.index.metrics()
    assert m["jobs"] == counts and m["stored_bytes"].get("jobs", 0) == job_bytes
    for kind, values in succeeded_elapsed.items():  # every job that became succeeded, deleted ones too
        buckets, n, total = m["durations"][kind]
        assert n == len(values) and abs(total - sum(values)) < 1e-9
        assert buckets[1.0] == sum(v <= 1.0 for v in values)
    st.rebuild_index()  # after a rebuild: the stored rows again, and the stored succeeded jobs' durations
    m = st.index.metrics()
    assert m["jobs"] == counts
    stored = [d for d in st.list_jobs() if d["status"] == "succeeded"]
    assert sum(v[1] for v in m["durations"].values()) == len(stored)


def test_a_metrics_scrape_reads_no_job_rows(tmp_path, monkeypatch):
    """``GET /metrics`` answers from the counters: listing the jobs or paging the index would raise."""
    client = _client(tmp_path)
    st = client.app.state.storage
    ids = _jobs(st, 40)
    for job_id in ids[:10]:
        st.update_job(job_id, lambda d: {**d, "status": "succeeded", "elapsed_s": 0.2})

    def refuse(*a, **k):
        raise AssertionError("a scrape read the job rows")

    monkeypatch.setattr(Storage, "list_jobs", refuse)
    monkeypatch.setattr(type(st.index), "page", refuse)
    text = client.get("/metrics").text
    kinds = {"order_sweep": 0, "sleep": 0}
    for job_id in ids[:10]:
        kinds["order_sweep" if int(job_id[-5:]) % 2 else "sleep"] += 1
    for kind, n in kinds.items():
        assert f'sysid_jobs{{kind="{kind}",status="succeeded"}} {float(n)}' in text
        assert f'sysid_jobs{{kind="{kind}",status="queued"}} {float(20 - n)}' in text
        assert f'sysid_job_duration_seconds_bucket{{kind="{kind}",le="0.25"}} {float(n)}' in text
        assert f'sysid_job_duration_seconds_bucket{{kind="{kind}",le="0.1"}} 0.0' in text


def _active_truth(st: Storage) -> dict[str, int]:
    """Active jobs by tenant ('' for none) counted on the job rows: what the counters must equal."""
    with st.index._db() as db:
        rows = db.execute(
            "SELECT COALESCE(tenant, ''), COUNT(*) FROM jobs WHERE status IN ('queued', 'running') GROUP BY 1"
        ).fetchall()
    return {t: n for t, n in rows}


def _active_counters(st: Storage, tenants: list[str | None]) -> dict[str, int]:
    out = {}
    for t in tenants:
        mine, _ = st.index.active_counts(t)
        if mine:
            out[t or ""] = mine
    return out


def test_the_active_job_counters_follow_every_change_and_a_rebuild(tmp_path):
    """The per-tenant active counts the quota reads equal a count of the rows after random creates,
    status changes and deletes, for every tenant and the open one; and again after a rebuild."""
    import random

    st = Storage(tmp_path)
    rng = random.Random(7)
    tenants: list[str | None] = [None, "acme", "globex"]
    ids = []
    for t in tenants:
        ids += _jobs(st, 15, tenant=t, prefix=f"job_{t or 'open'}_")
    for step in range(400):
        job_id = rng.choice(ids)
        r = rng.random()
        if r < 0.05:
            st.delete_job(job_id)
            ids.remove(job_id)
        elif r < 0.10:
            doc = new_job_doc(f"job_new{step:04d}", "sleep", "rec_0", [], [], [], {}, None)
            doc["tenant"] = rng.choice(tenants)
            doc["status"] = rng.choice(["queued", "running", "succeeded"])
            assert st.create_job(doc)
            ids.append(doc["id"])
        else:
            status = rng.choice(["queued", "running", "succeeded", "failed", "canceled"])
            st.update_job(job_id, lambda d, s=status: {**d, "status": s})
    truth = _active_truth(st)
    assert sum(truth.values()) > 0 and len(truth) == 3
    assert _active_counters(st, tenants) == truth
    assert st.index.active_counts("nobody") == (0, sum(truth.values()))
    assert st.index.queued_total() == sum(truth.values())
    assert st.index.active_jobs("acme") == truth.get("acme", 0)
    st.rebuild_index()
    assert _active_counters(st, tenants) == truth == _active_truth(st)


def _churn(root: str, prefix: str, seed: int, n: int) -> None:
    """One process's writes (as an API or a worker process makes them): creates, status changes, deletes."""
    import random

    st = Storage(root)
    rng = random.Random(seed)
    mine: list[str] = []
    for i in range(n):
        if not mine or rng.random() < 0.3:
            doc = new_job_doc(f"{prefix}{i:04d}", "sleep", "rec_0", [], [], [], {}, None)
            doc["tenant"] = rng.choice([None, "acme"])
            assert st.create_job(doc)
            mine.append(doc["id"])
        elif rng.random() < 0.1:
            st.delete_job(mine.pop(rng.randrange(len(mine))))
        else:
            status = rng.choice(["running", "succeeded", "failed", "queued"])
            st.update_job(rng.choice(mine), lambda d, s=status: {**d, "status": s})


def test_the_active_job_counters_are_exact_with_concurrent_writer_processes(tmp_path):
    import multiprocessing

    Storage(tmp_path).index.close()  # the index exists before the writers start
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=_churn, args=(str(tmp_path), f"job_p{k}_", k, 150)) for k in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
        assert p.exitcode == 0
    st = Storage(tmp_path)
    truth = _active_truth(st)
    assert sum(truth.values()) > 0
    assert _active_counters(st, [None, "acme"]) == truth
