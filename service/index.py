"""The listing index: an embedded SQLite file next to the data (``<data dir>/index.sqlite3``).

The files under ``records/`` and ``jobs/`` stay the truth; the index holds what listings filter and sort on
(tenant, status, kind, record, creation time), a copy of each document (a page is one indexed query, no
file reads: O(page), not O(all jobs)) and what quotas count (records, stored bytes, active jobs).
``Storage`` keeps it current on every write (a record saved or deleted, a job created, updated through
``update_job`` or deleted); it is rebuilt from the data directory when it is missing, unreadable or of
another schema version, and ``python -m service.index <data dir>`` rebuilds it by hand.

SQLite in WAL mode lets the API and the workers (separate processes on one host) write it concurrently.
A failed index write never fails the data write: it is logged and the index is marked stale, so the next
start rebuilds it.

Triggers keep the figures ``GET /metrics`` shows current as rows change (a scrape reads a few small
tables, never the job rows): jobs by kind and status, bytes stored, and a histogram of the succeeded jobs'
run times (by kind; it counts every job that succeeded since the index was built, the succeeded jobs stored
then included). They also keep each tenant's count of active (queued or running) jobs, which the
submission quota and the service-wide queue ceiling read (one row per tenant, not a count of job rows).
A trigger runs inside the statement that changes the row, so the counters are exact whichever process
(API or worker) writes.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import sqlite3
import sys
import threading
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import orjson

log = logging.getLogger("sysid.index")

SCHEMA_VERSION = 4
FILE_NAME = "index.sqlite3"
ACTIVE = ("queued", "running")
JOB_FILTERS = ("status", "kind", "record_id")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, tenant TEXT, status TEXT NOT NULL, kind TEXT, record_id TEXT,
    created_ts REAL NOT NULL, finished_ts REAL, bytes INTEGER NOT NULL DEFAULT 0, doc TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS jobs_by_time ON jobs (created_ts DESC, id DESC);
CREATE INDEX IF NOT EXISTS jobs_by_tenant ON jobs (tenant, created_ts DESC, id DESC);
CREATE INDEX IF NOT EXISTS jobs_by_status ON jobs (status, created_ts DESC, id DESC);
CREATE INDEX IF NOT EXISTS jobs_by_record ON jobs (record_id, created_ts DESC, id DESC);
CREATE TABLE IF NOT EXISTS records (
    id TEXT PRIMARY KEY, tenant TEXT, created_ts REAL NOT NULL, bytes INTEGER NOT NULL DEFAULT 0,
    doc TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS records_by_time ON records (created_ts DESC, id DESC);
CREATE INDEX IF NOT EXISTS records_by_tenant ON records (tenant, created_ts DESC, id DESC);
""" + """
CREATE TABLE IF NOT EXISTS job_counts (
    kind TEXT NOT NULL, status TEXT NOT NULL, n INTEGER NOT NULL, PRIMARY KEY (kind, status)
);
CREATE TABLE IF NOT EXISTS stored_bytes (what TEXT PRIMARY KEY, n INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS duration_buckets (le REAL PRIMARY KEY);
CREATE TABLE IF NOT EXISTS job_durations (
    kind TEXT NOT NULL, le REAL NOT NULL, n INTEGER NOT NULL, PRIMARY KEY (kind, le)
);
CREATE TABLE IF NOT EXISTS job_duration_sums (
    kind TEXT PRIMARY KEY, n INTEGER NOT NULL, total REAL NOT NULL
);
-- active (queued or running) jobs by tenant; '' stands for no tenant (open mode), not a tenant name
CREATE TABLE IF NOT EXISTS active_jobs (tenant TEXT PRIMARY KEY, n INTEGER NOT NULL);

CREATE TRIGGER IF NOT EXISTS jobs_activated AFTER INSERT ON jobs
WHEN NEW.status IN ('queued', 'running') BEGIN
    INSERT INTO active_jobs VALUES (COALESCE(NEW.tenant, ''), 1) ON CONFLICT (tenant) DO UPDATE SET n = n + 1;
END;
CREATE TRIGGER IF NOT EXISTS jobs_deactivated AFTER DELETE ON jobs
WHEN OLD.status IN ('queued', 'running') BEGIN
    UPDATE active_jobs SET n = n - 1 WHERE tenant = COALESCE(OLD.tenant, '');
END;
CREATE TRIGGER IF NOT EXISTS jobs_reactivated AFTER UPDATE OF status, tenant ON jobs
WHEN (OLD.status IN ('queued', 'running')) IS NOT (NEW.status IN ('queued', 'running'))
    OR OLD.tenant IS NOT NEW.tenant BEGIN
    UPDATE active_jobs SET n = n - 1
        WHERE OLD.status IN ('queued', 'running') AND tenant = COALESCE(OLD.tenant, '');
    INSERT INTO active_jobs SELECT COALESCE(NEW.tenant, ''), 1 WHERE NEW.status IN ('queued', 'running')
        ON CONFLICT (tenant) DO UPDATE SET n = n + 1;
END;

CREATE TRIGGER IF NOT EXISTS jobs_counted AFTER INSERT ON jobs BEGIN
    INSERT INTO job_counts VALUES (COALESCE(NEW.kind, ''), NEW.status, 1)
        ON CONFLICT (kind, status) DO UPDATE SET n = n + 1;
    INSERT INTO stored_bytes VALUES ('jobs', NEW.bytes) ON CONFLICT (what) DO UPDATE SET n = n + excluded.n;
END;
CREATE TRIGGER IF NOT EXISTS jobs_uncounted AFTER DELETE ON jobs BEGIN
    UPDATE job_counts SET n = n - 1 WHERE kind = COALESCE(OLD.kind, '') AND status = OLD.status;
    UPDATE stored_bytes SET n = n - OLD.bytes WHERE what = 'jobs';
END;
CREATE TRIGGER IF NOT EXISTS jobs_recounted AFTER UPDATE OF status ON jobs
WHEN NEW.status IS NOT OLD.status BEGIN
    UPDATE job_counts SET n = n - 1 WHERE kind = COALESCE(OLD.kind, '') AND status = OLD.status;
    INSERT INTO job_counts VALUES (COALESCE(NEW.kind, ''), NEW.status, 1)
        ON CONFLICT (kind, status) DO UPDATE SET n = n + 1;
END;
CREATE TRIGGER IF NOT EXISTS jobs_resized AFTER UPDATE OF bytes ON jobs WHEN NEW.bytes IS NOT OLD.bytes BEGIN
    INSERT INTO stored_bytes VALUES ('jobs', NEW.bytes - OLD.bytes)
        ON CONFLICT (what) DO UPDATE SET n = n + excluded.n;
END;
CREATE TRIGGER IF NOT EXISTS jobs_timed_on_update AFTER UPDATE OF status ON jobs
WHEN NEW.status = 'succeeded' AND OLD.status IS NOT 'succeeded'
    AND json_type(NEW.doc, '$.elapsed_s') IN ('real', 'integer') BEGIN
    INSERT INTO job_durations SELECT COALESCE(NEW.kind, ''), le, 1 FROM duration_buckets
        WHERE json_extract(NEW.doc, '$.elapsed_s') <= le ON CONFLICT (kind, le) DO UPDATE SET n = n + 1;
    INSERT INTO job_duration_sums VALUES (COALESCE(NEW.kind, ''), 1, json_extract(NEW.doc, '$.elapsed_s'))
        ON CONFLICT (kind) DO UPDATE SET n = n + 1, total = total + excluded.total;
END;
CREATE TRIGGER IF NOT EXISTS jobs_timed_on_insert AFTER INSERT ON jobs
WHEN NEW.status = 'succeeded' AND json_type(NEW.doc, '$.elapsed_s') IN ('real', 'integer') BEGIN
    INSERT INTO job_durations SELECT COALESCE(NEW.kind, ''), le, 1 FROM duration_buckets
        WHERE json_extract(NEW.doc, '$.elapsed_s') <= le ON CONFLICT (kind, le) DO UPDATE SET n = n + 1;
    INSERT INTO job_duration_sums VALUES (COALESCE(NEW.kind, ''), 1, json_extract(NEW.doc, '$.elapsed_s'))
        ON CONFLICT (kind) DO UPDATE SET n = n + 1, total = total + excluded.total;
END;
CREATE TRIGGER IF NOT EXISTS records_counted AFTER INSERT ON records BEGIN
    INSERT INTO stored_bytes VALUES ('records', NEW.bytes)
        ON CONFLICT (what) DO UPDATE SET n = n + excluded.n;
END;
CREATE TRIGGER IF NOT EXISTS records_uncounted AFTER DELETE ON records BEGIN
    UPDATE stored_bytes SET n = n - OLD.bytes WHERE what = 'records';
END;
"""
# the upper bounds (s) of the job-duration histogram's buckets (GET /metrics adds +Inf)
DURATION_BUCKETS = (0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 900.0)
_COUNTERS = ("job_counts", "stored_bytes", "job_durations", "job_duration_sums", "active_jobs")

Key = tuple[float, str]  # (created_ts, id): the listing order, newest first
_Q9 = ", ".join("?" * 9)


def _iso_ts(iso: str | None) -> float | None:
    if not iso:
        return None
    from datetime import datetime

    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def _json(doc: dict[str, Any]) -> str:
    # orjson (a sixth of json.dumps' time for a job document; NaN as null, as the stored job.json has
    # it); decoded: the column is TEXT, which SQLite's JSON functions in the triggers read
    return orjson.dumps(doc, option=orjson.OPT_NON_STR_KEYS).decode()


def job_row(doc: dict[str, Any], size: int = 0) -> tuple[Any, ...]:
    """The index row of a job document (``size``: bytes of its outputs)."""
    return (
        doc["id"],
        doc.get("tenant"),
        str(doc.get("status")),
        doc.get("kind"),
        doc.get("record_id"),
        float(doc.get("created_ts") or 0.0),
        _iso_ts(doc.get("finished_at")),
        size,
        _json(doc),
    )


def record_row(summary: dict[str, Any], size: int) -> tuple[Any, ...]:
    """The index row of a record summary (``size``: bytes of its files)."""
    return (
        summary["id"], summary.get("tenant"), float(summary.get("created_ts") or 0.0), size, _json(summary)
    )


def _rows(make: Any, items: list[tuple[dict[str, Any], int]]) -> list[tuple[Any, ...]]:
    """Index rows of (document, bytes) pairs; a malformed document is left out (and logged)."""
    out = []
    for doc, size in items:
        try:
            out.append(make(doc, size))
        except (KeyError, TypeError, ValueError, RecursionError) as exc:
            ident = str(doc.get("id"))[:64] if isinstance(doc, dict) else "?"
            log.warning("listing index: %r left out (%s: %s)", ident, type(exc).__name__, exc)
    return out


class ListingIndex:
    """The SQLite listing index of one data directory (one connection per process, used under a lock)."""

    def __init__(self, root: Path) -> None:
        self.path = Path(root) / FILE_NAME
        self._lock = threading.RLock()
        self._conn: sqlite3.Connection | None = None
        self._pid = -1
        self.last_sql = ""  # the last page query (its plan is checked in the tests)

    # ------------------------------------------------------------------ connection
    @contextlib.contextmanager
    def _db(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._conn is None or self._pid != os.getpid():  # a forked work horse opens its own
                self._conn = self._connect()
                self._pid = os.getpid()
            yield self._conn

    def _connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None, check_same_thread=False)
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute("PRAGMA recursive_triggers=ON")  # a row REPLACEd is uncounted before it is counted
        conn.executescript(_SCHEMA)
        conn.executemany("INSERT OR IGNORE INTO duration_buckets VALUES (?)",
                         [(b,) for b in DURATION_BUCKETS])
        return conn

    def close(self) -> None:
        with self._lock:
            if self._conn is not None and self._pid == os.getpid():
                self._conn.close()
            self._conn = None

    def _write(self, sql: str, params: Iterable[Any] = ()) -> None:
        """Run one write; on failure log it and mark the index stale (rebuilt at the next start)."""
        try:
            with self._db() as db:
                db.execute(sql, tuple(params))
        except sqlite3.Error as exc:
            log.error("listing index write failed (%s); it will be rebuilt at the next start", exc)
            with contextlib.suppress(OSError):
                (self.path.parent / (FILE_NAME + ".stale")).touch()

    # ------------------------------------------------------------------ state
    def needs_rebuild(self) -> bool:
        """Whether the index is missing, marked stale, unreadable or of another schema version."""
        if not self.path.exists() or (self.path.parent / (FILE_NAME + ".stale")).exists():
            return True
        try:
            with self._db() as db:
                row = db.execute("SELECT value FROM meta WHERE key = 'version'").fetchone()
        except sqlite3.Error:
            return True
        return row is None or row[0] != str(SCHEMA_VERSION)

    def rebuild(
        self, jobs: Iterable[tuple[dict[str, Any], int]], records: Iterable[tuple[dict[str, Any], int]]
    ) -> int:
        """Replace the index with rows for ``jobs`` and ``records`` ((document, bytes stored) pairs);
        returns the number of rows."""
        jobs, records = list(jobs), list(records)
        try:
            return self._fill(jobs, records)
        except sqlite3.DatabaseError as exc:  # a corrupt file: start a new one
            log.warning("listing index %s unusable (%s): recreating it", self.path, exc)
            self.close()
            for suffix in ("", "-wal", "-shm"):
                with contextlib.suppress(FileNotFoundError):
                    os.unlink(str(self.path) + suffix)
            return self._fill(jobs, records)

    def _fill(self, jobs: list[tuple[dict[str, Any], int]], records: list[tuple[dict[str, Any], int]]) -> int:
        with self._db() as db:
            try:
                db.execute("BEGIN IMMEDIATE")
                db.execute("DELETE FROM jobs")
                db.execute("DELETE FROM records")
                for table in _COUNTERS:  # the rows inserted next count themselves (triggers)
                    db.execute(f"DELETE FROM {table}")
                db.executemany(f"INSERT OR REPLACE INTO jobs VALUES ({_Q9})", _rows(job_row, jobs))
                db.executemany("INSERT OR REPLACE INTO records VALUES (?, ?, ?, ?, ?)",
                               _rows(record_row, records))
                n = len(jobs) + len(records)
                db.execute("INSERT OR REPLACE INTO meta VALUES ('version', ?)", (str(SCHEMA_VERSION),))
                db.execute("INSERT OR REPLACE INTO meta VALUES ('built_at', ?)", (str(time.time()),))
                db.execute("COMMIT")
            except BaseException:
                if db.in_transaction:
                    db.execute("ROLLBACK")
                raise
        with contextlib.suppress(FileNotFoundError):
            (self.path.parent / (FILE_NAME + ".stale")).unlink()
        return n

    # ------------------------------------------------------------------ writes
    def put_job(self, doc: dict[str, Any], size: int | None = None) -> None:
        """Insert or update a job's row; ``size``: the bytes of its outputs (``None``: unchanged)."""
        sql = (
            f"INSERT INTO jobs VALUES ({_Q9}) ON CONFLICT(id) DO UPDATE SET status = excluded.status, "
            "finished_ts = excluded.finished_ts, doc = excluded.doc"
        )
        if size is not None:
            sql += ", bytes = excluded.bytes"
        self._write(sql, job_row(doc, size or 0))

    def add_job(self, doc: dict[str, Any]) -> None:
        """Insert a new job's row, unless the job has one already (a worker that ran it meanwhile wrote
        a later state)."""
        self._write(f"INSERT INTO jobs VALUES ({_Q9}) ON CONFLICT(id) DO NOTHING", job_row(doc, 0))

    def set_job_bytes(self, job_id: str, size: int) -> None:
        self._write("UPDATE jobs SET bytes = ? WHERE id = ?", (size, job_id))

    def drop_job(self, job_id: str) -> None:
        self._write("DELETE FROM jobs WHERE id = ?", (job_id,))

    def put_record(self, summary: dict[str, Any], size: int) -> None:
        self._write("INSERT OR REPLACE INTO records VALUES (?, ?, ?, ?, ?)", record_row(summary, size))

    def drop_record(self, record_id: str) -> None:
        self._write("DELETE FROM records WHERE id = ?", (record_id,))

    # ------------------------------------------------------------------ reads
    def page(
        self, table: str, tenant: str | None, filters: dict[str, Any], after: Key | None, limit: int
    ) -> list[tuple[Key, dict[str, Any]]]:
        """Up to ``limit`` documents of ``table`` after ``after``, newest first, with their keys.

        Parameters
        ----------
        table : {"jobs", "records"}
            What to list.
        tenant : str or None
            Only this tenant's rows (``None``: every tenant's).
        filters : dict
            Column -> value (``None`` values are ignored); jobs: status, kind, record_id.
        after : tuple of (float, str) or None
            The key of the last row of the previous page.
        limit : int
            Rows wanted.

        Returns
        -------
        list of tuple of ((float, str), dict)
            (created_ts, id) key and document, newest first.
        """
        if table not in ("jobs", "records"):
            raise ValueError(table)
        where, params = [], []
        if tenant is not None:
            where.append("tenant = ?")
            params.append(tenant)
        for col, value in filters.items():
            if value is not None:
                if col not in JOB_FILTERS:
                    raise ValueError(col)
                where.append(f"{col} = ?")
                params.append(value)
        if after is not None:  # a row value: SQLite seeks the index to it (an OR here scanned every row)
            where.append("(created_ts, id) < (?, ?)")
            params += [after[0], after[1]]
        sql = f"SELECT created_ts, id, doc FROM {table}"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY created_ts DESC, id DESC LIMIT ?"
        self.last_sql = sql
        with self._db() as db:
            rows = db.execute(sql, (*params, limit)).fetchall()
        return [((float(ts), str(i)), json.loads(doc)) for ts, i, doc in rows]

    def usage(self, tenant: str | None) -> dict[str, int]:
        """What a tenant holds: records, stored bytes (records' samples and jobs' outputs), active jobs."""
        cond, params = ("tenant IS ?", (tenant,))
        with self._db() as db:
            n_rec, rec_bytes = db.execute(
                f"SELECT COUNT(*), COALESCE(SUM(bytes), 0) FROM records WHERE {cond}", params
            ).fetchone()
            job_bytes, active = db.execute(
                f"SELECT COALESCE(SUM(bytes), 0), COALESCE(SUM(status IN {ACTIVE}), 0) FROM jobs "
                f"WHERE {cond}",
                params,
            ).fetchone()
        return {"records": int(n_rec), "stored_bytes": int(rec_bytes + job_bytes), "active_jobs": int(active)}

    def metrics(self) -> dict[str, Any]:
        """The figures the triggers keep (a few small tables; nothing here reads the job rows).

        Returns
        -------
        dict
            ``jobs``: {(kind, status): count} (counts > 0), ``stored_bytes``: {"records"|"jobs": bytes},
            ``durations``: {kind: ({le: count of succeeded jobs that ran <= le s}, count, total s)}.
        """
        with self._db() as db:
            rows = db.execute("SELECT kind, status, n FROM job_counts WHERE n > 0")
            jobs = {(k, st): int(n) for k, st, n in rows}
            stored = {w: int(n) for w, n in db.execute("SELECT what, n FROM stored_bytes")}
            sums = db.execute("SELECT kind, n, total FROM job_duration_sums").fetchall()
            buckets = db.execute("SELECT kind, le, n FROM job_durations").fetchall()
        durations: dict[str, tuple[dict[float, int], int, float]] = {}
        for kind, n, total in sums:
            durations[kind] = ({b: 0 for b in DURATION_BUCKETS}, int(n), float(total))
        for kind, le, n in buckets:
            if kind in durations:
                durations[kind][0][float(le)] = int(n)
        return {"jobs": jobs, "stored_bytes": stored, "durations": durations}

    def active_jobs(self, tenant: str | None) -> int:
        """A tenant's jobs waiting or running (``None``: the open principal's), from the triggers' counter."""
        return self.active_counts(tenant)[0]

    def queued_total(self) -> int:
        """Jobs of every tenant waiting or running (the service-wide queue length), from the counters."""
        return self.active_counts(None)[1]

    def active_counts(self, tenant: str | None) -> tuple[int, int]:
        """A tenant's active (queued or running) jobs and every tenant's, in one read of the counters.

        Parameters
        ----------
        tenant : str or None
            The tenant (``None``: the jobs without one, open mode).

        Returns
        -------
        tuple of (int, int)
            The tenant's active jobs and the service's; O(tenants), never a count of job rows.
        """
        with self._db() as db:
            mine, total = db.execute(
                "SELECT COALESCE(SUM(n * (tenant = ?)), 0), COALESCE(SUM(n), 0) FROM active_jobs",
                (tenant if tenant is not None else "",),
            ).fetchone()
        return int(mine), int(total)

    def has_active_jobs(self, record_id: str) -> bool:
        """Whether a job on ``record_id`` is queued or running."""
        with self._db() as db:
            sql = f"SELECT 1 FROM jobs WHERE record_id = ? AND status IN {ACTIVE} LIMIT 1"
            return db.execute(sql, (record_id,)).fetchone() is not None

    def expired(self, table: str, before_ts: float, limit: int = 1000) -> list[str]:
        """Ids of finished jobs (``finished_ts``) or records (``created_ts``) older than ``before_ts``."""
        col = "finished_ts" if table == "jobs" else "created_ts"
        if table not in ("jobs", "records"):
            raise ValueError(table)
        with self._db() as db:
            rows = db.execute(f"SELECT id FROM {table} WHERE {col} IS NOT NULL AND {col} < ? LIMIT ?",
                              (before_ts, limit))
            return [r[0] for r in rows]


def main(argv: list[str]) -> int:
    """``python -m service.index <data dir>``: rebuild the listing index from the data directory."""
    from service.storage import Storage

    if len(argv) != 1:
        print("usage: python -m service.index <data dir>", file=sys.stderr)
        return 2
    storage = Storage(argv[0])
    n = storage.rebuild_index()
    print(json.dumps({"index": str(storage.index.path), "rows": n}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
