"""Warm-up of the worker parent: each kind runs once on a tiny record before the worker takes jobs.

The worker forks an executor process that runs the jobs (``worker/executor.py``). A numba dispatcher
(``@njit(cache=True)`` in ``sysid``) gets its machine code at its first call: compiled, or loaded from
numba's on-disk cache (0.2-0.6 s per job for the kinds' kernels). Running every kind's ``compute`` once
in the parent compiles or loads each kernel with the argument types a job really passes (same code
path: ``JobContext`` arrays -> the public ``sysid`` function), and imports the modules the kinds import
lazily, so the executor (and any executor forked again after a cancel) inherits them ready.

On an empty numba cache the first warm-up compiles everything (tens of seconds) and writes the cache;
later starts load it. The workers of one host take turns (a file lock per numba cache), so on an empty
cache one compiles and the others then load its cache instead of all compiling at once. The warm-up
runs before the worker registers with the broker (jobs wait in the queue meanwhile), in the worker's
main thread: nothing is left running when the executor is forked. A case that fails is logged and
skipped; the worker starts anyway (that kernel is then loaded or compiled by the executor at its first
job, as without the warm-up).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.kinds import JobContext, JobKind

log = logging.getLogger("sysid.warmup")

N_SAMPLES = 400  # enough for every case below to run through (closed_loop_subspace's settling time)
LOCK_WAIT_S = 300.0  # longest wait for another worker's warm-up; then this one runs anyway


@dataclass(frozen=True)
class WarmupCase:
    """One ``compute`` call of one kind on the synthetic record (:func:`synthetic_channels`)."""

    kind: str
    inputs: tuple[str, ...] = ()
    outputs: tuple[str, ...] = ()
    references: tuple[str, ...] = ()
    params: Mapping[str, Any] = field(default_factory=dict)


# Every kind with numba kernels or lazily imported modules; a case per distinct kernel path.
CASES: tuple[WarmupCase, ...] = (
    WarmupCase("order_sweep", ("u",), ("y",), (), {"max_order": 3}),
    WarmupCase("order_sweep", ("u",), ("y",), (), {"max_order": 3, "estimator": "fmls"}),  # sysid.fmls
    WarmupCase("lp_check", ("u",), ("y",), (), {"p": 2, "q": 0}),
    WarmupCase(  # sysid.subspace: run_loop (every tracker: a code argument), simulate, _track
        "closed_loop_subspace",
        ("u0", "u1"),
        ("y0", "y1", "y2", "y3"),
        ("r0", "r1"),
        {"order": 4, "hankel_rows": 4, "forgetting": 0.9},
    ),
)


@dataclass(frozen=True)
class WarmupReport:
    """What :func:`warm_up` did: seconds, the cases run and failed, numba kernels with machine code."""

    seconds: float
    ran: tuple[str, ...]
    failed: tuple[str, ...]
    kernels_ready: int
    kernels_total: int
    threads: int


def synthetic_channels(n: int = N_SAMPLES, seed: int = 0) -> dict[str, np.ndarray]:
    """A small record: ``u``, ``y`` (a damped second-order ARX system) and the two-link arm's ``r0, r1``
    (references), ``y0..y3`` (outputs), ``u0, u1`` (plant inputs) from ``sysid.subspace.examples``."""
    from sysid.subspace.examples import two_link_arm

    rng = np.random.default_rng(seed)
    u = rng.standard_normal(n)
    y = np.zeros(n)
    for t in range(2, n):
        y[t] = 1.5 * y[t - 1] - 0.7 * y[t - 2] + u[t - 1] + 0.5 * u[t - 2]
    y += 0.01 * rng.standard_normal(n)
    arm = two_link_arm(seed, snr=50, n_samples=n)
    out = {"u": u, "y": y}
    out |= {f"r{i}": np.ascontiguousarray(arm.r[:, i]) for i in range(arm.r.shape[1])}
    out |= {f"y{i}": np.ascontiguousarray(arm.y[:, i]) for i in range(arm.y.shape[1])}
    out |= {f"u{i}": np.ascontiguousarray(arm.u[:, i]) for i in range(arm.u.shape[1])}
    return out


def _context(case: WarmupCase, kind: JobKind, channels: dict[str, np.ndarray], dt: float) -> JobContext:
    return JobContext(
        job_id="warmup",
        record_id="warmup",
        dt=dt,
        t0=0.0,
        channels=channels,
        inputs=list(case.inputs),
        outputs=list(case.outputs),
        references=list(case.references),
        params=kind.params_model(**case.params),
    )


def numba_kernels() -> list[Any]:
    """The numba dispatchers defined in the loaded ``sysid`` modules."""
    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:  # pragma: no cover - numba is a dependency
        return []
    seen: dict[int, Any] = {}
    for name, module in list(sys.modules.items()):
        if module is None or not (name == "sysid" or name.startswith("sysid.")):
            continue
        for obj in vars(module).values():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                seen[id(obj)] = obj
    return list(seen.values())


def thread_count() -> int:
    """OS threads of this process (1 = safe to fork); Python's count where /proc is missing."""
    try:
        return len(os.listdir("/proc/self/task"))
    except OSError:  # pragma: no cover - not Linux
        import threading

        return threading.active_count()


def lock_path() -> Path:
    """The host-wide lock of the warm-up, one per numba cache (``NUMBA_CACHE_DIR``, else next to sysid)."""
    import numba

    import sysid

    key = f"{numba.config.CACHE_DIR}|{Path(sysid.__file__).resolve().parent}"
    return Path(tempfile.gettempdir()) / f"sysid-warmup-{hashlib.sha256(key.encode()).hexdigest()[:16]}.lock"


@contextlib.contextmanager
def _one_at_a_time(path: Path, wait_s: float = LOCK_WAIT_S) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``path`` (released when the file closes, or the process dies)."""
    t0 = time.monotonic()
    try:
        f = open(path, "a+b")  # noqa: SIM115 - closed in finally
    except OSError as exc:  # no lock: warm up anyway
        log.warning("warm-up lock %s unavailable (%s); not waiting for other workers", path, exc)
        yield
        return
    try:
        while True:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() - t0 > wait_s:
                    log.warning("another warm-up held %s for %.0f s; warming up anyway", path, wait_s)
                    break
                time.sleep(0.1)
        if time.monotonic() - t0 > 1.0:
            log.info("waited %.1f s for another worker's warm-up (shared numba cache)", time.monotonic() - t0)
        yield
    finally:
        f.close()  # before the executor is forked: it does not inherit the lock


def warm_up(kinds: Mapping[str, JobKind], cases: tuple[WarmupCase, ...] = CASES) -> WarmupReport:
    """Run each case whose kind is in ``kinds`` once (results discarded); never raises on a case's failure.

    Parameters
    ----------
    kinds : mapping
        The worker's kinds by name (``service.kinds.registry()``); cases of other kinds are skipped.
    cases : tuple of WarmupCase
        The calls to make (default :data:`CASES`).

    Returns
    -------
    WarmupReport
        Timing, which cases ran and failed, how many ``sysid`` numba kernels have machine code, and the
        process's thread count afterwards (a warning is logged unless it is 1: forking needs one thread).
    """
    t0 = time.monotonic()
    ran: list[str] = []
    failed: list[str] = []
    channels: dict[str, np.ndarray] | None = None
    todo = [(case, kinds[case.kind]) for case in cases if case.kind in kinds]
    with _one_at_a_time(lock_path()) if todo else contextlib.nullcontext():
        for case, kind in todo:
            label = f"{case.kind}{dict(case.params)}"
            try:
                if channels is None:
                    channels = synthetic_channels()
                kind.compute(_context(case, kind, channels, dt=0.01))
                ran.append(label)
            except Exception as exc:  # a warm-up failure must not stop the worker: the job compiles instead
                log.warning("warm-up case %s failed: %s: %s", label, type(exc).__name__, exc, exc_info=True)
                failed.append(label)
    kernels = numba_kernels()
    ready = sum(1 for d in kernels if d.signatures)
    threads = thread_count()
    report = WarmupReport(
        seconds=time.monotonic() - t0,
        ran=tuple(ran),
        failed=tuple(failed),
        kernels_ready=ready,
        kernels_total=len(kernels),
        threads=threads,
    )
    log.info(
        "warm-up: %d cases in %.1f s (%d failed); numba kernels with machine code: %d of %d "
        "(the others are only called from inside compiled kernels)",
        len(ran),
        report.seconds,
        len(failed),
        ready,
        len(kernels),
    )
    if threads != 1:
        log.warning("warm-up left %d threads in the worker process: forking the executor is unsafe", threads)
    return report
