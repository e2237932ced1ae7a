"""The worker supervisor: ``python -m worker`` — runs ``SYSID_WORKERS`` RQ worker processes, the reaper
and the webhook dispatcher (worker/webhooks.py, on threads of this process: no job slot waits for a
receiver).

A worker that exits (lost broker, crash, ``kill -9``) is restarted with a short back-off, so workers come
back by themselves once the broker is reachable again. SIGTERM/SIGINT: warm shutdown of the workers
(finish the current job), then a cold one after the grace period; an interrupted job is re-run by the
next reaper.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
from typing import TYPE_CHECKING

import worker  # noqa: F401
from service.run import die_with_parent
from service.settings import Settings, get_settings

if TYPE_CHECKING:
    from worker.webhooks import Dispatcher

log = logging.getLogger("sysid.supervisor")


class Supervisor:
    def __init__(
        self, settings: Settings | None = None, n_workers: int | None = None, grace_s: float = 10.0
    ) -> None:
        self.settings = settings or get_settings()
        self.n = self.settings.workers if n_workers is None else n_workers
        self.grace_s = grace_s
        self.procs: list[subprocess.Popen | None] = [None] * self.n
        self.next_start = [0.0] * self.n
        self.failures = [0] * self.n
        self.stopping = False

    def _spawn(self, i: int) -> None:
        self.procs[i] = subprocess.Popen(
            [sys.executable, "-m", "worker.main"],
            start_new_session=True,
            env=os.environ.copy(),
            preexec_fn=die_with_parent,  # noqa: PLW1509  (a killed supervisor leaves no orphan workers)
        )
        log.info("worker %d started (pid %d)", i, self.procs[i].pid)

    def _check_children(self) -> None:
        now = time.monotonic()
        for i, p in enumerate(self.procs):
            if p is None:
                if now >= self.next_start[i]:
                    self._spawn(i)
                continue
            rc = p.poll()
            if rc is None:
                continue
            self.failures[i] = self.failures[i] + 1 if rc != 0 else 0
            delay = min(0.5 * 2 ** min(self.failures[i], 5), 10.0)
            log.warning("worker %d (pid %d) exited with %s; restarting in %.1f s", i, p.pid, rc, delay)
            self.procs[i] = None
            self.next_start[i] = now + delay

    def run(self) -> int:
        signal.signal(signal.SIGTERM, self._on_signal)
        signal.signal(signal.SIGINT, self._on_signal)
        from worker.reaper import Reaper

        reaper = None
        dispatcher: Dispatcher | None = None
        next_sweep = 0.0
        while not self.stopping:
            self._check_children()
            if time.monotonic() >= next_sweep:
                next_sweep = time.monotonic() + self.settings.reaper_interval_s
                dispatcher = dispatcher or self._start_dispatcher()
                try:
                    reaper = reaper or Reaper(self.settings)
                    reaper.sweep()
                except Exception as exc:  # broker down etc.: try again next interval
                    log.warning("reaper sweep failed: %s: %s", type(exc).__name__, exc)
            time.sleep(0.25)
        if dispatcher is not None:
            dispatcher.stop()
        self.shutdown()
        return 0

    def _start_dispatcher(self) -> Dispatcher | None:
        """The webhook dispatcher, started (``None`` if the data directory cannot be opened yet)."""
        from service import queue as q
        from worker.webhooks import Dispatcher

        try:
            dispatcher = Dispatcher(self.settings, q.connection(self.settings))
        except Exception as exc:  # noqa: BLE001 - tried again at the next turn of the loop
            log.warning("webhook dispatcher not started (tried again at the next sweep): %s: %s",
                        type(exc).__name__, exc)
            return None
        dispatcher.start()
        return dispatcher

    def _on_signal(self, signum: int, frame: object) -> None:
        self.stopping = True

    def shutdown(self) -> None:
        live = [p for p in self.procs if p is not None and p.poll() is None]
        for p in live:
            _send_signal(p, signal.SIGTERM)  # warm: finish the current job
        deadline = time.monotonic() + self.grace_s
        while time.monotonic() < deadline and any(p.poll() is None for p in live):
            time.sleep(0.1)
        for p in live:
            if p.poll() is None:
                _send_signal(p, signal.SIGTERM)  # second SIGTERM: cold shutdown, kills the work horse
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(p.poll() is None for p in live):
            time.sleep(0.1)
        for p in live:
            if p.poll() is None:
                _send_signal(p, signal.SIGKILL)
                p.wait()


def _send_signal(p: subprocess.Popen, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.kill(p.pid, sig)


def main() -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return Supervisor().run()


if __name__ == "__main__":
    sys.exit(main())
