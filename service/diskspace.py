"""Free space in the data directory: the ``507`` refusal below ``SYSID_MIN_FREE_BYTES``, and the cleanup of
``tmp/`` (half-assembled uploads and outputs) and ``trash/`` (trees being deleted).

Refusing new uploads and submissions while some space is left keeps room for what is already accepted
(running jobs' outputs, the job documents' status updates) and for a broker that shares the disk.
"""

from __future__ import annotations

import errno
import logging
import shutil
import time
from pathlib import Path

from fastapi import Request

from service.problems import TYPE_BASE, ProblemError

log = logging.getLogger("sysid.diskspace")
_WRITES = frozenset({"POST", "PUT", "PATCH"})
_cache: dict[Path, tuple[float, int]] = {}


def free_bytes(path: Path, max_age_s: float = 1.0) -> int:
    """Bytes free for an unprivileged writer on the filesystem of ``path`` (cached ``max_age_s``)."""
    now = time.monotonic()
    hit = _cache.get(path)
    if hit is not None and now - hit[0] < max_age_s:
        return hit[1]
    free = shutil.disk_usage(path).free
    _cache[path] = (now, free)
    return free


def is_disk_full(exc: BaseException) -> bool:
    """Whether ``exc`` is the filesystem saying it is full (``ENOSPC``) or over quota (``EDQUOT``)."""
    return isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)


def insufficient_storage(free: int, minimum: int) -> ProblemError:
    """The ``507`` problem for a write refused because the data directory is (nearly) full."""
    return ProblemError(
        507,
        "Insufficient storage",
        f"the server's storage is nearly full ({free} bytes free, below the reserve of {minimum} bytes, "
        "SYSID_MIN_FREE_BYTES); nothing was stored, retry later",
        type_=TYPE_BASE + "insufficient-storage",
        headers={"Retry-After": "60"},
    )


def require_free_space(request: Request) -> None:
    """Refuse a write request with ``507`` while free space is below the reserve (a check of the guard
    every ``/v1`` router depends on, ``service.dependencies.guard``; one ``statvfs`` a second at most)."""
    if request.method not in _WRITES:
        return
    settings = request.app.state.settings
    if settings.min_free_bytes <= 0:
        return
    free = free_bytes(request.app.state.storage.root)
    if free < settings.min_free_bytes:
        raise insufficient_storage(free, settings.min_free_bytes)


def clean_scratch(root: Path, older_than_s: float) -> int:
    """Remove entries of ``root/tmp`` and ``root/trash`` last modified more than ``older_than_s`` ago.

    Parameters
    ----------
    root : Path
        The data directory.
    older_than_s : float
        Age in seconds (0: everything, for a start when no process of the stack is running).

    Returns
    -------
    int
        How many entries were removed.
    """
    removed = 0
    cutoff = time.time() - older_than_s
    for sub in ("tmp", "trash"):
        d = Path(root) / sub
        if not d.is_dir():
            continue
        for entry in d.iterdir():
            try:
                if entry.lstat().st_mtime > cutoff:
                    continue
                if entry.is_dir() and not entry.is_symlink():
                    shutil.rmtree(entry, ignore_errors=True)
                else:
                    entry.unlink(missing_ok=True)
                removed += 1
            except FileNotFoundError:
                continue
    if removed:
        log.info("removed %d leftover entries from %s/tmp and trash", removed, root)
    return removed
