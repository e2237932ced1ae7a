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

An attempt may answer early (:func:`answer_now`): once its outcome is in place, before it is durable
and announced, so the parent records it in RQ and takes its next job while the child finishes (the
outcome's fsync, listing row and event). The parent hands the next attempt over only after the child
said it finished (:meth:`Executor.run` waits for that first), and a kill while it finishes and holds no
attempt is not done: such a kill is meant for the next attempt, not yet handed over, which then finds
its job canceled as it starts.

The two pipes carry framed messages (:func:`_send`, :class:`_Inbox`): a 4-byte length, then the body
— ``job_id`` and ``attempt`` as text to the child, a kind byte and the outcome as JSON back (the outcome
is RQ's job result, which RQ stores as JSON anyway): ``o`` the outcome, ``e`` the attempt's error, or
``a`` an early answer, followed by ``d`` once the attempt finished (with the text of an error after it,
if one came). The parent waits with one ``poll`` object made per child: no pickling and no selector
built per wait (``multiprocessing.connection``'s ``Connection.poll`` builds one per call).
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
        self._inbox: _Inbox | None = None
        self._poller: select.poll | None = None
        self.busy = False
        self.tick: Callable[[], None] | None = None  # called every ``tick_every`` s while an attempt runs
        self.dispatched: Callable[[], None] | None = None  # called once an attempt is handed to the child
        self.tick_every = 5.0
        self.forks = 0
        self._finishing = False  # the child answered its attempt early and has not said it finished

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
        self._inbox = _Inbox(outcomes_r)
        self._poller = select.poll()
        self._poller.register(outcomes_r, select.POLLIN)
        self.forks += 1
        log.info("executor process %d started", pid)

    def kill(self) -> None:
        """SIGKILL the child (safe from any thread; the parent's waiting thread reaps it), unless it
        finishes an attempt that answered early and holds no other (see the module doc)."""
        if self._pid and (self.busy or not self._finishing):
            with contextlib.suppress(ProcessLookupError):
                os.kill(self._pid, signal.SIGKILL)

    def reap(self) -> int | None:
        """Wait for a killed child; returns its wait status (``None`` if already reaped)."""
        pid, self._pid = self._pid, 0
        self._finishing = False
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
        self._inbox = self._poller = None

    # ------------------------------------------------------------------ one attempt (parent)
    def run(self, job_id: str, attempt: int) -> dict[str, Any]:
        """Run one attempt in the child and return its outcome (as soon as the attempt answers, which
        may be before it finished: :func:`answer_now`).

        Raises ``ExecutorLostError`` if the child ends meanwhile; any exception raised into the wait (RQ's
        ``JobTimeoutException``, a cold shutdown's ``SystemExit``) kills the child and is re-raised.
        """
        self._settle()
        self.start()
        self.busy = True
        try:
            _send(self._to_child, f"{job_id}\n{attempt}".encode())
            if self.dispatched is not None:
                self.dispatched()
            body = self._next_message()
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
        self._finishing = body[:1] == b"a"
        return orjson.loads(body[1:])

    def _settle(self) -> None:
        """Wait until the child finished the attempt that answered early (if one did)."""
        if not self._finishing:
            return
        try:
            body = self._next_message()
        except (EOFError, OSError):
            log.error("executor process %d ended while it finished an attempt (%s)", self._pid,
                      _describe(self.reap()))
            return
        except BaseException:
            self.kill()
            self.reap()
            raise
        self._finishing = False
        if body[1:]:
            log.error("executor: an attempt failed after its answer: %s", body[1:].decode(errors="replace"))

    def _next_message(self) -> bytes:
        """The child's next message, sending RQ's heartbeats (``tick``) while it takes."""
        poller, inbox = self._poller, self._inbox
        assert poller is not None and inbox is not None
        tick_ms = max(1, int(self.tick_every * 1000))
        while not inbox.has_message() and not poller.poll(tick_ms):  # readable: a message, or EOF
            if self.tick is not None:
                self.tick()
        return inbox.receive()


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


class _Inbox:
    """The reading end of a pipe of framed messages: what a read brings beyond one message (the child's
    early answer and its end can come in one read) is kept for the next."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self._data = b""

    def _missing(self) -> int:
        """How many bytes the next message still lacks (0: it is all here)."""
        if len(self._data) < _HEADER.size:
            return _HEADER.size - len(self._data)
        return max(0, _HEADER.size + _HEADER.unpack_from(self._data)[0] - len(self._data))

    def has_message(self) -> bool:
        return self._missing() == 0

    def receive(self) -> bytes:
        """The next message's body; ``EOFError`` if the writer closed the pipe first."""
        while (missing := self._missing()) > 0:
            more = os.read(self.fd, max(65536, missing))
            if not more:
                raise EOFError
            self._data += more
        end = _HEADER.size + _HEADER.unpack_from(self._data)[0]
        body, self._data = self._data[_HEADER.size:end], self._data[end:]
        return body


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
    global _answer
    inbox = _Inbox(jobs)
    while True:
        try:
            job_id, _, attempt_text = inbox.receive().decode().partition("\n")
        except (EOFError, OSError):
            return  # the parent closed the pipe: exit
        attempt = int(attempt_text)
        _answer = _EarlyAnswer(outcomes)
        try:
            reply = b"o" + orjson.dumps(target(job_id, attempt))
        except Exception as exc:  # the job function itself failed: the parent raises it into RQ
            log.error("executor: job %s attempt %s raised\n%s", job_id, attempt, traceback.format_exc())
            reply = b"e" + f"{type(exc).__name__}: {exc}".encode(errors="replace")
        answered, _answer = _answer.sent, None
        if answered:  # the parent has the outcome: tell it the attempt finished (and how, if it failed)
            reply = b"d" + (reply[1:] if reply[:1] == b"e" else b"")
        try:
            _send(outcomes, reply)
        except OSError:
            return  # the parent is gone (it closed its end while this attempt finished)


class _EarlyAnswer:
    """The running attempt's way to answer the parent before it finished (:func:`answer_now`)."""

    def __init__(self, outcomes: int) -> None:
        self.outcomes = outcomes
        self.sent = False

    def send(self, outcome: dict[str, Any]) -> None:
        _send(self.outcomes, b"a" + orjson.dumps(outcome))
        self.sent = True


_answer: _EarlyAnswer | None = None  # in the child, while an attempt runs


def answer_now(outcome: dict[str, Any]) -> bool:
    """Answer the parent with the running attempt's ``outcome`` now, before the attempt finished.

    For an attempt whose outcome is decided and in place: the parent records it in RQ and takes its next
    job while the attempt finishes (the outcome's fsync, its listing row and event). What the attempt
    returns afterwards is not sent; an error after it is logged by the parent. Returns ``False`` (and
    sends nothing) outside an executor's child, where the attempt's return value is its answer.
    """
    if _answer is None or _answer.sent:
        return False
    _answer.send(outcome)
    return True
