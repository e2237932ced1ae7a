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

The two pipes carry one framed message each way per attempt (:func:`_send`, :func:`_receive`): a 4-byte
length, then the body — ``job_id`` and ``attempt`` as text to the child, a kind byte and the outcome as
JSON back (the outcome is RQ's job result, which RQ stores as JSON anyway). The parent waits with one
``poll`` object made per child: no pickling and no selector built per wait
(``multiprocessing.connection``'s ``Connection.poll`` builds one per call).
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import os
import random
import select
import signal
import struct
import traceback
from collections.abc import Callable
from typing import Any

import orjson

log = logging.getLogger("sysid.executor")

PR_SET_PDEATHSIG = 1
_HEADER = struct.Struct(">I")  # a message's body length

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
        self._to_child = self._from_child = -1  # the pipes' parent ends (-1: none)
        self._poller: select.poll | None = None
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
        jobs_r, jobs_w = os.pipe()  # parent -> child: the attempts
        outcomes_r, outcomes_w = os.pipe()  # child -> parent: their outcomes
        parent_pid = os.getpid()
        pid = os.fork()
        if pid == 0:  # the child
            os.close(jobs_w)
            os.close(outcomes_r)
            code = 0
            try:
                _serve(jobs_r, outcomes_w, self.target, parent_pid, self.after_fork)
            except BaseException:  # noqa: BLE001 - a child must never return into the parent's code
                code = 1
            finally:
                os._exit(code)
        os.close(jobs_r)
        os.close(outcomes_w)
        self._pid, self._to_child, self._from_child = pid, jobs_w, outcomes_r
        self._poller = select.poll()
        self._poller.register(outcomes_r, select.POLLIN)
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
        for fd in (self._to_child, self._from_child):
            if fd >= 0:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._to_child = self._from_child = -1
        self._poller = None

    # ------------------------------------------------------------------ one attempt (parent)
    def run(self, job_id: str, attempt: int) -> dict[str, Any]:
        """Run one attempt in the child and return its outcome.

        Raises ``ExecutorLostError`` if the child ends meanwhile; any exception raised into the wait (RQ's
        ``JobTimeoutException``, a cold shutdown's ``SystemExit``) kills the child and is re-raised.
        """
        self.start()
        poller = self._poller
        assert poller is not None
        tick_ms = max(1, int(self.tick_every * 1000))
        self.busy = True
        try:
            _send(self._to_child, f"{job_id}\n{attempt}".encode())
            if self.dispatched is not None:
                self.dispatched()
            while not poller.poll(tick_ms):  # readable: the outcome, or the child's end (EOF)
                if self.tick is not None:
                    self.tick()
            body = _receive(self._from_child)
        except (EOFError, OSError):
            status = self.reap()
            raise ExecutorLostError(f"the executor process ended ({_describe(status)})") from None
        except BaseException:
            self.kill()
            self.reap()
            raise
        finally:
            self.busy = False
        if body[:1] == b"e":
            raise ExecutorFailedError(body[1:].decode())
        return orjson.loads(body[1:])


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


def _send(fd: int, body: bytes) -> None:
    """Write one message (its length, then ``body``) to the pipe ``fd``."""
    data = memoryview(_HEADER.pack(len(body)) + body)
    while data:
        data = data[os.write(fd, data):]


def _receive(fd: int) -> bytes:
    """Read one message's body from the pipe ``fd``; ``EOFError`` if the writer closed it first."""
    data = os.read(fd, 65536)
    while len(data) < _HEADER.size:
        more = os.read(fd, 65536)
        if not more:
            raise EOFError
        data += more
    (size,) = _HEADER.unpack_from(data)
    end = _HEADER.size + size
    while len(data) < end:
        more = os.read(fd, max(65536, end - len(data)))
        if not more:
            raise EOFError
        data += more
    return data[_HEADER.size:end]


def _serve(
    jobs: int,
    outcomes: int,
    target: Callable[[str, int], dict[str, Any]],
    parent_pid: int,
    after_fork: Callable[[], None] | None,
) -> None:
    """The child's loop: run each attempt read from ``jobs`` (``job_id``, a newline, ``attempt``) and
    write its outcome to ``outcomes`` (``o`` and the JSON outcome, or ``e`` and the error's text)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides about shutdowns
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    signal.signal(signal.SIGALRM, signal.SIG_DFL)  # timeouts are the parent's (it kills this process)
    _die_with_parent(parent_pid)
    random.seed()
    if after_fork is not None:
        after_fork()
    while True:
        try:
            job_id, _, attempt_text = _receive(jobs).decode().partition("\n")
        except (EOFError, OSError):
            return  # the parent closed the pipe: exit
        attempt = int(attempt_text)
        try:
            reply = b"o" + orjson.dumps(target(job_id, attempt))
        except Exception as exc:  # the job function itself failed: the parent raises it into RQ
            log.error("executor: job %s attempt %s raised\n%s", job_id, attempt, traceback.format_exc())
            reply = b"e" + f"{type(exc).__name__}: {exc}".encode(errors="replace")
        _send(outcomes, reply)
