"""The worker's maintenance (run by the reaper about once a minute): retention and scratch cleanup.

- jobs finished more than ``SYSID_JOB_RETENTION_DAYS`` ago are deleted with their result, curves and
  artifacts;
- records created more than ``SYSID_RECORD_RETENTION_DAYS`` ago are deleted, unless a job on them is still
  queued or running (they go at a later pass);
- entries of ``tmp/`` and ``trash/`` older than ``max(SYSID_TMP_MAX_AGE_S, SYSID_JOB_TIMEOUT_S + 120)`` are
  removed (what a crash mid-save or mid-delete left).

A retention of 0 keeps that kind of object until the client deletes it. The candidates come from the
listing index (service/index.py), at most ``batch`` of each kind per pass.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass
from typing import Any

from service.app import scratch_age_s
from service.diskspace import clean_scratch
from service.settings import Settings
from service.storage import NotFound, Storage

log = logging.getLogger("sysid.maintenance")


@dataclass(frozen=True)
class MaintenanceReport:
    """What one maintenance pass removed."""

    jobs_deleted: int
    records_deleted: int
    scratch_removed: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def purge_expired(
    storage: Storage, settings: Settings, *, now: float | None = None, batch: int = 1000
) -> tuple[int, int]:
    """Delete the jobs and records past their retention; returns (jobs, records) deleted.

    Parameters
    ----------
    storage : Storage
        The data directory.
    settings : Settings
        ``job_retention_days``, ``record_retention_days``.
    now : float, optional
        The current time (seconds since the epoch).
    batch : int
        At most this many of each kind per call.

    Returns
    -------
    tuple of int
        Jobs deleted, records deleted.
    """
    now = time.time() if now is None else now
    jobs = records = 0
    if settings.job_retention_days > 0:
        for job_id in storage.index.expired("jobs", now - settings.job_retention_days * 86400, batch):
            try:
                storage.delete_job(job_id)
                jobs += 1
            except NotFound:
                storage.index.drop_job(job_id)
    if settings.record_retention_days > 0:
        cutoff = now - settings.record_retention_days * 86400
        for record_id in storage.index.expired("records", cutoff, batch):
            if storage.index.has_active_jobs(record_id):
                continue  # a queued or running job still needs it
            try:
                storage.delete_record(record_id)
                records += 1
            except NotFound:
                storage.index.drop_record(record_id)
    if jobs or records:
        log.info("retention: deleted %d jobs and %d records", jobs, records)
    return jobs, records


def maintain(storage: Storage, settings: Settings) -> MaintenanceReport:
    """One maintenance pass: retention, then the cleanup of ``tmp/`` and ``trash/``."""
    jobs, records = purge_expired(storage, settings)
    scratch = clean_scratch(storage.root, scratch_age_s(settings))
    return MaintenanceReport(jobs, records, scratch)
