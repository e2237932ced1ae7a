"""The executor: one pre-started child process per RQ worker that runs job attempts, job after job.

RQ's default worker forks a work horse for every job (~8 ms for the fork of a ~250 MB worker, and the
wait for the horse, on every job). Here the RQ worker (the parent, ``worker.main``) forks one child once,
after the warm-up (modules imported, numba kernels compiled), and hands it ``(job_id, attempt)`` over a
pipe; the child runs the attempt (``worker.tasks.run_attempt``) and answers with the outcome. Meanwhile
the parent waits on the pipe and sends RQ's heartbeats, so nothing about a job's guarantees changes:

- cancel: RQ's stop-job command reaches the parent (its pub/sub thread), which SIGKILLs the child;
- timeout: RQ's alarm interrupts the parent's wait, the parent SIGKILLs the child (a long C call in the
  child cannot delay it) and records the timeout;
- crash: a child killed from outside (OOM) ends the wait with :class:`ExecutorLostError`; RQ records the
  attempt failed and the reaper re-runs it;
- the parent killed: the child gets SIGKILL from the kernel (``PR_SET_PDEATHSIG``).

The child is replaced (forked again from the parent) only after it had to be killed or died.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing.connection as mpc
import os
import random
import signal
import traceback
from collections.abc import Callable
from multiprocessing import Pipe
from typing import Any

log = logging.getLogger("sysid.executor")

PR_SET_PDEATHSIG = 1

_active: Executor | None = None


class ExecutorLostError(RuntimeError):
    """The executor process ended while it ran an attempt (killed by a cancel, a timeout or from outside)."""


class ExecutorFailedError(RuntimeError):
    """The attempt raised in the executor process (the job function itself failed, not the job's kind)."""


def active() -> Executor | None:
    """The executor of this process's RQ worker (``None`` outside a worker: attempts run inline)."""
    return _active


def set_active(executor: Executor | None) -> None:
    global _active
    _active = executor


class Executor:
    """A child process that runs ``target(job_id, attempt)`` for the parent, one call at a time.

    Parameters
    ----------
    target : the function the child runs (``worker.tasks.run_attempt``); returns a JSON-ready dict.
    after_fork : called in the child right after the fork (drop the parent's broker connections).
    """

    def __init__(
        self,
        target: Callable[[str, int], dict[str, Any]],
        after_fork: Callable[[], None] | None = None,
    ) -> None:
        self.target = target
        self.after_fork = after_fork
        self._pid = 0
        self._conn: mpc.Connection | None = None
        self.busy = False
        self.tick: Callable[[], None] | None = None  # called every ``tick_every`` s while an attempt runs
        self.dispatched: Callable[[], None] | None = None  # called once an attempt is handed to the child
        self.tick_every = 5.0
        self.forks = 0

    @property
    def pid(self) -> int:
        """The child's pid (0 when there is none)."""
        return self._pid

    # ------------------------------------------------------------------ lifecycle (parent)
    def start(self) -> None:
        """Fork the child unless a live one is there."""
        if self._pid and self._alive():
            return
        self._close()
        parent_end, child_end = Pipe(duplex=True)
        parent_pid = os.getpid()
        pid = os.fork()
        if pid == 0:  # the child
            parent_end.close()
            code = 0
            try:
                _serve(child_end, self.target, parent_pid, self.after_fork)
            except BaseException:  # noqa: BLE001 - a child must never return into the parent's code
                code = 1
            finally:
                os._exit(code)
        child_end.close()
        self._pid, self._conn = pid, parent_end
        self.forks += 1
        log.info("executor process %d started", pid)

    def kill(self) -> None:
        """SIGKILL the child (safe from any thread; the parent's waiting thread reaps it)."""
        if self._pid:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGKILL)

    def reap(self) -> int | None:
        """Wait for a killed child; returns its wait status (``None`` if already reaped)."""
        pid, self._pid = self._pid, 0
        self._close()
        if not pid:
            return None
        try:
            return os.waitpid(pid, 0)[1]
        except ChildProcessError:
            return None

    def stop(self) -> None:
        """End the child (between attempts: it exits when its pipe closes; otherwise it is killed)."""
        if self.busy:
            self.kill()
        self._close()
        if self._pid:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self._pid, 0)
            self._pid = 0

    def _alive(self) -> bool:
        try:
            pid, _status = os.waitpid(self._pid, os.WNOHANG)
        except ChildProcessError:
            return False
        return pid == 0

    def _close(self) -> None:
        if self._conn is not None:
            with contextlib.suppress(OSError):
                self._conn.close()
            self._conn = None

    # ------------------------------------------------------------------ one attempt (parent)
    def run(self, job_id: str, attempt: int) -> dict[str, Any]:
        """Run one attempt in the child and return its outcome.

        Raises ``ExecutorLostError`` if the child ends meanwhile; any exception raised into the wait (RQ's
        ``JobTimeoutException``, a cold shutdown's ``SystemExit``) kills the child and is re-raised.
        """
        self.start()
        conn = self._conn
        assert conn is not None
        self.busy = True
        try:
            conn.send((job_id, attempt))
            if self.dispatched is not None:
                self.dispatched()
            while not conn.poll(self.tick_every):
                if self.tick is not None:
                    self.tick()
            kind, value = conn.recv()
        except (EOFError, OSError):
            status = self.reap()
            raise ExecutorLostError(f"the executor process ended ({_describe(status)})") from None
        except BaseException:
            self.kill()
            self.reap()
            raise
        finally:
            self.busy = False
        if kind == "error":
            raise ExecutorFailedError(value)
        return value


def _describe(status: int | None) -> str:
    if status is None:
        return "already reaped"
    if os.WIFSIGNALED(status):
        return f"signal {signal.Signals(os.WTERMSIG(status)).name}"
    return f"exit code {os.WEXITSTATUS(status)}"


def _die_with_parent(parent_pid: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux); exit if it already has."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(0)


def _serve(
    conn: mpc.Connection,
    target: Callable[[str, int], dict[str, Any]],
    parent_pid: int,
    after_fork: Callable[[], None] | None,
) -> None:
    """The child's loop: run each ``(job_id, attempt)`` received; answer ``("ok"|"error", value)``."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides about shutdowns
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)  # timeouts are the parent's (it kills this process)
    _die_with_parent(parent_pid)
    random.seed()
    if after_fork is not None:
        after_fork()
    while True:
        try:
            job_id, attempt = conn.recv()
        except (EOFError, OSError):
            return  # the parent closed the pipe: exit
        try:
            reply: tuple[str, Any] = ("ok", target(job_id, attempt))
        except Exception as exc:  # the job function itself failed: the parent raises it into RQ
            log.error("executor: job %s attempt %s raised\n%s", job_id, attempt, traceback.format_exc())
            reply = ("error", f"{type(exc).__name__}: {exc}")
        conn.send(reply)
